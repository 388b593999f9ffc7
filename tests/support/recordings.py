"""Small recordings for the replay tests: a hand-made one (made-up rows, sealed v2 as
the tests' own edits re-seal it), and one written by hil-run's own save_recording."""

from __future__ import annotations

import numpy as np

import configs
from hil.core.config import load_config
from hil.rig.replay import FORMAT_V2, recording_digest
from hil.runtime.flightlog import L_T, LOG_N


def recording(n_dgrams: int = 20, width: int = 64) -> dict:
    cfg = load_config()
    rows = np.zeros((30, LOG_N))
    rows[:, L_T] = np.arange(30) * cfg["sim"]["dt_s"]
    d = {"meta": {"config": cfg.plain(), "flight": "hover", "format": FORMAT_V2,
                  "flight_toml": (configs.path("flights", "hover.toml")).read_text(),
                  "flight_name": "hover", "summary": {"rms_cm": {"x": 0.1}}},
         "rows": rows, "rec_tick": np.arange(n_dgrams, dtype=np.int64),
         "rec_len": np.full(n_dgrams, 40, np.int64),
         "rec_bytes": np.zeros((n_dgrams, width), np.uint8),
         "events": np.zeros((0, 4), np.int64)}
    return sealed(d)


def sealed(d: dict) -> dict:
    d["meta"]["sha256"] = recording_digest(d, d["meta"])
    return d


def saved(tmp_path, data: dict | None = None, key: bytes | None = None):
    """A recording written by hil-run's own save_recording (not a hand-made npz)."""
    from types import SimpleNamespace

    from hil.rig.realtime import save_recording
    from hil.runtime.flight import load_flight

    d = data or recording()
    res = SimpleNamespace(rows=d["rows"], summary=d["meta"]["summary"], recording={
        "tick": d["rec_tick"], "len": d["rec_len"], "bytes": d["rec_bytes"],
        "events": d["events"]})
    return d, save_recording(tmp_path / "r.npz", d["meta"]["config"], load_flight("hover"),
                             None, res, key=key)


def replayable() -> dict:
    """The hand-made recording with the rows its replay gives and a summary claiming
    what replay recomputes: a recording that replays identical, with every claim right."""
    from hil.rig.replay import replay
    from hil.runtime import flightlog

    d = recording()
    out, _ = replay(d)
    d["rows"] = out
    dt = d["meta"]["config"]["sim"]["dt_s"]
    d["meta"]["summary"] = {"ticks": len(out), "sim_s": float(len(out) * dt),
                            "digest": flightlog.digest(out), "duration_s": 5.0,
                            "datagrams": {"recorded": len(d["rec_tick"])}, "flight": "hover"}
    return sealed(d)
