"""Loopback world: amplifier model, watchdog, wrench recovery from channel volts.

Tolerance of the recovered wrench (nominal coefficients, derived, not tuned):

* The drive waveform holds only DC, f and 2f with N whole samples per wingbeat, so
  after the amplifier's transient has died (its pole is (1-a)^N ~ 1e-68 per wingbeat)
  the sliding DFT sees each component scaled exactly by the discrete first-order
  response H(w) = a / (1 - (1-a) e^{-jw}): thrust, roll and pitch torque by |H(w1)|^2,
  yaw by |H(w1)| |H(w2)| cos(arg H(w2) - 2 arg H(w1)); DC passes with gain 1.
* DAC quantization adds at most half an LSB (4.6 mV at the amplifier output) per
  sample; the filter's impulse response is positive with unit sum, so that bound
  survives it. Over one window it moves an amplitude by at most 1 LSB, an offset by
  1/2 LSB (3/4 LSB for u_pitch, which subtracts half the bias), and propagates
  through the map as in :func:`quantization_bound`.

So ``|recovered - H-scaled command| <= quantization_bound`` (+1e-12 relative for
rounding), which at 3 kHz bandwidth means the recovered wrench is within 0.15 % of the
commanded thrust and within 0.5 % of each torque (plus < 1e-9 N m).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drivers.dac import drive_signal as DS
from drivers.dac.base import DacCapabilities
from drivers.dac.loopback import LoopbackDac
from firmware_sim import actuation as X
from firmware_sim import amplifier as A
from hil.runtime import drive as D
from tests.support.configs import wingbeat_config, with_table

# the shipped config; this file's drive tests latch at wingbeat boundaries
CFG = wingbeat_config()
G = 9.81
DP = DS.DriveParams.from_config(CFG)
N = DP.period_ticks
COEFFS = (DP.c_T, DP.c_r, DP.c_p, DP.c_y)
AMP = A.AmplifierParams.from_config(CFG)
GATE = X.ActuationConfig.from_config(CFG).bias_gate_frac
LSB = 3.0 / 65535 * 100.0  # volts at the amplifier output


def world(bandwidth_hz=3000.0, factors=(1.0, 1.0, 1.0, 1.0), **amp):
    ap = dataclasses.replace(AMP, bandwidth_hz=bandwidth_hz, **amp).to_array()
    xp = X.actuation_params(COEFFS, DP.mass_kg, N, DP.bias_V, factors=factors,
                            bias_gate_frac=GATE)
    return ap, A.init_amplifier_state(), xp, X.init_actuation_state(xp)


def armed_drive(update="wingbeat"):
    cfg = with_table(CFG, "drive", update=update)
    p = DS.DriveParams.from_config(cfg).to_array()
    s = D.init_drive_state()
    s[D.S_BIAS] = s[D.S_V_BIAS] = p[DS.P_VB]
    s[D.S_V_LEFT] = s[D.S_V_RIGHT] = 0.5 * p[DS.P_VB]
    return p, s


def chain(p, s, wfun, n, world_, k0=0, m0=0, armed=1):
    """Run drive -> codes -> amplifier -> actuation for n ticks; recovered wrench per tick."""
    ap, ast, xp, xs = world_
    volts, codes, vo = np.zeros(3), np.zeros(3, np.int64), np.zeros(3)
    wr, rec = np.zeros(4), np.zeros(X.R_LEN)
    out = np.zeros((n, 4))
    recs = np.zeros((n, X.R_LEN))
    flags = np.zeros(n, np.int64)
    for j in range(n):
        flags[j] = D.drive_tick(p, s, wfun(j), k0 + j, armed, volts, codes)
        A.amp_step(ap, ast, codes, 1, vo)
        X.actuation_step(xp, xs, vo, m0 + j, wr, rec)
        out[j] = wr
        recs[j] = rec
    return out, recs, flags


def response(alpha: float, w: float) -> complex:
    return alpha / (1.0 - (1.0 - alpha) * complex(math.cos(w), -math.sin(w)))


def amp_scaling(bandwidth_hz: float) -> np.ndarray:
    """Factor on (T, tau_x, tau_y, tau_z) from the amplifier's response at f and 2f."""
    a = 1.0 - math.exp(-2 * math.pi * bandwidth_hz * DP.dt)
    h1, h2 = response(a, 2 * math.pi / N), response(a, 4 * math.pi / N)
    g1 = abs(h1) ** 2
    gy = abs(h1) * abs(h2) * math.cos(np.angle(h2) - 2 * np.angle(h1))
    return np.array([g1, g1, g1, gy])


def quantization_bound(s: np.ndarray) -> np.ndarray:
    """Worst-case effect of +-1/2 LSB per sample on the recovered wrench (see docstring)."""
    v, ur, up, uy = s[D.S_VAMP], s[D.S_UR], s[D.S_UP], s[D.S_UY]
    c_T, c_r, c_p, c_y = COEFFS
    T = c_T * v * v
    dT = c_T * (2 * v * LSB + LSB**2)
    dtx = c_r * v * LSB * (2 * abs(ur) + 1) + c_r * LSB**2
    dtp = c_p * DP.mass_kg * (T * 0.75 * LSB + abs(up) * dT + dT * 0.75 * LSB)
    amin = v * (1 - abs(ur)) - LSB
    duy = LSB * (1 + abs(uy)) / amin
    dtz = c_y * ((2 * v * LSB + LSB**2) * (abs(uy) + duy) + v * v * duy)
    return np.array([dT, dtx, dtp, dtz])


GRID = [
    (G, 0.0, 0.0, 0.0),
    *[
        (T, tx, ty, tz)
        for T in (7.0, G, 13.0)
        for tx in (-0.8e-6, 0.0, 0.8e-6)
        for ty in (-0.8e-6, 0.8e-6)
        for tz in (-0.2e-6, 0.2e-6)
    ],
]


@pytest.mark.parametrize("bandwidth_hz", [math.inf, 3000.0])
def test_recovered_wrench_matches_command_at_hover_and_on_a_grid(bandwidth_hz):
    scale = amp_scaling(bandwidth_hz)
    authority = np.array([1.0, 1.0e-6, 1.0e-6, 0.3e-6])
    for cmd in GRID:
        w = np.array(cmd)
        p, s = armed_drive()
        # world's window starts mid-wingbeat relative to the drive: m0 = 37
        out, _, flags = chain(p, s, lambda j, w=w: w, 4 * N, world(bandwidth_hz), m0=37)
        assert np.all(flags[N:] == 0), cmd  # inside the authority: no clamp acts
        tail = out[3 * N :]  # settled: every sample of the 4th wingbeat
        bound = quantization_bound(s) + 1e-12 * np.abs(w * scale) + 1e-30
        err_model = np.abs(tail - w * scale).max(axis=0)
        assert np.all(err_model <= bound), (cmd, err_model, bound)
        # the stated tolerance against the command itself
        err = np.abs(tail - w).max(axis=0)
        assert err[0] <= 1.5e-3 * w[0], (cmd, err)
        assert np.all(err[1:] <= 5e-3 * np.abs(w[1:]) + 1e-3 * authority[1:]), (cmd, err)


def test_true_map_factors_scale_the_wrench():
    f = np.array([1.03, 0.97, 1.02, 0.95])
    w = np.array([11.0, 0.5e-6, -0.5e-6, 0.15e-6])
    p, s = armed_drive()
    nom, _, _ = chain(p, s, lambda j: w, 4 * N, world(math.inf))
    p, s = armed_drive()
    tru, _, _ = chain(p, s, lambda j: w, 4 * N, world(math.inf, factors=f))
    # tau_y = c_p m T u_pitch carries the thrust factor too
    expect = f * np.array([1.0, 1.0, f[0], 1.0])
    np.testing.assert_allclose(tru[-1], nom[-1] * expect, rtol=1e-12)


def test_per_robot_factors_are_seeded_and_a_few_percent():
    a, b, c = X.draw_factors(3, 0.05), X.draw_factors(3, 0.05), X.draw_factors(4, 0.05)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    many = np.array([X.draw_factors(k, 0.05) for k in range(200)])
    assert np.all(np.abs(many - 1) <= 0.05) and np.abs(many - 1).max() > 0.04
    xp = X.actuation_params_from_config(CFG)
    # from config: robot_seed 0 draws the factors
    np.testing.assert_allclose(
        xp[X.AC_C_T : X.AC_C_Y + 1], np.array(COEFFS) * X.draw_factors(0, 0.05), rtol=1e-15
    )


def test_bias_off_means_no_wrench():
    w = np.array([G, 0.5e-6, 0.5e-6, 0.1e-6])
    p, s = DS.DriveParams.from_config(CFG).to_array(), D.init_drive_state()
    out, recs, _ = chain(p, s, lambda j: w, 5 * N, world(), armed=0)  # never armed
    assert np.all(out == 0.0)
    # armed, then disarmed: zero once the bias has ramped down and the window has passed
    p, s = armed_drive()
    chain(p, s, lambda j: w, 3 * N, world_ := world())
    n_dn = round(DP.bias_ramp_down_s / DP.dt)
    out, _, _ = chain(p, s, lambda j: w, n_dn + 2 * N, world_, k0=3 * N, m0=3 * N, armed=0)
    assert out[0, 0] > 0.5 * G
    assert np.all(out[n_dn + N + 5 :] == 0.0)
    # the gate alone: flapping signals with the bias channel at 0 V produce nothing
    ap, ast, xp, xs = world()
    wr, rec = np.zeros(4), np.zeros(X.R_LEN)
    for m in range(2 * N):
        ph = 2 * math.pi * m / N
        X.actuation_step(xp, xs, np.array([0.0, 125 + 70 * math.sin(ph), 125 + 70 * math.sin(ph)]),
                         m, wr, rec)  # fmt: skip
    assert rec[X.R_VAMP] == pytest.approx(70.0) and np.all(wr == 0.0)


def test_end_to_end_through_the_loopback_driver():
    """Drive codes through the compiled dac_write, the endpoint reader, amplifier, actuation."""
    from drivers.dac.ring import dac_write

    drv = LoopbackDac(DacCapabilities(channels=3)).configure().arm()
    ep = drv.endpoint
    p, s = armed_drive()
    ap, ast, xp, xs = world()
    volts, codes, got, vo = np.zeros(3), np.zeros(3, np.int64), np.zeros(3, np.int64), np.zeros(3)
    wr, rec = np.zeros(4), np.zeros(X.R_LEN)
    w = np.array([G, 0.3e-6, -0.2e-6, 0.1e-6])
    while ep.read(got) != -1:
        pass  # the safe sample published at configure
    for k in range(4 * N):
        D.drive_tick(p, s, w, k, 1, volts, codes)
        assert dac_write(drv.out_buf, codes, k) >= 0
        assert ep.read(got) == k
        np.testing.assert_array_equal(got, codes)
        A.amp_step(ap, ast, got, 1, vo)
        X.actuation_step(xp, xs, vo, k, wr, rec)
    assert np.all(np.abs(wr - w * amp_scaling(3000.0)) <= quantization_bound(s) + 1e-20)
    drv.safe()
    assert ep.read(got) == -2 and np.all(got == 0)  # disarmed: the world sees safe codes
    drv.close()


def test_amplifier_first_order_response_slew_and_rails():
    ap = dataclasses.replace(AMP, dt=1e-4, bandwidth_hz=3000.0, slew_V_per_s=1e9,
                             rail_V=300.0).to_array()
    st, out = A.init_amplifier_state(), np.zeros(3)
    code = np.array([21845, 43690, 65535], np.int64)  # 1, 2, 3 V at the DAC
    a = 1 - math.exp(-2 * math.pi * 3000.0 * 1e-4)
    for k in range(1, 6):
        A.amp_step(ap, st, code, 1, out)
        target = code * 3.0 / 65535 * 100
        np.testing.assert_allclose(out, target * (1 - (1 - a) ** k), rtol=1e-12)
    # slew limit: 100 V/ms = 10 V per sample
    ap = dataclasses.replace(AMP, dt=1e-4, bandwidth_hz=math.inf, slew_V_per_s=1e5,
                             rail_V=250.0).to_array()
    st = A.init_amplifier_state()
    ys = []
    for _ in range(40):
        A.amp_step(ap, st, code, 1, out)
        ys.append(out.copy())
    ys = np.array(ys)
    np.testing.assert_allclose(ys[:10, 0], 10.0 * np.arange(1, 11))
    assert np.abs(np.diff(ys, axis=0)).max() <= 10.0 + 1e-9
    # rails: the 3 V channel would be 300 V; it stops at 250 V
    assert ys[-1, 2] == 250.0 and ys[-1, 1] == pytest.approx(200.0, abs=0.01)


def test_watchdog_ramps_outputs_to_zero_after_the_timeout_and_latches():
    ap = dataclasses.replace(AMP, dt=1e-4, watchdog_timeout_s=0.005,
                             watchdog_ramp_V_per_s=5e4).to_array()
    st, out = A.init_amplifier_state(), np.zeros(3)
    code = np.array([54613, 40000, 20000], np.int64)
    for _ in range(100):
        A.amp_step(ap, st, code, 1, out)
    held = out.copy()
    assert held[0] == pytest.approx(250.0, abs=0.01)
    ys, trips = [], []
    for _ in range(50 + 60):  # the controller died: no fresh update any more
        trips.append(A.amp_step(ap, st, code, 0, out))
        ys.append(out.copy())
    ys = np.array(ys)
    np.testing.assert_allclose(ys[:49], np.tile(held, (49, 1)))  # holds inside the timeout
    assert trips[48] == 0 and trips[49] == 1
    # then down at 5 V per sample: 250 V is gone 50 samples after the trip
    np.testing.assert_allclose(ys[49, 0], held[0] - 5.0)
    assert np.all(ys[49 + 50 :] == 0.0)
    # latched: fresh updates alone do not restart the outputs
    for _ in range(20):
        assert A.amp_step(ap, st, code, 1, out) == 1
    assert np.all(out == 0.0)
    A.amp_reset(st)
    for _ in range(20):
        A.amp_step(ap, st, code, 1, out)
    assert out[0] == pytest.approx(250.0, abs=0.01)


@pytest.mark.parametrize("update", ["wingbeat", "smooth"])
def test_thrust_step_latency_is_bounded(update):
    """Step in commanded thrust 7 -> 12 m/s^2 at every phase of the wingbeat: the recovered
    thrust reaches 90 % of the step within (latch wait <= N) + (window N) ticks for
    wingbeat latching, within N + 2.3 tau for smoothing (tau = 1 ms)."""
    lim = 2 * N + 3 if update == "wingbeat" else N + 23 + 3
    t90s = []
    for ph in range(0, N, 7):
        p, s = armed_drive(update)
        wld = world()
        pre = 4 * N + ph
        out, _, _ = chain(
            p, s, lambda j, pre=pre: np.array([7.0 if j < pre else 12.0, 0, 0, 0]), pre + 3 * N, wld
        )
        T = out[pre - 1 :, 0]
        lo, hi = T[0], out[-1, 0]
        assert hi == pytest.approx(12.0, rel=2e-3) and lo == pytest.approx(7.0, rel=2e-3)
        t90 = int(np.argmax(T >= lo + 0.9 * (hi - lo)))
        t90s.append(t90)
        assert t90 <= lim, (ph, t90)
        assert np.all(np.diff(T) >= -1e-3)  # monotone: no overshoot or ringing
    assert max(t90s) > N // 2  # and it is not instantaneous: the window averages a wingbeat
