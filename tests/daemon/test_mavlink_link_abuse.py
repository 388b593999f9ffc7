"""``--mavlink`` abuse (issue #16): a connection string pymavlink would take and then fail
on is refused before anything is opened, in one line; a link that fails at run time is
logged at most once per period with the count held back, never a traceback per send
(``udpout:127.0.0.1:99999`` used to log one 65 times a second, forever)."""

from __future__ import annotations

import errno
import logging
import time

import pytest

from hil.daemon import mavlink_endpoint as M
from hil.daemon.vehicle import SimulatedVehicle

BAD = [
    ("garbage", "not a connection string"),
    ("", "not a connection string"),
    ("udpout:127.0.0.1:99999", "port must be 1..65535"),
    ("udpout:127.0.0.1:0", "port must be 1..65535"),
    ("udpout:127.0.0.1:-1", "port must be 1..65535"),
    ("udpin:127.0.0.1:65536", "port must be 0..65535"),
    ("udpout:127.0.0.1:http", "port must be 1..65535"),
    ("udpout:127.0.0.1", "expected udpout:HOST:PORT"),
    ("udpout::14550", "expected udpout:HOST:PORT"),
    ("udpout:no.such.host.invalid:14550", "cannot resolve"),
    ("udpin:1.2.3.4.5:14550", "cannot resolve"),
    ("tcp:127.0.0.1", "expected tcp:HOST:PORT"),
    ("mcast:239.0.0.1:14550", "unknown link kind"),
    ("udpbcast:255.255.255.255:14550", "unknown link kind"),
    # without pyserial it says so; with it (MAVProxy installs it) the device is absent
    ("/dev/ttyNOPE", "pyserial|no such serial device"),
    ("udpout:127.0.0.1:14550 --x", "not a connection string"),
    ("u" * 300, "not a connection string"),
]


@pytest.mark.parametrize("url, says", BAD, ids=[u[:40] or "empty" for u, _ in BAD])
def test_a_bad_connection_string_is_refused_in_one_line(url: str, says: str) -> None:
    with pytest.raises(M.BadUrl) as e:
        M.check_url(url)
    msg = str(e.value)
    assert any(s in msg for s in says.split("|")) and "\n" not in msg, msg


def test_good_connection_strings_pass() -> None:
    for url in ("udpout:127.0.0.1:14550", "udpin:127.0.0.1:14551", "udp:0.0.0.0:14552",
                "udpin:127.0.0.1:0",
                "tcp:localhost:5760", "tcpin:127.0.0.1:5761"):
        assert M.check_url(url) == url


def test_the_endpoint_refuses_a_bad_port_before_it_opens_a_socket() -> None:
    with pytest.raises(M.BadUrl, match="1..65535"):
        M.MavlinkEndpoint(SimulatedVehicle(tick_s=0.001), "udpout:127.0.0.1:99999")


def test_the_throttle_says_how_many_it_held_back() -> None:
    t = M.Throttle(period_s=10.0)
    assert t.due(0.0) == 0  # the first is said at once
    assert [t.due(x) for x in (1.0, 2.0, 9.9)] == [None, None, None]
    assert t.due(10.0) == 3 and t.due(10.5) is None and t.due(20.1) == 1


@pytest.mark.rt  # a serving endpoint: its own thread, real time
def test_a_failing_link_is_logged_once_not_per_send(caplog: pytest.LogCaptureFixture) -> None:
    ep = M.MavlinkEndpoint(SimulatedVehicle(tick_s=0.001), "udpout:127.0.0.1:14599",
                           telemetry_hz=100.0)

    def unreachable(buf: bytes) -> None:
        raise OSError(errno.ENETUNREACH, "Network is unreachable")

    ep.conn.write = unreachable  # every send fails, as on a dead interface
    with caplog.at_level(logging.WARNING, logger=M.__name__):
        ep.start()
        time.sleep(1.5)
        ep.stop()
    stats = ep.stats()
    lines = [r for r in caplog.records if r.name == M.__name__]
    assert stats["tx_errors"] >= 100, stats  # ~300 messages a second, all failed
    assert len(lines) == 1, [r.getMessage() for r in lines]
    assert "Network is unreachable" in lines[0].getMessage() and not lines[0].exc_info
    assert stats.get("internal_errors", 0) == 0  # the loop kept serving


@pytest.mark.rt
def test_a_failing_iteration_is_logged_in_full_once(caplog: pytest.LogCaptureFixture,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    ep = M.MavlinkEndpoint(SimulatedVehicle(tick_s=0.001), "udpout:127.0.0.1:14598")

    def broken(now: float) -> None:
        raise RuntimeError("handler bug")

    monkeypatch.setattr(ep, "_periodic", broken)
    with caplog.at_level(logging.WARNING, logger=M.__name__):
        ep.start()
        time.sleep(1.0)
        ep.stop()
    lines = [r for r in caplog.records if r.name == M.__name__]
    assert ep.stats()["internal_errors"] >= 20  # it failed every ~10 ms ...
    assert len(lines) == 1 and lines[0].exc_info  # ... and said so once, with a traceback
