"""High-voltage amplifier board model: DAC codes -> channel volts, with a watchdog.

Per channel and per sample (dt): code -> DAC volts -> gain (100 V/V) -> first-order
low-pass (bandwidth of a few kHz, discretized exactly: a = 1 - exp(-2 pi f_c dt)) ->
slew limit (V/s) -> output rails [0, V_rail]. Real boards also have a watchdog: when
no fresh DAC update arrives within ``watchdog_timeout_s`` the board latches a trip and
ramps every output to 0 V at ``watchdog_ramp_V_per_s`` (this is what makes a SIGKILLed
controller safe); the trip clears only through :func:`amp_reset`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from drivers.dac.ring import ERR_AMP_TRIPPED, H_DRIVER_ERROR
from hil.core.config import RigConfig, require, section
from hil.core.fields import Layout

AMPLIFIER_PARAMS = Layout("A_", (
    ("dt", 1),
    ("gain", 1),
    ("dac_lo", 1),
    ("dac_hi", 1),
    ("code_max", 1),
    ("alpha", 1, "first-order coefficient per sample"),
    ("slew_step", 1, "volts per sample"),
    ("rail", 1),
    ("wd_ticks", 1, "samples without a fresh update before the trip"),
    ("wd_step", 1, "volts per sample while tripped"),
    ("nch", 1),
))
A_DT = AMPLIFIER_PARAMS.DT
A_GAIN = AMPLIFIER_PARAMS.GAIN
A_DAC_LO = AMPLIFIER_PARAMS.DAC_LO
A_DAC_HI = AMPLIFIER_PARAMS.DAC_HI
A_CODE_MAX = AMPLIFIER_PARAMS.CODE_MAX
A_ALPHA = AMPLIFIER_PARAMS.ALPHA
A_SLEW_STEP = AMPLIFIER_PARAMS.SLEW_STEP
A_RAIL = AMPLIFIER_PARAMS.RAIL
A_WD_TICKS = AMPLIFIER_PARAMS.WD_TICKS
A_WD_STEP = AMPLIFIER_PARAMS.WD_STEP
A_NCH = AMPLIFIER_PARAMS.NCH
A_LEN = AMPLIFIER_PARAMS.size

AMPLIFIER_STATE = Layout("AS_", (
    ("since", 1, "samples since the last fresh update"),
    ("tripped", 1, "1 once the watchdog fired (latched)"),
    ("reported", 1, "1 while the trip is raised on the DAC ring's fault word"),
))
AS_SINCE = AMPLIFIER_STATE.SINCE
AS_TRIPPED = AMPLIFIER_STATE.TRIPPED
AS_REPORTED = AMPLIFIER_STATE.REPORTED
AS_Y = AMPLIFIER_STATE.size  # then n_ch output volts, then n_ch held input volts


def amplifier_params(
    dt: float,
    *,
    gain: float,
    bandwidth_hz: float,
    slew_V_per_s: float,
    rail_V: float,
    watchdog_timeout_s: float,
    watchdog_ramp_V_per_s: float,
    dac_range_V: tuple[float, float],
    dac_bits: int,
    n_channels: int = 3,
) -> np.ndarray:
    """Parameter array (``A_*`` indices). ``bandwidth_hz = inf`` passes samples straight."""
    p = np.zeros(A_LEN)
    p[A_DT] = dt
    p[A_GAIN] = gain
    p[A_DAC_LO], p[A_DAC_HI] = dac_range_V
    p[A_CODE_MAX] = float((1 << dac_bits) - 1)
    p[A_ALPHA] = 1.0 - math.exp(-2.0 * math.pi * bandwidth_hz * dt)
    p[A_SLEW_STEP] = slew_V_per_s * dt
    p[A_RAIL] = rail_V
    p[A_WD_TICKS] = max(1.0, round(watchdog_timeout_s / dt))
    p[A_WD_STEP] = watchdog_ramp_V_per_s * dt
    p[A_NCH] = n_channels
    return p


@dataclass(frozen=True)
class AmplifierParams:
    """The amplifier model's settings; :meth:`to_array` packs them (``A_*`` indices)."""

    dt: float
    gain: float
    bandwidth_hz: float
    slew_V_per_s: float
    rail_V: float
    watchdog_timeout_s: float
    watchdog_ramp_V_per_s: float
    dac_range_V: tuple[float, float]
    dac_bits: int
    n_channels: int = 3

    @classmethod
    def from_config(cls, cfg: RigConfig) -> AmplifierParams:
        """From a full loaded config (``sim.dt_s``, ``[amplifier]``, ``[dac]``); a missing
        key is a ``ConfigError`` naming it."""
        a, q = section(cfg, "amplifier"), section(cfg, "dac")
        return cls(
            dt=float(require(cfg, "sim.dt_s")),
            gain=float(a["gain_V_per_V"]),
            bandwidth_hz=float(a["bandwidth_hz"]),
            slew_V_per_s=float(a["slew_V_per_s"]),
            rail_V=float(a["rail_V"]),
            watchdog_timeout_s=float(a["watchdog_timeout_s"]),
            watchdog_ramp_V_per_s=float(a["watchdog_ramp_V_per_s"]),
            dac_range_V=(float(q["range_V"][0]), float(q["range_V"][1])),
            dac_bits=int(q["resolution_bits"]),
        )

    def to_array(self) -> np.ndarray:
        return amplifier_params(
            self.dt, gain=self.gain, bandwidth_hz=self.bandwidth_hz,
            slew_V_per_s=self.slew_V_per_s, rail_V=self.rail_V,
            watchdog_timeout_s=self.watchdog_timeout_s,
            watchdog_ramp_V_per_s=self.watchdog_ramp_V_per_s, dac_range_V=self.dac_range_V,
            dac_bits=self.dac_bits, n_channels=self.n_channels,
        )  # fmt: skip


def amplifier_params_from_config(cfg: RigConfig) -> np.ndarray:
    """Parameter array from a full config (``sim.dt_s``, ``[amplifier]``, ``[dac]``)."""
    return AmplifierParams.from_config(cfg).to_array()


def init_amplifier_state(n_channels: int = 3) -> np.ndarray:
    """Powered up: outputs 0 V, watchdog armed with the first update pending."""
    return np.zeros(AS_Y + 2 * n_channels)


def amp_reset(s: np.ndarray) -> None:
    """Clear a latched watchdog trip (an operator action on the real board)."""
    s[AS_TRIPPED] = 0.0
    s[AS_SINCE] = 0.0
    s[AS_REPORTED] = 0.0


@njit(cache=True)
def amp_fault_line(s: np.ndarray, ring: np.ndarray) -> None:
    """The board's fault line on the DAC ring: a trip raises ``ERR_AMP_TRIPPED`` in the
    ring's driver-health word once (the runtime cuts off in the tick it sees it); when
    the driver clears the bit (``DacDriver.clear_fault``, an operator's reset) the board
    clears its latch, as a real board's CLEAR_FAULT input does."""
    if s[AS_TRIPPED] != 0.0 and s[AS_REPORTED] == 0.0:
        ring[H_DRIVER_ERROR] |= ERR_AMP_TRIPPED
        s[AS_REPORTED] = 1.0
    elif s[AS_REPORTED] != 0.0 and (ring[H_DRIVER_ERROR] & ERR_AMP_TRIPPED) == 0:
        s[AS_TRIPPED] = 0.0
        s[AS_SINCE] = 0.0
        s[AS_REPORTED] = 0.0


@njit(cache=True)
def amp_step(p: np.ndarray, s: np.ndarray, codes: np.ndarray, fresh: int, out: np.ndarray) -> int:
    """Advance one sample. ``fresh`` = 1 when ``codes`` is a new DAC update this sample.

    Writes the output volts to ``out`` and returns 1 while the watchdog is tripped.
    """
    nch = np.int64(p[A_NCH])
    yi = AS_Y
    ui = AS_Y + nch
    if fresh != 0:
        s[AS_SINCE] = 0.0
        lo = p[A_DAC_LO]
        k = (p[A_DAC_HI] - lo) / p[A_CODE_MAX]
        for c in range(nch):
            s[ui + c] = p[A_GAIN] * (lo + k * codes[c])
    else:
        s[AS_SINCE] += 1.0
        if s[AS_SINCE] >= p[A_WD_TICKS]:
            s[AS_TRIPPED] = 1.0
    tripped = s[AS_TRIPPED] != 0.0
    a = p[A_ALPHA]
    ds = p[A_SLEW_STEP]
    rail = p[A_RAIL]
    for c in range(nch):
        y = s[yi + c]
        if tripped:
            d = -y
            if d < -p[A_WD_STEP]:
                d = -p[A_WD_STEP]
        else:
            d = a * (s[ui + c] - y)
            if d > ds:
                d = ds
            elif d < -ds:
                d = -ds
        y += d
        if y > rail:
            y = rail
        elif y < 0.0:
            y = 0.0
        s[yi + c] = y
        out[c] = y
    return 1 if tripped else 0
