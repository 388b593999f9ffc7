"""Drive synthesis: calibration, clamps, slew, wingbeat latching, bias ramps, DAC codes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.dac import drive_signal as DS
from hil.core.config import ConfigError, load_config
from hil.runtime import drive as D
from tests.support.configs import missing, with_table

CFG = load_config()
G = 9.81


def make(update: str = "wingbeat", **drive):
    dp = DS.DriveParams.from_config(with_table(CFG, "drive", update=update, **drive))
    return dp, dp.to_array()


def armed_state(p: np.ndarray) -> np.ndarray:
    s = D.init_drive_state()
    s[D.S_BIAS] = p[DS.P_VB]  # already at full bias, flapping at zero amplitude
    s[D.S_V_BIAS] = p[DS.P_VB]
    s[D.S_V_LEFT] = s[D.S_V_RIGHT] = 0.5 * p[DS.P_VB]
    return s


def run(p, s, w, k0, n, armed=1):
    """Run n ticks from tick k0 with a constant (or per-tick callable) command."""
    volts = np.zeros(3)
    codes = np.zeros(3, np.int64)
    out = np.zeros((n, 3))
    cod = np.zeros((n, 3), np.int64)
    flags = np.zeros(n, np.int64)
    for j in range(n):
        wj = w(j) if callable(w) else w
        flags[j] = D.drive_tick(p, s, wj, k0 + j, armed, volts, codes)
        out[j] = volts
        cod[j] = codes
    return out, cod, flags


def test_calibration_puts_hover_mid_range_and_full_torque_at_configured_ratios():
    dp, p = make()
    assert dp.period_ticks == 83 and dp.flap_freq_hz == pytest.approx(120.48, abs=0.01)
    assert dp.c_T * 70.0**2 == pytest.approx(G)  # hover at 70 V of the 125 V half swing
    assert 0.4 < 70.0 / (dp.bias_V / 2) < 0.6
    assert dp.amp_max_V == pytest.approx(70.0 * math.sqrt(15.7 / G))
    s = armed_state(p)
    D.drive_tick(p, s, np.array([G, 1e-6, 1e-6, 0.3e-6]), 0, 1, np.zeros(3), np.zeros(3, np.int64))
    assert s[D.S_VAMP] == pytest.approx(70.0)
    assert s[D.S_UR] == pytest.approx(0.2)
    assert s[D.S_UP] == pytest.approx(10.0)
    assert s[D.S_UY] == pytest.approx(0.08)


def test_waveform_matches_the_formula_at_hover():
    dp, p = make()
    s = armed_state(p)
    w = np.array([G, 0.5e-6, -0.3e-6, 0.1e-6])
    out, _, flags = run(p, s, w, 0, 83)
    assert np.all(flags == 0)
    i = np.arange(83)
    phi = 2 * np.pi * i / 83
    va, ur, up, uy = s[D.S_VAMP], s[D.S_UR], s[D.S_UP], s[D.S_UY]
    vl = 125 + up + va * (1 + ur) * (np.sin(phi) + uy * np.sin(2 * phi))
    vr = 125 + up + va * (1 - ur) * (np.sin(phi) - uy * np.sin(2 * phi))
    np.testing.assert_allclose(out[:, DS.CH_LEFT], vl, atol=1e-9)
    np.testing.assert_allclose(out[:, DS.CH_RIGHT], vr, atol=1e-9)
    np.testing.assert_allclose(out[:, DS.CH_BIAS], 250.0)


def test_phase_comes_from_the_integer_tick_count():
    """At tick 10^12 + i the waveform is the same as at tick i (no float accumulation)."""
    _, p = make()
    w = np.array([G, 0.3e-6, 0.2e-6, 0.1e-6])
    base = 83 * 12_048_192_771  # a wingbeat boundary near 10^12
    a, _, _ = run(p, armed_state(p), w, 0, 200)
    b, _, _ = run(p, armed_state(p), w, base, 200)
    np.testing.assert_array_equal(a, b)


def test_input_clamps_and_flags():
    _, p = make()
    v, c = np.zeros(3), np.zeros(3, np.int64)
    s = armed_state(p)
    f = D.drive_tick(p, s, np.array([100.0, 0, 0, 0]), 0, 1, v, c)
    assert f & D.SAT_THRUST_HI and s[D.S_VAMP] == pytest.approx(p[DS.P_VAMP_MAX])
    f = D.drive_tick(p, s, np.array([-3.0, 0, 0, 0]), 83, 1, v, c)
    assert f & D.SAT_THRUST_LO and s[D.S_VAMP] == 0.0
    f = D.drive_tick(p, s, np.array([G, 5e-6, -5e-6, 1e-6]), 166, 1, v, c)
    assert f & D.SAT_TAU_X and f & D.SAT_TAU_Y and f & D.SAT_TAU_Z
    assert s[D.S_UR] == pytest.approx(0.2) and s[D.S_UP] == pytest.approx(-10.0)
    assert s[D.S_UY] == pytest.approx(0.08)
    # torque at low thrust: the ratio needed exceeds its clamp
    f = D.drive_tick(p, s, np.array([2.0, 1e-6, 1e-6, 0.3e-6]), 249, 1, v, c)
    assert f & D.SAT_GAMMA_FLOOR and f & D.SAT_U_ROLL and f & D.SAT_U_PITCH and f & D.SAT_U_YAW
    assert abs(s[D.S_UR]) == pytest.approx(0.3) and abs(s[D.S_UP]) == pytest.approx(20.0)
    assert abs(s[D.S_UY]) == pytest.approx(0.1)
    f = D.drive_tick(p, s, np.array([np.nan, 0, 0, 0]), 332, 1, v, c)
    assert f & D.SAT_NONFINITE and s[D.S_VAMP] == 0.0 and np.all(np.isfinite(v))
    # an in-range command raises no flag
    f = D.drive_tick(p, s, np.array([G, 0.5e-6, 0.5e-6, 0.1e-6]), 415, 1, v, c)
    assert f == 0


commands = st.tuples(
    st.floats(-20, 40), st.floats(-3e-6, 3e-6), st.floats(-3e-6, 3e-6), st.floats(-1e-6, 1e-6)
)


@settings(max_examples=25, deadline=None)
@given(st.lists(commands, min_size=4, max_size=4), st.integers(0, 10**9))
def test_rails_slew_and_dac_range_hold_for_any_command_sequence(cmds, k0):
    """Commands jumping anywhere every 40 ticks: signals stay in [0, bias], per-tick change
    is at most the slew step, codes stay in range and encode the volts to half an LSB."""
    _, p = make()
    s = armed_state(p)
    seq = [np.array(c) for c in cmds]
    out, cod, flags = run(p, s, lambda j: seq[(j // 40) % 4], k0, 400)
    vb = p[DS.P_VB]
    assert np.all(out >= 0.0) and np.all(out[:, 1:] <= vb + 1e-12)
    d = np.abs(np.diff(out[:, 1:], axis=0))
    assert d.max() <= p[DS.P_SLEW_TICK] + 1e-9
    lsb = (p[DS.P_DAC_HI] - p[DS.P_DAC_LO]) / p[DS.P_CODE_MAX] * p[DS.P_GAIN]
    assert np.all(cod >= 0) and np.all(cod <= p[DS.P_CODE_MAX])
    np.testing.assert_allclose(cod * lsb, out, atol=0.5 * lsb + 1e-9)


def test_slew_limit_acts_and_is_flagged():
    _, p = make(slew_V_per_s=2.0e4)  # 2 V per tick, below the natural ~5 V per tick
    s = armed_state(p)
    out, _, flags = run(p, s, np.array([G, 0, 0, 0]), 0, 83)
    assert np.any(flags & D.SAT_SLEW)
    assert np.abs(np.diff(out[:, 1])).max() <= 2.0 + 1e-9


def test_pitch_offset_beyond_rails_is_clipped_and_flagged():
    _, p = make(u_pitch_max_V=80.0, pitch_offset_at_max_V=80.0)  # 50 V offset at T_max
    s = armed_state(p)
    out, _, flags = run(p, s, np.array([15.7, 0, 1e-6, 0]), 0, 166)
    assert np.any(flags & D.SAT_RAIL)
    assert out[:, 1:].max() <= 250.0


@pytest.mark.parametrize("k_step", [1, 30, 82])
def test_no_parameter_change_inside_a_wingbeat(k_step):
    """A command step inside a wingbeat changes nothing until the next boundary."""
    _, p = make()
    w0 = np.array([G, 0.2e-6, 0.1e-6, 0.05e-6])
    w1 = np.array([14.0, -0.8e-6, -0.9e-6, -0.25e-6])
    k0 = 83 * 5
    ref, _, _ = run(p, armed_state(p), w0, k0, 2 * 83)
    stp, _, _ = run(p, armed_state(p), lambda j: w0 if j < k_step else w1, k0, 2 * 83)
    np.testing.assert_array_equal(stp[:83], ref[:83])
    assert np.abs(stp[83:] - ref[83:]).max() > 1.0  # the new command did arrive
    # at the boundary the sinusoids are zero: the amplitude change makes no step; the
    # only jump there is the pitch offset change, bounded by the slew limit
    assert abs(stp[83, 1] - stp[82, 1]) <= p[DS.P_SLEW_TICK] + 1e-9


def test_smooth_mode_changes_parameters_continuously():
    dp, p = make("smooth", smooth_tau_s=1e-3)
    s = armed_state(p)
    volts, codes = np.zeros(3), np.zeros(3, np.int64)
    w0 = np.array([G, 0, 0, 0])
    w1 = np.array([14.0, 0, 0, 0])
    for k in range(200):
        D.drive_tick(p, s, w0, k, 1, volts, codes)
    a = p[DS.P_SMOOTH]
    v_prev = v_start = s[D.S_VAMP]
    target = math.sqrt(14.0 / dp.c_T)
    steps = []
    for k in range(200, 300):
        D.drive_tick(p, s, w1, k, 1, volts, codes)
        steps.append(s[D.S_VAMP] - v_prev)
        v_prev = s[D.S_VAMP]
    steps = np.array(steps)
    assert steps.max() <= a * (target - v_start) + 1e-12  # never more than one smoothing step
    assert s[D.S_VAMP] == pytest.approx(target, rel=1e-3)  # 10 time constants later


def test_bias_ramps_up_on_arm_and_down_on_disarm():
    dp, p = make()
    s = D.init_drive_state()
    w = np.array([G, 0.4e-6, 0.4e-6, 0.1e-6])
    n_up = round(dp.bias_ramp_up_s / dp.dt)
    out, cod, flags = run(p, s, w, 0, n_up + 100)
    bias = out[:, DS.CH_BIAS]
    np.testing.assert_allclose(bias[:n_up], 250.0 * np.arange(1, n_up + 1) / n_up, atol=1e-6)
    assert np.all(bias[n_up:] == 250.0)
    assert np.all(flags[: n_up - 1] & D.SAT_BIAS) and not np.any(flags[n_up:] & D.SAT_BIAS)
    assert np.all(out[:, 1:] <= bias[:, None] + 1e-9)  # signals never exceed the bias
    # disarm (or cut-off): down at the configured rate, then everything at 0 V, code 0
    n_dn = round(dp.bias_ramp_down_s / dp.dt)
    out, cod, flags = run(p, s, w, n_up + 100, n_dn + 50, armed=0)
    bias = out[:, DS.CH_BIAS]
    np.testing.assert_allclose(bias[:n_dn], 250.0 * (1 - np.arange(1, n_dn + 1) / n_dn), atol=1e-6)
    assert np.all(out[:, 1:] <= bias[:, None] + 1e-9)
    assert np.all(out[n_dn:] == 0.0) and np.all(cod[n_dn:] == 0)
    assert np.all(flags & D.SAT_BIAS)


def test_dac_codes_through_the_gain():
    _, p = make()
    s = armed_state(p)
    volts, codes = np.zeros(3), np.zeros(3, np.int64)
    D.drive_tick(p, s, np.array([0.0, 0, 0, 0]), 0, 1, volts, codes)
    assert codes[DS.CH_BIAS] == math.floor(2.5 / 3.0 * 65535 + 0.5)  # 250 V -> 2.5 V
    assert codes[DS.CH_LEFT] == codes[DS.CH_RIGHT] == math.floor(1.25 / 3.0 * 65535 + 0.5)
    _, p12 = make()
    p12[DS.P_CODE_MAX] = 4095.0  # a 12-bit board
    D.drive_tick(p12, armed_state(p12), np.zeros(4), 0, 1, volts, codes)
    assert codes[DS.CH_BIAS] == math.floor(2.5 / 3.0 * 4095 + 0.5)


def test_config_rejects_a_bias_the_dac_cannot_reach():
    with pytest.raises(ValueError, match="bias"):  # the schema's rule, or the drive's
        DS.DriveParams.from_config(with_table(CFG, "drive", bias_V=350.0, hover_amp_V=100.0))


def test_from_config_names_a_missing_key():
    """No fallback: a config without a key is an error naming it (defaults: the TOML)."""
    for table, key in (("drive", "update"), ("amplifier", "gain_V_per_V"), ("dac", "range_V")):
        with pytest.raises(ConfigError, match=rf"'{table}\.{key}'.*missing"):
            DS.DriveParams.from_config(missing(CFG, f"{table}.{key}"))
    with pytest.raises(ConfigError, match=r"'sim\.dt_s'.*missing"):
        DS.DriveParams.from_config(missing(CFG, "sim.dt_s"))


def test_drive_refuses_a_dac_it_was_not_built_for():
    from drivers.dac.base import DacCapabilities

    dp, _ = make()
    dp.check_dac(DacCapabilities())
    with pytest.raises(ValueError, match="12 bit"):
        dp.check_dac(DacCapabilities(resolution_bits=12))
    with pytest.raises(ValueError, match="rate"):
        dp.check_dac(DacCapabilities(max_rate_hz=1000.0))
