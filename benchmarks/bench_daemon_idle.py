"""The daemon idles, then flies: does it still take off cleanly (issue #15)?

Starts the daemon in this process as ``hil-run`` does (``RigVehicle`` + the MAVLink
endpoint, the shipped config, ``--world loopback`` or ``lockstep``, the robot on its
pad), idles for ``--idle-s`` (600 s by default) while sampling, once a second, the
attitude on the pad
(tilt from the estimate's rotation; the mocap measures it), the estimated position,
the adaptive estimates (T_o_hat, eps, tau_hat) and the world's true height. Then,
as a ground station over 127.0.0.1 (pymavlink, COMMAND_LONG): arm, take off to
``--alt`` m, hover ``--hover-s``, land, disarm; then (``--kill-reset``, default on) a
second take-off (to ``--kill-alt``) killed mid-hover, the operator's reset, and a
third flight landed.

Reported: the pad's tilt and estimate drift over the idle, and for every flight
its file's first/last row times, the lift-off time (first row with the estimate
2 mm above the floor, from the take-off's reference start), T_o_hat at lift-off and
how much the estimates moved while the robot still sat on the pad, the RMS tracking
error of the hover (estimate against reference), cut-offs. Prints a table and writes
JSON (``--json``).

    python benchmarks/bench_daemon_idle.py [--idle-s 600] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from firmware_sim.plant import PX_POS
from hil.core import recorder
from hil.core.config import load_config
from hil.daemon.mavlink_endpoint import MavlinkEndpoint, open_link
from hil.daemon.rig import RigVehicle
from hil.rig.daemon_host import SN_POS, SN_R, SN_VEL
from hil.rig.preflight import PreflightRefused
from hil.rig.world import TR_POS, WC_TICKS
from hil.runtime.control.layout import CS_A_HAT, CS_TAU_HAT

LIFTOFF_M = 0.002


def _pad_sample(rig: RigVehicle, t0: float) -> dict[str, Any]:
    s = rig._snap()
    r = s[SN_R:SN_R + 9].reshape(3, 3)
    cs = rig.r["cs"]
    truth_z = math.nan
    if rig.rig.lockstep_truth is not None:  # lockstep: the plant is in this process
        truth_z = float(rig.rig.lockstep_truth[PX_POS + 2])
    elif rig.wc is not None and rig.rig.truth is not None and rig.rig.truth.shape[0]:
        k = int(rig.wc[WC_TICKS]) - 1
        if k >= 0:
            truth_z = float(rig.rig.truth[k % rig.rig.truth.shape[0], TR_POS + 2])
    return {"t_s": round(time.monotonic() - t0, 2),
            "tilt_deg": math.degrees(math.acos(max(-1.0, min(1.0, r[2, 2])))),
            "yaw_deg": math.degrees(math.atan2(r[1, 0], r[0, 0])),
            "pos_est_m": s[SN_POS:SN_POS + 3].tolist(), "speed_m_s": float(
                np.linalg.norm(s[SN_VEL:SN_VEL + 3])), "truth_z_m": truth_z,
            "a_hat": cs[CS_A_HAT:CS_A_HAT + 3].tolist(),
            "tau_hat": cs[CS_TAU_HAT:CS_TAU_HAT + 3].tolist(), "cutoff": rig.cutoff()}


class Station:
    """A pymavlink ground station on 127.0.0.1."""

    def __init__(self) -> None:
        self.conn = open_link("udpin:127.0.0.1:0", 255, mav.MAV_COMP_ID_MISSIONPLANNER)
        self.port = self.conn.port.getsockname()[1]

    def drain(self) -> None:
        while self.conn.recv_match(blocking=False) is not None:
            pass

    def command(self, cmd: int, *p: float, timeout: float = 5.0) -> tuple[int, str]:
        args = list(p) + [0.0] * (7 - len(p))
        self.drain()
        self.conn.mav.command_long_send(1, 1, cmd, 0, *args)
        deadline = time.monotonic() + timeout
        text = ""
        while time.monotonic() < deadline:
            m = self.conn.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True,
                                     timeout=0.1)
            if m is None:
                continue
            if m.get_type() == "STATUSTEXT":  # long texts come in chunks of one id
                part = m.text.decode() if isinstance(m.text, bytes) else str(m.text)
                text = text + part if m.id and getattr(m, "chunk_seq", 0) else part
            elif m.command == cmd:
                return int(m.result), text
        return -1, "no COMMAND_ACK"

    def heartbeat(self, timeout: float = 10.0) -> Any:
        return self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=timeout)


def _until(cond, timeout: float, step: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return cond()


def _arm(st: Station, tries: int = 20) -> tuple[int, str]:
    res: tuple[int, str] = (-1, "")
    for _ in range(tries):  # an operator retries a pre-arm refusal whose reason passed
        res = st.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if res[0] == mav.MAV_RESULT_ACCEPTED:
            return res
        time.sleep(1.0)
    return res


def _flight_figures(path: Path | None, hover: tuple[float, float]) -> dict[str, Any]:
    """From one flight file: its rows' span, lift-off, the pad's estimate drift, RMS."""
    if path is None or not Path(path).exists():
        return {"file": None}
    log = recorder.load(path)
    t = np.asarray(log["t"], float).reshape(-1)
    pos, ref = np.asarray(log["pos_est"], float), np.asarray(log["ref"], float)
    a_hat, tau_hat = np.asarray(log["a_hat"], float), np.asarray(log["tau_hat"], float)
    z = pos[:, 2]
    out: dict[str, Any] = {"file": str(path), "rows": int(t.size),
                           "dropped": (recorder.read_sidecar(path) or {}).get("dropped"),
                           "t_first_s": float(t[0]), "t_last_s": float(t[-1]),
                           "cutoff_rows": int((np.asarray(log["cutoff"]) != 0).sum())}
    rel = t - t[0]
    up = np.flatnonzero(z > LIFTOFF_M)
    if up.size:
        i = int(up[0])
        out["liftoff_s"] = float(rel[i])
        out["T_o_hat_at_liftoff"] = float(a_hat[i, 0])
        a, tau = a_hat[:i + 1], tau_hat[:i + 1]
        out["pad_a_hat_change"] = (a[-1] - a[0]).tolist()
        out["pad_tau_hat_change"] = (tau[-1] - tau[0]).tolist()
    else:
        out["liftoff_s"] = None
    h = (rel >= hover[0]) & (rel < hover[1])
    if h.any():
        err = pos[h] - ref[h]
        out["rms_cm"] = dict(zip("xyz", (100 * np.sqrt((err ** 2).mean(axis=0))).tolist(),
                                 strict=True))
        out["T_o_hat_end_of_hover"] = float(a_hat[np.flatnonzero(h)[-1], 0])
    return out


def _fly(rig: RigVehicle, st: Station, alt: float, hover_s: float, kill: bool,
         report, t0: float) -> dict[str, Any]:
    res: dict[str, Any] = {}
    res["arm"] = _arm(st)
    if res["arm"][0] != mav.MAV_RESULT_ACCEPTED:
        res["pad_after"] = _pad_sample(rig, t0)
        report(f"flight: arm refused: {res['arm']}, tilt {res['pad_after']['tilt_deg']:.1f} deg")
        return res
    res["takeoff"] = st.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt)
    climb_end = 0.6 + max(1.0, 10.0 * alt)  # BIAS_SETTLE_S + the climb
    time.sleep(climb_end + hover_s)
    res["cutoff_in_flight"] = rig.cutoff()
    if kill:
        res["kill"] = st.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
        _until(lambda: rig.cutoff() is not None, 2.0)
        res["cutoff_after_kill"] = rig.cutoff()
        time.sleep(1.0)  # the latched ticks pile into the ring
        _until(lambda: rig._rec is None, 2.0)
        res["reset"] = st.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        time.sleep(1.0)
    else:
        res["land"] = st.command(mav.MAV_CMD_NAV_LAND)
        res["landed"] = _until(lambda: rig._landed and rig._rec is None, 20.0)
        res["disarm"] = st.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    st_ = rig.stats()
    res["stall"] = {k: st_.get(k) for k in ("max_hold_ms", "world_max_late_ms", "max_late_us",
                                            "overruns", "skipped", "ticks")}
    res.update(_flight_figures(getattr(rig, "last_log", None),
                               (climb_end + 0.5, climb_end + hover_s)))
    res["pad_after"] = _pad_sample(rig, t0)  # where it came to rest
    report(f"flight: {json.dumps({k: v for k, v in res.items() if k != 'file'})}")
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--idle-s", type=float, default=600.0, help="idle on the pad first, s")
    ap.add_argument("--sample-s", type=float, default=1.0, help="pad sampling period, s")
    ap.add_argument("--alt", type=float, default=0.10, help="take-off altitude, m")
    ap.add_argument("--hover-s", type=float, default=3.0, help="hover before landing, s")
    ap.add_argument("--kill-alt", type=float, default=0.06,
                    help="the killed flight's altitude, m (as tests/daemon/test_daemon.py)")
    ap.add_argument("--no-kill-reset", action="store_true",
                    help="only the first flight (no kill, reset and third flight)")
    ap.add_argument("--log-dir", default=None, help="flight files (default: a temp dir)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, as hil-run --set")
    ap.add_argument("--start-tries", type=int, default=5,
                    help="start attempts when the pre-flight check refuses (20 s apart)")
    ap.add_argument("--world", choices=("loopback", "lockstep"), default="loopback",
                    help="the daemon's world: the world process on the wall clock, or "
                    "the robot stepped in the loop itself (hil-run --world lockstep)")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)

    fifo = 50 if os.geteuid() == 0 else 0
    sets = [f"executive.fifo_priority={fifo}", "executive.mlockall=false", "vicon.port=0",
            *args.set]
    cfg = load_config(overrides=sets)
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="hil-idle-"))
    report = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    st = Station()
    out: dict[str, Any] = {"idle_s": args.idle_s, "world": args.world, "overrides": sets,
                           "log_dir": str(log_dir), "preflight_refusals": []}
    for _ in range(args.start_tries):  # a shared machine may refuse for a while
        rig = RigVehicle(cfg, world=args.world, log_dir=log_dir)
        try:
            rig.start()
            break
        except PreflightRefused as exc:
            rig.close()
            out["preflight_refusals"].append(str(exc))
            report(f"pre-flight refused, retrying in 20 s: {exc}")
            time.sleep(20.0)
    else:
        print(f"pre-flight check refused {args.start_tries} times; last: "
              f"{out['preflight_refusals'][-1]}")
        st.conn.close()
        return 2
    ep = None
    try:
        ep = MavlinkEndpoint(rig, f"udpout:127.0.0.1:{st.port}", cfg=cfg, telemetry_hz=20.0,
                             params_file=log_dir / "params.toml")
        ep.start()
        st.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        st.heartbeat()
        t0 = time.monotonic()
        pad = [_pad_sample(rig, t0)]
        next_report = t0 + 60
        while time.monotonic() - t0 < args.idle_s:
            time.sleep(min(args.sample_s, max(0.0, args.idle_s - (time.monotonic() - t0))))
            st.drain()
            pad.append(_pad_sample(rig, t0))
            if time.monotonic() >= next_report:
                p = pad[-1]
                report(f"idle {p['t_s']:.0f} s: tilt {p['tilt_deg']:.3f} deg, T_o_hat "
                       f"{p['a_hat'][0]:.4f}, z {p['pos_est_m'][2] * 1e3:.2f} mm")
                next_report += 60
        out["pad"] = pad
        flights = [_fly(rig, st, args.alt, args.hover_s, False, report, t0)]
        if not args.no_kill_reset:
            flights.append(_fly(rig, st, args.kill_alt, args.hover_s, True, report, t0))
            flights.append(_fly(rig, st, args.alt, args.hover_s, False, report, t0))
        out["flights"] = flights
        out["pad_after"] = _pad_sample(rig, t0)
    finally:
        if ep is not None:
            out["endpoint_internal_errors"] = ep.stats().get("internal_errors", 0)
            ep.stop()
        out["stats"] = rig.stats() if hasattr(rig, "h_wake") else None
        rig.close()
        st.conn.close()

    pad = out.get("pad") or []
    if pad:
        tilt = [p["tilt_deg"] for p in pad]
        a0, a1 = np.array(pad[0]["a_hat"]), np.array(pad[-1]["a_hat"])
        t0_, t1_ = np.array(pad[0]["tau_hat"]), np.array(pad[-1]["tau_hat"])
        z = [p["pos_est_m"][2] for p in pad]
        out["pad_summary"] = {
            "samples": len(pad), "tilt_deg_first": tilt[0], "tilt_deg_last": tilt[-1],
            "tilt_deg_max": max(tilt), "yaw_deg_change": pad[-1]["yaw_deg"] - pad[0]["yaw_deg"],
            "a_hat_change": (a1 - a0).tolist(), "tau_hat_change": (t1_ - t0_).tolist(),
            "z_est_mm_range": [1e3 * min(z), 1e3 * max(z)],
            "cutoff_while_idle": next((p["cutoff"] for p in pad if p["cutoff"]), None)}
        s = out["pad_summary"]
        print(f"idle {args.idle_s:.0f} s on the pad ({s['samples']} samples)")
        print(f"  tilt deg      first {s['tilt_deg_first']:.4f}  last {s['tilt_deg_last']:.4f}"
              f"  max {s['tilt_deg_max']:.4f}   yaw change {s['yaw_deg_change']:.4f} deg")
        print(f"  a_hat change  {np.round(s['a_hat_change'], 6).tolist()}   tau_hat change "
              f"{np.array(s['tau_hat_change']).tolist()}")
        print(f"  z estimate    {s['z_est_mm_range'][0]:.3f} .. {s['z_est_mm_range'][1]:.3f} mm"
              f"   cut-off while idle: {s['cutoff_while_idle']}")
    print(f"{'flight':<8} {'rows':>7} {'t0 s':>8} {'lift s':>7} {'T_o@lift':>9} "
          f"{'pad dT_o':>9} {'rms x cm':>8} {'y':>6} {'z':>6} {'cut-off':<20}")
    for i, f in enumerate(out.get("flights") or []):
        rms = f.get("rms_cm") or {}
        cut = f.get("cutoff_in_flight") or f.get("cutoff_after_kill")
        lift = f.get("liftoff_s")
        print(f"{i + 1:<8} {f.get('rows', 0):>7} {f.get('t_first_s', math.nan):>8.3f} "
              f"{lift if lift is not None else math.nan:>7.3f} "
              f"{f.get('T_o_hat_at_liftoff', math.nan):>9.4f} "
              f"{(f.get('pad_a_hat_change') or [math.nan])[0]:>9.4f} "
              f"{rms.get('x', math.nan):>8.3f} {rms.get('y', math.nan):>6.3f} "
              f"{rms.get('z', math.nan):>6.3f} {str(cut):<20}")
        if f.get("arm", [0])[0] != 0:
            print(f"         arm refused: {f['arm'][1]}")
        if f.get("stall") and f["stall"].get("world_max_late_ms") is not None:
            print(f"         stall: runtime hold {f['stall']['max_hold_ms']:.2f} ms, world "
                  f"{f['stall']['world_max_late_ms']:.1f} ms late")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
