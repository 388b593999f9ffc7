"""Layer 4, tools: Table 1, the fault matrix, plots, the estimates store, ``hil-bench``'s
measurements. Import anything below; never ``hil.daemon`` or ``hil.cli``
(``tests/test_layers.py``).
"""
