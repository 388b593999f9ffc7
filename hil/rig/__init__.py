"""Layer 3, the rig: the only place that composes the runtime (``hil.runtime``) and the
simulated world (``firmware_sim``): assembly, the compiled loops, lockstep, the
real-time flight, the world process, replay, pre-flight checks and CPU placement.

Imports everything below it; nothing below imports it (``tests/test_layers.py``).
"""
