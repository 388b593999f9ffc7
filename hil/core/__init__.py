"""Layer 0, core primitives: clock, pacing, scheduling, sockets, histograms, overload,
unmanaged views, rotation, rng, config, the crash-safe recorder, the numba cache.

Imports nothing of ``drivers``, ``firmware_sim`` or the rest of ``hil``
(``tests/test_layers.py`` holds the rule).
"""
