"""A flood cannot hold the DAC by itself: one tick's drain of the socket is bounded.

The overload rule cuts off when the DAC held one sample longer than 4 ms. A flood of
foreign datagrams is refused by source, each costing one syscall, and a tick takes at
most ``MAX_DATAGRAMS_PER_TICK`` of them. The real-time storm test excuses an overload
cut-off during a flood as the machine's stall because this test shows that even a full
receive buffer (the most a stalled loop can find waiting) costs one tick a small
fraction of that limit, and is worked off, in order, over the next ticks.
"""

from __future__ import annotations

import contextlib
import socket
import time

import numpy as np

from drivers.dac import registry as dac_registry
from drivers.dac.base import DacCapabilities
from hil.core.config import load_config
from hil.core.net import allowlist_array, udp_socket
from hil.rig.assembly import build_runtime
from hil.rig.loop_stages import MAX_DATAGRAMS_PER_TICK, Net, drain_socket
from hil.runtime.flight import load_flight
from hil.runtime.safety import safety_inputs
from hil.runtime.tick import runtime_bundle
from tests.support.vicon import encode

SENT = 4000  # more than any receive buffer here holds: the kernel drops the rest


def _rig(cfg: dict):
    drv = dac_registry.create("null", capabilities=DacCapabilities.from_section(cfg["dac"]))
    drv.configure()
    r = build_runtime(cfg, load_flight("hover"), None, drv.out_buf)
    r["si"] = safety_inputs()
    return drv, r


def _fill(rx: socket.socket, tx: socket.socket, payload: bytes, n: int = SENT) -> None:
    dest = rx.getsockname()
    for _ in range(n):
        try:
            tx.sendto(payload, dest)
        except BlockingIOError:
            break


def _drain_all(net: Net, R, counts: np.ndarray) -> tuple[int, int, bool]:
    """Tick after tick until the socket is empty: (ticks, datagrams, a pose believed)."""
    ticks, total, believed = 0, 0, False
    while True:
        counts[:] = 0
        believed |= drain_socket(net, R, ticks, counts, 0, 1, None) != -1
        if counts[0] == 0:
            return ticks, total, believed
        ticks, total = ticks + 1, total + int(counts[0])
        assert ticks < 10_000, "the backlog never drained"


def test_a_full_buffer_of_foreign_datagrams_costs_one_tick_little_and_drains_in_order():
    cfg = load_config()
    drv, r = _rig(cfg)
    R = runtime_bundle(r)
    obj = cfg["vicon"]["object"]
    foreign = encode(10, {obj: (0.0, 0.0, 0.1, 0.0, 0.0, 0.0)})
    hold_limit_ms = 1e3 * float(cfg["executive"]["overload_max_hold_s"])
    with contextlib.closing(udp_socket("127.0.0.1", 0)) as rx, \
            contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as tx, \
            contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as good:
        tx.bind(("127.0.0.2", 0))  # not on the allowlist: every datagram is foreign
        tx.setblocking(False)
        good.bind(("127.0.0.1", 0))
        net = Net(rx.fileno(), r["dgram"], np.zeros(16, np.uint8), np.zeros(1, np.uint32),
                  allowlist_array("127.0.0.1"))
        counts = np.zeros(2, np.int64)
        drain_socket(net, R, 0, counts, 0, 1, None)  # compiled before it is timed
        best_ms, held = np.inf, 0
        for _ in range(5):  # the best of five: a preempted test process is not the drain
            _fill(rx, tx, foreign)
            counts[:] = 0
            t0 = time.perf_counter_ns()
            t_new = drain_socket(net, R, 0, counts, 0, 1, None)
            best_ms = min(best_ms, (time.perf_counter_ns() - t0) / 1e6)
            assert t_new == -1, "a foreign datagram was believed"
            assert counts[0] == counts[1] == MAX_DATAGRAMS_PER_TICK  # the cap, all refused
            ticks, rest, believed = _drain_all(net, R, counts)
            assert not believed
            held = max(held, MAX_DATAGRAMS_PER_TICK + rest)
        assert held > 4 * MAX_DATAGRAMS_PER_TICK, f"the buffer held only {held}"
        # half a buffer of flood, then one good pose: believed after exactly the ticks
        # the flood ahead of it takes, nothing lost or reordered
        n = held // 2
        _fill(rx, tx, foreign, n)
        good.sendto(encode(100, {obj: (0.0, 0.0, 0.1, 0.0, 0.0, 0.0)}), rx.getsockname())
        per_tick = []
        while True:
            counts[:] = 0
            t_new = drain_socket(net, R, len(per_tick), counts, 0, 1, None)
            per_tick.append((int(counts[0]), int(counts[1]), t_new != -1))
            if t_new != -1 or counts[0] == 0:
                break
    drv.close()
    assert per_tick[-1][2], "the good pose behind the flood was never believed"
    assert len(per_tick) == -(-(n + 1) // MAX_DATAGRAMS_PER_TICK)
    assert sum(c for c, _, _ in per_tick) == n + 1
    assert sum(d for _, d, _ in per_tick) == n
    assert best_ms < 0.1 * hold_limit_ms, (
        f"one tick's drain took {best_ms:.3f} ms (hold limit {hold_limit_ms:.0f} ms)")
