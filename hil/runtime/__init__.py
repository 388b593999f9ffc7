"""Layer 2, the runtime (what the target computer runs): estimator, control, trajectory,
flight plans, drive synthesis, safety, the flight log layout and the runtime's tick.

Imports ``hil.core`` and ``drivers`` only; never ``firmware_sim`` (the simulated world,
its peer on the same layer) nor the rig above (``tests/test_layers.py``).
"""
