"""The daemon's scope (issue #26, deliver 2): parameters and commands from a Foxglove
client through the same RigCommands a ground station's MAVLink meets, and each flight
streamed as its recorder writes it. On the lockstep daemon (full physics paced to the
wall clock), so a loaded host delays it and cuts nothing off."""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="the scope extra (foxglove-sdk) is not installed")
pytest.importorskip("websockets")

from hil.core import recorder  # noqa: E402
from hil.core.config import load_config  # noqa: E402
from hil.daemon.mavlink_endpoint import MavlinkEndpoint  # noqa: E402
from hil.daemon.rig import RigVehicle  # noqa: E402
from hil.daemon.scope_service import DaemonScope  # noqa: E402
from hil.daemon.state import State  # noqa: E402
from hil.scope.client import ScopeClient  # noqa: E402
from hil.scope.signals import BY_TOPIC, values_of  # noqa: E402
from tests.support.mavlink import Client, until  # noqa: E402

pytestmark = pytest.mark.rt  # the daemon's loop thread, paced


def cfg_dt() -> float:
    return float(load_config()["sim"]["dt_s"])


@contextlib.contextmanager
def _daemon_with_scope(logs: Path):
    cfg = load_config().replace({"scope.backlog": 65536})
    scope = DaemonScope(cfg, "127.0.0.1", 0)
    rig = RigVehicle(cfg, world="lockstep", log_dir=logs)
    rig.scope_tap = scope.tap
    gcs = Client()
    ep = None
    try:
        rig.start()
        ep = MavlinkEndpoint(rig, f"udpout:127.0.0.1:{gcs.port}", cfg=cfg, telemetry_hz=20.0)
        ep.start()
        scope.attach(ep)
        gcs.heartbeat()
        yield rig, ep, gcs, scope
    finally:
        if ep is not None:
            ep.stop()
        rig.close()
        scope.close()
        gcs.close()


def test_parameters_and_commands_from_the_scope_meet_the_ground_station_rules(tmp_path):
    with _daemon_with_scope(tmp_path) as (rig, ep, gcs, scope):
        fx = ScopeClient(scope.port, topics=["/pose/true", "/command/wrench"])
        try:
            assert until(lambda: len(fx.services) == 6, 10.0), fx.services
            values = fx.get_parameters([])
            assert set(values) == {s.name for s in rig.param_table()}
            l1 = values["SL_LAMBDA1"]
            assert l1 == rig.get_param("SL_LAMBDA1")

            # a valid set: applied (the vehicle's path, a tick boundary), and every
            # ground station hears the new value as PARAM_VALUE
            gcs.clear()
            new = l1 * 1.1
            assert fx.set_parameters({"SL_LAMBDA1": new})["SL_LAMBDA1"] == pytest.approx(new)
            assert rig.get_param("SL_LAMBDA1") == pytest.approx(new)
            pv = gcs.wait("PARAM_VALUE", lambda m: m.param_id == "SL_LAMBDA1")
            assert pv.param_value == pytest.approx(new, rel=1e-6)  # REAL32 on the wire

            # refused where MAVLink refuses it: nothing changes, the client is told why
            before = {n: rig.get_param(n) for n in ("SL_LAMBDA3", "SAF_VMIN_X")}
            l12 = rig.get_param("SL_LAMBDA1") * rig.get_param("SL_LAMBDA2")
            for name, bad in (("SL_LAMBDA3", 2 * l12), ("SAF_VMIN_X", -1e6)):
                got = fx.set_parameters({name: bad}, req=f"bad-{name}-{bad}")
                assert got[name] == before[name], (name, bad)
                st = fx.wait_op("status", lambda m: "refused" in m.get("message", ""))
                assert st["level"] == 1  # warning
            assert {n: rig.get_param(n) for n in before} == before

            # commands: a take-off refused for its argument, then flown, landed
            bad = fx.call("takeoff", {"altitude_m": -1.0})
            assert bad["ok"] is False and "altitude" in bad["message"]
            assert fx.call("takeoff", {"nope": 1})["ok"] is False
            armed = {"ok": False}
            for _ in range(30):  # armable once the estimate settles on the pad
                armed = fx.call("arm", {})
                if armed["ok"]:
                    break
                time.sleep(0.5)
            assert armed["ok"], armed
            assert fx.call("takeoff", {"altitude_m": 0.06})["ok"]
            assert until(lambda: abs(rig.telemetry()["pos"][2] - 0.06) < 0.003, 15.0)
            in_flight = rig.get_param("SL_LAMBDA1") * 0.95  # a set in the air: logged
            assert fx.set_parameters({"SL_LAMBDA1": in_flight}, req="air")["SL_LAMBDA1"] \
                == pytest.approx(in_flight)
            assert fx.call("land", {})["ok"]
            assert until(lambda: rig.telemetry()["pos"][2] < 0.005 and rig._rec is None,
                         20.0)
            time.sleep(0.5)
        finally:
            fx.close()
        log = recorder.load(rig.last_log)
        rows = np.ascontiguousarray(log).view(np.float64).reshape(len(log), -1)
        noted = recorder.read_sidecar(rig.last_log)["meta"]["params"]
        assert [(p["name"], p["value"]) for p in noted] == [("SL_LAMBDA1", in_flight)]
        row = noted[0]["row"]
        assert 0 <= row < len(rows)  # the tick it took effect at is that row's
        assert round(float(log["t"][row]) / cfg_dt()) == noted[0]["tick"]
        for topic in ("/pose/true", "/command/wrench"):
            sig, got = BY_TOPIC[topic], fx.messages[topic]
            assert len(got) >= len(rows) // 200 - 1 > 0, (topic, len(got), len(rows))
            vals = values_of(sig, rows)
            for _t, payload in got:
                m = json.loads(payload)
                assert [m["last"][n] for n in sig.names] == list(vals[m["tick"]]), topic


def test_the_scope_kill_needs_no_ground_station(tmp_path):
    """No ground station sends or reads anything: the scope's kill still latches."""
    with _daemon_with_scope(tmp_path) as (rig, ep, gcs, scope):
        fx = ScopeClient(scope.port, topics=[])
        try:
            assert until(lambda: "kill" in fx.services, 10.0)
            reply = fx.call("kill", {})
            assert reply["ok"], reply
            assert "kill" in reply["message"]
            assert until(lambda: ep.lifecycle.state == State.CUTOFF, 5.0)
            assert ep.lifecycle.cause == "kill"
        finally:
            fx.close()
