"""What the live scope costs a real-time flight, side by side in one run
(``hil-bench --scope-cost``).

Flies ``runs`` pairs of real-time hovers (``hil-run --flight hover``), alternating
without the scope and with it (``--scope :0``) while our protocol client subscribes to
every channel, the shipped rates plus ``full_rate`` topics sent every tick. Per flight:
the loop's TET p99, wake-up latency p99.9, overruns and skipped ticks, the cut-off (a
host pause past the backend's tolerance cuts a flight off on a busy machine, with or
without a scope), messages sent and received. The medians and their ratios (with /
without) are the result; quote the ratios, not one flight.
"""

from __future__ import annotations

import json
import os
import re
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

FIFO = 50 if os.geteuid() == 0 else 0
SETTINGS = [f"executive.fifo_priority={FIFO}", "executive.mlockall=false", "vicon.port=0"]
HIL_RUN = Path(sys.executable).with_name("hil-run")  # beside this interpreter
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
                from hil.scope.client import ScopeClient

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




def run_scope_cost(runs: int, duration_s: float, full_rate: str, workdir: Path,
                   progress=lambda m: None) -> dict[str, Any]:
    """The pairs, flown alternately so the machine's drift hits both; the result dict."""
    rows: list[dict[str, Any]] = []
    for i in range(runs):
        for scope in (False, True):
            r = flight(duration_s, workdir / f"{i}-{scope}.json", scope, full_rate)
            r["run"] = i
            rows.append(r)
            shown = {k: r.get(k) for k in ("tet_p99_us", "wake_p999_us", "overruns",
                                           "cutoff", "sent", "received")}
            progress(f"run {i + 1}/{runs} scope={'on' if scope else 'off'}: {shown}")
    off = [r for r in rows if not r.get("scope") and not r.get("refused")]
    on = [r for r in rows if r.get("scope") and not r.get("refused")]
    table = {}
    for key in ("tet_p99_us", "wake_p999_us", "overruns", "skipped"):
        x, y = _median(off, key), _median(on, key)
        table[key] = {"without": x, "with": y, "ratio": (y / x) if x and y is not None
                      else None}
    return {"runs": runs, "duration_s": duration_s, "full_rate": full_rate,
            "flights": rows, "medians": table}


def format_scope_cost(res: dict[str, Any]) -> str:
    lines = [f"{'figure':<16}{'without':>12}{'with scope':>12}{'ratio':>8}"]
    for key, m in res["medians"].items():
        x, y, r = m["without"], m["with"], m["ratio"]
        lines.append(f"{key:<16}{'-' if x is None else f'{x:.4g}':>12}"
                     f"{'-' if y is None else f'{y:.4g}':>12}"
                     f"{'-' if r is None else f'{r:.2f}':>8}")
    return "\n".join(lines)
