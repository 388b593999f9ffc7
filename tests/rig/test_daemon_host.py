"""The daemon's compiled stage at a tick boundary: where a new reference's log rows start."""

from __future__ import annotations

import numpy as np

from drivers.dac import registry as dac_registry
from drivers.dac.base import DacCapabilities
from hil.core.config import load_config
from hil.core.overload import overload_from_config
from hil.core.recorder import C_HEAD, C_TAIL, Recorder, ring_push
from hil.rig.assembly import build_runtime
from hil.rig.daemon_host import (
    D_ACKS,
    D_LOG_START,
    D_N,
    D_PEND_NSEG,
    D_REQ_PARAMS,
    D_REQ_REF,
    Pending,
    serve_requests,
)
from hil.runtime.flight import load_flight
from hil.runtime.safety import safety_inputs
from hil.runtime.tick import runtime_bundle


def test_a_new_reference_marks_the_ring_row_its_flight_file_starts_at(tmp_path):
    """The loop marks the recorder ring's head when it takes a new reference (the host's
    take-off file drains from there): rows the previous flight left in the ring after its
    file closed go to no file, whatever the ring held."""
    cfg = load_config()
    drv = dac_registry.create("null", capabilities=DacCapabilities.from_section(cfg["dac"]))
    drv.configure()
    try:
        flight = load_flight("hover")
        r = build_runtime(cfg, flight, None, drv.out_buf)
        r["si"] = safety_inputs()
        R = runtime_bundle(r)
        ov = overload_from_config(cfg)
        coef, knots = np.zeros((16, 3, 10)), np.zeros(17)
        pend = Pending(coef, knots, np.zeros_like(coef), np.zeros_like(knots), r["cp"].copy(),
                       r["sp"].copy())
        dctl = np.zeros(D_N, np.int64)
        ring, ctr = np.zeros((8, 2)), np.zeros(3, np.int64)
        for i in range(30):  # a previous flight's latched rows: the ring full, dropping
            ring_push(ring, ctr, np.array([float(i), 1.0]))
        dctl[D_PEND_NSEG] = 1
        dctl[D_REQ_REF] = 1
        serve_requests(dctl, 1000, R, pend, ov, ctr)
        assert dctl[D_ACKS] == 1 and dctl[D_LOG_START] == ctr[C_HEAD] == 8
        dctl[D_REQ_PARAMS] = 1  # other requests leave the mark alone
        serve_requests(dctl, 1001, R, pend, ov, ctr)
        assert dctl[D_ACKS] == 2 and dctl[D_LOG_START] == 8
        rec = Recorder(tmp_path / "next.npy", 2, ring=ring, ctr=ctr, start=int(dctl[D_LOG_START]),
                       flush_s=1.0)
        assert ctr[C_TAIL] == 8
        for i in range(3):
            assert ring_push(ring, ctr, np.array([100.0 + i, 2.0]))
        rec.close()
        np.testing.assert_array_equal(np.load(tmp_path / "next.npy")[:, 0], [100, 101, 102])
    finally:
        drv.close()
