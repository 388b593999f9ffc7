"""Hardware abstraction: motion-capture sources and DAC/amplifier drivers."""

import hil  # noqa: F401  (sets up the numba cache before numba is imported)
