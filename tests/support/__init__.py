"""What the tests share that is not a fixture: plain helpers, imported as
``tests.support.<module>`` (fixtures live in the ``conftest.py`` files). Nothing here
is a test or is collected; no module here imports a test module.

    configs     the configurations several test modules use, each defined once
    realtime    the real-time tests' settings and their honest, measured skips
    ideal_loop  the controller on the noise-free plant, fed the true state
    mavlink     a pymavlink ground station for the daemon's tests
    vicon       Vicon datagrams and loopback ports
    stats       checks on percentile dictionaries
    layers      the layer table (tests/test_layers.py checks the code against it,
                tests/test_test_layout.py the test tree)
"""

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]  # the repository root
