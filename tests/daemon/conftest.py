"""Fixtures the daemon's tests share."""

from __future__ import annotations

import pytest


@pytest.fixture
def real_daemon(tmp_path):
    """The daemon's own loop and world on the shipped config (``RigVehicle``, started;
    skipped with the measured reason when this machine's pre-flight check refuses),
    closed afterwards whatever the test did; yields (rig, cfg)."""
    from hil.daemon.rig import RigVehicle
    from hil.rig.preflight import PreflightRefused
    from tests.support.realtime import rt_config

    cfg = rt_config()
    rig = RigVehicle(cfg, log_dir=tmp_path / "flights")
    try:
        try:
            rig.start()
        except PreflightRefused as exc:
            pytest.skip(f"pre-flight check refused on this machine: {exc}")
        yield rig, cfg
    finally:
        rig.close()


@pytest.fixture
def lockstep_daemon(tmp_path):
    """The daemon on the shipped config with its robot stepped in the loop itself
    (``--world lockstep``): the full physics on virtual time, so it flies to the end
    on any machine; closed afterwards whatever the test did; yields (rig, cfg)."""
    from hil.core.config import load_config
    from hil.daemon.rig import RigVehicle

    cfg = load_config()
    rig = RigVehicle(cfg, world="lockstep", log_dir=tmp_path / "flights")
    try:
        rig.start()
        yield rig, cfg
    finally:
        rig.close()
