"""Flights through the CAN backend: the simulated amplifier board in the loop.

Issue 9's acceptance, product level (frame codec against cantools, rejected/counted
frames and the board watchdog are in tests/drivers/test_can_protocol.py,
tests/world/test_can_board.py and tests/world/test_can_dac.py; ``hil-sim --dac can``
is deterministic and a real-time ``hil-run --flight hover --dac can`` flies: in
tests/cli/test_sim.py and tests/cli/test_run.py):

* a bus error / bus-off on the virtual bus mid-flight cuts off with ``driver-error``,
  the board's outputs reach zero as the world sees them, and the log is complete;
* hover through CAN meets the Table I targets and stays within 20 % of the loopback
  path (lockstep, the five Table I seeds, mean RMS per axis).
"""

from __future__ import annotations

import dataclasses

import can
import numpy as np
import pytest

from drivers.dac import can_protocol as P
from drivers.dac import registry
from drivers.dac.can import CAN_ERR_ACK, CAN_ERR_BUSOFF, CanConfig
from hil.core.config import load_config
from hil.rig.lockstep import fly
from hil.runtime import flightlog
from hil.runtime.flight import load_flight
from tests.support.configs import TABLE1_ROW1_SEEDS, seeded_config


def can_cfg(*extra: str) -> dict:
    return load_config(overrides=['dac.backend="can"', *extra])


def test_backend_registered_and_configured():
    assert "can" in registry.available()
    assert registry.driver_class("can").__name__ == "CanDac"
    cfg = load_config()
    # the shipped [can] section is the driver's (plus sim.dt_s and the drive's update rule)
    assert set(cfg["can"]) == {f.name for f in dataclasses.fields(CanConfig)} - {
        "dt_s", "setpoint_source"}
    assert cfg["can"]["interface"] == "virtual"


@pytest.mark.parametrize("err_class,names", [(CAN_ERR_BUSOFF, ["bus-off"]),
                                             (CAN_ERR_ACK, ["bus-error"])])
def test_bus_error_mid_flight_cuts_off_with_driver_error(err_class, names):
    cfg = can_cfg("sim.seed=1")
    dt = cfg["sim"]["dt_s"]
    k_err = int(round(1.0 / dt))
    sent = []

    def inject(a, k):  # another node's controller reports the error on the bus
        if k >= k_err and not sent:
            with can.Bus(interface="virtual", channel=a["driver"].channel) as bus:
                bus.send(can.Message(is_error_frame=True, arbitration_id=err_class))
            sent.append(k)

    res = fly(cfg, load_flight("hover"), None, duration_s=2.0, chunk_hook=inject)
    s = res.summary
    c = s["cutoff"]
    assert c is not None and c["cause"] == "driver-error", c
    # the drain polls at the end of the chunk the frame arrived in: the next tick cuts off
    assert sent == [k_err] and k_err <= c["tick"] <= k_err + 10 + 1, (sent, c)
    assert s["can"]["driver"]["error"] == names
    assert s["can"]["board"]["state"] == "disarmed"  # the DISARM still got through
    # the board's outputs went to zero as the world saw them, within outputs_safe_s
    ws = s["world_outputs_safe"]
    assert ws["outputs_safe"] is True and c["outputs_safe"] is True, ws
    assert ws["safe_after_ticks"] <= ws["within_ticks"] and ws["max_after_safe"] < 1.0
    # the log is complete: every tick up to the cut-off and the post-cut-off ticks
    rec = flightlog.as_records(res.rows)
    k = np.rint(rec["t"] / dt).astype(np.int64)
    post = int(round(cfg["safety"]["post_cutoff_s"] / dt))
    assert np.array_equal(k, np.arange(len(k)))
    assert len(k) == c["tick"] + 1 + post
    assert np.all(rec["cutoff"][: c["tick"]] == 0) and np.all(rec["cutoff"][c["tick"]:] != 0)
    assert s["ticks"] == len(k)


def test_board_watchdog_fault_mid_flight_is_a_driver_error():
    """No setpoint reaches the board any more: its watchdog zeroes its outputs and
    reports FAULT, and the host cuts off with driver-error."""
    cfg = can_cfg("sim.seed=2")
    dt = cfg["sim"]["dt_s"]
    k_stop = int(round(0.5 / dt))

    def silence(a, k):  # from k_stop on the tick publishes nothing for the drain to send
        if k == k_stop:
            a["driver"].param_buf[P.H_PUB_EVERY] = 0

    res = fly(cfg, load_flight("hover"), None, duration_s=1.0, chunk_hook=silence)
    c = res.summary["cutoff"]
    assert c is not None and c["cause"] == "driver-error"
    wd = int(round(cfg["can"]["watchdog_s"] / dt))
    assert k_stop + wd <= c["tick"] <= k_stop + wd + 3 * 10, c
    assert res.summary["can"]["board"]["watchdog_trips"] == 1
    assert "board-fault" in res.summary["can"]["driver"]["error"]
    assert res.summary["world_outputs_safe"]["max_after_safe"] < 1.0


def test_hover_through_can_within_20_percent_of_loopback():
    flight = load_flight("hover")
    rms = {"loopback": [], "can": []}
    for seed, robot_seed in TABLE1_ROW1_SEEDS:
        for backend in rms:
            cfg = seeded_config(seed, robot_seed, f'dac.backend="{backend}"')
            s = fly(cfg, flight, None).summary
            assert s["cutoff"] is None, (backend, seed, s["cutoff"])
            for ax, bound in zip("xyz", flight.paper_rms_cm, strict=True):
                assert s["rms_cm"][ax] <= bound, (backend, seed, ax, s["rms_cm"])
            if backend == "can":
                b = s["can"]["board"]
                assert sum(b["rejects"].values()) == 0 and b["watchdog_trips"] == 0
                assert b["lost"] == 0 and s["can"]["driver"]["error"] == []
            rms[backend].append([s["rms_cm"][ax] for ax in "xyz"])
    lb, cn = np.mean(rms["loopback"], axis=0), np.mean(rms["can"], axis=0)
    assert np.all(cn <= 1.2 * lb), (cn, lb, rms)
