"""The drive waveform: the contract between the runtime and the DAC/amplifier hardware.

One compiled function, :func:`synth_sample`, makes every drive sample there is. The
runtime's drive synthesis (``hil.runtime.drive.drive_tick``: one sample per tick from the
controller's command) calls it, and so does a board that synthesises the waveform
itself from parameters sent to it (``firmware_sim.can_board``: the ``can`` backend's
amplifier board, from SETPOINT frames). So the waveform exists once, and the board's
codes are the drive's codes for the same parameters and phase, bit for bit.

One sample, at phase index ``i`` (``k mod N``, N whole ticks per wingbeat), with the
waveform parameters (V_amp, u_roll, u_pitch, u_yaw) and the bias level ``b`` in
effect (docs/drive_signals.md)::

    phi   = 2 pi i / N
    scale = b / V_b                           (the bias ramp scales the signals)
    left  = scale (V_b/2 + u_pitch + V_amp (1 + u_roll) (sin phi + u_yaw sin 2 phi))
    right = scale (V_b/2 + u_pitch + V_amp (1 - u_roll) (sin phi - u_yaw sin 2 phi))

then a per-sample slew limit against the previous sample, the rails [0, b] (rails win),
and the DAC codes of (bias, left, right) through the amplifier gain, rounded half up and
clipped to [0, code_max]. The constants come in a parameter array whose first
``WF_LEN`` words are the ``WF_*`` block below (:func:`pack_params`): the drive's and the
board's parameter arrays both start with it.

Backends whose hardware synthesises the waveform itself take its parameters instead of
samples. The runtime publishes them, exactly as in effect (float64 bit patterns, no
wire format), into the backend's *parameter ring* (``DacDriver.param_buf``, the ring
layout of :mod:`drivers.dac.ring` with 5 channels) with :func:`publish_params`; the
backend's drain encodes them for its wire. Backends that take samples hand the tick
``new_param_ring(0)``, which publishes nothing.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from drivers.dac import ring
from drivers.dac.ring import H_ARMED, H_PUB_EVERY, H_PUB_SRC, dac_write
from hil.core.fields import Layout

# ---- channels (DAC order) -----------------------------------------------------------
CHANNELS = Layout("CH_", (("bias", 1), ("left", 1), ("right", 1)))
CH_BIAS = CHANNELS.BIAS
CH_LEFT = CHANNELS.LEFT
CH_RIGHT = CHANNELS.RIGHT
N_CH = CHANNELS.size

# ---- the waveform's parameter block: the first words of the drive's (P_*) and the
# board's (BP_*) parameter arrays, whose tables start with this one ---------------------
WAVEFORM_TABLE = (
    ("nper", 1, "ticks per wingbeat (integer valued)"),
    ("vb", 1, "full bias voltage"),
    ("slew_tick", 1, "signal slew limit, volts per sample"),
    ("gain", 1, "amplifier V/V"),
    ("dac_lo", 1, "DAC range, volts"),
    ("dac_hi", 1),
    ("code_max", 1, "highest DAC code"),
)
WAVEFORM_PARAMS = Layout("WF_", WAVEFORM_TABLE)
WF_NPER = WAVEFORM_PARAMS.NPER
WF_VB = WAVEFORM_PARAMS.VB
WF_SLEW_TICK = WAVEFORM_PARAMS.SLEW_TICK
WF_GAIN = WAVEFORM_PARAMS.GAIN
WF_DAC_LO = WAVEFORM_PARAMS.DAC_LO
WF_DAC_HI = WAVEFORM_PARAMS.DAC_HI
WF_CODE_MAX = WAVEFORM_PARAMS.CODE_MAX
WF_LEN = WAVEFORM_PARAMS.size

# ---- what a sample's clamps did (bits of the drive's SAT_* flag word) -----------------
WF_RAIL = 1 << 9  # a signal clipped to [0, bias]
WF_SLEW = 1 << 10  # a channel slew-limited this sample
WF_DAC = 1 << 13  # a code clipped to the DAC range


def pack_params(p: np.ndarray, period_ticks: int, bias_V: float, slew_V_per_tick: float,
                gain: float, dac_range_V: tuple[float, float], dac_bits: int) -> np.ndarray:
    """Write the waveform's constants into ``p[0:WF_LEN]`` (the drive's and the board's)."""
    p[WF_NPER] = period_ticks
    p[WF_VB] = bias_V
    p[WF_SLEW_TICK] = slew_V_per_tick
    p[WF_GAIN] = gain
    p[WF_DAC_LO], p[WF_DAC_HI] = dac_range_V
    p[WF_CODE_MAX] = float((1 << dac_bits) - 1)
    return p


@njit(cache=True, inline="always")
def _limit(v: float, prev: float, dv: float, b: float) -> tuple[float, int]:
    """Slew limit ``v`` to ``prev`` +- ``dv``, then rails [0, b] (rails win)."""
    flags = 0
    if v > prev + dv:
        v = prev + dv
        flags |= WF_SLEW
    elif v < prev - dv:
        v = prev - dv
        flags |= WF_SLEW
    if v > b:
        v = b
        flags |= WF_RAIL
    elif v < 0.0:
        v = 0.0
        flags |= WF_RAIL
    return v, flags


@njit(cache=True, inline="always")
def _dac_code(v: float, gain: float, lo: float, span: float, cmax: float) -> tuple[int, int]:
    """DAC code of amplifier-output volts ``v`` (round half up), WF_DAC if clipped."""
    x = math.floor((v / gain - lo) / span * cmax + 0.5)
    if x > cmax:
        return np.int64(cmax), WF_DAC
    if x < 0.0:
        return np.int64(0.0), WF_DAC
    return np.int64(x), 0


@njit(cache=True, inline="always")
def synth_sample(wp: np.ndarray, i: int, b: float, vamp: float, ur: float, up: float,
                 uy: float, prev_l: float, prev_r: float):
    """One drive sample at phase index ``i``.

    ``wp[0:WF_LEN]`` holds the waveform's constants; ``b`` is the bias level in effect,
    (``vamp``, ``ur``, ``up``, ``uy``) the waveform parameters, ``prev_l``/``prev_r`` the
    previous sample's signal volts (the slew limit's reference). Returns ``(flags,
    v_left, v_right, code_bias, code_left, code_right)``: the ``WF_*`` bits of the
    clamps that acted, the signal volts (the bias channel's volts are ``b``) and the
    three DAC codes in channel order. Scalars in, scalars out, inlined into the caller:
    no array traffic, no allocation.
    """
    n = np.int64(wp[WF_NPER])
    vb = wp[WF_VB]
    phi = 2.0 * math.pi * i / n
    s1 = math.sin(phi)
    s2 = math.sin(2.0 * phi)
    scale = b / vb
    al = vamp * (1.0 + ur)
    ar = vamp * (1.0 - ur)
    mid = 0.5 * vb + up
    dv = wp[WF_SLEW_TICK]
    vl, fl = _limit(scale * (mid + al * (s1 + uy * s2)), prev_l, dv, b)
    vr, fr = _limit(scale * (mid + ar * (s1 - uy * s2)), prev_r, dv, b)
    # DAC codes through the amplifier gain
    gain = wp[WF_GAIN]
    lo = wp[WF_DAC_LO]
    span = wp[WF_DAC_HI] - lo
    cmax = wp[WF_CODE_MAX]
    cb, f0 = _dac_code(b, gain, lo, span, cmax)
    cl, f1 = _dac_code(vl, gain, lo, span, cmax)
    cr, f2 = _dac_code(vr, gain, lo, span, cmax)
    return fl | fr | f0 | f1 | f2, vl, vr, cb, cl, cr


# ---- the waveform's parameters, for a backend whose board synthesises it ---------------
# The five values, in this order: V_amp, u_roll, u_pitch, u_yaw, bias.
N_PARAMS = 5

# The first words of a waveform state array (hil.runtime.drive's S_* layout starts so).
WAVEFORM_STATE = Layout("WS_", (
    ("active", 4, "V_amp, u_roll, u_pitch, u_yaw in effect this tick"),
    ("target", 4, "the latest command, before the drive's smoothing"),
    ("bias", 1, "the bias level, volts"),
))
WS_ACTIVE = WAVEFORM_STATE.ACTIVE
WS_TARGET = WAVEFORM_STATE.TARGET
WS_BIAS = WAVEFORM_STATE.BIAS

# A parameter ring's header words (drivers.dac.ring: H_PUB_EVERY, H_PUB_SRC) say how
# often it publishes (0: never -- backends that take samples) and which state words.
PUB_ACTIVE = WS_ACTIVE  # the parameters in effect
PUB_TARGET = WS_TARGET  # the command they are smoothed towards


@intrinsic
def _f64_bits(typingctx, x):
    """The IEEE 754 bit pattern of a float64 as an int64 (no conversion)."""
    if not isinstance(x, types.Float):
        return None
    sig = types.int64(types.float64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return sig, codegen


@intrinsic
def f64_of_bits(typingctx, x):
    """The float64 whose IEEE 754 bit pattern is the int64 ``x`` (``_f64_bits`` undone):
    how compiled code reads a parameter-ring sample."""
    if not isinstance(x, types.Integer):
        return None
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


@njit(cache=True)
def publish_params(pring: np.ndarray, s: np.ndarray, k: int, raw: np.ndarray) -> int:
    """Publish the waveform parameters of state ``s`` every ``pring[H_PUB_EVERY]`` ticks.

    Call once per tick right after the drive's tick (``s`` is its state array).
    ``pring[H_PUB_SRC]`` picks the words: PUB_ACTIVE the parameters in effect,
    PUB_TARGET the command they are smoothed towards (with the drive's ``smooth``
    update a board's own ramp over one parameter period then does the smoothing,
    instead of ramping an already smoothed, sampled value, which adds about a
    millisecond). The bias is always the level in effect. Publishes on the last tick of
    each period (``k % every == every - 1``) so the drain sends the freshest value;
    the five values go into the ring as their float64 bit patterns (``param_values``
    reads them back). ``raw`` is an int64[5] scratch. Returns the ring sequence, or -1
    when not due, when ``every`` is 0 or when the ring is disarmed (counted in its
    H_REFUSED). Never blocks, never allocates.
    """
    every = pring[H_PUB_EVERY]
    if every <= 0 or k % every != every - 1:
        return -1
    if pring[H_ARMED] == 0:
        return dac_write(pring, raw, k)  # refused and counted
    o = PUB_TARGET if pring[H_PUB_SRC] == PUB_TARGET else PUB_ACTIVE
    raw[0] = _f64_bits(s[o])
    raw[1] = _f64_bits(s[o + 1])
    raw[2] = _f64_bits(s[o + 2])
    raw[3] = _f64_bits(s[o + 3])
    raw[4] = _f64_bits(s[WS_BIAS])
    return dac_write(pring, raw, k)


def param_values(raw: np.ndarray) -> np.ndarray:
    """The five float64 values of one parameter-ring sample (a view of ``raw``)."""
    return np.asarray(raw, np.int64).view(np.float64)


def state_params(s: np.ndarray, pring: np.ndarray) -> tuple[float, ...]:
    """What :func:`publish_params` would publish from state ``s`` now (Python side)."""
    o = PUB_TARGET if pring[H_PUB_SRC] == PUB_TARGET else PUB_ACTIVE
    return (float(s[o]), float(s[o + 1]), float(s[o + 2]), float(s[o + 3]),
            float(s[WS_BIAS]))


def new_param_ring(every: int = 0, n_slots: int = 64, source: int = PUB_ACTIVE) -> np.ndarray:
    """A parameter ring (5 channels) publishing every ``every`` ticks (0: never).

    Backends that take samples hand the tick ``new_param_ring(0)``, so the publish is
    a no-op. ``source``: PUB_ACTIVE or PUB_TARGET (see ``publish_params``).
    """
    if source not in (PUB_ACTIVE, PUB_TARGET):
        raise ValueError(f"parameter source must be PUB_ACTIVE or PUB_TARGET, got {source}")
    buf = ring.new_ring(N_PARAMS, n_slots, [0] * N_PARAMS)
    buf[H_PUB_EVERY] = int(every)
    buf[H_PUB_SRC] = int(source)
    return buf
