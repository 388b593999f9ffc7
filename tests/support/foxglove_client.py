"""A Foxglove WebSocket protocol client of the tests' own (``foxglove.sdk.v1``, the
subprotocol the SDK's server speaks), written from the protocol's spec with the
``websockets`` package: it reads ``serverInfo`` and ``advertise``, subscribes to
channels and collects ``MessageData`` frames (opcode 1: u32 subscription id, u64 log
time ns, payload), as Foxglove's app does. Nothing of the server's code is used."""

from __future__ import annotations

import json
import struct
import threading
import time
from typing import Any

from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01


class ScopeClient:
    """Connects, learns the channels, subscribes to ``topics`` (None: all) and collects
    every message on a thread; ``messages[topic]`` is a list of (log_time_ns, payload)."""

    def __init__(self, port: int, topics: list[str] | None = None, read: bool = True,
                 timeout_s: float = 20.0) -> None:
        self._conn = connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                             open_timeout=timeout_s, max_size=None)
        self.ws = self._conn.__enter__()  # the context-manager form websockets asks for
        self.server_info: dict[str, Any] = {}
        self.channels: dict[int, dict[str, Any]] = {}
        self.other: list[dict[str, Any]] = []
        deadline = time.monotonic() + timeout_s
        while not (self.server_info and self.channels):
            if time.monotonic() > deadline:
                raise TimeoutError("no serverInfo and advertise from the scope")
            msg = self.ws.recv(timeout=timeout_s)
            if isinstance(msg, str):
                self._control(json.loads(msg))
        self.by_sub: dict[int, str] = {}
        subs = []
        for i, (cid, ch) in enumerate(sorted(self.channels.items())):
            if topics is None or ch["topic"] in topics:
                subs.append({"id": i + 1, "channelId": cid})
                self.by_sub[i + 1] = ch["topic"]
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        self.messages: dict[str, list[tuple[int, bytes]]] = {t: [] for t in
                                                               self.by_sub.values()}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run if read else self._stall,
                                        daemon=True)
        self._thread.start()

    def topic_channel(self, topic: str) -> dict[str, Any]:
        return next(ch for ch in self.channels.values() if ch["topic"] == topic)

    def _control(self, m: dict[str, Any]) -> None:
        if m.get("op") == "serverInfo":
            self.server_info = m
        elif m.get("op") == "advertise":
            for ch in m["channels"]:
                self.channels[int(ch["id"])] = ch
        else:
            self.other.append(m)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # closed by the server at the end of the flight
                return
            if isinstance(msg, str):
                self._control(json.loads(msg))
            elif msg and msg[0] == OP_MESSAGE_DATA:
                sub, t_ns = struct.unpack_from("<IQ", msg, 1)
                self.messages[self.by_sub[sub]].append((t_ns, bytes(msg[13:])))

    def _stall(self) -> None:
        """A client that never reads: the server's queue for it fills."""
        self._stop.wait()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        try:
            self._conn.__exit__(None, None, None)
        except Exception:
            pass
