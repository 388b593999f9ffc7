"""The drive waveform exists once: drivers.dac.waveform, called by the drive and the board."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from drivers.dac import drive_signal as DS
from drivers.dac import ring
from drivers.dac import waveform as WF
from firmware_sim import board_core as cb
from firmware_sim.can_board import board_params
from hil.core.config import load_config
from hil.runtime import drive as D

ROOT = Path(__file__).resolve().parents[2]
# the shipped config, latching at wingbeat boundaries (the test holds the parameters)
CFG = load_config(overrides=['drive.update="wingbeat"'])
DP = DS.DriveParams.from_config(CFG)


def _tree(rel: str) -> ast.Module:
    return ast.parse((ROOT / rel).read_text())


def _function(tree: ast.Module, name: str) -> ast.FunctionDef:
    return next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == name)


def _calls(node: ast.AST) -> set[str]:
    out = set()
    for n in ast.walk(node):
        if isinstance(n, ast.Call):
            f = n.func
            out.add(f.id if isinstance(f, ast.Name) else getattr(f, "attr", ""))
    return out


@pytest.mark.parametrize(("rel", "fn"), [("hil/runtime/drive.py", "drive_tick"),
                                         ("firmware_sim/board_core.py", "board_synth")])
def test_drive_and_board_call_the_one_waveform(rel, fn):
    tree = _tree(rel)
    assert "synth_sample" in _calls(_function(tree, fn))
    froms = {(n.module, a.name) for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
             for a in n.names}
    assert ("drivers.dac.waveform", "synth_sample") in froms
    # the waveform's maths is nowhere else: no sinusoid in either module
    assert not {"sin", "cos"} & _calls(tree), f"{rel} computes a waveform of its own"


def test_waveform_module_imports_nothing_above_the_driver_layer():
    tree = _tree("drivers/dac/waveform.py")
    mods = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    mods |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    # core utilities (hil.core: field tables) only, nothing of the runtime or the world
    def above(m: str) -> bool:
        return m.split(".")[0] == "firmware_sim" or (
            m.startswith("hil.") and not m.startswith("hil.core."))

    assert not {m for m in mods if m and above(m)}, mods


def _drive_sample(p, k, vals, b, prev):
    """One drive_tick with its active parameters and bias fixed (no latch, no ramp)."""
    p = p.copy()
    p[DS.P_BIAS_UP_TICK] = 0.0  # the bias stays where it is (armed, b <= V_b)
    s = D.init_drive_state()
    s[[D.S_VAMP, D.S_UR, D.S_UP, D.S_UY]] = vals
    s[D.S_BIAS] = b
    s[D.S_V_LEFT], s[D.S_V_RIGHT] = prev
    volts, codes = np.zeros(3), np.zeros(3, np.int64)
    flags = D.drive_tick(p, s, np.zeros(4), k, 1, volts, codes)
    return flags, volts, codes


def _board_sample(bp, k, vals, b, prev):
    """One board_synth sample with the same setpoint, bias and slew reference."""
    bs = np.zeros(cb.B_LEN)
    bs[cb.B_K] = k
    bs[cb.B_ARMED] = 1.0
    bs[cb.B_CUR:cb.B_CUR + 4] = vals
    bs[cb.B_CUR + 4] = bs[cb.B_BIAS] = b  # at its target: no bias slew
    bs[cb.B_VL], bs[cb.B_VR] = prev
    out = ring.new_ring(3, 4, [0, 0, 0])
    out[ring.H_ARMED] = 1
    codes = np.zeros(3, np.int64)
    assert cb.board_synth(bp, bs, 1, out, codes) == 0
    got = np.zeros(3, np.int64)
    assert ring.ring_read(out, ring.new_cursor(), got) == k
    assert list(got) == list(codes)
    return bs, codes


@pytest.mark.parametrize("variant", ["shipped", "slew", "dac_clip"])
def test_drive_and_board_samples_are_bit_identical(variant):
    p = DP.to_array()
    bp = board_params(DP, watchdog_s=1.0, interp_ticks=1)
    assert np.array_equal(p[:WF.WF_LEN], bp[:WF.WF_LEN])  # one block, one packer
    if variant == "slew":  # slew-limited nearly every sample
        p[WF.WF_SLEW_TICK] = bp[WF.WF_SLEW_TICK] = 0.5
    elif variant == "dac_clip":  # half the gain: high signals clip at the DAC's top code
        p[WF.WF_GAIN] = bp[WF.WF_GAIN] = DP.gain / 2.0
    rnd = np.random.default_rng(13)
    n = DP.period_ticks
    seen = 0
    for _ in range(3000):
        k = int(rnd.integers(0, 50 * n))
        if k % n == 0:
            continue  # the drive latches new parameters there; the rest is the waveform
        vals = rnd.uniform([0.0, -0.3, -20.0, -0.1], [120.0, 0.3, 20.0, 0.1])
        b = float(rnd.uniform(0.0, DP.bias_V))
        prev = tuple(rnd.uniform(-10.0, DP.bias_V + 10.0, 2))
        flags, volts, codes = _drive_sample(p, k, vals, b, prev)
        bs, bcodes = _board_sample(bp, k, vals, b, prev)
        assert list(codes) == list(bcodes), (k, vals, b, prev)
        assert (volts[WF.CH_LEFT], volts[WF.CH_RIGHT]) == (bs[cb.B_VL], bs[cb.B_VR])
        seen |= flags
    want = {"shipped": D.SAT_RAIL, "slew": D.SAT_SLEW, "dac_clip": D.SAT_DAC}[variant]
    assert seen & want  # the variant did exercise its clamp


def test_synth_sample_flags_are_the_drive_sat_bits():
    assert (D.SAT_RAIL, D.SAT_SLEW, D.SAT_DAC) == (WF.WF_RAIL, WF.WF_SLEW, WF.WF_DAC)
    assert (D.S_VAMP, D.S_TGT_VAMP, D.S_BIAS) == (WF.WS_ACTIVE, WF.WS_TARGET, WF.WS_BIAS)
    assert DS.P_NPER == WF.WF_NPER and DS.P_CODE_MAX == WF.WF_CODE_MAX


def test_publish_params_publishes_the_exact_parameters():
    pr = WF.new_param_ring(every=10)
    pr[ring.H_ARMED] = 1
    raw = np.zeros(WF.N_PARAMS, np.int64)
    got = np.zeros(WF.N_PARAMS, np.int64)
    cur = ring.new_cursor()
    rnd = np.random.default_rng(4)
    for k in range(500):
        s = rnd.uniform(-300.0, 300.0, D.S_LEN)
        seq = WF.publish_params(pr, s, k, raw)
        if k % 10 != 9:
            assert seq == -1
            continue
        assert ring.ring_read(pr, cur, got) == k
        want = s[[D.S_VAMP, D.S_UR, D.S_UP, D.S_UY, D.S_BIAS]]
        assert list(WF.param_values(got)) == list(want)  # bit for bit, no wire format
        assert WF.state_params(s, pr) == tuple(want)
    target = WF.new_param_ring(every=1, source=WF.PUB_TARGET)
    target[ring.H_ARMED] = 1
    s = np.arange(D.S_LEN, dtype=np.float64)
    WF.publish_params(target, s, 0, raw)
    assert list(WF.param_values(raw)) == [4.0, 5.0, 6.0, 7.0, 8.0]  # S_TGT_* and S_BIAS
    pr[ring.H_ARMED] = 0
    refused = pr[ring.H_REFUSED]
    assert WF.publish_params(pr, s, 19, raw) == -1 and pr[ring.H_REFUSED] == refused + 1
    silent = WF.new_param_ring(0)  # backends that take samples: never publishes
    silent[ring.H_ARMED] = 1
    assert all(WF.publish_params(silent, s, k, raw) == -1 for k in range(30))
    assert not ring.driver_failed(silent)
    silent[ring.H_DRIVER_ERROR] = 1
    assert ring.driver_failed(silent)
    with pytest.raises(ValueError, match="PUB_ACTIVE or PUB_TARGET"):
        WF.new_param_ring(1, source=3)
