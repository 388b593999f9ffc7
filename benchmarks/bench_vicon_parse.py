"""Vicon datagram parse cost: compiled parser vs a pure-Python struct parser, same datagrams.

Three rows per case: the compiled parser inside a compiled loop (how the tick calls it),
the compiled parser called once per datagram from Python (includes numba's dispatch),
and a pure-Python ``struct`` parser doing the same validation and selection. Target:
compiled <= 1 us per datagram. ``--json PATH`` writes the table.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import struct
import sys
import time

import numpy as np
from numba import njit

from drivers.mocap import vicon_wire as w

HDR = struct.Struct("<IB")
ITEM = struct.Struct("<BH")
BODY = struct.Struct("<24s6d")


def make_datagrams(n: int, n_obj: int, block: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` consecutive frames of ``n_obj`` objects (the wanted one last), padded."""
    rng = np.random.default_rng(0)
    names = np.stack([w.name_bytes(f"obj{i}") for i in range(n_obj - 1)] + [w.name_bytes("bee")])
    bufs = np.zeros((n, block), dtype=np.uint8)
    lens = np.zeros(n, dtype=np.int64)
    present = np.ones(n_obj, dtype=np.bool_)
    for k in range(n):
        poses = np.column_stack([rng.uniform(-2, 2, (n_obj, 3)), rng.uniform(-1, 1, (n_obj, 3))])
        lens[k] = w.encode_datagram(bufs[k], k, names, poses, present, block)
    return bufs, lens


@njit(cache=True)
def _parse_loop_compiled(bufs, lens, n_iter, want, state, bound, counters, out):
    """Parse ``n_iter`` datagrams cycling through ``bufs`` (a cache-resident set).

    Each iteration first stamps the next FrameNumber into the buffer, as the receive
    into the preallocated buffer would, so every datagram is a new, accepted frame.
    """
    acc = 0
    m = bufs.shape[0]
    for k in range(n_iter):
        b = bufs[k % m]
        b[0] = k & 0xFF
        b[1] = (k >> 8) & 0xFF
        b[2] = (k >> 16) & 0xFF
        b[3] = (k >> 24) & 0xFF
        acc += w.parse_datagram(b, lens[k % m], True, want, state, bound, counters, out)
    return acc


def python_parse(data: bytes, want: bytes, last: list[int], bound_mm: float) -> tuple | int:
    """Pure-Python equivalent of ``parse_datagram`` (validation, selection, rotation)."""
    n = len(data)
    if n < 5:
        return -w.REJ_SHORT
    frame, count = HDR.unpack_from(data)
    off, objs = 5, []
    for _ in range(count):
        if off + 3 > n:
            return -w.REJ_ITEMS_OVERRUN
        item_id, size = ITEM.unpack_from(data, off)
        if off + 3 + size > n or (item_id == 0 and size < 72):
            return -w.REJ_ITEM_SIZE
        if item_id == 0:
            objs.append(BODY.unpack_from(data, off + 3))
        off += 3 + size
    for rec in objs:
        if not all(math.isfinite(v) for v in rec[1:]):
            return -w.REJ_NON_FINITE
        if abs(rec[1]) > bound_mm or abs(rec[2]) > bound_mm or abs(rec[3]) > bound_mm:
            return -w.REJ_OUT_OF_BOUND
    if last[0] >= 0:
        d = (frame - last[0]) % 2**32
        if d == 0 or d > w.DEFAULT_WINDOW:
            return -w.REJ_FRAME_ORDER
    last[0] = frame
    for rec in objs:
        if rec[0].split(b"\0", 1)[0] == want:
            a, b, c = rec[4], rec[5], rec[6]
            ca, sa, cb, sb, cc, sc = (math.cos(a), math.sin(a), math.cos(b), math.sin(b),
                                      math.cos(c), math.sin(c))  # fmt: skip
            R = (cb * cc, -cb * sc, sb, sa * sb * cc + ca * sc, -sa * sb * sc + ca * cc, -sa * cb,
                 -ca * sb * cc + sa * sc, ca * sb * sc + sa * cc, ca * cb)  # fmt: skip
            return (rec[1] / 1000.0, rec[2] / 1000.0, rec[3] / 1000.0, *R)
    return w.OBJECT_ABSENT


def bench_case(n_obj: int, block: int, n_compiled: int, n_python: int, repeats: int) -> list[dict]:
    bufs, lens = make_datagrams(max(n_python, 64), n_obj, block)
    hot = bufs[:64].copy()  # 64 distinct datagrams: in cache, as a just-received one is
    want = w.name_bytes("bee")
    out = np.zeros(w.OUT_SIZE)
    rows = []

    def fresh():
        return w.new_state(), w.new_counters()

    s, c = fresh()
    _parse_loop_compiled(hot, lens, 10, want, s, 10.0, c, out)  # compile / load cache
    best = math.inf
    for _ in range(repeats):
        s, c = fresh()
        t0 = time.perf_counter_ns()
        _parse_loop_compiled(hot, lens, n_compiled, want, s, 10.0, c, out)
        best = min(best, (time.perf_counter_ns() - t0) / n_compiled)
        assert c[w.CNT_ACCEPTED] == n_compiled, "benchmark datagrams must all be accepted"
    rows.append({"parser": "compiled, in compiled loop", "ns_per_datagram": best,
                 "n": n_compiled})  # fmt: skip

    m = n_python
    best = math.inf
    for _ in range(repeats):
        s, c = fresh()
        parse = w.parse_datagram
        t0 = time.perf_counter_ns()
        for k in range(m):
            parse(bufs[k], lens[k], True, want, s, 10.0, c, out)
        best = min(best, (time.perf_counter_ns() - t0) / m)
    rows.append({"parser": "compiled, called from Python", "ns_per_datagram": best, "n": m})

    raw = [bufs[k, : lens[k]].tobytes() for k in range(m)]
    best = math.inf
    for _ in range(repeats):
        last = [-1]
        t0 = time.perf_counter_ns()
        for data in raw:
            python_parse(data, b"bee", last, 10000.0)
        best = min(best, (time.perf_counter_ns() - t0) / m)
    rows.append({"parser": "pure Python struct", "ns_per_datagram": best, "n": m})
    # Same datagrams, same answer: check the last one against the compiled result.
    ref = python_parse(raw[m - 1], b"bee", [-1], 10000.0)
    s, c = fresh()
    w.parse_datagram(bufs[m - 1], lens[m - 1], True, want, s, 10.0, c, out)
    assert np.allclose(out, ref, rtol=0, atol=1e-15)
    for r in rows:
        r.update(objects=n_obj, block_size=block)
    return rows


def main(argv: list[str] | None = None) -> int:
    """Run the cases, print the table, optionally write JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="PATH", help="write results as JSON")
    ap.add_argument("--n", type=int, default=200_000, help="datagrams for the compiled loop")
    ap.add_argument("--n-python", type=int, default=20_000, help="datagrams for Python loops")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    rows = []
    for n_obj, block in ((1, 512), (4, 512), (13, 1024)):
        rows += bench_case(n_obj, block, args.n, args.n_python, args.repeats)
    compiled = [r["ns_per_datagram"] for r in rows if r["parser"].endswith("compiled loop")]
    print(f"{'objects':>7} {'block':>5}  {'parser':<30} {'ns/datagram':>12} {'vs Python':>10}")
    for r in rows:
        py = next(x["ns_per_datagram"] for x in rows
                  if x["objects"] == r["objects"] and x["parser"] == "pure Python struct")
        print(f"{r['objects']:>7} {r['block_size']:>5}  {r['parser']:<30} "
              f"{r['ns_per_datagram']:>12.1f} {py / r['ns_per_datagram']:>9.1f}x")  # fmt: skip
    ok = max(compiled) <= 1000.0
    print(f"target compiled <= 1000 ns/datagram: {'met' if ok else 'NOT met'} "
          f"(worst {max(compiled):.1f} ns)")
    if args.json:
        meta = {"python": sys.version.split()[0], "machine": platform.machine(),
                "target_ns": 1000.0, "target_met": ok}  # fmt: skip
        with open(args.json, "w") as fh:
            json.dump({"meta": meta, "results": rows}, fh, indent=2)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
