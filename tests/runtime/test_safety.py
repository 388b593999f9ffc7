"""Safety supervisor: every cause latches in the tick its condition becomes true, the
latch survives good inputs, re-arm is refused while the cause persists and allowed after."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from drivers.dac import ring as R
from hil.core import overload as OV
from hil.core.config import ConfigError, load_config
from hil.runtime import safety as S
from hil.runtime.drive import SAT_BIAS, SAT_NONFINITE, SAT_RAIL, SAT_SLEW, SAT_THRUST_LO, SAT_U_ROLL
from hil.runtime.estimator import ES_N, ES_OMEGA, ES_POS, ES_R
from tests.support.configs import missing, with_table

DT = 1e-4
CFG = load_config()


def params(**safety) -> np.ndarray:
    return S.safety_params(with_table(CFG, "safety", **safety), DT, 10.0)


def good_est() -> np.ndarray:
    e = np.zeros(ES_N)
    e[ES_POS + 2] = 0.1
    e[ES_R + 0] = e[ES_R + 4] = e[ES_R + 8] = 1.0
    return e


def good_wrench() -> np.ndarray:
    return np.array([9.81, 1e-8, -1e-8, 0.0])


SP = params()
STALE = int(SP[S.SP_STALE_TICKS])
SAT_N = int(SP[S.SP_SAT_TICKS])


def tilted(deg: float) -> np.ndarray:
    e = good_est()
    a = np.radians(deg)
    # rotation about x by a: R = [[1,0,0],[0,c,-s],[0,s,c]]
    e[ES_R + 4] = np.cos(a)
    e[ES_R + 5] = -np.sin(a)
    e[ES_R + 7] = np.sin(a)
    e[ES_R + 8] = np.cos(a)
    return e


def run_until(sp, ss, k_bad, bad_est, n=None, fresh=True):
    """Tick 0..n with good inputs, bad_est from k_bad on; return the first latched tick."""
    n = k_bad + 5 if n is None else n
    for k in range(n):
        if fresh:
            ss[S.SS_LAST_POSE_TICK] = k
        est = bad_est if k >= k_bad else good_est()
        w = good_wrench()
        c = S.supervise(sp, ss, k, 0, est, w)
        if c:
            assert np.all(w == 0.0), "outputs zeroed in the latching tick"
            return k, c
    return None, 0


def box_out() -> np.ndarray:
    e = good_est()
    e[ES_POS + 0] = CFG["safety"]["volume_max_m"][0] + 1e-6
    return e


def box_low() -> np.ndarray:
    e = good_est()
    e[ES_POS + 2] = CFG["safety"]["volume_min_m"][2] - 1e-6
    return e


def spinning() -> np.ndarray:
    e = good_est()
    e[ES_OMEGA + 1] = -(CFG["safety"]["rate_max_rad_s"] + 1e-3)
    return e


def nan_est() -> np.ndarray:
    e = good_est()
    e[ES_OMEGA + 2] = np.nan
    return e


@pytest.mark.parametrize("make,cause", [
    (box_out, S.CAUSE_GEOFENCE), (box_low, S.CAUSE_GEOFENCE),
    (lambda: tilted(CFG["safety"]["tilt_max_deg"] + 0.1), S.CAUSE_TILT),
    (spinning, S.CAUSE_RATE), (nan_est, S.CAUSE_NONFINITE),
])
def test_estimate_causes_latch_in_the_tick_they_become_true(make, cause):
    ss = S.safety_state()
    k, c = run_until(SP, ss, 137, make())
    assert (k, c) == (137, cause)
    assert ss[S.SS_TICK] == 137 and ss[S.SS_CAUSE] == cause


def test_limits_are_not_crossed_early():
    ss = S.safety_state()
    for k, e in enumerate([tilted(CFG["safety"]["tilt_max_deg"] - 0.1), good_est()]):
        ss[S.SS_LAST_POSE_TICK] = k
        assert S.supervise(SP, ss, k, 0, e, good_wrench()) == 0
    e = good_est()
    e[ES_OMEGA] = CFG["safety"]["rate_max_rad_s"]  # at the limit: still fine
    e[ES_POS] = CFG["safety"]["volume_max_m"][0]
    assert S.check_conditions(SP, ss, 2, 0, e, good_wrench()) == 0


def test_nonfinite_wrench_latches_with_stage():
    ss = S.safety_state()
    w = good_wrench()
    w[2] = np.inf
    assert S.supervise(SP, ss, 5, 0, good_est(), w) == S.CAUSE_NONFINITE
    assert ss[S.SS_DETAIL] == S.NF_WRENCH and np.all(w == 0)
    ss = S.safety_state()
    S.supervise(SP, ss, 5, 0, nan_est(), good_wrench())
    assert ss[S.SS_DETAIL] == S.NF_ESTIMATE
    assert S.cutoff_dict(ss, DT)["detail"] == "estimate"


def test_stale_pose_latches_exactly_after_stale_ticks():
    ss = S.safety_state()
    ss[S.SS_LAST_POSE_TICK] = 1000
    for k in range(1000, 1000 + STALE + 1):
        assert S.supervise(SP, ss, k, 0, good_est(), good_wrench()) == 0, k
    k = 1000 + STALE + 1
    assert S.supervise(SP, ss, k, 0, good_est(), good_wrench()) == S.CAUSE_STALE_POSE
    assert ss[S.SS_TICK] == k


def test_max_flight_time():
    sp = S.safety_params(CFG, DT, 0.01)  # 100 ticks
    ss = S.safety_state()
    c = 0
    for k in range(50, 300):
        ss[S.SS_LAST_POSE_TICK] = k
        c = S.supervise(sp, ss, k, 50, good_est(), good_wrench())
        if c:
            break
    assert c == S.CAUSE_MAX_TIME
    assert ss[S.SS_TICK] == 50 + 100  # k - k_start reaches the limit


def test_latch_survives_a_burst_of_good_frames_and_first_cause_wins():
    ss = S.safety_state()
    S.supervise(SP, ss, 10, 0, box_out(), good_wrench())
    si = S.safety_inputs()
    si[S.SI_KILL] = S.KILL_OPERATOR
    ring = R.new_ring(3, 4, [0, 0, 0])
    ring[S.H_DRIVER_ERROR] = 3
    for k in range(11, 3000):
        ss[S.SS_LAST_POSE_TICK] = k  # a fresh, perfect frame every tick
        S.supervise_inputs(ss, k, si, ring)
        w = good_wrench()
        assert S.supervise(SP, ss, k, 0, good_est(), w) == S.CAUSE_GEOFENCE
        assert np.all(w == 0.0)
        S.check_outputs(SP, ss, k, 0, np.zeros(3), np.zeros(3, np.int64))
        S.latch_external(ss, S.CAUSE_OVERLOAD, k)
    assert ss[S.SS_CAUSE] == S.CAUSE_GEOFENCE and ss[S.SS_TICK] == 10


def test_rearm_refused_while_condition_persists_then_allowed():
    ss = S.safety_state()
    S.supervise(SP, ss, 10, 0, box_out(), good_wrench())
    ok, msg = S.rearm(SP, ss, 11, 0, box_out(), good_wrench())
    assert not ok and "geofence" in msg and ss[S.SS_CAUSE] == S.CAUSE_GEOFENCE
    ok, msg = S.rearm(SP, ss, 11, 0, good_est(), good_wrench())
    assert ok, msg
    assert ss[S.SS_CAUSE] == 0 and ss[S.SS_TICK] == -1 and ss[S.SS_REARMS] == 1
    # re-armed supervisor cuts off again on a new condition
    assert S.supervise(SP, ss, 12, 0, spinning(), good_wrench()) == S.CAUSE_RATE


def test_rearm_stale_pose_needs_a_fresh_frame():
    ss = S.safety_state()
    k = STALE + 1
    assert S.supervise(SP, ss, k, 0, good_est(), good_wrench()) == S.CAUSE_STALE_POSE
    assert not S.rearm(SP, ss, k + 5, 0, good_est(), good_wrench())[0]
    ss[S.SS_LAST_POSE_TICK] = k + 5
    assert S.rearm(SP, ss, k + 5, 0, good_est(), good_wrench())[0]


def test_kill_latches_in_the_same_tick_and_persists_until_cleared():
    ss = S.safety_state()
    si = S.safety_inputs()
    ring = R.new_ring(3, 4, [0, 0, 0])
    assert S.supervise_inputs(ss, 7, si, ring) == 0
    si[S.SI_KILL] = S.KILL_OPERATOR
    assert S.supervise_inputs(ss, 8, si, ring) == S.CAUSE_KILL
    w = good_wrench()
    ss[S.SS_LAST_POSE_TICK] = 8
    assert S.supervise(SP, ss, 8, 0, good_est(), w) == S.CAUSE_KILL and np.all(w == 0)
    assert ss[S.SS_TICK] == 8 and ss[S.SS_DETAIL] == S.KILL_OPERATOR
    assert S.cutoff_dict(ss, DT) == {"cause": "kill", "tick": 8, "t_s": 8 * DT,
                                     "detail": "operator"}
    ok, msg = S.rearm(SP, ss, 9, 0, good_est(), good_wrench(), si, ring)
    assert not ok and "kill" in msg
    # without the kill word the supervisor cannot know: refused too
    si[S.SI_KILL] = 0
    assert not S.rearm(SP, ss, 9, 0, good_est(), good_wrench(), None, ring)[0]
    assert S.rearm(SP, ss, 9, 0, good_est(), good_wrench(), si, ring)[0]


def test_driver_error_word_latches_and_persists_until_backend_clears():
    from drivers.dac import can_protocol

    # the ring's backend-agnostic health word; CAN names it H_ERROR (its ERR_* bits)
    assert S.H_DRIVER_ERROR == R.H_DRIVER_ERROR == can_protocol.H_ERROR == 9 < R.HDR
    used = {v for n, v in vars(R).items() if n.startswith("H_") and n != "H_DRIVER_ERROR"}
    assert S.H_DRIVER_ERROR not in used  # a word of its own in the ring's header table
    assert S.H_DRIVER_ERROR == R.RING_HEADER.DRIVER_ERROR
    ring = R.new_ring(3, 4, [0, 0, 0])
    assert ring[S.H_DRIVER_ERROR] == 0  # a fresh ring reports no error
    ss = S.safety_state()
    si = S.safety_inputs()
    ring[S.H_DRIVER_ERROR] = 42
    assert S.supervise_inputs(ss, 100, si, ring) == S.CAUSE_DRIVER_ERROR
    assert ss[S.SS_TICK] == 100 and ss[S.SS_DETAIL] == 42
    assert not S.rearm(SP, ss, 101, 0, good_est(), good_wrench(), si, ring)[0]
    assert not S.rearm(SP, ss, 101, 0, good_est(), good_wrench(), si, None)[0]
    ring[S.H_DRIVER_ERROR] = 0
    assert S.rearm(SP, ss, 101, 0, good_est(), good_wrench(), si, ring)[0]


def test_kill_wins_over_driver_error_in_the_same_tick():
    ss = S.safety_state()
    si = S.safety_inputs()
    ring = R.new_ring(3, 4, [0, 0, 0])
    ring[S.H_DRIVER_ERROR] = 1
    si[S.SI_KILL] = S.KILL_SIGTERM
    assert S.supervise_inputs(ss, 3, si, ring) == S.CAUSE_KILL
    assert S.detail_name(S.CAUSE_KILL, int(ss[S.SS_DETAIL])) == "sigterm"


def test_overload_cutoff_latches_via_latch_overload_and_persists_until_reset():
    ov = OV.overload_new("skip", max_count=3)  # xPC: three overloads allowed
    ss = S.safety_state()
    period = 100_000
    action = OV.CONTINUE
    k = 0
    for k in range(3):
        t = k * period
        action = OV.overload_update(ov, t, t, t + period + 10, period)
    assert action == OV.CUTOFF
    assert S.latch_overload(ss, ov, k) == S.CAUSE_OVERLOAD
    assert ss[S.SS_TICK] == k and ss[S.SS_DETAIL] == OV.LIMIT_COUNT
    assert S.detail_name(S.CAUSE_OVERLOAD, int(ss[S.SS_DETAIL])) == "overrun_count"
    ss[S.SS_LAST_POSE_TICK] = k + 1
    args = (SP, ss, k + 1, 0, good_est(), good_wrench(), S.safety_inputs(),
            R.new_ring(3, 4, [0, 0, 0]))
    assert not S.rearm(*args, ov)[0]
    assert not S.rearm(*args, None)[0]  # cannot verify: refused
    OV.overload_reset(ov)
    assert S.rearm(*args, ov)[0]


def test_latch_external_default_and_explicit_detail():
    ss = S.safety_state()
    S.latch_external(ss, S.CAUSE_OVERLOAD, 5)
    assert (ss[S.SS_CAUSE], ss[S.SS_TICK], ss[S.SS_DETAIL]) == (S.CAUSE_OVERLOAD, 5, 0)
    ss = S.safety_state()
    S.latch_external(ss, S.CAUSE_DRIVER_ERROR, 6, 9)
    assert (ss[S.SS_CAUSE], ss[S.SS_TICK], ss[S.SS_DETAIL]) == (S.CAUSE_DRIVER_ERROR, 6, 9)


def outs(ss, k, flags, sp=SP):
    return S.check_outputs(sp, ss, k, flags, np.array([250.0, 125.0, 125.0]),
                           np.array([100, 200, 300], np.int64))


def test_persistent_saturation_below_threshold_never_cuts_off():
    assert SAT_N == round(0.05 / DT)
    ss = S.safety_state()
    k = 0
    for _ in range(5):  # runs of SAT_N - 1 ticks, interrupted by one clean tick
        for _ in range(SAT_N - 1):
            assert outs(ss, k, SAT_RAIL | SAT_BIAS) == 0
            k += 1
        assert outs(ss, k, 0) == 0 and ss[S.SS_SAT_RUN] == 0
        k += 1


def test_persistent_saturation_cuts_off_on_the_threshold_tick():
    ss = S.safety_state()
    flags = (SAT_RAIL, SAT_SLEW, SAT_U_ROLL)
    for k in range(SAT_N - 1):
        assert outs(ss, k, flags[k % 3]) == 0  # any mix of masked bits counts
    assert outs(ss, SAT_N - 1, SAT_SLEW) == S.CAUSE_ACTUATOR
    assert ss[S.SS_TICK] == SAT_N - 1 and ss[S.SS_DETAIL] == SAT_SLEW
    assert S.cutoff_dict(ss, DT)["detail"] == "slew"
    # persists while the saturation does; clears once a clean tick was seen
    ss[S.SS_LAST_POSE_TICK] = SAT_N
    assert not S.rearm(SP, ss, SAT_N, 0, good_est(), good_wrench())[0]
    outs(ss, SAT_N, SAT_BIAS)  # ramping bias after the cut-off is not saturation
    assert S.rearm(SP, ss, SAT_N, 0, good_est(), good_wrench())[0]


def test_unmasked_flags_and_disabled_check():
    ss = S.safety_state()
    for k in range(2 * SAT_N):
        assert outs(ss, k, SAT_BIAS | SAT_THRUST_LO) == 0
    sp = params(actuator_sat_s=0.0)
    ss = S.safety_state()
    for k in range(2 * SAT_N):
        assert outs(ss, k, SAT_RAIL, sp) == 0
    sp = params(actuator_sat_s=0.001, actuator_sat_flags=["thrust_lo"])
    ss = S.safety_state()
    for k in range(10):
        assert outs(ss, k, SAT_RAIL, sp) == 0
    assert [outs(ss, 10 + k, SAT_THRUST_LO, sp) for k in range(10)][-1] == S.CAUSE_ACTUATOR
    assert ss[S.SS_TICK] == 19
    with pytest.raises(ValueError, match="'rial'"):  # the schema's choice names it first
        params(actuator_sat_flags=["rial"])
    with pytest.raises(ValueError, match="actuator_sat_s"):
        params(actuator_sat_s=-1.0)


@pytest.mark.parametrize("volts,codes,flags,detail", [
    ([np.nan, 0, 0], [0, 0, 0], 0, S.NF_VOLTS),
    ([0, np.inf, 0], [0, 0, 0], 0, S.NF_VOLTS),
    ([0, 0, 0], [0, 65536, 0], 0, S.NF_CODES),
    ([0, 0, 0], [0, 0, -1], 0, S.NF_CODES),
    ([0, 0, 0], [0, 0, 0], SAT_NONFINITE, S.NF_DRIVE),
])
def test_nonfinite_drive_outputs_latch_same_tick(volts, codes, flags, detail):
    ss = S.safety_state()
    assert S.check_outputs(SP, ss, 77, flags, np.array(volts, float),
                           np.array(codes, np.int64)) == S.CAUSE_NONFINITE
    assert ss[S.SS_TICK] == 77 and ss[S.SS_DETAIL] == detail
    ss[S.SS_LAST_POSE_TICK] = 78
    assert not S.rearm(SP, ss, 78, 0, good_est(), good_wrench())[0]
    S.check_outputs(SP, ss, 78, 0, np.zeros(3), np.zeros(3, np.int64))
    assert S.rearm(SP, ss, 78, 0, good_est(), good_wrench())[0]


def test_code_max_from_dac_resolution():
    assert SP[S.SP_CODE_MAX] == 2 ** CFG["dac"]["resolution_bits"] - 1
    ss = S.safety_state()
    top = np.array([65535, 0, 0], np.int64)
    assert S.check_outputs(SP, ss, 0, 0, np.zeros(3), top) == 0


def test_shipped_saturation_rule_and_a_missing_key_is_named():
    sp = S.safety_params(CFG, DT, 10.0)
    assert sp[S.SP_SAT_TICKS] == round(CFG["safety"]["actuator_sat_s"] / DT) == 500
    assert int(sp[S.SP_SAT_MASK]) == S.sat_mask(CFG["safety"]["actuator_sat_flags"])
    # no fallback: a [safety] table without a key is an error naming it
    for key in ("actuator_sat_s", "tracking_error_s", "stale_pose_s"):
        with pytest.raises(ConfigError, match=rf"'safety\.{key}'.*missing"):
            S.safety_params(missing(CFG, f"safety.{key}"), DT, 10.0)
    with pytest.raises(ConfigError, match=r"'dac\.resolution_bits'.*missing"):
        S.SafetyConfig.from_config(missing(CFG, "dac.resolution_bits"))


def test_signal_handlers_set_the_kill_word():
    si = S.safety_inputs()
    before = signal.getsignal(signal.SIGINT)  # SIG_IGN when started in the background
    restore = S.install_kill_signals(si)
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        assert si[S.SI_KILL] == S.KILL_SIGTERM
        os.kill(os.getpid(), signal.SIGINT)  # first one wins: detail stays sigterm
        assert si[S.SI_KILL] == S.KILL_SIGTERM
    finally:
        restore()
    assert signal.getsignal(signal.SIGINT) is before
