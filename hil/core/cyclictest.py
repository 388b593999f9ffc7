"""Run ``cyclictest`` (Debian ``rt-tests``) as the reference for our wake latency.

Why: "how late does a thread wake on this machine" depends on the kernel, the
hypervisor and the load at that moment, so our loop's wake latency only means
something next to the standard tool's number measured in the same run, at the same
interval, with the same scheduling class.

cyclictest measures what our ``SLEEP`` strategy does: an absolute
``clock_nanosleep`` on CLOCK_MONOTONIC, latency = wake - scheduled. Its histogram
has 1 µs buckets and truncates to whole µs (so it slightly flatters cyclictest
against our ns-resolution histogram); the max comes from its exact summary line.
"""

from __future__ import annotations

import math
import shutil
import subprocess
from typing import Any

CYCLICTEST = "cyclictest"


def find_cyclictest(install: bool = False) -> tuple[str | None, str | None]:
    """Path of ``cyclictest``, installing ``rt-tests`` with apt-get if asked.

    Returns ``(path, None)`` or ``(None, reason)``. ``install`` is for the benchmark
    only (never in tests).
    """
    path = shutil.which(CYCLICTEST)
    if path:
        return path, None
    if not install:
        return None, "cyclictest not installed (Debian package rt-tests)"
    if not shutil.which("apt-get"):
        return None, "cyclictest not installed and apt-get not available"
    try:
        proc = subprocess.run(
            ["apt-get", "install", "-y", "rt-tests"],
            capture_output=True, text=True, timeout=300, check=False,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return None, f"apt-get install rt-tests failed: {exc}"
    path = shutil.which(CYCLICTEST)
    if path:
        return path, None
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or [""]
    return None, f"apt-get install rt-tests failed (rc={proc.returncode}): {tail[0]}"


def parse_histogram(text: str) -> dict[str, Any]:
    """Parse ``cyclictest -q -h N -t 1`` stdout into buckets and the summary lines.

    Returns ``{"buckets": {us: count}, "total", "min", "avg", "max", "overflows"}``
    (summary values None when a line is missing).
    """
    buckets: dict[int, int] = {}
    summary: dict[str, int | None] = {
        "total": None, "min": None, "avg": None, "max": None, "overflows": None,
    }
    keys = {
        "Total:": "total", "Min Latencies:": "min", "Avg Latencies:": "avg",
        "Max Latencies:": "max", "Histogram Overflows:": "overflows",
    }
    for raw in text.splitlines():
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            body = line[1:].strip()
            for prefix, key in keys.items():
                if body.startswith(prefix):
                    fields = body[len(prefix):].split()
                    if fields and fields[0].lstrip("-").isdigit():
                        summary[key] = int(fields[0])
            continue
        fields = line.split()
        if len(fields) >= 2 and all(f.isdigit() for f in fields[:2]):
            count = int(fields[1])
            if count:
                buckets[int(fields[0])] = buckets.get(int(fields[0]), 0) + count
    return {"buckets": buckets, **summary}


def late_fraction(stats: dict[str, Any], threshold_us: float) -> float | None:
    """Fraction of cyclictest's wakes later than ``threshold_us`` (overflows included):
    what a loop that needs ``period - work`` of slack would have missed."""
    buckets = stats.get("buckets")
    n = int(stats.get("count") or 0)
    if not buckets or n == 0:
        return None
    late = sum(c for v, c in buckets.items() if v > threshold_us)
    return (late + int(stats.get("overflows") or 0)) / n


def histogram_percentiles(parsed: dict[str, Any]) -> dict[str, float | int | None]:
    """p50/p99/p999/max in µs from a parsed histogram (nearest rank).

    Samples beyond the histogram range (overflows) rank above every bucket and are
    given the exact max, so high percentiles are never under-reported.
    """
    buckets: dict[int, int] = parsed["buckets"]
    overflows = int(parsed.get("overflows") or 0)
    n_in = sum(buckets.values())
    n = n_in + overflows
    mx = parsed.get("max")
    out: dict[str, float | int | None] = {"count": n, "overflows": overflows}
    if n == 0:
        out.update(p50=None, p99=None, p999=None, max=mx)
        return out
    values = sorted(buckets)
    for name, q in (("p50", 0.5), ("p99", 0.99), ("p999", 0.999)):
        rank = max(1, math.ceil(q * n))
        acc = 0
        val: float | None = None
        for v in values:
            acc += buckets[v]
            if acc >= rank:
                val = float(v)
                break
        if val is None:  # the rank falls among the overflows
            val = float(mx) if mx is not None else float("inf")
        out[name] = val
    out["max"] = float(mx) if mx is not None else float(values[-1]) if values else None
    return out


def run_cyclictest(
    duration_s: float,
    interval_us: int = 100,
    fifo_priority: int | None = None,
    cpu: int | None = None,
    hist_max_us: int = 5000,
    install: bool = False,
) -> tuple[dict[str, Any] | None, str | None]:
    """Run one cyclictest thread for ``duration_s`` and return its latency stats.

    ``fifo_priority`` None runs it as SCHED_OTHER (``--policy=other``), else
    SCHED_FIFO at that priority. Returns ``({p50, p99, p999, max, count, ...}, None)``
    in µs or ``(None, reason)``; never raises for an unavailable/failed tool.
    """
    path, reason = find_cyclictest(install)
    if path is None:
        return None, reason
    loops = max(1, int(round(duration_s * 1e6 / interval_us)))
    cmd = [path, "-q", "-t", "1", "-i", str(interval_us), "-l", str(loops),
           "-h", str(hist_max_us), "-m"]
    if fifo_priority is None:
        cmd += ["--policy=other"]
    else:
        cmd += ["-p", str(fifo_priority)]
    if cpu is not None:
        cmd += ["-a", str(cpu)]
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=duration_s + 30, check=False
        )
    except subprocess.TimeoutExpired:
        return None, f"cyclictest did not finish within {duration_s + 30:.0f} s"
    except OSError as exc:
        return None, f"cyclictest could not start: {exc}"
    if proc.returncode != 0:
        err = (proc.stderr.strip().splitlines() or [""])[-1]
        return None, f"cyclictest failed (rc={proc.returncode}): {err}"
    parsed = parse_histogram(proc.stdout)
    stats = histogram_percentiles(parsed)
    if not stats["count"]:
        return None, "cyclictest produced no samples"
    stats["min"] = parsed["min"]
    stats["avg"] = parsed["avg"]
    stats["buckets"] = parsed["buckets"]
    stats["fifo"] = fifo_priority is not None
    stats["interval_us"] = interval_us
    stats["command"] = " ".join(cmd)
    return stats, None
