"""Closed chain through CAN: drive synthesis -> CanDac -> virtual bus -> board -> ring ->
amplifier -> actuation recovers the commanded hover wrench, next to the loopback path.

Tolerance (derived, not tuned). Settled, the only differences between the two paths are

* the setpoint quantization, at most half an LSB per field: V_amp 0.01 V -> thrust
  2 c_T V 0.01 = 2.9e-4 relative; u_roll 1.5e-4 -> c_r V^2 1.5e-4 = 7.5e-10 N m; u_pitch
  0.01 V -> c_p m Gamma 0.01 = 1.0e-9 N m; u_yaw 2e-4 -> c_y V^2 2e-4 = 7.5e-10 N m;
* the DAC rounding of two slightly different waveforms, each bounded by the loopback
  test's quantization bound (tests/test_amplifier_actuation.py), so twice it between them.

Against the command itself both then stay inside the loopback tolerance (0.15 % of the
thrust, 0.5 % of each torque + 0.1 % of its authority) widened by the setpoint terms.
The CAN path is later by the transport (one 1 ms chunk: the board steps before the
kernel chunk whose setpoint it has not yet heard) plus the 1 ms linear ramp to each
setpoint; ``test_step_latency`` bounds that at 2.5 ms on the recovered thrust.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from drivers.dac import can_protocol as P
from drivers.dac import drive_signal as DS
from drivers.dac import ring
from drivers.dac.can import CanDac
from drivers.dac.waveform import publish_params
from firmware_sim import actuation as X
from firmware_sim import amplifier as A
from firmware_sim.can_board import CanBoard
from hil.core.config import load_config
from hil.runtime import drive as D

CFG = load_config()  # the shipped config (drive.update = "smooth")
DP = DS.DriveParams.from_config(CFG)
N = DP.period_ticks
G = 9.81
HOVER = np.array([G + 0.34, -0.26e-6, 0.15e-6, 0.08e-6])  # trims against the robot's offsets
AUTHORITY = np.array([1.0, 1.0e-6, 1.0e-6, 0.3e-6])
LSB = 3.0 / 65535 * 100.0
_chan = itertools.count()


def world():
    ap = A.amplifier_params_from_config(CFG)
    xp = X.actuation_params((DP.c_T, DP.c_r, DP.c_p, DP.c_y), DP.mass_kg, N, DP.bias_V,
                            bias_gate_frac=CFG["actuation"]["bias_gate_frac"])
    return ap, A.init_amplifier_state(), xp, X.init_actuation_state(xp)


def armed_state():
    s = D.init_drive_state()
    s[D.S_BIAS] = s[D.S_V_BIAS] = DP.bias_V
    return s


def fly_both(wfun, n_chunks: int, chunk: int = 10, **dac_kw):
    """Run the loopback and the CAN chain side by side; recovered wrench per tick, per path."""
    ch = f"chain-{next(_chan)}"
    board = CanBoard(DP, channel=ch)
    drv = CanDac.from_config(CFG, channel=ch, threaded=False, **dac_kw)
    drv.configure().arm()
    board.step(0)
    board.airborne_start()
    p = DP.to_array()
    s_lb, s_can = armed_state(), armed_state()
    w_lb, w_can = world(), world()
    volts, codes = np.zeros(3), np.zeros(3, np.int64)
    raw, got, vo = np.zeros(P.N_RAW, np.int64), np.zeros(3, np.int64), np.zeros(3)
    wr, rec = np.zeros(4), np.zeros(X.R_LEN)
    cursor = ring.new_cursor()
    n = n_chunks * chunk
    out = np.zeros((2, n, 4))
    try:
        for c in range(n_chunks):
            board.step(chunk)  # the board first: it has heard what the last drain sent
            for j in range(chunk):
                k = c * chunk + j
                w = wfun(k)
                # loopback: codes straight to the world
                D.drive_tick(p, s_lb, w, k, 1, volts, codes)
                ap, ast, xp, xs = w_lb
                A.amp_step(ap, ast, codes, 1, vo)
                X.actuation_step(xp, xs, vo, k, wr, rec)
                out[0, k] = wr
                # CAN: the kernel writes its ring and publishes the setpoint ...
                D.drive_tick(p, s_can, w, k, 1, volts, codes)
                ring.dac_write(drv.out_buf, codes, k)
                publish_params(drv.param_buf, s_can, k, raw)
                # ... and the world reads the board's ring exactly as world_actuators does
                r = ring.ring_read(board.out_buf, cursor, got)
                ap, ast, xp, xs = w_can
                A.amp_step(ap, ast, got, 0 if r == -1 else 1, vo)
                X.actuation_step(xp, xs, vo, k, wr, rec)
                out[1, k] = wr
            drv.poll()
        assert drv.error == 0 and board.rx_reject == 0 and board.trips == 0
        assert cursor[1] == 0  # the world never fell behind the board
    finally:
        drv.close()
        board.close()
    return out


def setpoint_bound(w: np.ndarray) -> np.ndarray:
    """Half an LSB of each SETPOINT field, through the map (see the module docstring)."""
    v2 = w[0] / DP.c_T
    v = math.sqrt(v2)
    return np.array([
        2 * DP.c_T * v * 0.5 * P.SETPOINT_SCALE[P.RAW_VAMP] + DP.c_T * 0.01**2,
        DP.c_r * v2 * 0.5 * P.SETPOINT_SCALE[P.RAW_UR] * 1.01,
        DP.c_p * DP.mass_kg * w[0] * 0.5 * P.SETPOINT_SCALE[P.RAW_UP] * 1.01,
        DP.c_y * v2 * 0.5 * P.SETPOINT_SCALE[P.RAW_UY] * 1.01,
    ])


def dac_bound(w: np.ndarray) -> np.ndarray:
    """tests/test_amplifier_actuation.quantization_bound at this command (u ~ 0: upper bound)."""
    v = math.sqrt(w[0] / DP.c_T)
    ur = abs(w[1]) / (DP.c_r * v * v)
    uy = abs(w[3]) / (DP.c_y * v * v)
    up = abs(w[2]) / (DP.c_p * DP.mass_kg * w[0])
    T = DP.c_T * v * v
    dT = DP.c_T * (2 * v * LSB + LSB**2)
    dtx = DP.c_r * v * LSB * (2 * ur + 1) + DP.c_r * LSB**2
    dtp = DP.c_p * DP.mass_kg * (T * 0.75 * LSB + up * dT + dT * 0.75 * LSB)
    duy = LSB * (1 + uy) / (v * (1 - ur) - LSB)
    dtz = DP.c_y * ((2 * v * LSB + LSB**2) * (uy + duy) + v * v * duy)
    return np.array([dT, dtx, dtp, dtz])


def test_hover_wrench_recovered_through_can():
    out = fly_both(lambda k: HOVER, n_chunks=8 * N // 10 + 1)
    tail = slice(out.shape[1] - 2 * N, out.shape[1])  # settled: the last two wingbeats
    lb, cn = out[0, tail], out[1, tail]
    # the loopback path's own stated tolerance against the command
    tol = np.r_[1.5e-3 * HOVER[0], 5e-3 * np.abs(HOVER[1:]) + 1e-3 * AUTHORITY[1:]]
    assert np.all(np.abs(lb - HOVER).max(axis=0) <= tol)
    # CAN vs loopback: setpoint quantization + both paths' DAC rounding
    between = setpoint_bound(HOVER) + 2 * dac_bound(HOVER)
    diff = np.abs(cn - lb).max(axis=0)
    assert np.all(diff <= between), (diff, between)
    # CAN vs the command: within the loopback tolerance widened by the setpoint terms
    err = np.abs(cn - HOVER).max(axis=0)
    assert np.all(err <= tol + setpoint_bound(HOVER)), (err, tol)
    # in numbers: thrust within 0.2 %, each torque within 1.5e-9 N m of the command
    assert err[0] <= 2e-3 * HOVER[0] and np.all(err[1:] <= 1.5e-9)


@pytest.mark.parametrize("source, min_lag_s", [("target", 0.0), ("active", 0.5e-3)])
def test_step_latency(source, min_lag_s):
    """A thrust step: the CAN path lags the loopback path by at most 2.5 ms.

    With the shipped smooth update rule the setpoints carry the drive's targets
    (``setpoint_source = "target"``) and the board's ramp stands in for the drive's
    smoothing: no lag beyond a tick. Sending the drive's active (already smoothed)
    parameters instead adds transport + ramp (0.5 .. 2.5 ms).
    """
    k_step = 4 * N
    lo, hi = np.array([G, 0, 0, 0.0]), np.array([G + 2.0, 0, 0, 0.0])
    out = fly_both(lambda k: hi if k >= k_step else lo, n_chunks=(k_step + 6 * N) // 10,
                   setpoint_source=source)
    half = G + 1.0

    def crossing(x):
        return int(np.argmax(x[k_step:, 0] >= half))

    lag = (crossing(out[1]) - crossing(out[0])) * DP.dt
    assert min_lag_s <= lag <= 2.5e-3, lag
    np.testing.assert_allclose(out[1, -N:, 0], out[0, -N:, 0], rtol=1e-3)  # both settled
