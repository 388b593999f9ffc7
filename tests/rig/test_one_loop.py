"""Every mode runs the same loop (hil.rig.rig_loop): a lockstep flight, recorded as a
real-time flight records itself, replays bit for bit through the loop's player stage.

Deterministic on any machine (no clock, no socket), so the datagram playback that
``hil-replay`` runs is checked even where the real-time tests skip.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.dac import ring as dac_ring
from firmware_sim.plant import unknowns_from_config
from hil.core.config import load_config
from hil.rig import lockstep
from hil.rig.assembly import build_runtime
from hil.rig.loop_stages import (
    EV_CUT_AFTER_TICK,
    EV_CUT_BEFORE_TICK,
    RC_FULL,
    RC_N_EV,
    RC_N_REC,
    ReplayRecord,
    new_replay_record,
)
from hil.rig.replay import replay_ticks
from hil.runtime import flightlog
from hil.runtime.flight import load_flight
from hil.runtime.safety import CAUSE_KILL, CAUSE_OVERLOAD, safety_inputs
from hil.runtime.tick import runtime_bundle

TRUTH_COLUMNS = [*range(flightlog.L_POS, flightlog.L_POS + 3),
                 *range(flightlog.L_ZAXIS, flightlog.L_ZAXIS + 3)]


def _lockstep_with_datagrams(cfg: dict, flight_name: str, n: int):
    flight = load_flight(flight_name)
    a = lockstep.build(cfg, flight, unknowns_from_config(cfg), None, record_datagrams=n // 10)
    log = np.zeros((n, flightlog.LOG_N))
    try:
        done = lockstep.run(a, 0, n, log)
    finally:
        lockstep.close_dac(a["driver"], a["board"])
    rec = a["dgram_rec"]
    m = int(rec.counts[RC_N_REC])
    trimmed = ReplayRecord(rec.tick[:m].copy(), rec.len[:m].copy(), rec.bytes[:m].copy(),
                           rec.frame[:m].copy(), rec.dac_ns[:m].copy(),
                           np.zeros((0, 4), np.int64), rec.counts.copy())
    return flight, log[:done], trimmed


def _replayed(cfg: dict, flight, rec: ReplayRecord, n: int) -> np.ndarray:
    ring = dac_ring.new_ring(3, 64, [0, 0, 0])
    ring[dac_ring.H_ARMED] = 1
    r = build_runtime(cfg, flight, None, ring)
    r["si"] = safety_inputs()
    out = np.zeros((n, flightlog.LOG_N))
    rows = replay_ticks(np.arange(n), rec, runtime_bundle(r), (r["coef"], r["knots"], 0), out)
    assert rows == n
    return out


@pytest.mark.parametrize("flight_name,actuators", [("traj_1s", "volts"),
                                                   ("hover", "wrench")])
def test_a_lockstep_flight_replays_bit_for_bit_from_its_datagrams(flight_name, actuators):
    cfg = load_config(overrides=[f'sim.actuators="{actuators}"'])
    n = 8000  # 0.8 s: adaptation on (from 0.2 s), the trajectory under way
    flight, rows, rec = _lockstep_with_datagrams(cfg, flight_name, n)
    assert rows.shape[0] == n
    # 500 Hz camera: about one datagram per 20 ticks, every one kept
    assert 0.9 * n / 20 <= rec.tick.shape[0] <= 1.1 * n / 20 and rec.counts[RC_FULL] == 0
    out = _replayed(cfg, flight, rec, n)
    keep = [c for c in range(flightlog.LOG_N) if c not in TRUTH_COLUMNS]
    assert np.array_equal(out[:, keep].view(np.uint64), rows[:, keep].view(np.uint64))
    assert not out[:, TRUTH_COLUMNS].any()  # replay does not know the truth


def test_a_missing_datagram_changes_the_replay():
    """The comparison above can fail: drop one datagram and the rows part."""
    cfg = load_config()
    n = 4000
    flight, rows, rec = _lockstep_with_datagrams(cfg, "hover", n)
    j = rec.tick.shape[0] // 2
    keep = np.ones(rec.tick.shape[0], bool)
    keep[j] = False
    holed = ReplayRecord(rec.tick[keep], rec.len[keep], rec.bytes[keep], rec.frame[keep],
                         rec.dac_ns[keep], rec.events, rec.counts)
    out = _replayed(cfg, flight, holed, n)
    diff = np.any(out[:, flightlog.L_POS_EST:flightlog.L_POS_EST + 3]
                  != rows[:, flightlog.L_POS_EST:flightlog.L_POS_EST + 3], axis=1)
    assert diff.any() and int(np.argmax(diff)) == int(rec.tick[j])


def test_a_lockstep_flight_records_nothing_by_default():
    cfg = load_config()
    a = lockstep.build(cfg, load_flight("hover"), unknowns_from_config(cfg), None)
    try:
        lockstep.run(a, 0, 200, np.zeros((200, flightlog.LOG_N)))
    finally:
        lockstep.close_dac(a["driver"], a["board"])
    assert a["dgram_rec"].tick.shape[0] == 0 and a["dgram_rec"].counts[RC_FULL] > 0
    assert new_replay_record(0, 1, 0).counts[RC_N_REC] == 0


@pytest.mark.parametrize("kind,cause,first_cut_row", [
    (EV_CUT_BEFORE_TICK, CAUSE_KILL, 2000),  # latched before the tick: that tick is cut
    (EV_CUT_AFTER_TICK, CAUSE_OVERLOAD, 2001),  # after it: the next tick is
])
def test_recorded_cut_offs_latch_where_the_live_run_latched_them(kind, cause, first_cut_row):
    cfg = load_config()
    n = 3000
    flight, _, rec = _lockstep_with_datagrams(cfg, "hover", n)
    events = np.array([[2000, kind, cause, 0]], np.int64)
    counts = rec.counts.copy()
    counts[RC_N_EV] = 1
    with_event = ReplayRecord(rec.tick, rec.len, rec.bytes, rec.frame, rec.dac_ns, events,
                              counts)
    out = _replayed(cfg, flight, with_event, n)
    cut = out[:, flightlog.L_CUTOFF]
    assert not cut[:first_cut_row].any()
    assert np.all(cut[first_cut_row:] == cause)


def test_the_named_stages_are_rig_loops_own_parameters_in_order():
    """Every mode hands its stages by name (``*Stages(world=...)``): a parameter added,
    dropped or reordered in ``rig_loop`` without ``Stages`` would hand a stage to the
    wrong slot, so the two are held to each other."""
    import inspect

    from hil.rig.rig_loop import Stages, rig_loop

    params = list(inspect.signature(rig_loop.py_func).parameters)
    assert params[:5] == ["span", "ctl", "R", "ref", "log"]
    assert list(Stages._fields) == params[5:]
    assert all(v is None for v in Stages())
