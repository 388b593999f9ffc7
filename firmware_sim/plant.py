"""The robot plant: 6-DOF rigid body with thrust lag, the paper's unknowns and wing drag.

Truth, not known to the controller (docs/controller.md, "Plant"):

    m r''  = m Gamma (z + eps_x x - eps_y y) + m g + F_aero
    Gamma' = gamma (T_c - T_o - Gamma)
    J w'   = tau_c + tau_o - w x J w + tau_aero
    R'     = R [w]x

``F_aero`` is the RoboBee wing drag (``b_w`` acting at ``r_w`` above the centre of
mass along z-hat, on the stroke-plane component of that point's velocity, as in
Fuller et al.), optionally with the flapping-frequency ripple of thrust and
torque that the cycle-averaged model ignores. Integrated with RK4 at the tick,
the attitude re-orthonormalised after every step.

State ``x`` (float64[PX_N]): position, velocity, R (row-major), omega (body), Gamma.
Input ``u`` (float64[4]): commanded thrust T_c (m/s^2) and body torques (N m) as
delivered by the actuators (ideal wrench stage or the voltage-level world).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from hil.core.config import RigConfig
from hil.core.fields import Layout
from hil.core.rng import new_stream, uniform
from hil.core.rotation import orthonormal_frame

# --- state layout ---------------------------------------------------------------
PLANT_STATE = Layout("PX_", (
    ("pos", 3),
    ("vel", 3),
    ("r", 9),
    ("omega", 3),
    ("gamma", 1),
))
PX_POS = PLANT_STATE.POS
PX_VEL = PLANT_STATE.VEL
PX_R = PLANT_STATE.R
PX_OMEGA = PLANT_STATE.OMEGA
PX_GAMMA = PLANT_STATE.GAMMA
PX_N = PLANT_STATE.size

GUST_SINES = 6  # per axis: log-spaced 0.3-8 Hz, amplitudes on a turbulence spectrum
STREAM_GUSTS = 3  # rng stream (of sim.seed) of the gusts' phases

# --- parameter layout -----------------------------------------------------------
PLANT_PARAMS = Layout("PP_", (
    ("mass", 1),
    ("j", 3),
    ("g", 1),
    ("gamma_lag", 1),
    ("eps_x", 1),
    ("eps_y", 1),
    ("tau_o", 3),
    ("t_o", 1),
    ("drag", 1),
    ("drag_arm", 1),
    ("flap_on", 1),
    ("flap_freq", 1),
    ("flap_thrust", 1),
    ("flap_torque", 1),
    ("ground", 1),
    ("thrust_gain", 1, "nominal / true mass: the drive's force makes this much of the "
     "acceleration the controller meant"),
    ("tether_k", 1, "the slack power tether's sideways pull toward its anchor, N/m"),
    ("tether_weight", 1, "the weight of the tether the robot carries, N"),
    ("tether_anchor", 3, "where the tether is held, m"),
    ("tether_arm", 1, "where it attaches: this far above the centre of mass along z-hat, m"),
    ("gust", 6 * 3 * GUST_SINES, "force (world x, y, z) and torque (body) gusts: "
     "amplitude, 2 pi f, phase per sine"),
))
PP_MASS = PLANT_PARAMS.MASS
PP_THRUST_GAIN = PLANT_PARAMS.THRUST_GAIN
PP_TETHER_K = PLANT_PARAMS.TETHER_K
PP_TETHER_WEIGHT = PLANT_PARAMS.TETHER_WEIGHT
PP_TETHER_ANCHOR = PLANT_PARAMS.TETHER_ANCHOR
PP_TETHER_ARM = PLANT_PARAMS.TETHER_ARM
PP_GUST = PLANT_PARAMS.GUST
PP_J = PLANT_PARAMS.J
PP_G = PLANT_PARAMS.G
PP_GAMMA_LAG = PLANT_PARAMS.GAMMA_LAG
PP_EPS_X = PLANT_PARAMS.EPS_X
PP_EPS_Y = PLANT_PARAMS.EPS_Y
PP_TAU_O = PLANT_PARAMS.TAU_O
PP_T_O = PLANT_PARAMS.T_O
PP_DRAG = PLANT_PARAMS.DRAG
PP_DRAG_ARM = PLANT_PARAMS.DRAG_ARM
PP_FLAP_ON = PLANT_PARAMS.FLAP_ON
PP_FLAP_FREQ = PLANT_PARAMS.FLAP_FREQ
PP_FLAP_THRUST = PLANT_PARAMS.FLAP_THRUST
PP_FLAP_TORQUE = PLANT_PARAMS.FLAP_TORQUE
PP_GROUND = PLANT_PARAMS.GROUND
PP_N = PLANT_PARAMS.size

# Stream ids of hil.core.rng used by the world.
STREAM_UNKNOWNS = 1
STREAM_TRUTH = 2  # the robot's true mass, inertia and thrust lag around the nominal


@dataclass(frozen=True)
class RobotUnknowns:
    """The paper's six unknowns for one robot (truth)."""

    eps_x_rad: float
    eps_y_rad: float
    torque_offset_N_m: tuple[float, float, float]
    thrust_offset_m_s2: float

    def as_dict(self) -> dict[str, object]:
        return {
            "thrust_offset_m_s2": self.thrust_offset_m_s2,
            "eps_x_rad": self.eps_x_rad,
            "eps_y_rad": self.eps_y_rad,
            "torque_offset_N_m": list(self.torque_offset_N_m),
        }


def draw_unknowns(cfg: RigConfig, robot_seed: int) -> RobotUnknowns:
    """Per-robot fabrication errors of realistic size, reproducible from ``robot_seed``."""
    draw = cfg["robot"]["unknowns_draw"]
    s = new_stream(robot_seed, STREAM_UNKNOWNS)

    def sym(bound: float) -> float:
        return (2.0 * uniform(s) - 1.0) * bound

    eps_x = sym(draw["eps_max_rad"])
    eps_y = sym(draw["eps_max_rad"])
    lo, hi = draw["torque_offset_frac"]
    taus = []
    for tmax in cfg["robot"]["torque_max_N_m"]:
        mag = (lo + (hi - lo) * uniform(s)) * tmax
        taus.append(mag if uniform(s) < 0.5 else -mag)
    t_o = sym(draw["thrust_offset_max_m_s2"])
    return RobotUnknowns(eps_x, eps_y, (taus[0], taus[1], taus[2]), t_o)


def unknowns_from_config(cfg: RigConfig) -> RobotUnknowns:
    """The unknowns written in ``[robot.unknowns]``, or drawn from ``sim.robot_seed``."""
    if cfg["robot"]["unknowns_from"] == "config":
        u = cfg["robot"]["unknowns"]
        tau = u["torque_offset_N_m"]
        return RobotUnknowns(u["eps_x_rad"], u["eps_y_rad"], (tau[0], tau[1], tau[2]),
                             u["thrust_offset_m_s2"])
    return draw_unknowns(cfg, int(cfg["sim"]["robot_seed"]))


def true_scales(cfg: RigConfig) -> dict[str, Any]:
    """The simulated robot's true mass, inertia and thrust lag as multiples of the
    controller's nominal ``[robot]``: ``[plant.truth]``'s fixed scales times a per-robot
    draw (uniform within +-``*_draw_frac``, from ``sim.robot_seed``; a 0 fraction draws
    nothing, so a robot the controller knows exactly stays bit-identical)."""
    t = cfg["plant"]["truth"]
    s = new_stream(int(cfg["sim"]["robot_seed"]), STREAM_TRUTH)

    def drawn(frac: float) -> float:
        u = 2.0 * uniform(s) - 1.0  # always drawn: each key keeps its place in the stream
        return 1.0 + u * frac if frac > 0.0 else 1.0

    mass = float(t["mass_scale"]) * drawn(float(t["mass_draw_frac"]))
    inertia = [float(a) * drawn(float(t["inertia_draw_frac"])) for a in t["inertia_scale"]]
    lag = float(t["thrust_lag_scale"]) * drawn(float(t["thrust_lag_draw_frac"]))
    return {"mass": mass, "inertia": inertia, "thrust_lag": lag}


def plant_params(cfg: RigConfig, unknowns: RobotUnknowns) -> np.ndarray:
    """Pack the plant's true parameters for compiled code: the controller's nominal
    robot times ``true_scales``, the unknowns, the unmodelled terms."""
    r, pl = cfg["robot"], cfg["plant"]
    sc = true_scales(cfg)
    p = np.zeros(PP_N)
    p[PP_MASS] = r["mass_kg"] * sc["mass"]
    # the drive makes the force the nominal robot needs: a heavier one accelerates less
    p[PP_THRUST_GAIN] = 1.0 / sc["mass"]
    p[PP_J:PP_J + 3] = [j * f for j, f in zip(r["inertia_kg_m2"], sc["inertia"], strict=True)]
    p[PP_G] = r["gravity_m_s2"]
    p[PP_GAMMA_LAG] = r["thrust_lag_per_s"] * sc["thrust_lag"]
    p[PP_EPS_X] = unknowns.eps_x_rad
    p[PP_EPS_Y] = unknowns.eps_y_rad
    p[PP_TAU_O:PP_TAU_O + 3] = unknowns.torque_offset_N_m
    p[PP_T_O] = unknowns.thrust_offset_m_s2
    p[PP_DRAG] = pl["drag_N_s_m"]
    p[PP_DRAG_ARM] = pl["drag_arm_m"]
    p[PP_FLAP_ON] = 1.0 if pl["flap_oscillation"] else 0.0
    p[PP_FLAP_FREQ] = pl["flap_freq_hz"]
    p[PP_FLAP_THRUST] = pl["flap_thrust_ripple"]
    p[PP_FLAP_TORQUE] = pl["flap_torque_ripple_N_m"]
    p[PP_GROUND] = 1.0 if pl["ground"] else 0.0
    te = pl["tether"]
    p[PP_TETHER_K] = te["stiffness_N_m"]
    p[PP_TETHER_WEIGHT] = te["weight_N"]
    p[PP_TETHER_ANCHOR:PP_TETHER_ANCHOR + 3] = te["anchor_m"]
    p[PP_TETHER_ARM] = te["arm_m"]
    p[PP_GUST:PP_GUST + 6 * 3 * GUST_SINES] = gust_table(cfg)
    return p


def gust_table(cfg: RigConfig) -> np.ndarray:
    """Turbulent air as a sum of sines per axis (stateless, so lockstep and the world
    process agree bit for bit): ``GUST_SINES`` log-spaced 0.3-8 Hz, amplitudes falling
    as f^(-5/6) (a Kolmogorov velocity spectrum) scaled to the configured RMS, phases
    drawn from ``sim.seed``. Rows: force x, y, z (world, N), torque x, y, z (body, N m)."""
    g = cfg["plant"]["gusts"]
    f = np.geomspace(0.3, 8.0, GUST_SINES)
    shape = f ** (-5.0 / 6.0)
    shape = shape / np.sqrt(0.5 * np.sum(shape**2))  # unit RMS of the sum
    s = new_stream(int(cfg["sim"]["seed"]), STREAM_GUSTS)
    out = np.zeros((6, 3, GUST_SINES))
    for axis in range(6):
        rms = float(g["force_rms_N"] if axis < 3 else g["torque_rms_N_m"])
        for i in range(GUST_SINES):
            out[axis, 0, i] = rms * shape[i]
            out[axis, 1, i] = 2.0 * np.pi * f[i]
            out[axis, 2, i] = 2.0 * np.pi * uniform(s)
    return out.ravel()


@njit(cache=True)
def _gust(p: np.ndarray, axis: int, t: float) -> float:
    base = PP_GUST + axis * 3 * GUST_SINES
    v = 0.0
    for i in range(GUST_SINES):
        a = p[base + i]
        if a != 0.0:
            v += a * np.sin(p[base + GUST_SINES + i] * t + p[base + 2 * GUST_SINES + i])
    return v


def plant_init(position: np.ndarray, gamma: float) -> np.ndarray:
    """Level, at rest at ``position``, with the thrust state at ``gamma``."""
    x = np.zeros(PX_N)
    x[PX_POS:PX_POS + 3] = position
    x[PX_R + 0] = 1.0
    x[PX_R + 4] = 1.0
    x[PX_R + 8] = 1.0
    x[PX_GAMMA] = gamma
    return x


@njit(cache=True)
def plant_deriv(p: np.ndarray, x: np.ndarray, u: np.ndarray, t: float, dx: np.ndarray) -> None:
    """Time derivative of the plant state (writes ``dx``; no allocation)."""
    m = p[PP_MASS]
    jx, jy, jz = p[PP_J], p[PP_J + 1], p[PP_J + 2]
    ex, ey = p[PP_EPS_X], p[PP_EPS_Y]
    # body axes as columns of R (row-major storage)
    r11, r12, r13 = x[PX_R], x[PX_R + 1], x[PX_R + 2]
    r21, r22, r23 = x[PX_R + 3], x[PX_R + 4], x[PX_R + 5]
    r31, r32, r33 = x[PX_R + 6], x[PX_R + 7], x[PX_R + 8]
    wx, wy, wz = x[PX_OMEGA], x[PX_OMEGA + 1], x[PX_OMEGA + 2]
    gam = x[PX_GAMMA]

    thrust = gam * p[PP_THRUST_GAIN]
    tq_rip = 0.0
    if p[PP_FLAP_ON] > 0.0:
        ph = 2.0 * np.pi * p[PP_FLAP_FREQ] * t
        thrust = gam * (1.0 + p[PP_FLAP_THRUST] * np.sin(2.0 * ph))
        tq_rip = p[PP_FLAP_TORQUE] * np.sin(ph)
    if thrust < 0.0:
        thrust = 0.0

    # thrust along z + eps_x x - eps_y y
    fx = thrust * (r13 + ex * r11 - ey * r12)
    fy = thrust * (r23 + ex * r21 - ey * r22)
    fz = thrust * (r33 + ex * r31 - ey * r32)

    # wing drag at r_w along z-hat, on the stroke-plane velocity of that point
    bw, rw = p[PP_DRAG], p[PP_DRAG_ARM]
    tax = 0.0
    tay = 0.0
    if bw > 0.0:
        # world angular velocity w_w = R w; point velocity v + w_w x (rw z)
        wwx = r11 * wx + r12 * wy + r13 * wz
        wwy = r21 * wx + r22 * wy + r23 * wz
        wwz = r31 * wx + r32 * wy + r33 * wz
        zx, zy, zz = r13 * rw, r23 * rw, r33 * rw
        vpx = x[PX_VEL] + wwy * zz - wwz * zy
        vpy = x[PX_VEL + 1] + wwz * zx - wwx * zz
        vpz = x[PX_VEL + 2] + wwx * zy - wwy * zx
        # body-frame components; drag acts on the x, y (stroke-plane) ones
        vbx = r11 * vpx + r21 * vpy + r31 * vpz
        vby = r12 * vpx + r22 * vpy + r32 * vpz
        dbx = -bw * vbx
        dby = -bw * vby
        fx += (r11 * dbx + r12 * dby) / m
        fy += (r21 * dbx + r22 * dby) / m
        fz += (r31 * dbx + r32 * dby) / m
        # torque of a body force (dbx, dby, 0) at (0, 0, rw): rw z x F
        tax = -rw * dby
        tay = rw * dbx

    # the power tether: pulled toward its anchor, its weight carried, at its attachment
    # point above the centre of mass (a world force there: rw_t z x F in the body)
    if p[PP_TETHER_K] > 0.0 or p[PP_TETHER_WEIGHT] > 0.0:
        rt = p[PP_TETHER_ARM]
        px_ = x[PX_POS] + rt * r13
        py_ = x[PX_POS + 1] + rt * r23
        k = p[PP_TETHER_K]
        tfx = k * (p[PP_TETHER_ANCHOR] - px_)
        tfy = k * (p[PP_TETHER_ANCHOR + 1] - py_)
        tfz = -p[PP_TETHER_WEIGHT]  # slack: it pulls sideways, and hangs
        fx += tfx / m
        fy += tfy / m
        fz += tfz / m
        bfx = r11 * tfx + r21 * tfy + r31 * tfz  # the force in the body frame
        bfy = r12 * tfx + r22 * tfy + r32 * tfz
        tax += -rt * bfy
        tay += rt * bfx
    gtx = 0.0
    gty = 0.0
    gtz = 0.0
    if p[PP_GUST] != 0.0 or p[PP_GUST + 3 * 3 * GUST_SINES] != 0.0:
        fx += _gust(p, 0, t) / m
        fy += _gust(p, 1, t) / m
        fz += _gust(p, 2, t) / m
        gtx = _gust(p, 3, t)
        gty = _gust(p, 4, t)
        gtz = _gust(p, 5, t)

    dx[PX_POS] = x[PX_VEL]
    dx[PX_POS + 1] = x[PX_VEL + 1]
    dx[PX_POS + 2] = x[PX_VEL + 2]
    dx[PX_VEL] = fx
    dx[PX_VEL + 1] = fy
    dx[PX_VEL + 2] = fz - p[PP_G]

    # Euler: J w' = tau - w x J w
    tx = u[1] + p[PP_TAU_O] + tax + tq_rip + gtx
    ty = u[2] + p[PP_TAU_O + 1] + tay + gty
    tz = u[3] + p[PP_TAU_O + 2] + gtz
    dx[PX_OMEGA] = (tx - (wy * jz * wz - wz * jy * wy)) / jx
    dx[PX_OMEGA + 1] = (ty - (wz * jx * wx - wx * jz * wz)) / jy
    dx[PX_OMEGA + 2] = (tz - (wx * jy * wy - wy * jx * wx)) / jz

    # R' = R [w]x ; row i: (R_i2 wz - R_i3 wy, R_i3 wx - R_i1 wz, R_i1 wy - R_i2 wx)
    for i in range(3):
        a = x[PX_R + 3 * i]
        b = x[PX_R + 3 * i + 1]
        c = x[PX_R + 3 * i + 2]
        dx[PX_R + 3 * i] = b * wz - c * wy
        dx[PX_R + 3 * i + 1] = c * wx - a * wz
        dx[PX_R + 3 * i + 2] = a * wy - b * wx

    t_in = u[0] - p[PP_T_O]
    if t_in < 0.0:
        t_in = 0.0
    dx[PX_GAMMA] = p[PP_GAMMA_LAG] * (t_in - gam)


@njit(cache=True)
def orthonormalize(x: np.ndarray) -> None:
    """Project R back onto SO(3) (Gram-Schmidt on the columns, z-hat first)."""
    xx, xy, xz, yx, yy, yz, zx, zy, zz = orthonormal_frame(
        x[PX_R + 2], x[PX_R + 5], x[PX_R + 8], x[PX_R], x[PX_R + 3], x[PX_R + 6])
    x[PX_R], x[PX_R + 1], x[PX_R + 2] = xx, yx, zx
    x[PX_R + 3], x[PX_R + 4], x[PX_R + 5] = xy, yy, zy
    x[PX_R + 6], x[PX_R + 7], x[PX_R + 8] = xz, yz, zz


@njit(cache=True)
def plant_step(p: np.ndarray, x: np.ndarray, u: np.ndarray, t: float, dt: float,
               work: np.ndarray) -> None:
    """Advance the plant by ``dt`` with RK4 (``work`` is float64[5, PX_N] scratch).

    On the pad (ground contact on, z <= 0 at the start of the step) the ground holds the
    body: a step that ends still in contact keeps the attitude and the x/y position it
    began with. Zeroing the velocities alone is not enough: inside the step the torque
    and force offsets still turn and slide the body by a*dt^2/2, which accumulates
    (~0.5 deg/s of roll and yaw on a robot left idle).
    """
    k1, k2, k3, k4, xt = work[0], work[1], work[2], work[3], work[4]
    n = x.shape[0]
    # what the ground holds, restored below if the step starts and ends in contact
    on_pad = p[PP_GROUND] > 0.0 and x[PX_POS + 2] <= 0.0
    r0, r1, r2 = x[PX_R], x[PX_R + 1], x[PX_R + 2]
    r3, r4, r5 = x[PX_R + 3], x[PX_R + 4], x[PX_R + 5]
    r6, r7, r8 = x[PX_R + 6], x[PX_R + 7], x[PX_R + 8]
    px0, py0 = x[PX_POS], x[PX_POS + 1]
    plant_deriv(p, x, u, t, k1)
    for i in range(n):
        xt[i] = x[i] + 0.5 * dt * k1[i]
    plant_deriv(p, xt, u, t + 0.5 * dt, k2)
    for i in range(n):
        xt[i] = x[i] + 0.5 * dt * k2[i]
    plant_deriv(p, xt, u, t + 0.5 * dt, k3)
    for i in range(n):
        xt[i] = x[i] + dt * k3[i]
    plant_deriv(p, xt, u, t + dt, k4)
    for i in range(n):
        x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    orthonormalize(x)
    if p[PP_GROUND] > 0.0 and x[PX_POS + 2] < 0.0:
        # resting on the ground: no penetration, contact friction stops the body
        x[PX_POS + 2] = 0.0
        for i in range(3):
            x[PX_VEL + i] = 0.0
            x[PX_OMEGA + i] = 0.0
        if on_pad:
            x[PX_R], x[PX_R + 1], x[PX_R + 2] = r0, r1, r2
            x[PX_R + 3], x[PX_R + 4], x[PX_R + 5] = r3, r4, r5
            x[PX_R + 6], x[PX_R + 7], x[PX_R + 8] = r6, r7, r8
            x[PX_POS], x[PX_POS + 1] = px0, py0

