"""A Foxglove WebSocket protocol client of our own (``foxglove.sdk.v1``, the subprotocol
the SDK's server speaks), written from the protocol's spec with the ``websockets``
package: it reads ``serverInfo`` and ``advertise``, subscribes to channels, collects
``MessageData`` frames (opcode 1: u32 subscription id, u64 log time ns, payload), gets
and sets parameters and calls services, as Foxglove's app does. Nothing of the SDK's
server is used, so the tests and ``hil-bench --scope-cost`` check the server from the
outside."""

from __future__ import annotations

import json
import struct
import threading
import time
from typing import Any

from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01
OP_SERVICE_CALL = 0x02  # client -> server: u32 service, u32 call, u32 len, encoding, payload
OP_SERVICE_REPLY = 0x03  # server -> client, the same layout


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
        self.services: dict[str, int] = {}
        self.replies: dict[int, bytes] = {}
        self._calls = 0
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
        elif m.get("op") == "advertiseServices":
            for sv in m["services"]:
                self.services[sv["name"]] = int(sv["id"])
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
            elif msg and msg[0] == OP_SERVICE_REPLY:
                _sid, call, n = struct.unpack_from("<III", msg, 1)
                self.replies[call] = bytes(msg[13 + n:])

    def wait_op(self, op: str, pred=lambda m: True, timeout_s: float = 10.0) -> dict[str, Any]:
        """The first text message ``op`` that ``pred`` accepts (taken from ``other``)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for i, m in enumerate(list(self.other)):
                if m.get("op") == op and pred(m):
                    del self.other[i]
                    return m
            time.sleep(0.02)
        raise TimeoutError(f"no {op} from the scope in {timeout_s} s")

    def get_parameters(self, names: list[str], req: str = "get") -> dict[str, Any]:
        self.ws.send(json.dumps({"op": "getParameters", "parameterNames": names, "id": req}))
        m = self.wait_op("parameterValues", lambda m: m.get("id") == req)
        return {p["name"]: p.get("value") for p in m["parameters"]}

    def set_parameters(self, values: dict[str, float], req: str = "set") -> dict[str, Any]:
        self.ws.send(json.dumps({"op": "setParameters", "id": req, "parameters": [
            {"name": k, "value": v, "type": "float64"} for k, v in values.items()]}))
        m = self.wait_op("parameterValues", lambda m: m.get("id") == req)
        return {p["name"]: p.get("value") for p in m["parameters"]}

    def call(self, service: str, args: dict[str, Any], timeout_s: float = 10.0
             ) -> dict[str, Any]:
        """A service call, JSON both ways; the decoded reply."""
        self._calls += 1
        call, enc = self._calls, b"json"
        self.ws.send(struct.pack("<BIII", OP_SERVICE_CALL, self.services[service], call,
                                 len(enc)) + enc + json.dumps(args).encode())
        deadline = time.monotonic() + timeout_s
        while call not in self.replies:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no reply to {service}")
            time.sleep(0.02)
        return json.loads(self.replies.pop(call))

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
