"""Each fault class through the real lockstep kernel: cause, timing, safe outputs, log.

For every class: the cut-off cause; the cut-off in the same tick its detection
condition first holds (read back from the log); the outputs safe as seen by the
world (amplifier volts, not the runtime's belief); the log complete (one row per
executed tick) and readable with one numpy call. Storms of bad datagrams must not
cut off a healthy flight. Through hil-sim (--inject, its log): tests/cli/test_sim.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from hil.core.config import load_config
from hil.rig.lockstep import fly
from hil.runtime import flightlog
from hil.runtime.flight import load_flight
from hil.runtime.safety import CAUSE_NAMES

ONSET = 1.0
DT = 1e-4


def _fly(spec: str, duration: float = 2.0, **over):
    cfg = load_config(overrides=[f"{k}={v}" for k, v in over.items()])
    res = fly(cfg, load_flight("hover"), None, duration_s=duration, injections=[spec])
    return cfg, res.rows, res.summary


def _log(rows):
    rec = flightlog.as_records(rows)
    ticks = np.rint(rec["t"] / DT).astype(int)
    return rec, ticks


def _cut_index(rec):
    nz = np.nonzero(rec["cutoff"])[0]
    return int(nz[0]) if len(nz) else None


def _assert_safe_and_complete(s, rows, cause):
    c = s["cutoff"]
    assert c is not None and c["cause"] == cause, c
    assert c["outputs_safe"] is True, c  # the world's amplifier outputs, not our belief
    rec, ticks = _log(rows)
    assert len(rows) == s["ticks"]
    # one row per executed tick, contiguous, and the latch holds to the end
    assert np.all(np.diff(ticks) == 1)
    i = _cut_index(rec)
    assert ticks[i] == c["tick"]
    assert np.all(rec["cutoff"][i:] == CAUSE_NAMES.index(cause))
    assert np.all(rec["wrench"][i:] == 0.0)
    return rec, ticks, i


def test_stale_pose_cuts_off_the_tick_the_pose_is_too_old():
    cfg, rows, s = _fly(f"stale-pose@{ONSET}")
    rec, ticks, i = _assert_safe_and_complete(s, rows, "stale-pose")
    stale = round(cfg["safety"]["stale_pose_s"] / DT)
    last_pose = ticks[:i][rec["pose_new"][:i] > 0][-1]
    assert ticks[i] - last_pose == stale + 1  # the first tick where k - last > stale


def test_nan_pose_is_rejected_and_goes_stale():
    _, rows, s = _fly(f"nan@{ONSET}")
    _assert_safe_and_complete(s, rows, "stale-pose")
    assert s["vicon"]["receiver"]["non_finite"] > 0


def test_teleport_trips_the_geofence_the_tick_the_estimate_leaves():
    cfg, rows, s = _fly(f"teleport@{ONSET}")
    rec, ticks, i = _assert_safe_and_complete(s, rows, "geofence")
    lo, hi = np.array(cfg["safety"]["volume_min_m"]), np.array(cfg["safety"]["volume_max_m"])
    out = np.any((rec["pos_est"] < lo) | (rec["pos_est"] > hi), axis=1)
    assert int(np.argmax(out)) == i


@pytest.mark.parametrize("spec,causes", [(f"flyaway@{ONSET}", ("geofence", "tilt", "rate")),
                                         (f"tilt@{ONSET}", ("rate", "tilt"))])
def test_pushed_and_tipped_robots_are_cut_off(spec, causes):
    cfg, rows, s = _fly(spec)
    assert s["cutoff"]["cause"] in causes
    rec, ticks, i = _assert_safe_and_complete(s, rows, s["cutoff"]["cause"])
    if s["cutoff"]["cause"] == "rate":
        fast = np.any(np.abs(rec["omega_est"]) > cfg["safety"]["rate_max_rad_s"], axis=1)
        assert int(np.argmax(fast)) == i


@pytest.mark.parametrize("spec,detail", [(f"sigterm@{ONSET}", "sigterm"),
                                         (f"sigint@{ONSET}", "sigint"),
                                         (f"driver-error@{ONSET}", "code 1")])
def test_kill_signals_and_driver_errors_cut_off_in_the_tick_they_are_seen(spec, detail):
    _, rows, s = _fly(spec)
    cause = "driver-error" if spec.startswith("driver") else "kill"
    _assert_safe_and_complete(s, rows, cause)
    assert s["cutoff"]["detail"] == detail
    assert s["cutoff"]["detect_ticks"] == 0


def test_latch_survives_a_burst_of_good_frames():
    _, rows, s = _fly(f"sigterm@{ONSET}")
    rec, ticks, i = _assert_safe_and_complete(s, rows, "kill")
    assert rec["pose_new"][i + 1:].sum() >= 5  # frames kept arriving, the latch held


def test_stall_is_an_overload_cut_off_when_the_loop_resumes():
    cfg, rows, s = _fly(f"stall@{ONSET}")
    c = s["cutoff"]
    assert c["cause"] == "overload" and c["outputs_safe"] is True
    rec, ticks = _log(rows)
    gap = np.diff(ticks)
    assert gap.max() == round(cfg["faults"]["stall_s"] / DT) + 1  # the held ticks are missing
    assert c["tick"] == ticks[int(np.argmax(gap)) + 1]  # cut off at the resume tick


def test_sigkill_leaves_only_the_watchdog_which_zeroes_the_outputs():
    cfg, rows, s = _fly(f"sigkill@{ONSET}")
    assert s["cutoff"] is None  # nothing of ours ran after the kill
    w = s["world_outputs_safe"]
    assert w["outputs_safe"] is True
    wd = round(cfg["amplifier"]["watchdog_timeout_s"] / DT)
    assert wd <= w["safe_after_ticks"] <= w["within_ticks"]
    assert len(rows) == round(ONSET / DT)  # the log holds every tick the runtime ran


@pytest.mark.parametrize("spec,reasons", [
    (f"malformed@{ONSET}", {"short_header", "items_overrun", "item_size_overrun", "non_finite",
                            "out_of_bound", "frame_not_advancing"}),
    (f"flood@{ONSET}", {"source"})])
def test_storms_are_counted_and_do_not_cut_off_a_healthy_flight(spec, reasons):
    _, rows, s = _fly(spec, duration=3.0)
    assert s["cutoff"] is None
    rej = {k for k, v in s["vicon"]["receiver"].items() if v and k != "accepted"}
    assert rej == reasons
    for ax, bound in zip("xyz", (0.72, 0.70, 0.15), strict=True):
        assert s["rms_cm"][ax] <= bound


def test_a_robot_sinking_onto_the_floor_is_cut_off_for_tracking_error():
    """Pushed down beyond its thrust margin, it lands inside the geofence: the tracking
    check (estimate beyond max_tracking_error_m from the reference for tracking_error_s)
    must cut off, or the drive would stay on at full thrust on the floor."""
    cfg, rows, s = _fly(f"flyaway@{ONSET}:force=0,0,-8e-4", duration=2.5)
    rec, ticks, i = _assert_safe_and_complete(s, rows, "tracking-error")
    err = np.linalg.norm(rec["pos_est"] - rec["ref"], axis=1)
    over = err > cfg["safety"]["max_tracking_error_m"]
    run = round(cfg["safety"]["tracking_error_s"] / DT)
    # the cut-off tick is the first one ending a run of `run` consecutive ticks over
    assert np.all(over[i - run + 1:i + 1]) and not np.all(over[i - run:i + 1])
    assert rec["pos"][i][2] < 0.03  # it really was sinking


def test_fast_trajectories_do_not_trip_the_tracking_check():
    for name in ("traj_1s", "traj_1_5s"):
        s = fly(load_config(), load_flight(name), None).summary
        assert s["cutoff"] is None, (name, s["cutoff"])
