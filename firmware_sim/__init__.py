"""The simulated world: robot plant, Vicon emulator, amplifier, loopback endpoint."""

import hil  # noqa: F401  (sets up the numba cache before numba is imported)
