"""The live scope: a Foxglove WebSocket server (Foxglove's own SDK) fed from a flight's
log by a host thread, and the wall-clock pacing of a lockstep flight so it can be
watched.

The loop only publishes how many rows it has written (``feed``: one integer, no
lock); the scope thread wakes at the topics' rate, reads the rows below that count
(final once written) and sends them. A slow or stalled client never reaches the loop:
the SDK queues ``scope.backlog`` messages per client and drops the oldest past that.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from hil.core.config import RigConfig
from hil.runtime.flight import Flight
from hil.scope.address import ScopeUnavailable


class LiveScope:
    """A running scope for one flight: ``feed(log, rows)`` from the loop's side,
    ``close()`` on every exit path (it flushes what was written, then stops)."""

    def __init__(self, cfg: RigConfig, flight: Flight, host: str, port: int,
                 say=lambda m: None) -> None:
        import foxglove

        from hil.scope.publisher import ScopePublisher

        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name=f"robobee-hil {flight.name}", host=host, port=port,
                context=self.context, message_backlog_size=int(cfg["scope"]["backlog"]))
        except Exception as exc:  # the SDK's own error type for a bind that fails
            raise ScopeUnavailable(f"--scope {host}:{port}: cannot serve there ({exc})"
                                   ) from None
        self.publisher = ScopePublisher(cfg, flight.waypoints, self.context,
                                        t0_ns=time.time_ns())
        self.period_s = 1.0 / float(cfg["scope"]["rate_hz"])
        self._log: np.ndarray | None = None
        self._rows = 0
        self._stop = threading.Event()
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name="hil-scope", daemon=True)
        self._thread.start()
        say(f"scope: Foxglove WebSocket on ws://{host}:{self.server.port} "
            f"(open it in Foxglove: Open connection, Foxglove WebSocket)")

    @property
    def port(self) -> int:
        return int(self.server.port)

    def feed(self, log: np.ndarray, rows: int) -> None:
        """The loop's side: rows ``[0, rows)`` of ``log`` are written and final."""
        self._log, self._rows = log, int(rows)

    def _run(self) -> None:
        while not self._stop.wait(min(self.period_s, 0.05)):
            self._send()

    def _send(self) -> None:
        log, rows = self._log, self._rows
        if log is None:
            return
        try:
            self.publisher.publish(log, rows)
        except Exception as exc:  # the scope is a watcher: it stops, the flight goes on
            self.error = f"{type(exc).__name__}: {exc}"
            self._stop.set()

    def finish(self, linger_s: float = 0.0) -> dict[str, Any]:
        """``close`` after serving ``linger_s`` more seconds (the flight's end stays up)."""
        if linger_s > 0:
            time.sleep(linger_s)
        return self.close()

    def close(self) -> dict[str, Any]:
        """Send what is left, stop the thread and the server; the counts."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        if self.error is None:
            self._send()
        try:
            self.server.stop()
        finally:
            out = self.publisher.counts()
            out["error"] = self.error
        return out


class WallPacer:
    """Paces a lockstep flight to the wall clock, chunk by chunk, and feeds the scope:
    ``__call__(log, rows)`` after each chunk sleeps until the flight time of ``rows``."""

    def __init__(self, scope: LiveScope, dt: float, chunk_ticks: int) -> None:
        self.scope, self.dt, self.chunk_ticks = scope, float(dt), int(chunk_ticks)
        self.t0: float | None = None  # set at the first chunk: after the JIT warm-up
        self.behind_s = 0.0  # the most the flight fell behind the wall clock

    def __call__(self, log: np.ndarray, rows: int) -> None:
        self.scope.feed(log, rows)
        now = time.monotonic()
        if self.t0 is None:
            self.t0 = now - rows * self.dt
        wait = self.t0 + rows * self.dt - now
        if wait > 0:
            time.sleep(wait)
        else:
            self.behind_s = max(self.behind_s, -wait)
