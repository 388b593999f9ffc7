"""Drive synthesis: commanded wrench -> flapping waveform volts -> DAC codes, every tick.

The controller's output ``w = (T_c, tau_x, tau_y, tau_z)`` (T_c in m/s^2, torques in
N m) leaves the runtime as what the hardware takes: the bias and the two signal
voltages of DRIVE_SIGNALS.md, quantized to DAC codes through the amplifier gain.

Per tick (:func:`drive_tick`, compiled, no allocation):

1. input clamps: T_c to [0, T_max], torques to +-authority, non-finite -> zero;
2. nominal inverse map ``Gamma = c_T V^2``, ``tau_x = c_r V^2 u_roll``,
   ``tau_y = c_p m Gamma u_pitch``, ``tau_z = c_y V^2 u_yaw`` (Gamma in the
   denominators floored at ``gamma_floor``), ratio clamps;
3. the new (V_amp, u_roll, u_pitch, u_yaw) take effect at the next wingbeat boundary
   (``update = wingbeat``; the sinusoids are zero there, so amplitude changes make no
   step) or are smoothed first-order (``update = smooth``);
4. the waveform at phase ``2 pi (k mod N) / N`` with N whole ticks per wingbeat (the
   phase comes from the integer tick count, f = 1/(N dt) ~ 120 Hz), scaled by the
   bias level ``b / V_b`` so signals stay inside [0, bias] while the bias ramps up
   on arm and down on disarm or cut-off;
5. rail clamp [0, bias], per-tick slew limit, then DAC codes.

The returned flag word says which clamp acted (``SAT_*`` bits); the controller must
not adapt while it is non-zero.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numba import njit

# ---- channels (DAC order) --------------------------------------------------------
CH_BIAS = 0
CH_LEFT = 1
CH_RIGHT = 2
N_CH = 3

# ---- wrench / waveform parameter indices -------------------------------------------
W_T = 0
W_TX = 1
W_TY = 2
W_TZ = 3

# ---- saturation flags ------------------------------------------------------------------
SAT_THRUST_HI = 1 << 0  # T_c above T_max
SAT_THRUST_LO = 1 << 1  # T_c below 0
SAT_TAU_X = 1 << 2  # torque beyond authority
SAT_TAU_Y = 1 << 3
SAT_TAU_Z = 1 << 4
SAT_U_ROLL = 1 << 5  # waveform ratio clamps
SAT_U_PITCH = 1 << 6
SAT_U_YAW = 1 << 7
SAT_GAMMA_FLOOR = 1 << 8  # T_c below gamma_floor with torque asked: torques scaled down
SAT_RAIL = 1 << 9  # a signal clipped to [0, bias]
SAT_SLEW = 1 << 10  # a channel slew-limited this tick
SAT_BIAS = 1 << 11  # bias not at full (ramping or off): drive is not what was asked
SAT_NONFINITE = 1 << 12  # non-finite command replaced by zero
SAT_DAC = 1 << 13  # a code clipped to the DAC range
SAT_ANY = (1 << 14) - 1  # any of them: the controller must not adapt this tick

# ---- parameter array ---------------------------------------------------------------------
P_DT = 0
P_NPER = 1  # ticks per wingbeat (integer valued)
P_VB = 2  # full bias voltage
P_C_T = 3
P_C_R = 4
P_C_P = 5
P_C_Y = 6
P_MASS = 7
P_T_MAX = 8
P_TAU_MAX_X = 9
P_TAU_MAX_Y = 10
P_TAU_MAX_Z = 11
P_GAMMA_FLOOR = 12
P_UR_MAX = 13
P_UP_MAX = 14  # volts
P_UY_MAX = 15
P_VAMP_MAX = 16
P_SLEW_TICK = 17  # volts per tick
P_BIAS_UP_TICK = 18  # volts per tick
P_BIAS_DOWN_TICK = 19
P_SMOOTH = 20  # 0: latch at wingbeat boundaries; else first-order coefficient per tick
P_GAIN = 21  # amplifier V/V
P_DAC_LO = 22
P_DAC_HI = 23
P_CODE_MAX = 24
P_LEN = 25

# ---- state array ----------------------------------------------------------------------------
S_VAMP = 0  # active waveform parameters
S_UR = 1
S_UP = 2
S_UY = 3
S_TGT_VAMP = 4  # targets from the latest command
S_TGT_UR = 5
S_TGT_UP = 6
S_TGT_UY = 7
S_BIAS = 8  # bias level, volts
S_V_BIAS = 9  # last output volts per channel (amplifier output)
S_V_LEFT = 10
S_V_RIGHT = 11
S_LEN = 12

DEFAULTS: dict[str, dict[str, Any]] = {
    "drive": {
        "flap_freq_hz": 120.0,
        "bias_V": 250.0,
        "hover_amp_V": 70.0,
        "roll_ratio_at_max": 0.2,
        "pitch_offset_at_max_V": 10.0,
        "yaw_ratio_at_max": 0.08,
        "u_roll_max": 0.3,
        "u_pitch_max_V": 20.0,
        "u_yaw_max": 0.1,
        "gamma_floor_m_s2": 4.9,
        "slew_V_per_s": 1.5e5,
        "bias_ramp_up_s": 0.5,
        "bias_ramp_down_s": 0.05,
        "update": "wingbeat",
        "smooth_tau_s": 1e-3,
    },
    "amplifier": {
        "gain_V_per_V": 100.0,
        "bandwidth_hz": 3000.0,
        "slew_V_per_s": 5.0e5,
        "rail_V": 300.0,
        "watchdog_timeout_s": 0.005,
        "watchdog_ramp_V_per_s": 5.0e4,
    },
    "dac": {
        "backend": "loopback",
        "range_V": [0.0, 3.0],
        "resolution_bits": 16,
        "max_rate_hz": 10000.0,
        "ring_slots": 1024,
    },
}


def section(cfg: dict[str, Any], name: str) -> dict[str, Any]:
    """``cfg[name]`` over this module's defaults (so a config without it still works)."""
    out = dict(DEFAULTS[name])
    out.update(cfg.get(name, {}))
    return out


def period_ticks(flap_freq_hz: float, dt: float) -> int:
    """Whole ticks per wingbeat: the drive and the world both use exactly this period."""
    n = int(round(1.0 / (flap_freq_hz * dt)))
    if n < 8:
        raise ValueError(f"flapping at {flap_freq_hz} Hz leaves {n} ticks per wingbeat (< 8)")
    return n


@dataclass(frozen=True)
class DriveParams:
    """Readable drive parameters; :meth:`to_array` packs them for the compiled tick."""

    dt: float
    period_ticks: int
    bias_V: float
    c_T: float  # m/s^2 per V^2
    c_r: float  # N m per V^2
    c_p: float  # m per V  (tau_y = c_p m Gamma u_pitch)
    c_y: float  # N m per V^2
    mass_kg: float
    thrust_max: float
    torque_max: tuple[float, float, float]
    gamma_floor: float
    u_roll_max: float
    u_pitch_max_V: float
    u_yaw_max: float
    slew_V_per_s: float
    bias_ramp_up_s: float
    bias_ramp_down_s: float
    update: str
    smooth_tau_s: float
    gain: float
    dac_range_V: tuple[float, float]
    dac_bits: int

    @property
    def flap_freq_hz(self) -> float:
        """Actual flapping frequency (whole ticks per wingbeat)."""
        return 1.0 / (self.period_ticks * self.dt)

    @property
    def amp_max_V(self) -> float:
        """Amplitude at full thrust."""
        return math.sqrt(self.thrust_max / self.c_T)

    @classmethod
    def from_config(cls, cfg: dict[str, Any]) -> DriveParams:
        """From a full config dict (``sim``, ``robot``, and ``drive``/``amplifier``/``dac``)."""
        d, a, q = section(cfg, "drive"), section(cfg, "amplifier"), section(cfg, "dac")
        robot = cfg["robot"]
        dt = float(cfg["sim"]["dt_s"])
        g, m = float(robot["gravity_m_s2"]), float(robot["mass_kg"])
        tmax = [float(x) for x in robot["torque_max_N_m"]]
        v_h = float(d["hover_amp_V"])
        if d["update"] not in ("wingbeat", "smooth"):
            raise ValueError(f"drive.update must be wingbeat or smooth, got {d['update']!r}")
        p = cls(
            dt=dt,
            period_ticks=period_ticks(float(d["flap_freq_hz"]), dt),
            bias_V=float(d["bias_V"]),
            c_T=g / v_h**2,
            c_r=tmax[0] / (float(d["roll_ratio_at_max"]) * v_h**2),
            c_p=tmax[1] / (float(d["pitch_offset_at_max_V"]) * m * g),
            c_y=tmax[2] / (float(d["yaw_ratio_at_max"]) * v_h**2),
            mass_kg=m,
            thrust_max=float(robot["thrust_max_m_s2"]),
            torque_max=(tmax[0], tmax[1], tmax[2]),
            gamma_floor=float(d["gamma_floor_m_s2"]),
            u_roll_max=float(d["u_roll_max"]),
            u_pitch_max_V=float(d["u_pitch_max_V"]),
            u_yaw_max=float(d["u_yaw_max"]),
            slew_V_per_s=float(d["slew_V_per_s"]),
            bias_ramp_up_s=float(d["bias_ramp_up_s"]),
            bias_ramp_down_s=float(d["bias_ramp_down_s"]),
            update=str(d["update"]),
            smooth_tau_s=float(d["smooth_tau_s"]),
            gain=float(a["gain_V_per_V"]),
            dac_range_V=(float(q["range_V"][0]), float(q["range_V"][1])),
            dac_bits=int(q["resolution_bits"]),
        )
        p.check()
        return p

    def check(self) -> None:
        """Reject parameters the hardware cannot follow (one line naming the field)."""
        lo, hi = self.dac_range_V
        if not hi > lo:
            raise ValueError(f"dac range_V must be increasing, got {self.dac_range_V}")
        if lo > 0.0:
            raise ValueError(f"dac range_V {self.dac_range_V} cannot output 0 V (the safe value)")
        if self.bias_V / self.gain > hi:
            raise ValueError(
                f"bias {self.bias_V} V needs {self.bias_V / self.gain:.3f} V at the DAC, "
                f"outside its range {self.dac_range_V} through gain {self.gain}"
            )
        if self.amp_max_V > self.bias_V / 2:
            raise ValueError(f"amplitude at full thrust {self.amp_max_V:.1f} V > bias/2")
        for name in ("slew_V_per_s", "bias_ramp_up_s", "bias_ramp_down_s", "gamma_floor"):
            if not getattr(self, name) > 0:
                raise ValueError(f"drive {name} must be > 0")

    def check_dac(self, caps: Any) -> None:
        """Refuse a driver whose range, resolution or rate differ from what we quantize for."""
        if tuple(caps.range_v) != self.dac_range_V or caps.resolution_bits != self.dac_bits:
            raise ValueError(
                f"DAC driver is {caps.range_v} V / {caps.resolution_bits} bit, the drive "
                f"synthesis was built for {self.dac_range_V} V / {self.dac_bits} bit"
            )
        if caps.channels < N_CH:
            raise ValueError(f"DAC driver has {caps.channels} channels, the drive needs {N_CH}")
        if caps.max_rate_hz < 1.0 / self.dt - 1e-6:
            raise ValueError(f"DAC max rate {caps.max_rate_hz} Hz < tick rate {1.0 / self.dt} Hz")

    def to_array(self) -> np.ndarray:
        """The float64 parameter array indexed by the ``P_*`` constants."""
        p = np.zeros(P_LEN)
        p[P_DT] = self.dt
        p[P_NPER] = self.period_ticks
        p[P_VB] = self.bias_V
        p[P_C_T], p[P_C_R], p[P_C_P], p[P_C_Y] = self.c_T, self.c_r, self.c_p, self.c_y
        p[P_MASS] = self.mass_kg
        p[P_T_MAX] = self.thrust_max
        p[P_TAU_MAX_X], p[P_TAU_MAX_Y], p[P_TAU_MAX_Z] = self.torque_max
        p[P_GAMMA_FLOOR] = self.gamma_floor
        p[P_UR_MAX], p[P_UP_MAX], p[P_UY_MAX] = self.u_roll_max, self.u_pitch_max_V, self.u_yaw_max
        p[P_VAMP_MAX] = self.amp_max_V
        p[P_SLEW_TICK] = self.slew_V_per_s * self.dt
        p[P_BIAS_UP_TICK] = self.bias_V / self.bias_ramp_up_s * self.dt
        p[P_BIAS_DOWN_TICK] = self.bias_V / self.bias_ramp_down_s * self.dt
        p[P_SMOOTH] = (
            0.0 if self.update == "wingbeat" else 1.0 - math.exp(-self.dt / self.smooth_tau_s)
        )
        p[P_GAIN] = self.gain
        p[P_DAC_LO], p[P_DAC_HI] = self.dac_range_V
        p[P_CODE_MAX] = float((1 << self.dac_bits) - 1)
        return p

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (for the flight recorder's metadata)."""
        return asdict(self)


def init_drive_state() -> np.ndarray:
    """Drive state at power-up: bias off, all outputs 0 V, no flapping."""
    return np.zeros(S_LEN)


@njit(cache=True)
def drive_tick(
    p: np.ndarray,
    s: np.ndarray,
    w: np.ndarray,
    k: int,
    armed: int,
    volts: np.ndarray,
    codes: np.ndarray,
) -> int:
    """One tick: wrench ``w`` at tick ``k`` -> ``volts[3]`` (amplifier out) and ``codes[3]``.

    ``armed`` = 1 ramps the bias up and drives; 0 ramps it down (disarm / cut-off).
    Returns the ``SAT_*`` flag word.
    """
    flags = 0
    T = w[W_T]
    tx = w[W_TX]
    ty = w[W_TY]
    tz = w[W_TZ]
    if not (np.isfinite(T) and np.isfinite(tx) and np.isfinite(ty) and np.isfinite(tz)):
        flags |= SAT_NONFINITE
        T = 0.0
        tx = 0.0
        ty = 0.0
        tz = 0.0
    # 1. input clamps
    if T > p[P_T_MAX]:
        T = p[P_T_MAX]
        flags |= SAT_THRUST_HI
    elif T < 0.0:
        T = 0.0
        flags |= SAT_THRUST_LO
    m = p[P_TAU_MAX_X]
    if tx > m or tx < -m:
        tx = m if tx > 0 else -m
        flags |= SAT_TAU_X
    m = p[P_TAU_MAX_Y]
    if ty > m or ty < -m:
        ty = m if ty > 0 else -m
        flags |= SAT_TAU_Y
    m = p[P_TAU_MAX_Z]
    if tz > m or tz < -m:
        tz = m if tz > 0 else -m
        flags |= SAT_TAU_Z
    # 2. nominal inverse map
    c_T = p[P_C_T]
    vamp = math.sqrt(T / c_T)
    if vamp > p[P_VAMP_MAX]:
        vamp = p[P_VAMP_MAX]
    gd = T
    if gd < p[P_GAMMA_FLOOR]:
        gd = p[P_GAMMA_FLOOR]
        if tx != 0.0 or ty != 0.0 or tz != 0.0:
            flags |= SAT_GAMMA_FLOOR
    v2 = gd / c_T  # V_amp^2 used in the torque inversions
    ur = tx / (p[P_C_R] * v2)
    up = ty / (p[P_C_P] * p[P_MASS] * gd)
    uy = tz / (p[P_C_Y] * v2)
    m = p[P_UR_MAX]
    if ur > m or ur < -m:
        ur = m if ur > 0 else -m
        flags |= SAT_U_ROLL
    m = p[P_UP_MAX]
    if up > m or up < -m:
        up = m if up > 0 else -m
        flags |= SAT_U_PITCH
    m = p[P_UY_MAX]
    if uy > m or uy < -m:
        uy = m if uy > 0 else -m
        flags |= SAT_U_YAW
    s[S_TGT_VAMP] = vamp
    s[S_TGT_UR] = ur
    s[S_TGT_UP] = up
    s[S_TGT_UY] = uy
    # 3. take effect at the wingbeat boundary, or smoothed
    n = np.int64(p[P_NPER])
    i = k % n
    a = p[P_SMOOTH]
    if a == 0.0:
        if i == 0:
            s[S_VAMP] = vamp
            s[S_UR] = ur
            s[S_UP] = up
            s[S_UY] = uy
    else:
        s[S_VAMP] += a * (vamp - s[S_VAMP])
        s[S_UR] += a * (ur - s[S_UR])
        s[S_UP] += a * (up - s[S_UP])
        s[S_UY] += a * (uy - s[S_UY])
    # bias ramp
    vb = p[P_VB]
    b = s[S_BIAS]
    if armed != 0:
        b += p[P_BIAS_UP_TICK]
        if b > vb:
            b = vb
    else:
        b -= p[P_BIAS_DOWN_TICK]
        if b < 0.0:
            b = 0.0
    s[S_BIAS] = b
    if b < vb:
        flags |= SAT_BIAS
    # 4. waveform, scaled by the bias level
    phi = 2.0 * math.pi * i / n
    s1 = math.sin(phi)
    s2 = math.sin(2.0 * phi)
    scale = b / vb
    al = s[S_VAMP] * (1.0 + s[S_UR])
    ar = s[S_VAMP] * (1.0 - s[S_UR])
    mid = 0.5 * vb + s[S_UP]
    vl = scale * (mid + al * (s1 + s[S_UY] * s2))
    vr = scale * (mid + ar * (s1 - s[S_UY] * s2))
    # 5. slew limit, then rails [0, bias] (rails win)
    dv = p[P_SLEW_TICK]
    prev = s[S_V_LEFT]
    if vl > prev + dv:
        vl = prev + dv
        flags |= SAT_SLEW
    elif vl < prev - dv:
        vl = prev - dv
        flags |= SAT_SLEW
    prev = s[S_V_RIGHT]
    if vr > prev + dv:
        vr = prev + dv
        flags |= SAT_SLEW
    elif vr < prev - dv:
        vr = prev - dv
        flags |= SAT_SLEW
    if vl > b:
        vl = b
        flags |= SAT_RAIL
    elif vl < 0.0:
        vl = 0.0
        flags |= SAT_RAIL
    if vr > b:
        vr = b
        flags |= SAT_RAIL
    elif vr < 0.0:
        vr = 0.0
        flags |= SAT_RAIL
    s[S_V_BIAS] = b
    s[S_V_LEFT] = vl
    s[S_V_RIGHT] = vr
    volts[CH_BIAS] = b
    volts[CH_LEFT] = vl
    volts[CH_RIGHT] = vr
    # DAC codes through the amplifier gain
    lo = p[P_DAC_LO]
    span = p[P_DAC_HI] - lo
    cmax = p[P_CODE_MAX]
    for ch in range(3):
        x = math.floor((volts[ch] / p[P_GAIN] - lo) / span * cmax + 0.5)
        if x > cmax:
            x = cmax
            flags |= SAT_DAC
        elif x < 0.0:
            x = 0.0
            flags |= SAT_DAC
        codes[ch] = np.int64(x)
    return flags
