"""The rig's lifecycle (hil.rig.rig.Rig): every transition, legal and illegal, and the
clean-up on every exit path.

These test the lifecycle's mechanics, not what a user's flight gets: they run with
the pre-flight check off (``executive.preflight_s = 0``), SCHED_OTHER and no mlockall,
so they hold on a loaded machine. The safety defaults themselves (the check before
every arm, its refusal leaving nothing behind) are tested where users meet them, in
tests/test_realtime.py and tests/test_daemon.py. The world-process cases spawn the
real ``hil.rig.world`` (but never fly a real-time loop) and are marked ``rt``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

import hil.rig.rig as rig_mod
from drivers.dac import ring
from drivers.dac.base import LifecycleState
from hil.core.config import ConfigError, RigConfig, load_config
from hil.rig.rig import MAX_TRUTH_ROWS, Rig, RigError, RigState, RigStateError
from hil.rig.world import WC_STOP, WC_TICKS
from hil.runtime.flight import load_flight
from tests.support.realtime import process_alive

MECHANICS = ["executive.preflight_s=0.0", "executive.fifo_priority=0",
             "executive.mlockall=false", "executive.gc_freeze=false", "vicon.port=0"]

U, INACTIVE, ACTIVE = RigState.UNCONFIGURED, RigState.INACTIVE, RigState.ACTIVE


def _cfg(*extra: str) -> dict:
    return load_config(overrides=[*MECHANICS, *extra])


def _shm_gone(name: str | None) -> bool:
    return name is None or not Path(f"/dev/shm/{name.lstrip('/')}").exists()


@pytest.fixture
def hover():
    return load_flight("hover")


def _to(state: RigState, rig: Rig, flight) -> Rig:
    if state in (INACTIVE, ACTIVE):
        rig.configure(flight, truth_rows=1000)
    if state is ACTIVE:
        rig.activate()
    return rig


# ----------------------------------------------------------------- transitions
def test_every_legal_transition_without_a_world(hover):
    rig = Rig(_cfg(), world="none")
    assert rig.state is U
    assert rig.configure(hover, truth_rows=1000) is rig and rig.state is INACTIVE
    drv, ep = rig.driver, rig.endpoint
    assert drv.state is LifecycleState.INACTIVE and rig.r is not None and rig.sock is not None
    assert rig.activate() is rig and rig.state is ACTIVE
    assert rig.plan is not None and rig.plan.check is None  # the check is off here
    rig.arm()
    assert drv.state is LifecycleState.ACTIVE and drv.out_buf[ring.H_ARMED] == 1
    assert rig.deactivate() is rig and rig.state is INACTIVE
    assert drv.out_buf[ring.H_ARMED] == 0  # outputs safe first
    assert rig.cleanup() is rig and rig.state is U
    assert drv.state is LifecycleState.FINALIZED and rig.driver is None
    assert _shm_gone(ep.name if ep is not None else None)
    assert rig.plan is not None  # the outcome stays readable after cleanup
    # UNCONFIGURED again: the same rig can be configured for the next flight, afresh
    rig.configure(hover, truth_rows=1000)
    assert rig.plan is None and rig.driver is not drv
    rig.activate().deactivate().cleanup()
    assert rig.state is U


ILLEGAL = [
    (U, "activate"), (U, "deactivate"), (U, "cleanup"), (U, "arm"), (U, "start_loop"),
    (INACTIVE, "configure"), (INACTIVE, "deactivate"), (INACTIVE, "arm"),
    (INACTIVE, "start_loop"),
    (ACTIVE, "configure"), (ACTIVE, "activate"), (ACTIVE, "cleanup"),
]


@pytest.mark.parametrize(("state", "op"), ILLEGAL, ids=[f"{s.value}-{o}" for s, o in ILLEGAL])
def test_illegal_transitions_raise_and_change_nothing(hover, state, op):
    with Rig(_cfg(), world="none") as rig:
        _to(state, rig, hover)
        call = {"configure": lambda: rig.configure(hover, truth_rows=1000),
                "activate": rig.activate, "deactivate": rig.deactivate,
                "cleanup": rig.cleanup, "arm": rig.arm,
                "start_loop": lambda: rig.start_loop(lambda t0: None)}[op]
        with pytest.raises(RigStateError, match=f"in state {state.value}"):
            call()
        assert rig.state is state
    assert rig.state is U  # and the context manager still took it down


def test_the_loop_thread_starts_once(hover):
    with Rig(_cfg(), world="none") as rig:
        _to(ACTIVE, rig, hover)
        rig.start_loop(lambda t0: None).join(5)
        with pytest.raises(RigStateError, match="already started"):
            rig.start_loop(lambda t0: None)


def test_unknown_world_is_refused():
    with pytest.raises(RigError, match="unknown world"):
        Rig(_cfg(), world="moon")


def test_shutdown_is_idempotent_from_every_state(hover):
    for state in (U, INACTIVE, ACTIVE):
        rig = _to(state, Rig(_cfg(), world="none"), hover)
        rig.shutdown()
        rig.shutdown()
        assert rig.state is U


# ----------------------------------------------------------------- exit paths
@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()],
                         ids=["exception", "ctrl-c"])
def test_leaving_the_with_block_makes_outputs_safe_and_frees_everything(hover, exc):
    with pytest.raises(type(exc)):
        with Rig(_cfg(), world="none") as rig:
            _to(ACTIVE, rig, hover)
            rig.arm()
            drv, name = rig.driver, rig.endpoint.name
            raise exc
    assert rig.state is U
    assert drv.out_buf[ring.H_ARMED] == 0 and drv.state is LifecycleState.FINALIZED
    assert _shm_gone(name)


def test_a_failing_configure_frees_what_it_made(hover, monkeypatch):
    made = []
    real = rig_mod.open_driver

    def recording(*a, **k):
        out = real(*a, **k)
        made.append(out)
        return out

    def no_socket(*a, **k):
        raise OSError("port busy")

    monkeypatch.setattr(rig_mod, "open_driver", recording)
    monkeypatch.setattr(rig_mod, "udp_socket", no_socket)
    rig = Rig(_cfg(), world="none")
    with pytest.raises(RigError, match="port busy"):  # bad input now, said as such
        rig.configure(hover, truth_rows=1000)
    assert rig.state is U and rig.driver is None
    (drv, _, ep), = made
    assert drv.state is LifecycleState.FINALIZED and _shm_gone(ep.name)


@pytest.mark.parametrize("rows", [0, -5, MAX_TRUTH_ROWS + 1, 2.5, "many"])
def test_the_truth_record_size_is_checked_before_anything_is_made(hover, monkeypatch, rows):
    monkeypatch.setattr(rig_mod, "open_driver",
                        lambda *a, **k: pytest.fail("created a driver for a bad size"))
    rig = Rig(_cfg(), world="loopback")
    with pytest.raises(RigError, match="truth rows"):
        rig.configure(hover, truth_rows=rows)
    assert rig.state is U


def test_the_ring_size_from_config_is_checked(hover):
    with pytest.raises(ConfigError, match="dac.ring_slots"):  # the schema refuses it ...
        _cfg("dac.ring_slots=1099511627776")
    data = _cfg().plain()
    data["dac"]["ring_slots"] = 1 << 40  # ... and the rig, in a config built past it
    cfg = RigConfig._of(data)  # on purpose (no tool can)
    with pytest.raises(RigError, match="dac.ring_slots"):
        Rig(cfg, world="none").configure(hover)


def test_a_failing_stop_still_winds_everything_down(hover):
    rig = _to(ACTIVE, Rig(_cfg(), world="none"), hover)
    rig.arm()

    def bad_stop():
        raise RuntimeError("stop word")

    with pytest.raises(RuntimeError, match="stop word"):
        rig.deactivate(bad_stop)
    assert rig.state is INACTIVE and rig.driver.out_buf[ring.H_ARMED] == 0
    rig.cleanup()
    assert rig.state is U


def test_a_loop_error_is_kept_for_the_caller(hover):
    with Rig(_cfg(), world="none") as rig:
        _to(ACTIVE, rig, hover)
        seen = []

        def body(t0: int) -> None:
            assert t0 > 0
            raise ValueError("in the loop")

        rig.start_loop(body, on_error=seen.append)
        rig.wait_started()
        rig.deactivate()
        assert isinstance(rig.loop_error, ValueError) and seen == [rig.loop_error]


# ----------------------------------------------------------------- with the world process
@pytest.mark.rt
def test_world_process_lifecycle_and_its_confirmation(hover, monkeypatch):
    """configure makes three segments, activate starts the world, the loop thread's t0
    starts it ticking on the (safe) ring, deactivate proves the outputs safe from the
    world's side and stops it, cleanup unlinks everything."""
    made: list[str] = []
    real = rig_mod._shm

    def recording(n_bytes: int):
        seg = real(n_bytes)
        made.append(seg.name)
        return seg

    monkeypatch.setattr(rig_mod, "_shm", recording)
    with Rig(_cfg(), world="loopback") as rig:
        rig.configure(hover, truth_rows=20_000)
        assert len(made) == 3 and rig.proc is None
        ring_name = rig.endpoint.name
        rig.activate()
        pid = rig.world_pid
        assert pid is not None and rig.world_exited() is None
        rig.start_loop(lambda t0: time.sleep(0.2))
        assert rig.wait_started() > 0
        rig.thread.join(5)
        rig.deactivate()
        assert rig.wc[WC_STOP] == 1 and rig.wc[WC_TICKS] > 0
        assert rig.outputs_safe is True
        assert rig.world_report is not None and rig.world_report["pid"] == pid
        assert not np.isnan(rig.truth[: int(rig.wc[WC_TICKS])]).all()
    assert rig.state is U and rig.world_pid == pid and not process_alive(pid)
    assert all(_shm_gone(n) for n in [*made, ring_name])


@pytest.mark.rt
def test_an_interrupted_activate_stops_the_world_and_leaves_nothing(hover, monkeypatch):
    """A raise while the world starts (what hil-run's SIGTERM handler does): the world
    is stopped again, the rig stays INACTIVE, and cleanup frees every segment."""
    made: list[str] = []
    real = rig_mod._shm
    monkeypatch.setattr(rig_mod, "_shm",
                        lambda n: made.append((seg := real(n)).name) or seg)
    rig = Rig(_cfg(), world="loopback").configure(hover, truth_rows=1000)
    started = time.monotonic()

    class Stop(Exception):
        pass

    def interrupt():
        if rig.proc is not None and time.monotonic() - started > 0.2:
            raise Stop

    with pytest.raises(Stop):
        rig.activate(interrupt)
    assert rig.state is INACTIVE and rig.world_exited() is not None
    assert rig.driver.out_buf[ring.H_ARMED] == 0
    ring_name = rig.endpoint.name
    rig.cleanup()
    assert all(_shm_gone(n) for n in [*made, ring_name]) and len(made) == 3
