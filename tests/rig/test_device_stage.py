"""The paced loop writes a card itself (drivers.dac.device_io in hil.rig.rig_loop).

The card's library is replaced by ctypes doubles of its C functions at the same seam
the backends fill (function addresses in the DeviceIO words): the real loop, paced,
calls them every tick. What is asserted is the loop's behaviour: the card gets every
sample the tick published, in order, and the safe codes once the ring is disarmed; a
card that paces the loop is waited for once per tick and its late flag is counted as
an overrun by the overload rule; a failing write cuts off (driver-error) within a tick.
"""

from __future__ import annotations

import ctypes
import time

import numpy as np
import pytest

from drivers.dac import registry as dac_registry
from drivers.dac import ring as dac_ring
from drivers.dac.base import DacCapabilities
from drivers.dac.device_io import (
    DIO_CHAN,
    DIO_FN_WAIT,
    DIO_FN_WRITE,
    DIO_HANDLE,
    DIO_LATE,
    DIO_PACE,
    DIO_WAITS,
    ERR_DEVICE,
    IO_COMEDI,
    PACE_DEVICE,
    device_io_new,
)
from hil.core import histogram
from hil.core.config import load_config
from hil.core.faultspec import FaultDefaults, new_schedule
from hil.core.net import allowlist_array, udp_socket
from hil.core.overload import (
    OV_OVERRUNS,
    overload_from_config,
    overload_start,
    overload_summary,
)
from hil.core.sched import RealtimeSetup
from hil.rig.assembly import build_runtime
from hil.rig.realtime import _loop_args, _recording
from hil.rig.rig_loop import new_loop_control, rig_loop
from hil.rig.world_watch import world_watch_off
from hil.runtime import flightlog
from hil.runtime.flight import load_flight
from hil.runtime.safety import (
    CAUSE_DRIVER_ERROR,
    CAUSE_OVERLOAD,
    SS_CAUSE,
    SS_DETAIL,
    safety_inputs,
)
from tests.support.realtime import FIFO

pytestmark = pytest.mark.rt  # the real paced loop

WRITE = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint,
                         ctypes.c_uint, ctypes.c_uint, ctypes.c_uint)
WAIT = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_void_p, ctypes.c_double,
                        ctypes.POINTER(ctypes.c_uint32))
N_TICKS = 400  # under the stale-pose limit (no world sends poses here)


def _fly(device):
    """N_TICKS of the real-time loop (no world: no pose comes, the hover reference
    runs), handed the card ``device``. Returns (runtime, ov, ring)."""
    cfg = load_config()
    caps = DacCapabilities.from_section(cfg["dac"])
    drv = dac_registry.create("null", capabilities=caps, n_slots=1024)
    drv.configure()
    drv.arm()
    r = build_runtime(cfg, load_flight("hover"), None, drv.out_buf)
    r["si"] = safety_inputs()
    ov = overload_from_config(cfg)
    h = {k: histogram.hist_new() for k in ("wake", "tet", "age")}
    log = np.zeros((N_TICKS + 200, flightlog.LOG_N))
    sched = new_schedule(cfg["sim"]["dt_s"], FaultDefaults.from_config(cfg))
    sock = udp_socket("127.0.0.1", 0)
    def args(n: int, t0: int):
        return _loop_args(r, sock, allowlist_array("127.0.0.1"), new_loop_control(), log,
                          _recording(8, 0.01), h, ov, n, 100_000, t0, 2, 0, 100, sched,
                          world_watch_off(), device)

    try:
        rig_loop(*args(0, 0))  # compile (or load) first, as the rig's warm-up does
        # as the rig's loop thread runs: SCHED_FIFO where permitted, GC frozen
        with RealtimeSetup(fifo_priority=FIFO or None, freeze_gc=True, timer_slack_ns=1):
            overload_start(ov, t0 := time.monotonic_ns() + 20_000_000, 100_000)
            rig_loop(*args(N_TICKS, t0))
    finally:
        sock.close()
        drv.safe()
        drv.close()
    if r["ss"][SS_CAUSE] == CAUSE_OVERLOAD:  # the shipped overload rule, on a busy machine
        pytest.skip(f"this machine stalled the loop: longest DAC hold "
                    f"{overload_summary(ov)['max_hold_ms']:.1f} ms, the overload rule cut off")
    return r, ov, drv.out_buf


def _card(calls: list, fail_at: int | None = None):
    def write(handle, sub, chan, rng, aref, code):
        calls.append((handle, sub, chan, code))
        return -5 if fail_at is not None and len(calls) >= fail_at * 3 else 1

    fn = WRITE(write)
    dev = device_io_new(IO_COMEDI, 3, (0.0, 3.0), 65535)
    dev.words[DIO_FN_WRITE] = ctypes.cast(fn, ctypes.c_void_p).value
    dev.words[DIO_HANDLE] = 0xBEE
    dev.words[DIO_CHAN:DIO_CHAN + 3] = (0, 1, 2)
    return dev, fn


def test_the_card_gets_every_sample_the_tick_published_in_order():
    calls: list = []
    dev, keep = _card(calls)
    r, _, ring = _fly(dev)
    assert {c[0] for c in calls} == {0xBEE} and {c[2] for c in calls} == {0, 1, 2}
    got = np.array([c[3] for c in calls]).reshape(-1, 3)
    assert len(got) > N_TICKS * 0.5  # a late start skips ticks; every run tick wrote
    # the card's last samples are the ring's last ones the loop published (stamped with
    # its ticks; the driver's safe() after the loop publishes more, stamped after them)
    n_ch, n_slots = int(ring[dac_ring.H_NCH]), int(ring[dac_ring.H_NSLOTS])
    wseq = int(ring[dac_ring.H_WSEQ])
    want = []
    for seq in range(wseq - 300, wseq):
        base = dac_ring.HDR + n_ch + (seq % n_slots) * dac_ring.slot_words(n_ch)
        if ring[base + dac_ring.SL_TICK] < N_TICKS:
            want.append(ring[base + dac_ring.SL_CODES: base + dac_ring.SL_CODES + n_ch].copy())
    # in order, nothing invented, the newest last: the card's last 200 writes are the
    # ring's samples in their order, each once; a wake that ran more than one tick (a
    # host stall, caught up) writes only its newest, so a few may be passed over
    assert np.array_equal(got[-1], want[-1])
    j = len(want) - 1
    for row in got[-200:][::-1]:
        while j >= 0 and not np.array_equal(want[j], row):
            j -= 1
        assert j >= 0, "the card got a sample the loop did not publish, or out of order"
        j -= 1
    passed_over = (len(want) - 1 - j) - 200
    assert passed_over <= 20, f"{passed_over} of the last samples never reached the card"
    del keep


def test_a_failing_card_write_cuts_off_as_a_driver_error_and_then_writes_safe():
    calls: list = []
    dev, keep = _card(calls, fail_at=200)
    r, _, ring = _fly(dev)
    assert r["ss"][SS_CAUSE] == CAUSE_DRIVER_ERROR and r["ss"][SS_DETAIL] & ERR_DEVICE
    safe = list(DacCapabilities.from_section(load_config()["dac"]).safe_codes)
    assert [c[3] for c in calls[-3:]] == safe  # the latched ticks write the safe codes
    del keep


def test_a_card_that_paces_the_loop_is_waited_for_and_its_late_flag_is_an_overrun():
    calls: list = []
    dev, keep = _card(calls)
    waits = [0]

    def wait(task, timeout, is_late):
        waits[0] += 1
        time.sleep(50e-6)  # the double's "sample clock"
        is_late[0] = 1 if waits[0] % 100 == 0 else 0
        return 0

    fn_wait = WAIT(wait)
    dev.words[DIO_FN_WAIT] = ctypes.cast(fn_wait, ctypes.c_void_p).value
    dev.words[DIO_PACE] = PACE_DEVICE
    _, ov, _ = _fly(dev)
    assert dev.words[DIO_WAITS] == waits[0] >= N_TICKS * 0.5
    late = int(dev.words[DIO_LATE])
    assert late == waits[0] // 100
    assert ov[OV_OVERRUNS] >= late  # each late clock counted, besides the host's own
    del keep, fn_wait


def test_a_card_whose_write_does_not_fit_the_period_is_refused_before_arming():
    """The pre-arm device check times the card's own write (on the disarmed ring: the
    safe codes) and refuses, with the figures, a p99 over half the period; a fast card
    passes with its figures, a buffered one is not timed (its writes queue ahead)."""
    from hil.rig.preflight import DeviceTooSlow, check_device

    ring = dac_ring.new_ring(3, 16, [1, 2, 3])

    def slow(handle, sub, chan, rng, aref, code):
        time.sleep(40e-6)  # 3 channels: ~120 us a tick, over the 50 us half period
        return 1

    fn_slow = WRITE(slow)
    dev = device_io_new(IO_COMEDI, 3, (0.0, 3.0), 65535)
    dev.words[DIO_FN_WRITE] = ctypes.cast(fn_slow, ctypes.c_void_p).value
    with pytest.raises(DeviceTooSlow, match=r"refusing to arm: card's write takes .* us \(p99\)"):
        check_device(dev, ring, 100_000, "card")
    assert check_device(dev, ring, 100_000, "card", buffered=True) is None
    calls: list = []
    fast, keep = _card(calls)
    got = check_device(fast, ring, 10_000_000, "card")  # a 10 ms period: anything fits
    assert got["writes"] == 2000 and got["p99_us"] <= got["limit_us"] == 5000.0
    assert {c[3] for c in calls} == {1, 2, 3}  # only the safe codes were written
    del fn_slow, keep
