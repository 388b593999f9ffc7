"""Fault injection: spec parsing, each compiled fault helper, malformed datagrams rejected
with the intended counter, and the world-side outputs-safe verification."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drivers.dac import ring as R
from drivers.dac.base import DacCapabilities
from drivers.dac.drive_signal import DriveParams
from drivers.mocap import vicon_wire as V
from firmware_sim import faults as F
from firmware_sim import safe_monitor as MON
from firmware_sim.amplifier import amp_step, amplifier_params_from_config, init_amplifier_state
from firmware_sim.plant import PP_J, PP_MASS, PX_N, PX_OMEGA, PX_VEL
from hil.core import faultspec as FS
from hil.core import overload as OV
from hil.core.config import ConfigError, load_config
from hil.core.rng import new_stream
from hil.rig import fault_expectations as FX
from hil.runtime import fault_hooks as FH
from hil.runtime import safety as S
from hil.runtime.drive import S_BIAS, drive_tick, init_drive_state
from hil.runtime.estimator import ES_N, ES_POS, ES_R
from tests.support.configs import missing, with_table

CFG = load_config()
DT = CFG["sim"]["dt_s"]
FD = FS.FaultDefaults.from_config(CFG)  # the shipped [faults] table


# ---- parsing -------------------------------------------------------------------------
def test_parse_every_fault_name_with_defaults():
    specs = [f"{n}@{0.5 + 0.1 * i}" for i, n in enumerate(FS.FAULT_NAMES)]
    s = FS.parse_injections(specs, DT, FD)
    for i, n in enumerate(FS.FAULT_NAMES):
        assert s[FS.FS_ONSET + FS.FAULT_KIND[n]] == round((0.5 + 0.1 * i) / DT)
    assert [n for n, _ in FS.injected(s)] == list(FS.FAULT_NAMES)
    faults = CFG["faults"]
    assert list(s[FS.FS_TELEPORT:FS.FS_TELEPORT + 3]) == faults["teleport_offset_m"]
    assert s[FS.FS_DUR + FS.F_STALL] == round(faults["stall_s"] / DT)
    assert s[FS.FS_FLOOD_RATE] == pytest.approx(faults["flood_rate_hz"] * DT)
    assert s[FS.FS_DUR + FS.F_FLYAWAY] == -1  # until the end
    assert FH.signal_onsets(s) == [(round(1.3 / DT), S.KILL_SIGTERM),
                                   (round(1.4 / DT), S.KILL_SIGINT)]


def test_fault_defaults_come_from_the_config_and_name_a_missing_key():
    assert FD.stall_s == CFG["faults"]["stall_s"] and FD.driver_error_code == 1
    for key in ("stall_s", "teleport_offset_m"):
        with pytest.raises(ConfigError, match=rf"'faults\.{key}'.*missing"):
            FS.FaultDefaults.from_config(missing(CFG, f"faults.{key}"))
    with pytest.raises(ConfigError, match=r"'faults'.*missing"):
        FS.FaultDefaults.from_config(missing(CFG, "faults"))


def test_parse_parameters_override():
    s = FS.parse_injections([
        "teleport@1:offset=0,0.25,-0.1", "flyaway@2:force=0,-1e-3,0:dur=0.3",
        "tilt@3:torque=0,2e-6,0", "stall@4:ticks=37", "flood@0:rate=1e5:dur=0.01",
        "malformed@0.2:rate=2500", " Driver-Error@5:code=7 "], DT, FD)
    assert list(s[FS.FS_TELEPORT:FS.FS_TELEPORT + 3]) == [0.0, 0.25, -0.1]
    assert list(s[FS.FS_PUSH:FS.FS_PUSH + 3]) == [0.0, -1e-3, 0.0]
    assert s[FS.FS_DUR + FS.F_FLYAWAY] == 3000
    assert s[FS.FS_TORQUE + 1] == 2e-6
    assert s[FS.FS_DUR + FS.F_STALL] == 37
    assert s[FS.FS_FLOOD_RATE] == pytest.approx(10.0) and s[FS.FS_DUR + FS.F_FLOOD] == 100
    assert s[FS.FS_MALFORMED_RATE] == pytest.approx(0.25)
    assert s[FS.FS_DRIVER_CODE] == 7 and s[FS.FS_ONSET + FS.F_DRIVER_ERROR] == 50000
    s2 = FS.parse_injections(["stall@4:dur=0.002"], DT, FD)
    assert s2[FS.FS_DUR + FS.F_STALL] == 20
    s3 = FS.parse_injections([], DT, dataclasses.replace(FD, stall_s=0.001,
                                                         teleport_offset_m=(0.0, 0.0, 1.0)))
    assert s3[FS.FS_DUR + FS.F_STALL] == 10 and s3[FS.FS_TELEPORT + 2] == 1.0
    assert FS.injected(s3) == []


@pytest.mark.parametrize("spec,msg", [
    ("teleport", "expected FAULT@T_S"),
    ("@1", "expected FAULT@T_S"),
    ("teleport@", "expected FAULT@T_S"),
    ("warp@1", "unknown fault 'warp'"),
    ("nan@soon", "T_S must be a number"),
    ("nan@inf", "T_S must be finite"),
    ("nan@-1", "T_S must be >= 0"),
    ("teleport@1:offset=1,2", "offset needs 3 value"),
    ("teleport@1:force=1,2,3", "teleport has no parameter 'force' (allowed: offset)"),
    ("nan@1:x=1", "nan has no parameter 'x' (allowed: none)"),
    ("teleport@1:offset", "is not key=value"),
    ("teleport@1:offset=a,b,c", "offset must be a number"),
    ("stall@1:ticks=2.5", "ticks must be a whole number"),
    ("stall@1:ticks=0", "ticks 0 last 0 s, which must be in (0, 60]"),
    ("flood@1:rate=-3", "rate must be in (0, 1e+06]"),
    # each parameter is held to its [faults] key's schema rule (#25 item 5)
    ("flood@1:rate=0", "faults.flood_rate_hz's rule"),
    ("malformed@1:rate=2e6", "faults.malformed_rate_hz's rule"),
    ("flyaway@1:dur=-0.5", "dur must be in [0, 86400]"),
    ("tilt@1:torque=0,2,0", "torque[1] must be in [-1, 1]"),
    ("driver-error@1:code=0", "code must be in [1, "),
    ("driver-error@1:code=-7", "faults.driver_error_code's rule"),
    ("stall@1:ticks=700000", "ticks 700000 last 70 s"),
    ("tilt@1:dur=0.1:dur=0.2", "dur given twice"),
    ("stall@1:dur=0.1:ticks=5", "ticks given twice"),
])
def test_bad_specs_give_one_line_errors(spec, msg):
    with pytest.raises(FS.FaultSpecError) as e:
        FS.parse_injections([spec], DT, FD)
    text = str(e.value)
    assert msg in text and "\n" not in text and repr(spec) in text


def test_duplicate_fault_rejected():
    with pytest.raises(FS.FaultSpecError, match="nan already injected"):
        FS.parse_injections(["nan@1", "nan@2"], DT, FD)


# ---- compiled helpers ------------------------------------------------------------------
def test_fault_active_window():
    s = FS.parse_injections(["flyaway@0.01:dur=0.001", "nan@0.02"], DT, FD)
    assert not FS.fault_active(s, FS.F_FLYAWAY, 99)
    assert FS.fault_active(s, FS.F_FLYAWAY, 100) and FS.fault_active(s, FS.F_FLYAWAY, 109)
    assert not FS.fault_active(s, FS.F_FLYAWAY, 110)
    assert FS.fault_active(s, FS.F_NAN, 10**9) and not FS.fault_active(s, FS.F_NAN, 199)
    assert not FS.fault_active(s, FS.F_TILT, 10**6)


def test_camera_and_runtime_liveness():
    s = FS.parse_injections(["stale-pose@0.01", "sigkill@0.02"], DT, FD)
    assert F.camera_running(s, 99) and not F.camera_running(s, 100)
    assert FH.runtime_alive(s, 199) and not FH.runtime_alive(s, 200)
    e = FS.new_schedule(DT, FD)
    assert F.camera_running(e, 10**7) and FH.runtime_alive(e, 10**7)


def test_apply_pose_faults():
    s = FS.parse_injections(["teleport@0.01:offset=0.1,0.2,0.3", "nan@0.02"], DT, FD)
    pos = np.array([[0.01, 0.02, 0.1]])
    rot = np.eye(3).reshape(1, 3, 3).copy()
    F.apply_pose_faults(s, 99, pos, rot)
    assert np.allclose(pos, [[0.01, 0.02, 0.1]])
    F.apply_pose_faults(s, 100, pos, rot)
    assert np.allclose(pos, [[0.11, 0.22, 0.4]]) and np.all(rot[0] == np.eye(3))
    F.apply_pose_faults(s, 200, pos, rot)
    assert math.isnan(pos[0, 0])


def test_apply_plant_faults_and_disturbance():
    s = FS.parse_injections(["flyaway@0.01:force=1e-3,0,0", "tilt@0.02:torque=0,2e-6,0"], DT,
                            FD)
    f, t = np.ones(3), np.ones(3)
    assert not F.apply_plant_faults(s, 50, f, t) and not f.any() and not t.any()
    assert F.apply_plant_faults(s, 150, f, t)
    assert list(f) == [1e-3, 0, 0] and not t.any()
    F.apply_plant_faults(s, 250, f, t)
    assert list(t) == [0, 2e-6, 0]
    pp = np.zeros(32)
    pp[PP_MASS] = 80e-6
    pp[PP_J:PP_J + 3] = [1.42e-9, 1.34e-9, 0.45e-9]
    px = np.zeros(PX_N)
    F.apply_disturbance(pp, px, f, t, DT)
    assert px[PX_VEL] == pytest.approx(1e-3 * DT / 80e-6)
    assert px[PX_OMEGA + 1] == pytest.approx(2e-6 * DT / 1.34e-9)


def test_stall_feeds_the_overload_policy():
    s = FS.parse_injections(["stall@0.1"], DT, FD)  # default 150 ticks
    assert FH.stall_at(s, 999) == 0 and FH.stall_at(s, 1000) == 150
    period = round(DT * 1e9)

    def ov_new():
        return OV.overload_from_config(CFG)

    ov = ov_new()
    for k in range(1000):
        assert FH.overload_on_time(ov, k, period) == OV.CONTINUE
    assert FH.stall_overload(ov, 1000, 150, period) == OV.CUTOFF
    ss = S.safety_state()
    assert S.latch_overload(ss, ov, 1000 + 150) == S.CAUSE_OVERLOAD
    assert ss[S.SS_DETAIL] == OV.LIMIT_HOLD  # 15 ms > the 4 ms hold limit
    # a stall the rule tolerates (2 ms: a short hold, a small waveform error) is counted
    ov = ov_new()
    FH.overload_on_time(ov, 0, period)
    assert FH.stall_overload(ov, 1, 20, period) == OV.SKIP
    assert ov[OV.OV_ADVANCE] == 21 and ov[OV.OV_SKIPPED] == 20


def test_driver_fault_sets_ring_word_and_cuts_off():
    s = FS.parse_injections(["driver-error@0.01:code=5"], DT, FD)
    ring = R.new_ring(3, 8, [0, 0, 0])
    ss, si = S.safety_state(), S.safety_inputs()
    assert not F.apply_driver_fault(s, 99, ring) and ring[S.H_DRIVER_ERROR] == 0
    assert S.supervise_inputs(ss, 99, si, ring) == 0
    assert F.apply_driver_fault(s, 100, ring) and ring[S.H_DRIVER_ERROR] == 5
    assert S.supervise_inputs(ss, 100, si, ring) == S.CAUSE_DRIVER_ERROR
    assert ss[S.SS_TICK] == 100
    assert FX.detect_ticks(100, int(ss[S.SS_TICK])) == 0


def test_rate_counts_are_exact():
    s = FS.parse_injections(["flood@0.01:rate=23000:dur=0.1", "malformed@0:rate=3333"], DT, FD)
    fl = [F.flood_count(s, k) for k in range(0, 1200)]
    assert sum(fl[:100]) == 0 and sum(fl[1100:]) == 0
    assert sum(fl) == pytest.approx(2.3 * 1000, abs=1) and max(fl) == 3
    mc = [F.malformed_count(s, k) for k in range(3000)]
    assert sum(mc) == pytest.approx(0.3333 * 3000, abs=1) and max(mc) == 1


def receiver(first_frame=5000):
    """A parser that has accepted one good frame (so frame order is checked)."""
    want = V.name_bytes("robobee")
    st = V.new_state()
    cnt = V.new_counters()
    out = np.zeros(V.OUT_SIZE)
    buf = np.zeros(512, np.uint8)
    n = V.encode_datagram(buf, first_frame, want.reshape(1, -1),
                          np.array([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0]]), np.ones(1, np.bool_), 0)
    assert V.parse_datagram(buf, n, True, want, st, 10.0, cnt, out) == V.ACCEPTED
    return want, st, cnt, out


@pytest.mark.parametrize("cls", range(F.N_MAL))
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_each_malformation_class_is_rejected_with_its_counter(cls, seed):
    want, st, cnt, out = receiver()
    before_state, before_out, before = st.copy(), out.copy(), cnt.copy()
    rng = new_stream(seed, 5)
    buf = np.zeros(512, np.uint8)
    for _ in range(25):
        n = F.malformed_of_class(cls, rng, 5000, buf)
        assert 0 <= n <= F.MAL_DATAGRAM_BYTES
        assert V.parse_datagram(buf, n, True, want, st, 10.0, cnt, out) == -F.MAL_REJECT[cls]
    d = cnt - before
    assert d[F.MAL_REJECT[cls]] == 25 and d.sum() == 25, V.counter_summary(d)
    assert np.array_equal(st, before_state) and np.array_equal(out, before_out)


def test_malformed_storm_then_good_frame_still_accepted():
    s = FS.parse_injections(["malformed@0"], DT, FD)
    want, st, cnt, out = receiver()
    rng = new_stream(9, 1)
    buf = np.zeros(512, np.uint8)
    n_sent = 0
    for k in range(600):
        n = F.malformed_datagram(s, k, rng, 5000, buf)
        assert V.parse_datagram(buf, n, True, want, st, 10.0, cnt, out) < 0
        n_sent += 1
    rej = V.reject_counts(cnt)
    assert sum(rej.values()) == n_sent and rej["source"] == 0
    assert all(rej[V.REJECT_NAMES[c - 1]] > 50 for c in F.MAL_REJECT)  # every class seen
    good = np.zeros(512, np.uint8)
    n = V.encode_datagram(good, 5001, want.reshape(1, -1),
                          np.array([[0.01, 0.0, 0.1, 0.0, 0.0, 0.0]]), np.ones(1, np.bool_), 0)
    assert V.parse_datagram(good, n, True, want, st, 10.0, cnt, out) == V.ACCEPTED
    assert out[0] == pytest.approx(0.01)
    assert F.malformed_datagram(FS.new_schedule(DT, FD), 0, rng, 5000, buf) == 0


def test_flood_rejected_by_source_and_well_formed_otherwise():
    s = FS.parse_injections(["flood@0"], DT, FD)
    want, st, cnt, out = receiver()
    rng = new_stream(3, 2)
    buf = np.zeros(512, np.uint8)
    before = st.copy()
    for k in range(100):
        n = F.flood_datagram(s, k, rng, want, 5000, buf)
        assert V.parse_datagram(buf, n, False, want, st, 10.0, cnt, out) == -F.FLOOD_REJECT
    assert cnt[V.REJ_SOURCE] == 100 and np.array_equal(st, before)
    # the same bytes from the allowed source would be taken: the source check is what saves us
    assert V.parse_datagram(buf, n, True, want, st, 10.0, cnt, out) == V.ACCEPTED
    assert F.flood_datagram(FS.new_schedule(DT, FD), 0, rng, want, 5000, buf) == 0


def test_nan_pose_through_the_wire_is_rejected():
    # what the emulator encodes for a nan-faulted pose never becomes an accepted pose
    want, st, cnt, out = receiver()
    buf = np.zeros(512, np.uint8)
    n = V.encode_datagram(buf, 5001, want.reshape(1, -1),
                          np.array([[np.nan, 0.0, 0.1, 0.0, 0.0, 0.0]]), np.ones(1, np.bool_), 0)
    assert V.parse_datagram(buf, n, True, want, st, 10.0, cnt, out) == -V.REJ_NON_FINITE


# ---- world-side outputs-safe verification ----------------------------------------------
def test_safe_monitor():
    m = MON.safe_monitor_new()
    for k, v in enumerate([5.0, 5.0, 3.0, 0.5, 0.0, 0.0]):
        MON.safe_monitor_update(m, k, 1, np.array([v, 0.0, -v]), 1.0)
    r = MON.outputs_safe(m, 3, 1.0)
    assert r == {"outputs_safe": True, "safe_after_ticks": 2, "max_after_safe": 0.0,
                 "observed_ticks": 5}
    assert not MON.outputs_safe(m, 1, 1.0)["outputs_safe"]  # too slow for a 1-tick budget
    MON.safe_monitor_update(m, 6, 1, np.array([0.0, 2.0, 0.0]), 1.0)  # re-driven
    assert not MON.outputs_safe(m, 3, 1.0)["outputs_safe"]
    m = MON.safe_monitor_new()
    MON.safe_monitor_update(m, 0, -1, np.array([9.0]), 1.0)  # no reference yet: ignored
    MON.safe_monitor_update(m, 1, 1, np.array([np.nan]), 1.0)
    assert m[MON.MON_MAX_AFTER_REF] == np.inf and m[MON.MON_SAFE_TICK] == -1
    assert not MON.outputs_safe(m, 10, 1.0)["outputs_safe"]


def _rig():
    """Drive + ring + amplifier from the default config, flapping at hover, armed."""
    cfg = with_table(CFG, "sim", actuators="volts")
    drive = DriveParams.from_config(cfg)
    dp = drive.to_array()
    ds = init_drive_state()
    ds[S_BIAS] = drive.bias_V
    caps = DacCapabilities.from_section(cfg["dac"])
    ring = R.new_ring(caps.channels, 64, caps.safe_codes)
    ring[R.H_ARMED] = 1
    ap = amplifier_params_from_config(cfg)
    return cfg, dp, ds, ring, ap, init_amplifier_state(3)


def _fly(sched, n, kill_at=-1):
    """The integration recipe, tick by tick, in its order; returns (ss, monitor)."""
    cfg, dp, ds, ring, ap, ast = _rig()
    sp = S.safety_params(cfg, DT, 10.0)
    ss, si = S.safety_state(), S.safety_inputs()
    est = np.zeros(ES_N)
    est[ES_POS + 2] = 0.1
    est[ES_R] = est[ES_R + 4] = est[ES_R + 8] = 1.0
    volts, codes = np.zeros(3), np.zeros(3, np.int64)
    cursor, got, vamp = R.new_cursor(), np.zeros(3, np.int64), np.zeros(3)
    mon = MON.safe_monitor_new()
    for k in range(n):
        F.apply_driver_fault(sched, k, ring)  # world: backend faults first
        if FH.runtime_alive(sched, k):
            if k == kill_at:
                si[S.SI_KILL] = S.KILL_OPERATOR
            ss[S.SS_LAST_POSE_TICK] = k
            S.supervise_inputs(ss, k, si, ring)
            wrench = np.array([9.81, 0.0, 0.0, 0.0])
            cause = S.supervise(sp, ss, k, 0, est, wrench)
            flags = drive_tick(dp, ds, wrench, k, 1 if cause == 0 else 0, volts, codes)
            cause = S.check_outputs(sp, ss, k, flags, volts, codes)
            if cause == 0:
                R.dac_write(ring, codes, k)
            else:
                R.write_safe(ring, k)
        r = R.ring_read(ring, cursor, got)
        amp_step(ap, ast, got, 0 if r == R.READ_EMPTY else 1, vamp)
        ref = int(ss[S.SS_TICK]) if ss[S.SS_CAUSE] else -1
        if not FH.runtime_alive(sched, k):
            ref = int(sched[FS.FS_ONSET + FS.F_SIGKILL])
        MON.safe_monitor_update(mon, k, ref, vamp, 1.0)
    return ss, mon, vamp


def test_kill_outputs_safe_seen_by_the_world_within_ticks():
    ss, mon, vamp = _fly(FS.new_schedule(DT, FD), 600, kill_at=300)
    assert ss[S.SS_CAUSE] == S.CAUSE_KILL and ss[S.SS_TICK] == 300
    r = MON.outputs_safe(mon, 10, 1.0)
    assert r["outputs_safe"], r
    assert np.all(vamp <= 1.0)


def test_driver_error_outputs_safe():
    ss, mon, _ = _fly(FS.parse_injections(["driver-error@0.02"], DT, FD), 600)
    assert ss[S.SS_CAUSE] == S.CAUSE_DRIVER_ERROR and ss[S.SS_TICK] == 200
    assert MON.outputs_safe(mon, 10, 1.0)["outputs_safe"]


def test_sigkill_outputs_safe_via_amplifier_watchdog_only():
    sched = FS.parse_injections(["sigkill@0.02"], DT, FD)
    ss, mon, vamp = _fly(sched, 1000)
    assert ss[S.SS_CAUSE] == 0  # nobody in the runtime noticed: it is dead
    wd, ramp = round(0.005 / DT), math.ceil(CFG["drive"]["bias_V"] / (5.0e4 * DT))
    r = MON.outputs_safe(mon, wd + ramp + 2, 1.0)
    assert r["outputs_safe"], r
    assert r["safe_after_ticks"] >= wd  # nothing happened before the watchdog fired
    lo, hi = FX.expected_ticks("sigkill", CFG)
    assert lo == wd


# ---- detection table --------------------------------------------------------------------
def test_detection_table_covers_every_fault():
    assert tuple(d.fault for d in FX.DETECTION) == FS.FAULT_NAMES
    for d in FX.DETECTION:
        assert d.cause is None or d.cause in S.CAUSE_NAMES
        assert all(c in S.CAUSE_NAMES for c in d.alt_causes)


def test_expected_ticks_and_attribution():
    stale = round(CFG["safety"]["stale_pose_s"] / DT)
    lo, hi = FX.expected_ticks("stale-pose", CFG)
    assert stale < lo <= hi <= stale + 100
    assert FX.expected_ticks("sigterm", CFG) == (0, 1)
    sched = FS.parse_injections(["stall@1:ticks=33"], DT, FD)
    assert FX.expected_ticks("stall", CFG, sched) == (33, 34)
    assert FX.expected_ticks("flyaway", CFG) is None
    s = FS.parse_injections(["malformed@0.1", "teleport@0.5", "driver-error@2"], DT, FD)
    a = FX.attribute(s, "geofence", 5123)
    assert a["fault"] == "teleport" and a["detect_ticks"] == 123 and a["as_expected"]
    a = FX.attribute(s, "rate", 5200)
    assert a["fault"] == "teleport" and a["as_expected"]  # an alternative cause
    a = FX.attribute(s, "tilt", 1100)
    assert a["fault"] == "malformed" and not a["as_expected"]
    assert FX.attribute(s, "geofence", 10) is None and FX.attribute(s, None, None) is None
    assert FX.detect_ticks(100, 99) is None and FX.detect_ticks(None, 5) is None
