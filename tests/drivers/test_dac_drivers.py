"""DAC drivers: lifecycle, refusal, safe() everywhere, registry and entry points, ring, shm."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import textwrap
import time

import numpy as np
import pytest
from numba import njit

from drivers.dac import registry, ring
from drivers.dac.base import DacCapabilities, DacDriver, DriverStateError, LifecycleState
from drivers.dac.loopback import LoopbackDac, LoopbackEndpoint
from drivers.dac.null import NullDac

S = LifecycleState
CAPS = DacCapabilities(channels=3, range_v=(0.0, 3.0), resolution_bits=16)
LIVE = np.array([50_000, 40_000, 30_000], np.int64)


class FlakyDac(DacDriver):
    """A backend whose hooks fail on demand, to reach ERROR; records what reached 'hardware'."""

    name = "flaky"

    def __init__(self, fail_on: str = "", **kw):
        self.fail_on = fail_on
        self.hw = None
        super().__init__(**kw)

    def _on_configure(self):
        if self.fail_on == "configure":
            raise OSError("board not found")

    def _on_arm(self):
        if self.fail_on == "arm":
            raise OSError("HV enable failed")

    def _on_safe(self):
        self.hw = self.output_codes()
        if self.fail_on == "safe":
            raise OSError("bus gone")


def failing(cls: type[DacDriver]) -> type[DacDriver]:
    """``cls`` with a hardware enable that fails: arm() takes it to ERROR."""

    class Failing(cls):
        def _on_arm(self):
            raise OSError("HV enable failed")

    return Failing


BACKENDS = {
    "null": (NullDac, {}),
    "loopback": (LoopbackDac, {"shared": True}),  # ring in shared memory
    "flaky": (FlakyDac, {}),
}


def drive_to(state: LifecycleState, cls: type[DacDriver], **kw) -> DacDriver:
    """A driver in ``state`` that has output live codes if it ever could."""
    if state is S.ERROR:
        d = failing(cls)(capabilities=CAPS, **kw).configure()
        with pytest.raises(OSError):
            d.arm()
        return d
    d = cls(capabilities=CAPS, **kw)
    if state is S.UNCONFIGURED:
        return d
    d.configure().arm()
    d.write(LIVE)
    if state is S.ACTIVE:
        return d
    if state is S.INACTIVE:
        d.deactivate()
        return d
    d.close()
    return d


@pytest.mark.parametrize("backend", list(BACKENDS))
@pytest.mark.parametrize("state", list(S))
def test_safe_from_every_state_leaves_every_channel_safe(backend, state):
    cls, kw = BACKENDS[backend]
    d = drive_to(state, cls, **kw)
    assert d.state is state
    d.safe()
    safe = np.array(CAPS.safe_codes)
    np.testing.assert_array_equal(d.output_codes(), safe)
    assert d.out_buf[ring.H_ARMED] == 0
    # a consumer of the ring (the world, a drain thread) outputs the safe codes too
    got = np.zeros(3, np.int64)
    assert ring.ring_read(d.out_buf, ring.new_cursor(), got) == ring.READ_DISARMED
    np.testing.assert_array_equal(got, safe)
    if isinstance(d, FlakyDac) and state not in (S.UNCONFIGURED, S.FINALIZED):
        np.testing.assert_array_equal(d.hw, safe)  # the hardware hook was commanded
    assert d.state is {S.ACTIVE: S.INACTIVE}.get(state, state)
    if isinstance(d, LoopbackDac):
        if state is S.FINALIZED:
            assert d.endpoint.name is None  # segment unlinked; a private copy shows safe
        else:
            d.close()


@pytest.mark.parametrize("state", [S.UNCONFIGURED, S.INACTIVE, S.FINALIZED, S.ERROR])
def test_write_to_a_driver_that_is_not_armed_is_refused(state):
    d = drive_to(state, FlakyDac)
    n = d.write_count
    with pytest.raises(DriverStateError, match=f"write refused.*{state.name}.*not ACTIVE"):
        d.write(LIVE)
    # the compiled path cannot raise: it refuses, counts, and publishes nothing
    assert ring.dac_write(d.out_buf, LIVE, 123) == -1
    assert d.out_buf[ring.H_REFUSED] == 1 and d.write_count == n
    np.testing.assert_array_equal(d.output_codes(), CAPS.safe_codes)


def test_lifecycle_transitions_and_invalid_ones():
    d = NullDac(CAPS)
    assert d.state is S.UNCONFIGURED
    with pytest.raises(DriverStateError, match="cannot arm in state UNCONFIGURED"):
        d.arm()
    assert d.open() is d and d.state is S.INACTIVE
    with pytest.raises(DriverStateError):
        d.configure()
    d.activate()
    assert d.state is S.ACTIVE
    with pytest.raises(DriverStateError):
        d.arm()
    d.write(LIVE)
    np.testing.assert_array_equal(d.output_codes(), LIVE)
    d.deactivate()
    assert d.state is S.INACTIVE
    d.arm()  # re-arm is explicit and allowed
    d.cleanup()
    assert d.state is S.FINALIZED
    d.close()  # idempotent
    with pytest.raises(DriverStateError):
        d.configure()


def test_error_path_and_reset():
    d = FlakyDac(capabilities=CAPS, fail_on="arm").configure()
    with pytest.raises(OSError, match="HV enable"):
        d.arm()
    assert d.state is S.ERROR and "HV enable failed" in d.last_error
    np.testing.assert_array_equal(d.output_codes(), CAPS.safe_codes)
    d.fail_on = ""
    d.reset().configure().arm()
    d.write(LIVE)
    np.testing.assert_array_equal(d.output_codes(), LIVE)
    # a failing safe hook never raises (safe runs on exit paths) but the ring is safe
    d.fail_on = "safe"
    d.safe()
    assert d.state is S.ERROR and "bus gone" in d.last_error
    np.testing.assert_array_equal(d.output_codes(), CAPS.safe_codes)
    d.close()
    assert d.state is S.FINALIZED


def test_safe_from_a_signal_handler_interrupting_writes():
    d = LoopbackDac(CAPS).configure().arm()
    old = signal.signal(signal.SIGUSR1, lambda *_: d.safe())
    try:
        refused = 0
        for i in range(200):
            if i == 100:
                os.kill(os.getpid(), signal.SIGUSR1)
            try:
                d.write(LIVE)
            except DriverStateError:
                refused += 1
    finally:
        signal.signal(signal.SIGUSR1, old)
    assert d.state is S.INACTIVE and 95 <= refused <= 100
    np.testing.assert_array_equal(d.output_codes(), CAPS.safe_codes)
    d.close()


def test_capabilities_and_safe_codes():
    c = DacCapabilities(channels=4, range_v=(-10.0, 10.0), resolution_bits=12)
    assert c.code_max == 4095 and c.safe_codes == (2048,) * 4  # 0 V is mid-scale
    assert c.code_to_volts(c.volts_to_code(2.5)) == pytest.approx(2.5, abs=20 / 4095)
    f = DacCapabilities.from_section(
        {"range_V": [0.0, 3.0], "resolution_bits": 16, "max_rate_hz": 1e4}
    )
    assert f == DacCapabilities()
    with pytest.raises(ValueError):
        DacCapabilities(channels=3, safe_codes=(0, 0))
    with pytest.raises(ValueError):
        DacCapabilities(resolution_bits=12, safe_codes=(0, 0, 5000))


@njit(cache=True)
def _write_many(buf, codes, n, k0):
    ok = 0
    for k in range(k0, k0 + n):
        codes[0] = 3 * k
        codes[1] = 3 * k + 1
        codes[2] = 3 * k + 2
        if ring.dac_write(buf, codes, k) >= 0:
            ok += 1
    return ok


def test_null_counts_python_and_compiled_writes():
    d = NullDac(CAPS).configure().arm()
    base = d.write_count  # the safe sample published by configure
    for _ in range(5):
        d.write(LIVE)
    assert _write_many(d.out_buf, np.zeros(3, np.int64), 1000, 0) == 1000
    assert d.write_count == base + 1005
    d.safe()
    assert _write_many(d.out_buf, np.zeros(3, np.int64), 10, 0) == 0
    assert d.out_buf[ring.H_REFUSED] == 10


def test_ring_reader_in_order_and_loss_accounting():
    buf = ring.new_ring(3, 64, [0, 0, 0])
    buf[ring.H_ARMED] = 1
    cur, out = ring.new_cursor(), np.zeros(3, np.int64)
    assert ring.ring_read(buf, cur, out) == ring.READ_EMPTY
    _write_many(buf, np.zeros(3, np.int64), 10, 0)
    ticks = [ring.ring_read(buf, cur, out) for _ in range(11)]
    assert ticks == list(range(10)) + [ring.READ_EMPTY]
    # fall 500 samples behind a 64-slot ring: the oldest are lost and counted
    _write_many(buf, np.zeros(3, np.int64), 500, 10)
    got = []
    while (t := ring.ring_read(buf, cur, out)) >= 0:
        assert np.all(out == 3 * t + np.arange(3))
        got.append(t)
    assert got == list(range(got[0], 510)) and len(got) >= 62
    assert cur[1] + len(got) == 500


def test_registry_builtins_unknown_name_and_lazy_import():
    assert {"null", "loopback"} <= set(registry.available())
    assert registry.driver_class("null") is NullDac
    assert isinstance(registry.create("loopback", capabilities=CAPS), LoopbackDac)
    with pytest.raises(registry.UnknownDriverError) as e:
        registry.create("no-such-card")
    msg = str(e.value)
    assert "'no-such-card'" in msg and "loopback" in msg and "null" in msg
    assert "hil.dac_drivers" in msg
    assert registry.BUILTIN_BACKENDS["null"] == "drivers.dac.null:NullDac"


def _dist(tmp_path, name, eps, module_src=None):
    d = tmp_path / f"{name}-0.1.dist-info"
    d.mkdir()
    (d / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (d / "entry_points.txt").write_text("[hil.dac_drivers]\n" + eps)
    if module_src is not None:
        pkg = tmp_path / name.replace("-", "_")
        pkg.mkdir()
        (pkg / "__init__.py").write_text(textwrap.dedent(module_src))


def test_third_party_backend_found_through_an_entry_point(tmp_path, monkeypatch):
    _dist(
        tmp_path,
        "acme-dac",
        "acme = acme_dac:AcmeDac\nnull = acme_dac:AcmeDac\nbroken = acme_dac.nope:X\n",
        """
        from drivers.dac.base import DacCapabilities, DacDriver

        class AcmeDac(DacDriver):
            name = "acme"

            def __init__(self, **kw):
                super().__init__(DacCapabilities(channels=8, resolution_bits=18), **kw)
        """,
    )
    assert "acme" not in registry.available()
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "acme" in registry.available()
    d = registry.create("acme")
    assert type(d).__name__ == "AcmeDac" and d.capabilities.channels == 8
    d.configure().arm()
    d.write(np.arange(8) * 1000)
    d.close()
    assert registry.driver_class("null") is NullDac  # built-ins win over entry points
    with pytest.raises(ImportError, match="'broken'.*acme_dac.nope"):
        registry.create("broken")


def _echo_child(name_in: str, name_out: str, n_expect_last: int) -> None:
    """Other process: read every sample it can, check it is whole, echo it back."""
    src = LoopbackEndpoint.attach(name_in)
    dst = LoopbackEndpoint.attach(name_out)
    got = np.zeros(3, np.int64)
    deadline = time.monotonic() + 30.0
    torn = 0
    try:
        while time.monotonic() < deadline:
            t = src.read(got)
            if t == ring.READ_EMPTY:
                continue
            if t == ring.READ_DISARMED:
                time.sleep(1e-4)
                continue
            if not np.array_equal(got, 3 * t + np.arange(3)):
                torn += 1
            ring.dac_write(dst.buf, got, t)
            if t == n_expect_last:
                break
    finally:
        src.close()
        dst.close()
    os._exit(0 if torn == 0 else 3)


@pytest.mark.rt
def test_shared_memory_endpoint_round_trips_between_processes():
    total = 200_000
    with LoopbackEndpoint.create(n_slots=1024) as a, LoopbackEndpoint.create(n_slots=4096) as b:
        probe = LoopbackEndpoint.attach(a.name)
        assert probe.n_channels == 3 and probe.name == a.name
        probe.close()
        b.buf[ring.H_ARMED] = 1  # the child is b's producer
        child = mp.get_context("spawn").Process(
            target=_echo_child, args=(a.name, b.name, total - 1)
        )
        child.start()
        a.buf[ring.H_ARMED] = 1
        codes, got = np.zeros(3, np.int64), np.zeros(3, np.int64)
        echoed, last = 0, -1
        t_end = time.monotonic() + 60.0
        k = 0
        while k < total and time.monotonic() < t_end:  # bursts, racing the reader
            k += _write_many(a.buf, codes, 1000, k)
            while (t := b.read(got)) >= 0:
                assert np.array_equal(got, 3 * t + np.arange(3)) and t > last
                echoed, last = echoed + 1, t
            time.sleep(2e-4)
        while last != total - 1 and time.monotonic() < t_end:
            while (t := b.read(got)) >= 0:
                assert np.array_equal(got, 3 * t + np.arange(3)) and t > last
                echoed, last = echoed + 1, t
            time.sleep(1e-3)
        child.join(timeout=max(1.0, t_end - time.monotonic()))
        if child.is_alive():
            child.terminate()
        assert child.exitcode == 0, "child saw a torn sample or timed out"
        assert last == total - 1 and echoed > 100
