"""Daemon take-offs as a ground station sees them: each holds its height, or says why.

Starts ``hil-run`` (the daemon, default config, ``--world loopback``) as a user would,
optionally beside CPU hogs (``--hogs N``: ``python -c "while True: pass"``), idles for
``--idle-s`` (60 s), then as a pymavlink ground station on 127.0.0.1 flies
``--takeoffs`` (10) take-offs in turn: arm, take off to ``--alt`` (0.10 m), watch
LOCAL_POSITION_NED until the robot has held within 1 cm of the height for
``--hover-s`` (5 s), land, disarm. Each take-off ends in one of:

- ``held``: within 1 cm for the whole hover, then landed;
- ``cut-off``: a CUT-OFF STATUSTEXT (its cause and figures), reset by a disarm;
- ``take-off failed``: the daemon's "take-off to ... failed: ..." STATUSTEXT;
- ``refused``: the arm or the take-off refused (the STATUSTEXT gives the reason);
- ``SILENT``: none of these within the take-off's time: the failure this bench exists
  to catch.

At the end the daemon is stopped (SIGTERM) and every flight file's sidecar is read: a
cut-off or failed take-off must be there with its figures. Prints one row per take-off
and a verdict, writes JSON (``--json``); exit 1 when any take-off was silent or its
file lacks the figures.

    python benchmarks/bench_daemon_takeoffs.py [--takeoffs 10] [--idle-s 60] [--hogs 1]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mav

from hil.core import recorder
from hil.daemon.mavlink_endpoint import open_link

HOLD_M = 0.01  # the ground station's "holds": within 1 cm of the height


class Station:
    """A pymavlink ground station keeping every STATUSTEXT it receives (reassembled)."""

    def __init__(self) -> None:
        self.conn = open_link("udpin:127.0.0.1:0", 255, mav.MAV_COMP_ID_MISSIONPLANNER)
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.port = self.conn.port.getsockname()[1]
        self.texts: list[tuple[float, int, str]] = []
        self._chunks: dict[int, list[str]] = {}
        self.last_pos: Any = None

    def _text(self, m: Any) -> None:
        part = m.text.decode("ascii", "replace") if isinstance(m.text, bytes) else str(m.text)
        if not m.id:
            self.texts.append((time.monotonic(), int(m.severity), part))
            return
        parts = self._chunks.setdefault(m.id, [])
        parts.append(part)
        if len(part) < 50:  # the last chunk
            self.texts.append((time.monotonic(), int(m.severity), "".join(parts)))
            del self._chunks[m.id]

    def pump(self, timeout: float = 0.05) -> list[Any]:
        got = []
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        while m is not None:
            kind = m.get_type()
            if kind == "STATUSTEXT":
                self._text(m)
            elif kind == "LOCAL_POSITION_NED":
                self.last_pos = m
            got.append(m)
            m = self.conn.recv_match(blocking=False)
        return got

    def command(self, cmd: int, *p: float, timeout: float = 5.0) -> int:
        args = list(p) + [0.0] * (7 - len(p))
        self.conn.mav.command_long_send(1, 1, cmd, 0, *args)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for m in self.pump(0.1):
                if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    return int(m.result)
        return -1

    def texts_since(self, t0: float) -> list[tuple[int, str]]:
        return [(sev, t) for when, sev, t in self.texts if when >= t0]


def _wait_landed(st: Station, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for m in st.pump(0.1):
            if m.get_type() == "EXTENDED_SYS_STATE" and \
                    m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND:
                return True
    return False


def _arm(st: Station, tries_s: float = 20.0) -> tuple[bool, str]:
    """Arm as an operator does, retrying a refusal whose reason may pass."""
    deadline = time.monotonic() + tries_s
    t0 = time.monotonic()
    while time.monotonic() < deadline:
        if st.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED:
            return True, ""
        time.sleep(1.0)
    why = [t for _, t in st.texts_since(t0) if "refused" in t or "arm" in t]
    return False, why[-1] if why else "arm refused (no reason seen)"


def fly_one(st: Station, alt: float, hover_s: float) -> dict[str, Any]:
    """One take-off, judged from what the ground station received."""
    t0 = time.monotonic()
    ok, why = _arm(st)
    if not ok:
        return {"end": "refused", "why": why}
    if st.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) != mav.MAV_RESULT_ACCEPTED:
        texts = st.texts_since(t0)
        return {"end": "refused", "why": texts[-1][1] if texts else "take-off refused"}
    t_cmd = time.monotonic()
    held_since = None
    errs: list[float] = []
    limit = t_cmd + 0.6 + max(1.0, 10 * alt) + 1.0 + hover_s + 5.0  # the plan, margins
    end: dict[str, Any] | None = None
    while end is None and time.monotonic() < limit:
        st.pump(0.05)
        for sev, text in st.texts_since(t_cmd):
            if text.startswith("CUT-OFF"):
                end = {"end": "cut-off", "why": text, "severity": sev}
            elif text.startswith("take-off to"):
                end = {"end": "take-off failed", "why": text, "severity": sev}
        p = st.last_pos
        if end is None and p is not None:
            err = abs(-p.z - alt)
            if err < HOLD_M:
                if held_since is None:
                    held_since = time.monotonic()
                errs.append(err)
                if time.monotonic() - held_since >= hover_s:
                    # the last second of the hold: settled, not the climb's last centimetre
                    tail = errs[-max(1, len(errs) // hover_s_int(hover_s)):]
                    end = {"end": "held", "worst_err_cm": 100 * max(errs),
                           "last_s_rms_cm": 100 * (sum(e * e for e in tail) / len(tail)) ** 0.5,
                           "reached_s": held_since - t_cmd}
            elif held_since is not None:
                held_since, errs = None, []
    if end is None:
        end = {"end": "SILENT", "why": "no hold, no cut-off, no take-off verdict",
               "last_z_m": -st.last_pos.z if st.last_pos is not None else None}
    if end["end"] in ("held", "take-off failed", "SILENT"):
        st.command(mav.MAV_CMD_NAV_LAND)
        end["landed"] = _wait_landed(st, 20.0)
    time.sleep(0.5)
    st.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)  # disarm, or the cut-off's reset
    time.sleep(0.5)
    end["texts"] = [t for _, t in st.texts_since(t0)]
    return end


def hover_s_int(hover_s: float) -> int:
    """Whole seconds in the hold (at least one): its last second is judged settled."""
    return max(1, int(hover_s))


def _file_figures(path: Path) -> dict[str, Any]:
    side = recorder.read_sidecar(path) or {}
    meta = side.get("meta") or {}
    return {"file": str(path), "cutoff": meta.get("cutoff"), "takeoff": meta.get("takeoff"),
            "world_lag": meta.get("world_lag")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--takeoffs", type=int, default=10)
    ap.add_argument("--idle-s", type=float, default=60.0, help="idle first, s")
    ap.add_argument("--hover-s", type=float, default=5.0, help="hold this long, s")
    ap.add_argument("--alt", type=float, default=0.10, help="take-off height, m")
    ap.add_argument("--hogs", type=int, default=0, help="CPU hogs to run beside it")
    ap.add_argument("--log-dir", default=None, help="flight files (default: a temp dir)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, as hil-run --set")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)
    if not (1 <= args.takeoffs <= 100 and 0 <= args.hogs <= 8 and 0 <= args.idle_s <= 7200
            and 0.02 <= args.alt <= 0.25 and 0 < args.hover_s <= 60):
        ap.error("--takeoffs 1..100, --hogs 0..8, --idle-s 0..7200, --alt 0.02..0.25, "
                 "--hover-s (0, 60]")
    say = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="hil-takeoffs-"))
    st = Station()
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(args.hogs)]
    daemon_json = log_dir / "daemon.json"
    cmd = [sys.executable, "-m", "hil.cli.run", "--mavlink", f"udpout:127.0.0.1:{st.port}",
           "--log-dir", str(log_dir), "--json", str(daemon_json), "--quiet"]
    for s in args.set:
        cmd += ["--set", s]
    proc = subprocess.Popen(cmd)
    out: dict[str, Any] = {"takeoffs": [], "hogs": args.hogs, "idle_s": args.idle_s,
                           "log_dir": str(log_dir), "overrides": args.set}
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            if any(m.get_type() == "HEARTBEAT" for m in st.pump(0.5)):
                break
        if proc.poll() is not None:
            print(f"the daemon exited ({proc.returncode}) before its first heartbeat")
            return 2
        say(f"daemon up; idling {args.idle_s:.0f} s ...")
        t_idle = time.monotonic()
        while time.monotonic() - t_idle < args.idle_s:
            st.pump(0.2)
        for i in range(args.takeoffs):
            res = fly_one(st, args.alt, args.hover_s)
            out["takeoffs"].append(res)
            say(f"take-off {i + 1}: {res['end']} {res.get('why', '')}")
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
        for h in hogs:
            h.kill()
        st.conn.close()
    out["daemon_exit"] = proc.returncode
    files = sorted(log_dir.glob("*-takeoff.npy"))
    out["files"] = [_file_figures(f) for f in files]
    bad = 0
    print(f"{'#':>2} {'end':<16} {'in file':<8} detail")
    for i, t in enumerate(out["takeoffs"]):
        f = out["files"][i] if i < len(out["files"]) else {}
        in_file = "-"
        if t["end"] == "cut-off":
            in_file = "yes" if (f.get("cutoff") or {}).get("figures") else "NO"
        elif t["end"] == "take-off failed":
            in_file = "yes" if (f.get("takeoff") or {}).get("figures") else "NO"
        bad += t["end"] == "SILENT" or in_file == "NO"
        detail = (f"held {args.hover_s:g} s: reached {t['reached_s']:.2f} s after the command, "
                  f"worst {t['worst_err_cm']:.2f} cm, last second RMS {t['last_s_rms_cm']:.3f} cm"
                  if t["end"] == "held" else t.get("why", ""))
        print(f"{i + 1:>2} {t['end']:<16} {in_file:<8} {detail}")
    ends = [t["end"] for t in out["takeoffs"]]
    print(f"{ends.count('held')} held, {ends.count('cut-off')} cut off, "
          f"{ends.count('take-off failed')} failed take-offs, {ends.count('refused')} refused, "
          f"{ends.count('SILENT')} silent; {bad} without their cause told")
    out["verdict"] = "pass" if bad == 0 else "FAIL"
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=str) + "\n")
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
