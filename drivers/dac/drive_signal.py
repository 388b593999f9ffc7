"""The drive signals: what the runtime's drive synthesis, the simulated amplifier and
actuators, and the CAN amplifier board all agree on.

The drive synthesis (``hil.runtime.drive``) turns the controller's wrench into the bias
and the two signal voltages of docs/drive_signals.md, quantized to DAC codes through the
amplifier gain; the world (``firmware_sim.amplifier``, ``firmware_sim.actuation``) and
the CAN board's firmware (``firmware_sim.can_board``) take the same signals back. What
they share lives here, below both: the channel order, the waveform's constants
(:class:`DriveParams`, from the ``[drive]``, ``[amplifier]``, ``[dac]`` and ``[robot]``
config sections), its packed parameter array (``P_*``, which starts with the waveform's
``WF_*`` block: ``drivers.dac.waveform``, where the one waveform function lives) and the
actuator mode.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from drivers.dac import waveform as WF
from hil.core.config import RigConfig, require, section
from hil.core.fields import Layout

# ---- actuator mode: DAC codes through the amplifier, or the ideal wrench --------------
ACT_WRENCH = 0
ACT_VOLTS = 1

# ---- channels (DAC order): the waveform's (drivers.dac.waveform) ----------------------
CHANNELS = WF.CHANNELS
CH_BIAS = CHANNELS.BIAS
CH_LEFT = CHANNELS.LEFT
CH_RIGHT = CHANNELS.RIGHT
N_CH = CHANNELS.size

# ---- parameter array: the waveform's block (drivers.dac.waveform, WF_*) first ---------
DRIVE_PARAMS = Layout("P_", (
    *WF.WAVEFORM_TABLE,  # nper, vb, slew_tick, gain, dac_lo, dac_hi, code_max
    ("dt", 1),
    ("c_t", 1),
    ("c_r", 1),
    ("c_p", 1),
    ("c_y", 1),
    ("mass", 1),
    ("t_max", 1),
    ("tau_max_x", 1),
    ("tau_max_y", 1),
    ("tau_max_z", 1),
    ("gamma_floor", 1),
    ("ur_max", 1),
    ("up_max", 1, "volts"),
    ("uy_max", 1),
    ("vamp_max", 1),
    ("bias_up_tick", 1, "volts per tick"),
    ("bias_down_tick", 1),
    ("smooth", 1, "0: latch at wingbeat boundaries; else first-order coefficient per tick"),
))
P_DT = DRIVE_PARAMS.DT
P_NPER = DRIVE_PARAMS.NPER
P_VB = DRIVE_PARAMS.VB
P_C_T = DRIVE_PARAMS.C_T
P_C_R = DRIVE_PARAMS.C_R
P_C_P = DRIVE_PARAMS.C_P
P_C_Y = DRIVE_PARAMS.C_Y
P_MASS = DRIVE_PARAMS.MASS
P_T_MAX = DRIVE_PARAMS.T_MAX
P_TAU_MAX_X = DRIVE_PARAMS.TAU_MAX_X
P_TAU_MAX_Y = DRIVE_PARAMS.TAU_MAX_Y
P_TAU_MAX_Z = DRIVE_PARAMS.TAU_MAX_Z
P_GAMMA_FLOOR = DRIVE_PARAMS.GAMMA_FLOOR
P_UR_MAX = DRIVE_PARAMS.UR_MAX
P_UP_MAX = DRIVE_PARAMS.UP_MAX
P_UY_MAX = DRIVE_PARAMS.UY_MAX
P_VAMP_MAX = DRIVE_PARAMS.VAMP_MAX
P_SLEW_TICK = DRIVE_PARAMS.SLEW_TICK
P_BIAS_UP_TICK = DRIVE_PARAMS.BIAS_UP_TICK
P_BIAS_DOWN_TICK = DRIVE_PARAMS.BIAS_DOWN_TICK
P_SMOOTH = DRIVE_PARAMS.SMOOTH
P_GAIN = DRIVE_PARAMS.GAIN
P_DAC_LO = DRIVE_PARAMS.DAC_LO
P_DAC_HI = DRIVE_PARAMS.DAC_HI
P_CODE_MAX = DRIVE_PARAMS.CODE_MAX
P_LEN = DRIVE_PARAMS.size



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
    def from_config(cls, cfg: RigConfig) -> DriveParams:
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
