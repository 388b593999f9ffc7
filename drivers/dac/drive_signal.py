"""The drive signals: what the runtime's drive synthesis, the simulated amplifier and
actuators, and the CAN amplifier board all agree on.

The drive synthesis (``hil.runtime.drive``) turns the controller's wrench into the bias
and the two signal voltages of docs/drive_signals.md, quantized to DAC codes through the
amplifier gain; the world (``firmware_sim.amplifier``, ``firmware_sim.actuation``) and
the CAN board's firmware (``firmware_sim.can_board``) take the same signals back. What
they share lives here, below both: the channel order, the waveform's constants
(:class:`DriveParams`, from the ``[drive]``, ``[amplifier]``, ``[dac]`` and ``[robot]``
config sections), its packed parameter array (``P_*``) and the actuator mode.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from drivers.dac import waveform as WF
from hil.core.config import require, section

# ---- actuator mode: DAC codes through the amplifier, or the ideal wrench --------------
MODE_WRENCH = 0
MODE_VOLTS = 1

# ---- channels (DAC order): the waveform's (drivers.dac.waveform) ----------------------
CH_BIAS = WF.CH_BIAS
CH_LEFT = WF.CH_LEFT
CH_RIGHT = WF.CH_RIGHT
N_CH = WF.N_CH

# ---- parameter array: the waveform's block (drivers.dac.waveform, WF_*) first ---------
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
