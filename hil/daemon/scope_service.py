"""The daemon's scope (``hil-run --scope``): each flight as its recorder writes it, and
the daemon's parameters and commands from the scope, through the MAVLink endpoint's
``RigCommands`` (the same checks a ground station meets, run on the endpoint's thread,
which owns the lifecycle).

Parameters: the protocol's get/set lists and sets the MAVLink table (``SL_LAMBDA1``...);
a set is applied at a tick boundary, every ground station gets its PARAM_VALUE, and a
refusal is a status message to the scope's clients and changes nothing. Services
(JSON): ``arm``, ``disarm``, ``reset``, ``land``, ``kill`` take ``{}``, ``takeoff`` takes
``{"altitude_m": 0.05}``; each answers ``{"ok": bool, "message": str}``. The kill needs no
other client: the endpoint's thread runs whether or not a ground station is connected.
"""

from __future__ import annotations

import collections
import json
import threading
import time
from typing import Any

import foxglove
import numpy as np
from foxglove import (
    Capability,
    MessageSchema,
    Parameter,
    ParameterType,
    Schema,
    Service,
    ServiceSchema,
    StatusLevel,
)
from foxglove.websocket import ServerListener

from hil.core.config import RigConfig
from hil.daemon.commands import RigCommands
from hil.runtime import flightlog as FL
from hil.scope.address import ScopeUnavailable
from hil.scope.publisher import ScopePublisher

CALL_TIMEOUT_S = 2.0


def _json_schema(name: str, schema: dict[str, Any]) -> MessageSchema:
    return MessageSchema(encoding="json", schema=Schema(
        name=name, encoding="jsonschema", data=json.dumps(schema).encode()))


_REPLY = _json_schema("hil.CommandReply", {
    "type": "object", "required": ["ok", "message"],
    "properties": {"ok": {"type": "boolean"}, "message": {"type": "string"}}})
_EMPTY = _json_schema("hil.NoArguments", {"type": "object", "additionalProperties": False})
_TAKEOFF = _json_schema("hil.Takeoff", {
    "type": "object", "required": ["altitude_m"], "additionalProperties": False,
    "properties": {"altitude_m": {"type": "number", "description": "metres"}}})


class DaemonScope(ServerListener):
    """One server for the daemon's life; ``tap`` is every flight recorder's tap."""

    def __init__(self, cfg: RigConfig, host: str, port: int, say=lambda m: None) -> None:
        self.context = foxglove.Context()
        self.endpoint: Any = None  # the MavlinkEndpoint, once it runs (attach)
        self._lock = threading.Lock()
        self.publisher = ScopePublisher(cfg, np.zeros((0, 3)), self.context)
        self.errors: collections.deque[str] = collections.deque(maxlen=100)  # newest refusals
        services = [Service(name, schema=ServiceSchema(
            f"hil.{name}", request=_TAKEOFF if name == "takeoff" else _EMPTY,
            response=_REPLY), handler=self._service) for name in RigCommands.COMMANDS]
        try:
            self.server = foxglove.start_server(
                name="robobee-hil daemon", host=host, port=port, context=self.context,
                capabilities=[Capability.Parameters, Capability.Services],
                server_listener=self, services=services,
                message_backlog_size=int(cfg["scope"]["backlog"]))
        except Exception as exc:
            raise ScopeUnavailable(f"--scope {host}:{port}: cannot serve there ({exc})"
                                   ) from None
        say(f"scope: Foxglove WebSocket on ws://{host}:{self.server.port} (each flight as "
            "it is recorded; parameters and commands)")

    @property
    def port(self) -> int:
        return int(self.server.port)

    def attach(self, endpoint: Any) -> None:
        """The endpoint whose commands the scope calls; told of every parameter set."""
        self.endpoint = endpoint
        endpoint.call(lambda lc: endpoint.commands.param_listeners.append(
            self._param_changed)).result(timeout=5.0)

    # ------------------------------------------------------------------ data
    def tap(self, rows: np.ndarray, first: int) -> None:
        """A recorder's block of written rows (``first`` = its row index in the file)."""
        with self._lock:
            if first == 0:  # a new flight's file: its topics start again
                t = float(rows[0, FL.L_T]) if len(rows) else 0.0
                self.publisher.restart(time.time_ns() - int(t * 1e9))
            self.publisher.push(rows, first)

    # ------------------------------------------------------------------ control
    def _commands(self, fn) -> tuple[bool, str]:
        ep = self.endpoint
        if ep is None:
            return False, "the daemon is still starting"
        try:
            return ep.call(lambda lc: fn(ep.commands)).result(timeout=CALL_TIMEOUT_S)
        except TimeoutError:
            return False, f"the daemon did not answer within {CALL_TIMEOUT_S:g} s"

    def _service(self, request: Any) -> bytes:
        name = request.service_name
        try:
            args = json.loads(request.payload or b"{}")
            if not isinstance(args, dict):
                raise ValueError("arguments must be a JSON object")
        except ValueError as exc:
            ok, why = False, f"{name}: {exc}"
        else:
            ok, why = self._commands(lambda c: c.run(name, **args))
        return json.dumps({"ok": bool(ok), "message": str(why)}).encode()

    def _param(self, name: str, value: float | None) -> Parameter:
        return Parameter(name, value=None if value is None else float(value),
                         type=ParameterType.Float64)

    def _values(self, names: list[str] | None = None) -> list[Parameter]:
        def read(c: RigCommands) -> list[tuple[str, float | None]]:
            want = names or c.param_names()
            return [(n, c.get_param(n)) for n in want if n in c.param_names()]

        ep = self.endpoint
        if ep is None:
            return []
        try:
            pairs = ep.call(lambda lc: read(ep.commands)).result(timeout=CALL_TIMEOUT_S)
        except TimeoutError:
            return []
        return [self._param(n, v) for n, v in pairs]

    def on_get_parameters(self, client: Any, param_names: list[str],
                          request_id: str | None = None) -> list[Parameter]:
        return self._values(list(param_names) or None)

    def on_set_parameters(self, client: Any, parameters: list[Parameter],
                          request_id: str | None = None) -> list[Parameter]:
        for p in parameters:
            value = p.get_value()
            ok, why = self._commands(lambda c, n=p.name, v=value: c.set_param(n, v))
            if not ok:
                self.errors.append(why)
                self.server.publish_status(f"parameter set refused: {why}",
                                           StatusLevel.Warning)
        return self._values([p.name for p in parameters])

    def _param_changed(self, name: str) -> None:
        """After any set (the endpoint's thread): the new value to the scope's clients,
        sent from a thread of its own so the SDK's callback that asked never waits on it."""
        p = self._param(name, self.endpoint.commands.get_param(name))
        threading.Thread(target=self.server.publish_parameter_values, args=([p],),
                         daemon=True).start()

    def close(self) -> dict[str, Any]:
        self.server.stop()
        out = self.publisher.counts()
        out["refused"] = list(self.errors)
        return out
