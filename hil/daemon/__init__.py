"""The ``hil-run`` daemon's host-facing side: lifecycle, MAVLink 2 endpoint, missions,
parameters and signing.

Everything here talks to the running rig only through :class:`hil.daemon.vehicle.Vehicle`,
so the same endpoint serves the real-time executive and the pure-Python
:class:`hil.daemon.vehicle.SimulatedVehicle` used in tests. None of it runs in, or
waits on, the 10 kHz loop.
"""
