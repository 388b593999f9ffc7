"""Drive synthesis: commanded wrench -> flapping waveform volts -> DAC codes, every tick.

The controller's output ``w = (T_c, tau_x, tau_y, tau_z)`` (T_c in m/s^2, torques in
N m) leaves the runtime as what the hardware takes: the bias and the two signal
voltages of docs/drive_signals.md, quantized to DAC codes through the amplifier gain.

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
5. per-tick slew limit, rail clamp [0, bias], then DAC codes.

Steps 4 and 5 are the waveform itself, ``drivers.dac.waveform.synth_sample``: the one
function that makes drive samples, which the CAN amplifier board's simulation
(``firmware_sim.can_board``) calls too. The parameter array starts with its block
(``P_NPER`` .. ``P_CODE_MAX`` are ``WF_*``), and the state array with the words a
parameter backend is sent (``S_VAMP`` .. ``S_UY``, ``S_TGT_*``, ``S_BIAS``).

The returned flag word says which clamp acted (``SAT_*`` bits); the controller must
not adapt while it is non-zero.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numba import njit

from drivers.dac import waveform as WF
from drivers.dac.waveform import synth_sample
from hil.config import require, section

# ---- channels (DAC order) --------------------------------------------------------
CH_BIAS = WF.CH_BIAS
CH_LEFT = WF.CH_LEFT
CH_RIGHT = WF.CH_RIGHT
N_CH = WF.N_CH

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
SAT_RAIL = WF.WF_RAIL  # (1 << 9) a signal clipped to [0, bias]
SAT_SLEW = WF.WF_SLEW  # (1 << 10) a channel slew-limited this tick
SAT_BIAS = 1 << 11  # bias not at full (ramping or off): drive is not what was asked
SAT_NONFINITE = 1 << 12  # non-finite command replaced by zero
SAT_DAC = WF.WF_DAC  # (1 << 13) a code clipped to the DAC range
SAT_ANY = (1 << 14) - 1  # any of them: the controller must not adapt this tick

# ---- parameter array: the waveform's block (drivers.dac.waveform) first ---------------
P_NPER = WF.WF_NPER  # ticks per wingbeat (integer valued)
P_VB = WF.WF_VB  # full bias voltage
P_SLEW_TICK = WF.WF_SLEW_TICK  # volts per tick
P_GAIN = WF.WF_GAIN  # amplifier V/V
P_DAC_LO = WF.WF_DAC_LO
P_DAC_HI = WF.WF_DAC_HI
P_CODE_MAX = WF.WF_CODE_MAX
P_DT = WF.WF_LEN
P_C_T = WF.WF_LEN + 1
P_C_R = WF.WF_LEN + 2
P_C_P = WF.WF_LEN + 3
P_C_Y = WF.WF_LEN + 4
P_MASS = WF.WF_LEN + 5
P_T_MAX = WF.WF_LEN + 6
P_TAU_MAX_X = WF.WF_LEN + 7
P_TAU_MAX_Y = WF.WF_LEN + 8
P_TAU_MAX_Z = WF.WF_LEN + 9
P_GAMMA_FLOOR = WF.WF_LEN + 10
P_UR_MAX = WF.WF_LEN + 11
P_UP_MAX = WF.WF_LEN + 12  # volts
P_UY_MAX = WF.WF_LEN + 13
P_VAMP_MAX = WF.WF_LEN + 14
P_BIAS_UP_TICK = WF.WF_LEN + 15  # volts per tick
P_BIAS_DOWN_TICK = WF.WF_LEN + 16
P_SMOOTH = WF.WF_LEN + 17  # 0: latch at wingbeat boundaries; else first-order coefficient
P_LEN = WF.WF_LEN + 18

# ---- state array: the waveform state's words (drivers.dac.waveform) first -------------
S_VAMP = WF.WS_ACTIVE  # active waveform parameters
S_UR = WF.WS_ACTIVE + 1
S_UP = WF.WS_ACTIVE + 2
S_UY = WF.WS_ACTIVE + 3
S_TGT_VAMP = WF.WS_TARGET  # targets from the latest command
S_TGT_UR = WF.WS_TARGET + 1
S_TGT_UP = WF.WS_TARGET + 2
S_TGT_UY = WF.WS_TARGET + 3
S_BIAS = WF.WS_BIAS  # bias level, volts
S_V_BIAS = 9  # last output volts per channel (amplifier output)
S_V_LEFT = 10
S_V_RIGHT = 11
S_LEN = 12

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
        """From a full loaded config (``sim``, ``robot``, ``drive``, ``amplifier``, ``dac``).

        A missing key is a ``ConfigError`` naming it (defaults: configs/default.toml).
        """
        d, a, q = section(cfg, "drive"), section(cfg, "amplifier"), section(cfg, "dac")
        robot = section(cfg, "robot")
        dt = float(require(cfg, "sim.dt_s"))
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
        WF.pack_params(p, self.period_ticks, self.bias_V, self.slew_V_per_s * self.dt,
                       self.gain, self.dac_range_V, self.dac_bits)
        p[P_DT] = self.dt
        p[P_C_T], p[P_C_R], p[P_C_P], p[P_C_Y] = self.c_T, self.c_r, self.c_p, self.c_y
        p[P_MASS] = self.mass_kg
        p[P_T_MAX] = self.thrust_max
        p[P_TAU_MAX_X], p[P_TAU_MAX_Y], p[P_TAU_MAX_Z] = self.torque_max
        p[P_GAMMA_FLOOR] = self.gamma_floor
        p[P_UR_MAX], p[P_UP_MAX], p[P_UY_MAX] = self.u_roll_max, self.u_pitch_max_V, self.u_yaw_max
        p[P_VAMP_MAX] = self.amp_max_V
        p[P_BIAS_UP_TICK] = self.bias_V / self.bias_ramp_up_s * self.dt
        p[P_BIAS_DOWN_TICK] = self.bias_V / self.bias_ramp_down_s * self.dt
        p[P_SMOOTH] = (
            0.0 if self.update == "wingbeat" else 1.0 - math.exp(-self.dt / self.smooth_tau_s)
        )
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
    # 4.-5. the waveform at phase i scaled by the bias level, slew limit, rails [0, bias],
    # DAC codes: the one waveform (drivers.dac.waveform), the CAN board's too
    f, vl, vr, cb, cl, cr = synth_sample(p, i, b, s[S_VAMP], s[S_UR], s[S_UP], s[S_UY],
                                         s[S_V_LEFT], s[S_V_RIGHT])
    s[S_V_BIAS] = b
    s[S_V_LEFT] = vl
    s[S_V_RIGHT] = vr
    volts[CH_BIAS] = b
    volts[CH_LEFT] = vl
    volts[CH_RIGHT] = vr
    codes[CH_BIAS] = cb
    codes[CH_LEFT] = cl
    codes[CH_RIGHT] = cr
    return flags | f
