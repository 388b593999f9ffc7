"""What the live scope costs a real-time flight, side by side in one run.

Flies ``--runs`` pairs of real-time hovers (``hil-run --flight hover``), alternating
without the scope and with it (``--scope :0``) while a protocol client subscribes to
every channel, the shipped rates plus ``--full-rate`` topics sent every tick. Per
flight: the loop's TET p99, wake-up latency p99.9, overruns and skipped ticks, the
cut-off (a host pause past the backend's tolerance cuts a flight off on a busy
machine, with or without a scope). Prints a table of the medians and their ratios
(with / without) and writes JSON (``--json``). Quote the ratios, not one flight.

    python benchmarks/bench_scope.py [--runs 3] [--duration 10] [--full-rate /command/wrench]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.support's client

FIFO = 50 if os.geteuid() == 0 else 0
SETTINGS = [f"executive.fifo_priority={FIFO}", "executive.mlockall=false", "vicon.port=0"]
HIL_RUN = Path(sys.executable).with_name("hil-run")
PORT_LINE = re.compile(r"ws://127\.0\.0\.1:(\d+)")


def flight(duration_s: float, out: Path, scope: bool, full_rate: str) -> dict[str, Any]:
    """One real-time hover, with the scope and a client on every channel or without."""
    cmd = [str(HIL_RUN), "--flight", "hover", "--duration", f"{duration_s:g}",
           "--json", str(out), "--estimates", "none"]
    for s in [*SETTINGS, f'scope.full_rate="{full_rate}"']:
        cmd += ["--set", s]
    if scope:
        cmd += ["--scope", ":0"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    client, got = None, {"messages": 0}
    lines: list[str] = []

    def read_stderr() -> None:
        nonlocal client
        for line in proc.stderr:
            lines.append(line)
            m = PORT_LINE.search(line)
            if m and client is None:
                from tests.support.foxglove_client import ScopeClient

                client = ScopeClient(int(m.group(1)))

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    rc = proc.wait(timeout=duration_s + 600)
    reader.join(5)
    if client is not None:
        time.sleep(0.3)
        client.close()
        got["messages"] = sum(len(v) for v in client.messages.values())
    if not out.exists():
        return {"rc": rc, "refused": True, "stderr": "".join(lines)[-400:]}
    s = json.loads(out.read_text())
    if "ticks" not in s:
        return {"rc": rc, "refused": True}
    ov = s.get("overload") or {}
    return {"rc": rc, "scope": scope, "tet_p99_us": (s.get("tet_us") or {}).get("p99"),
            "wake_p999_us": (s.get("wake_us") or {}).get("p999"),
            "overruns": ov.get("overruns"), "skipped": ov.get("skipped"),
            "cutoff": (s.get("cutoff") or {}).get("cause"),
            "sent": (s.get("scope") or {}).get("messages"), "received": got["messages"]}


def _median(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return statistics.median(vals) if vals else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--full-rate", default="/command/wrench,/error",
                    help="topics the scope sends every tick (default %(default)s)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    if not 1 <= a.runs <= 20 or not 1.0 <= a.duration <= 120.0:
        ap.error("--runs in [1, 20], --duration in [1, 120] s")
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.runs):
            for scope in (False, True):  # alternating: the machine's drift hits both
                r = flight(a.duration, Path(tmp) / f"{i}-{scope}.json", scope, a.full_rate)
                r["run"] = i
                rows.append(r)
                shown = {k: r.get(k) for k in ("tet_p99_us", "wake_p999_us", "overruns",
                                               "cutoff", "sent", "received")}
                print(f"run {i + 1}/{a.runs} scope={'on' if scope else 'off'}: {shown}",
                      flush=True)
    off = [r for r in rows if not r.get("scope") and not r.get("refused")]
    on = [r for r in rows if r.get("scope") and not r.get("refused")]
    table = {}
    print(f"\n{'figure':<16}{'without':>12}{'with scope':>12}{'ratio':>8}")
    for key in ("tet_p99_us", "wake_p999_us", "overruns", "skipped"):
        x, y = _median(off, key), _median(on, key)
        ratio = (y / x) if x and y is not None else None
        table[key] = {"without": x, "with": y, "ratio": ratio}
        print(f"{key:<16}{x if x is not None else '-':>12}{y if y is not None else '-':>12}"
              f"{(f'{ratio:.2f}' if ratio is not None else '-'):>8}")
    out = {"runs": a.runs, "duration_s": a.duration, "full_rate": a.full_rate,
           "flights": rows, "medians": table}
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
