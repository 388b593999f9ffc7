"""The simulated world: robot plant, Vicon emulator, amplifier, loopback endpoint."""
