"""The live scope (issue #26): decimation that keeps peaks, the 3-D view's rotation, a
real protocol client reading a paced lockstep flight, a stalled client, the MCAP
export read back with the mcap package's reader, and the CLIs' refusals."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="the scope extra (foxglove-sdk) is not installed")
pytest.importorskip("websockets")

from hil.core.config import ConfigError, load_config  # noqa: E402
from hil.rig.lockstep import fly  # noqa: E402
from hil.runtime import flightlog as FL  # noqa: E402
from hil.runtime.flight import load_flight  # noqa: E402
from hil.scope.address import scope_address  # noqa: E402
from hil.scope.client import ScopeClient  # noqa: E402
from hil.scope.publisher import SCENE_TOPIC, TF_TOPIC, full_rate_topics  # noqa: E402
from hil.scope.scene import tilt_quaternion  # noqa: E402
from hil.scope.signals import BY_TOPIC, SIGNALS, TOPICS, values_of, windows  # noqa: E402

FLIGHT_S = 1.0


def _log(n: int = 40) -> np.ndarray:
    log = np.zeros((n, FL.LOG_N))
    log[:, FL.L_T] = np.arange(n) * 1e-4
    log[:, FL.L_POS] = np.sin(np.arange(n))
    return log


def test_a_one_tick_spike_survives_decimation_and_last_is_the_row():
    log = _log()
    log[13, FL.L_WRENCH + 1] = 5.0  # one tick of roll torque (tau_x) among zeros
    log[17, FL.L_POS + 1] = np.nan  # a gap: null, and the window's envelope without it
    msgs = list(windows(BY_TOPIC["/command/wrench"], log, 0, 40, 10))
    assert [m["tick"] for m in msgs] == [9, 19, 29, 39] and all(m["n"] == 10 for m in msgs)
    assert msgs[1]["max"]["tau_x"] == 5.0 and msgs[1]["last"]["tau_x"] == 0.0
    assert all(m["max"]["tau_x"] == 0.0 for i, m in enumerate(msgs) if i != 1)
    pos = list(windows(BY_TOPIC["/pose/true"], log, 0, 40, 10))
    win = log[10:20, FL.L_POS + 1]
    assert pos[1]["min"]["y"] == np.nanmin(win) and pos[1]["max"]["y"] == np.nanmax(win)
    gap = list(windows(BY_TOPIC["/pose/true"], log, 17, 18, 1))
    assert gap[0]["last"]["y"] is None  # JSON has no NaN
    assert list(windows(BY_TOPIC["/pose/true"], log, 0, 9, 10)) == []  # no whole window
    with pytest.raises(ValueError, match="does not start"):
        list(windows(BY_TOPIC["/pose/true"], log, 5, 40, 10))
    err = values_of(BY_TOPIC["/error"], log)
    assert np.array_equal(err, log[:, FL.L_POS:FL.L_POS + 3] - log[:, FL.L_REF:FL.L_REF + 3],
                          equal_nan=True)


@pytest.mark.parametrize("z", [(0, 0, 1), (0.1, 0, 0.99), (0.3, -0.2, 0.9), (0, 0, -1),
                               (1, 0, 0)])
def test_the_robot_frame_tilts_world_z_onto_the_body_z_axis(z):
    x, y, zq, w = tilt_quaternion(np.array(z, float))
    assert math.isclose(x * x + y * y + zq * zq + w * w, 1.0, rel_tol=1e-12)
    # R(q) e_z = the third column of the rotation matrix
    col = np.array([2 * (x * zq + w * y), 2 * (y * zq - w * x), 1 - 2 * (x * x + y * y)])
    assert np.allclose(col, np.array(z) / np.linalg.norm(z), atol=1e-12)


def test_full_rate_names_and_the_address_are_checked_by_the_config_rules():
    assert full_rate_topics(" /command/wrench, /error ") == ("/command/wrench", "/error")
    with pytest.raises(ConfigError, match=r"scope\.full_rate.*no topic '/nope'"):
        full_rate_topics("/nope")
    cfg = load_config()
    assert scope_address("", cfg) == ("127.0.0.1", 8765)  # loopback by default
    assert scope_address(":0", cfg) == ("127.0.0.1", 0)
    assert scope_address("127.0.0.2:9000", cfg) == ("127.0.0.2", 9000)
    for bad, says in [(":99999", "scope.port"), (":x", "must be a number"),
                      ("example.org:1", "scope.bind")]:
        with pytest.raises(ValueError, match=says):
            scope_address(bad, cfg)
    for linger in (-1.0, math.nan, 1e9):
        with pytest.raises(ValueError, match="--scope-linger"):
            scope_address("", cfg, linger)


def _delivered(scope, client, timeout_s: float = 20.0) -> None:
    """Wait until the client has what the scope's thread sent of the finished flight
    (stopping the server drops what is still queued for a client: a viewer who wants
    the end on screen gives --scope-linger)."""
    from tests.support.mavlink import until

    pub = scope.publisher

    def caught_up() -> bool:
        rows = scope._rows  # the flight's last feed: every whole window of it sent ...
        done = rows > 0 and rows - pub.scene_sent < pub.scene_every and all(
            rows - pub.sent[t] < pub.every[t] for t in pub.sent)
        sent = pub.counts()["per_topic"]  # ... and received
        return done and all(len(v) >= sent[t] for t, v in client.messages.items())

    assert until(caught_up, timeout_s), "the client never received what was sent"


def _paced_flight(cfg, client_kw: dict | None = None):
    """A lockstep hover paced to the wall clock with the live scope, a client subscribed
    to every channel before the first tick; (result, scope counts, client, wall s)."""
    from hil.scope.live import LiveScope, WallPacer

    flight = load_flight("hover")
    scope = LiveScope(cfg, flight, "127.0.0.1", 0)
    try:
        client = ScopeClient(scope.port, **(client_kw or {}))
        time.sleep(0.3)  # the subscription reaches the server before the first message
        pacer = WallPacer(scope, cfg["sim"]["dt_s"], 100)
        t0 = time.monotonic()
        res = fly(cfg, flight, None, FLIGHT_S, pace=pacer, pace_ticks=100)
        wall = time.monotonic() - t0
        if client_kw is None:  # a reading client: delivered before the server stops
            _delivered(scope, client)
    finally:
        counts = scope.close()
    return res, counts, client, wall


def test_a_client_sees_every_channel_equal_to_the_flight_log_rows():
    cfg = load_config().replace({"scope.backlog": 65536})  # lossless for this client
    res, counts, client, wall = _paced_flight(cfg)
    time.sleep(0.5)
    client.close()
    assert counts["error"] is None
    rows = res.rows
    # pacing changes nothing of the flight (the kernel resumes where it stopped)
    assert res.summary["digest"] == fly(cfg, load_flight("hover"), None,
                                        FLIGHT_S).summary["digest"]
    for sig in SIGNALS:
        ch = client.topic_channel(sig.topic)
        assert ch["encoding"] == "json"
        props = json.loads(ch["schema"])["properties"]
        assert set(props["last"]["properties"]) == set(sig.names)
        got = client.messages[sig.topic]
        assert len(got) == counts["per_topic"][sig.topic] > 0, sig.topic
        vals = values_of(sig, rows)
        for _t_ns, payload in got:
            m = json.loads(payload)
            k, n = m["tick"], m["n"]
            assert m["t"] == rows[k, FL.L_T]
            for j, name in enumerate(sig.names):
                win = vals[k - n + 1:k + 1, j]
                assert m["last"][name] == vals[k, j], (sig.topic, k, name)
                assert m["min"][name] == win.min() and m["max"][name] == win.max()
    for topic, schema_name in ((SCENE_TOPIC, "foxglove.SceneUpdate"),
                               (TF_TOPIC, "foxglove.FrameTransform")):
        assert client.topic_channel(topic)["schemaName"] == schema_name
        assert len(client.messages[topic]) == counts["per_topic"][topic] > 0
    assert wall >= 0.9 * FLIGHT_S  # paced: a lockstep flight is ~60x faster unpaced


def test_a_stalled_client_never_holds_the_flight():
    cfg = load_config().replace({"scope.backlog": 16, "scope.full_rate": "/command/wrench"})
    res, counts, client, wall = _paced_flight(cfg, {"read": False})
    client.close()
    assert counts["error"] is None and res.summary["ticks"] == round(FLIGHT_S / 1e-4)
    assert counts["per_topic"]["/command/wrench"] == res.summary["ticks"]  # all sent
    assert wall < FLIGHT_S + 30.0  # generous: the point is that it ends at all


def test_mcap_export_reads_back_every_channel_and_row(tmp_path: Path):
    from mcap.reader import make_reader

    from hil.scope.mcap_export import export_mcap

    cfg = load_config()
    rows = fly(cfg, load_flight("hover"), None, 0.1).rows
    out = tmp_path / "f.mcap"
    counts = export_mcap(rows, cfg, load_flight("hover").waypoints, out,
                         rate_hz=1.0 / cfg["sim"]["dt_s"])
    with out.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        by_topic = {c.topic: c for c in summary.channels.values()}
        assert set(by_topic) == {*TOPICS, SCENE_TOPIC, TF_TOPIC}
        for topic, c in by_topic.items():
            assert summary.statistics.channel_message_counts[c.id] == \
                counts["per_topic"][topic], topic
            assert summary.schemas[c.schema_id].name in (
                "foxglove.SceneUpdate", "foxglove.FrameTransform") or c.message_encoding == \
                "json"
        seen = {t: [] for t in TOPICS}
        for _schema, channel, message in reader.iter_messages(topics=list(TOPICS)):
            seen[channel.topic].append(json.loads(message.data))
    for sig in SIGNALS:  # full rate: one message per row, equal to it
        vals = values_of(sig, rows)
        assert [m["tick"] for m in seen[sig.topic]] == list(range(len(rows)))
        for m in seen[sig.topic]:
            assert [m["last"][n] for n in sig.names] == list(vals[m["tick"]]), sig.topic


@pytest.mark.rt  # names hil-run's main (it refuses here before starting anything)
def test_the_clis_refuse_bad_scope_input_in_one_line(tmp_path: Path, capsys):
    from hil.cli.log import main as log_main
    from hil.cli.sim import main as sim_main
    from hil.core import recorder

    for argv, says in [(["--scope", ":99999"], "scope.port"),
                       (["--scope", "--scope-linger", "-1"], "--scope-linger")]:
        assert sim_main(["--duration", "0.1", "--estimates", "none", *argv]) == 2
        err = capsys.readouterr().err
        assert says in err and err.count("\n") == 1, err
    from hil.cli.run import main as run_main

    for argv in (["--scope", ":99999"], ["--flight", "hover", "--scope", "0.0.0.0.1"]):
        assert run_main(argv) == 2  # refused before a loop, a world or a socket exists
        err = capsys.readouterr().err
        assert "scope." in err and err.count("\n") == 1, err
    other = tmp_path / "daemon.npy"  # a recorder log of another layout
    recorder.write_array(other, np.zeros(3, dtype=[("t", "f8"), ("x", "f8")]))
    assert log_main(["export", str(other), "--to", "mcap"]) == 2
    err = capsys.readouterr().err
    assert "not a flight log" in err and err.count("\n") == 1, err
    log = tmp_path / "f.npy"
    FL.save(log, fly(load_config(), load_flight("hover"), None, 0.05).rows)
    for rate, says in [("x", "--rate"), ("0", "scope.rate_hz"), ("nan", "scope.rate_hz")]:
        assert log_main(["export", str(log), "--to", "mcap", "--rate", rate]) == 2
        err = capsys.readouterr().err
        assert says in err and err.count("\n") == 1, (rate, err)
    assert not list(tmp_path.glob("*.mcap")) and not list(tmp_path.glob(".*.part"))


@pytest.mark.rt
def test_a_realtime_flight_is_seen_equal_to_its_rows():
    """The real 10 kHz loop against the world process, the scope fed from the main
    thread: whatever this machine does to the flight (a stall may cut it off), every
    message is its row. Timing belongs to hil-bench."""
    from hil.scope.live import LiveScope
    from tests.support.realtime import fly_or_skip, rt_config

    cfg = rt_config().replace({"scope.backlog": 65536})
    flight = load_flight("hover")
    scope = LiveScope(cfg, flight, "127.0.0.1", 0)
    try:
        client = ScopeClient(scope.port, topics=["/pose/true", "/command/wrench", "/error"])
        time.sleep(0.3)
        res = fly_or_skip(cfg, flight, None, duration_s=1.5, watch_rows=scope.feed)
        _delivered(scope, client)
    finally:
        counts = scope.close()
    time.sleep(0.5)
    client.close()
    assert counts["error"] is None
    rows = res.rows
    for topic in ("/pose/true", "/command/wrench", "/error"):
        sig, got = BY_TOPIC[topic], client.messages[topic]
        assert len(got) == counts["per_topic"][topic] > 0
        assert counts["per_topic"][topic] == len(rows) // 200  # every whole window, sent
        vals = values_of(sig, rows)
        for _t, payload in got:
            m = json.loads(payload)
            assert [m["last"][n] for n in sig.names] == list(vals[m["tick"]]), topic


def test_the_shipped_layout_is_the_generated_one_and_names_only_sent_topics():
    import configs
    from hil.scope.layout import LAYOUT_FILE, layout_json

    shipped = configs.path(*LAYOUT_FILE).read_text()
    assert shipped == layout_json(), "regenerate: python -m hil.scope.layout > " \
        "configs/foxglove/hil.json"
    panels, paths = [], []

    def walk(node):
        if isinstance(node, dict):
            if node.get("type") == "panel":
                panels.append(node["panelType"])
                paths.extend(p["value"] for p in node.get("config", {}).get("paths", []))
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(json.loads(shipped))
    assert {"ThreeDee", "Parameters", "Plot"} <= set(panels)
    for value in paths:  # /topic.part.field: a topic the scope sends, a field it has
        topic, part, field = value.rsplit(".", 2)
        assert part in ("last", "min", "max") and field in BY_TOPIC[topic].names, value


def test_hil_sim_log_mcap_is_the_flight_as_the_scope_sends_it(tmp_path: Path):
    from mcap.reader import make_reader

    from hil.cli.sim import main as sim_main

    out = tmp_path / "f.mcap"
    assert sim_main(["--duration", "0.2", "--estimates", "none", "--quiet", "--log",
                     str(out)]) == 0
    with out.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    counts = {c.topic: summary.statistics.channel_message_counts[c.id]
              for c in summary.channels.values()}
    assert set(counts) == {*TOPICS, SCENE_TOPIC, TF_TOPIC}
    assert all(counts[t] == 10 for t in TOPICS)  # 0.2 s at 50 Hz


def test_without_the_sdk_the_scope_and_an_mcap_log_are_refused_naming_the_extra(monkeypatch):
    import importlib.util

    from hil.scope import address

    real = importlib.util.find_spec
    monkeypatch.setattr(address.importlib.util, "find_spec",
                        lambda name, *a: None if name == "foxglove" else real(name, *a))
    with pytest.raises(ValueError, match=r"pip install -e '\.\[scope\]'"):
        scope_address("", load_config())
    with pytest.raises(ValueError, match=r"--log f\.mcap: .*\[scope\]"):
        address.is_mcap("f.mcap")
    assert address.is_mcap("f.npz") is False and address.is_mcap(None) is False


def test_scope_cost_medians_and_ratios_from_the_flights():
    from hil.tools.scope_cost import format_scope_cost

    res = {"medians": {"tet_p99_us": {"without": 10.0, "with": 9.5, "ratio": 0.95},
                       "overruns": {"without": None, "with": 2, "ratio": None}}}
    text = format_scope_cost(res)
    assert "0.95" in text and "tet_p99_us" in text and text.count("\n") == 2


@pytest.mark.rt  # two real-time hovers (hil-bench spawns hil-run)
def test_hil_bench_scope_cost_flies_both_and_reports_both(tmp_path: Path, capsys):
    from hil.cli.bench import main as bench_main

    out = tmp_path / "cost.json"
    assert bench_main(["--scope-cost", "--quick", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    flown = [f for f in res["flights"] if not f.get("refused")]
    if len(flown) < 2:
        pytest.skip(f"the pre-flight check refused this machine: {res['flights']}")
    with_scope = [f for f in flown if f["scope"]]
    assert with_scope and all(f["received"] == f["sent"] > 0 for f in with_scope)
    assert set(res["medians"]) == {"tet_p99_us", "wake_p999_us", "overruns", "skipped"}
    capsys.readouterr()  # the flights' progress
    for argv in (["--runs", "0"], ["--duration", "nan"], ["--full-rate", "/nope"]):
        assert bench_main(["--scope-cost", *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "error" in err, err
