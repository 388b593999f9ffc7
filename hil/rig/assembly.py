"""Every array of one flight, built once from config + flight + initial estimates.

Split the way the rig is split: ``build_runtime`` is what the target computer holds
(parser state, estimator, controller, safety, drive synthesis), ``build_world`` what
physics holds (plant, Vicon emulator, amplifier, the robot's actuators). Lockstep
builds both in one process; real time builds them in two; replay rebuilds the
runtime alone and must reach the same state bit for bit, so all of it lives here.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from drivers.dac import ring as dac_ring
from drivers.dac.drive_signal import ACT_VOLTS, ACT_WRENCH, DriveParams
from drivers.dac.waveform import N_PARAMS, new_param_ring
from drivers.mocap import vicon_wire
from firmware_sim.actuation import (
    actuation_params_from_config,
    actuation_step,
    init_actuation_state,
)
from firmware_sim.amplifier import amp_step, amplifier_params_from_config, init_amplifier_state
from firmware_sim.faults import WorldFaults
from firmware_sim.plant import PX_N, PX_POS, PX_R, RobotUnknowns, plant_init, plant_params
from firmware_sim.safe_monitor import safe_monitor_new
from firmware_sim.stages import World, world_bundle
from firmware_sim.vicon_emulator import emulator_from_config
from hil.core.config import ConfigError, RigConfig
from hil.core.overload import overload_from_config
from hil.core.rng import new_stream
from hil.rig.lockstep_stages import LockstepWorld
from hil.rig.loop_stages import new_replay_record
from hil.runtime.control.layout import CD_N, CS_LAST_TC, CW_N, controller_params, controller_state
from hil.runtime.drive import S_BIAS, drive_tick, init_drive_state
from hil.runtime.estimator import ES_N, estimator_params, estimator_reset, estimator_state
from hil.runtime.flight import Flight
from hil.runtime.gap_bridge import gap_params, gap_state
from hil.runtime.predictor import (
    predictor_history,
    predictor_params,
    predictor_seed,
    predictor_state,
)
from hil.runtime.safety import safety_params, safety_state
from hil.runtime.tick import POSE_N, RT_FRAME, RT_N, TRUTH_POS, TRUTH_R, runtime_preroll

# The runtime logs the true position and z-axis from the state vector it is handed
# (``runtime_tick``'s ``px_log``); lockstep hands it the plant's. The two layouts are
# declared on their own sides of the layer line and must agree here, where they meet.
if (PX_POS, PX_R) != (TRUTH_POS, TRUTH_R):
    raise ImportError(f"plant state layout (PX_POS={PX_POS}, PX_R={PX_R}) differs from the "
                      f"runtime log's (TRUTH_POS={TRUTH_POS}, TRUTH_R={TRUTH_R})")

PREROLL_WINGBEATS = 4
STREAM_FAULTS = 40  # hil.core.rng stream of the injected bad datagrams
MAX_RECORDED_DATAGRAMS = 100_000


def actuator_mode(cfg: RigConfig) -> int:
    return ACT_VOLTS if cfg["sim"]["actuators"] == "volts" else ACT_WRENCH


def _hover_wrench(cfg: RigConfig, estimates: dict | None) -> np.ndarray:
    t_o = estimates["thrust_offset_m_s2"] if estimates else 0.0
    return np.array([cfg["robot"]["gravity_m_s2"] + t_o, 0.0, 0.0, 0.0])


MAX_LOG_BYTES = 4 << 30  # the per-tick log of one flight (a 60 s flight's is 190 MB)


def flight_ticks(cfg: RigConfig, flight: Flight, duration_s: float | None = None) -> int:
    """The ticks of ``flight`` (for ``duration_s``, else its own length), refused
    (ConfigError, one line) when that is not a finite positive time, outlasts the
    supervisor's safety.max_flight_s, would need a per-tick log larger than this
    machine should hold, or starts in the air under ``sim.start = "ground"``."""
    from hil.runtime.flightlog import LOG_N

    sim_s = flight.duration_s if duration_s is None else float(duration_s)
    what = "--duration" if duration_s is not None else "flight duration"
    limit = float(cfg["safety"]["max_flight_s"])
    if not (math.isfinite(sim_s) and sim_s > 0):
        raise ConfigError(what, f"must be a finite time > 0 s, got {sim_s}")
    if sim_s > limit:  # not even a second past it: the cut-off would end the flight there
        raise ConfigError(what, f"{sim_s:g} s outlasts safety.max_flight_s = {limit:g} s "
                          f"(the supervisor would cut it off; raise that key to fly longer)")
    starts_on_ground(cfg, flight)  # a ground start must be a take-off (refused otherwise)
    n = int(round(sim_s / float(cfg["sim"]["dt_s"])))
    if n * LOG_N * 8 > MAX_LOG_BYTES:
        raise ConfigError(what, f"{sim_s:g} s needs a {n * LOG_N * 8 / 2**30:.1f} GiB "
                          f"per-tick log (at most {MAX_LOG_BYTES / 2**30:.0f} GiB)")
    return max(n, 1)


def flight_time_limit_s(flight: Flight, duration_s: float | None = None) -> float:
    """The max-flight-time cut-off of one flight: one second past what was asked for
    (the flight file's length, or a longer ``--duration`` that holds the last waypoint);
    never beyond ``safety.max_flight_s`` (applied in ``safety_params``)."""
    asked = flight.duration_s if duration_s is None else max(flight.duration_s, duration_s)
    return float(asked) + 1.0


def starts_on_ground(cfg: RigConfig, flight: Flight) -> bool:
    """A take-off flight starts on the floor; so does any flight under ``sim.start =
    "ground"``, which must then be one (an airborne first waypoint would drop the robot
    from there: refused with the fix)."""
    if flight.take_off:
        return True
    if cfg["sim"]["start"] == "ground":
        z = float(flight.start[2])
        if z > 0.0:
            raise ConfigError("sim.start", f"flight '{flight.name}' starts in the air "
                              f"(z = {z:.3f} m) but sim.start = \"ground\": give the flight "
                              "take_off = true, or fly it with sim.start = \"airborne\"")
        return True
    return False


def build_runtime(cfg: RigConfig, flight: Flight, estimates: dict | None, ring: np.ndarray,
                  pring: np.ndarray | None = None, duration_s: float | None = None) -> dict:
    """The target side at t = 0: airborne at the first waypoint, level, trimmed to hover.

    ``ring`` is the DAC driver's output ring the tick writes; ``pring`` its parameter
    ring if it has one (``DacDriver.param_buf``: a backend whose board synthesises the
    waveform itself), else a ring that never publishes.
    """
    dt = cfg["sim"]["dt_s"]
    vic = cfg["vicon"]
    start = np.asarray(flight.start, dtype=np.float64)
    pose = np.zeros(POSE_N)
    pose[0:3] = start
    pose[3:12] = np.eye(3).ravel()
    fs = estimator_state()
    estimator_reset(fs, pose[0:3], pose[3:12])
    cs = controller_state(estimates)
    hover = _hover_wrench(cfg, estimates)
    ground = starts_on_ground(cfg, flight)
    cs[CS_LAST_TC] = 0.0 if ground else hover[0]  # airborne: trimmed to hover
    rt = np.zeros(RT_N, np.int64)
    rt[RT_FRAME] = -1
    drive = DriveParams.from_config(cfg)
    r = dict(
        dt=dt, mode=actuator_mode(cfg), drive=drive,
        dgram=np.zeros(max(2048, int(vic["block_size"])), np.uint8),
        want=vicon_wire.name_bytes(vic["object"]),
        vstate=vicon_wire.new_state(int(vic["frame_window"]), bool(vic["repeat_is_stale"])),
        pos_bound=float(vic["pos_bound_m"]), vcount=vicon_wire.new_counters(), pose=pose,
        rt=rt, fp=estimator_params(cfg, dt), fs=fs, est=np.zeros(ES_N),
        coef=np.ascontiguousarray(flight.coef), knots=np.ascontiguousarray(flight.knots),
        ref=np.zeros((5, 3)), cp=controller_params(cfg, dt), cs=cs, cwork=np.zeros(CW_N),
        wrench=np.zeros(4), diag=np.zeros(CD_N),
        sp=safety_params(cfg, dt, flight_time_limit_s(flight, duration_s), flight.land_from_s),
        ss=safety_state(),
        k_start=0,
        dp=drive.to_array(), dstate=init_drive_state(), volts=np.zeros(3),
        codes=np.zeros(3, np.int64), ring=ring,
        pring=new_param_ring(0) if pring is None else pring, praw=np.zeros(N_PARAMS, np.int64),
        lp=predictor_params(cfg, dt), lps=predictor_state(), lhist=predictor_history(),
        est_p=np.zeros(ES_N), ref_p=np.zeros((5, 3)),
        gp=gap_params(cfg, dt), gs=gap_state(), gpose=np.zeros(POSE_N),
    )
    predictor_seed(r["lp"], r["lps"], r["lhist"], cs[CS_LAST_TC])
    if r["mode"] == ACT_VOLTS and not ground:
        # simulation-only airborne start: bias already up, the waveform flapping at hover
        r["dstate"][S_BIAS] = drive.bias_V
        runtime_preroll(PREROLL_WINGBEATS * drive.period_ticks, r["dp"], r["dstate"], hover,
                        r["volts"], r["codes"])
    return r


@njit(cache=True)
def world_preroll(n: int, dp: np.ndarray, dstate: np.ndarray, wrench: np.ndarray,
                  volts: np.ndarray, codes: np.ndarray, W: World) -> None:
    """Fill the amplifier's and the actuators' per-wingbeat windows with hover flapping.

    The world does this with its own copy of the drive, so a simulated flight that
    starts in the air does not first drop for a wingbeat, in lockstep or in its own
    process alike.
    """
    for k in range(n):
        drive_tick(dp, dstate, wrench, k, 1, volts, codes)
        amp_step(W.ap, W.ast, codes, 1, W.vamp)
        actuation_step(W.actp, W.acts, W.vamp, k, W.u, W.rec)


def build_world(cfg: RigConfig, flight: Flight, unknowns: RobotUnknowns, estimates: dict | None,
                world_ring: np.ndarray) -> dict:
    """The physics side at t = 0: the robot hovering at the first waypoint.

    ``world_ring`` is the ring the world reads the DAC codes from.
    """
    g = cfg["robot"]["gravity_m_s2"]
    start = np.asarray(flight.start, dtype=np.float64)
    ground = starts_on_ground(cfg, flight)
    w = dict(
        pp=plant_params(cfg, unknowns), px=plant_init(start, 0.0 if ground else g),
        pwork=np.zeros((5, PX_N)),
        u=np.zeros(4), emu=emulator_from_config(cfg["vicon"], int(cfg["sim"]["seed"])),
        epos=np.zeros((1, 3)), erot=np.zeros((1, 3, 3)), evis=np.ones(1, np.bool_),
        wclock=np.zeros(2), world_ring=world_ring, cursor=dac_ring.new_cursor(),
        got=np.zeros(3, np.int64), got2=np.zeros(3, np.int64), ap=amplifier_params_from_config(cfg),
        ast=init_amplifier_state(3), vamp=np.zeros(3), actp=actuation_params_from_config(cfg),
        rec=np.zeros(5),
    )
    w["acts"] = init_actuation_state(w["actp"])
    if actuator_mode(cfg) == ACT_VOLTS and not ground:
        drive = DriveParams.from_config(cfg)
        dstate = init_drive_state()
        dstate[S_BIAS] = drive.bias_V
        world_preroll(PREROLL_WINGBEATS * drive.period_ticks, drive.to_array(), dstate,
                      _hover_wrench(cfg, estimates), np.zeros(3), np.zeros(3, np.int64),
                      world_bundle(w, np.zeros(1, np.uint8)))
    return w


def lockstep_world(cfg: RigConfig, w: dict, dgram: np.ndarray, sched: np.ndarray,
                   record_datagrams: int = 0, pause_tolerance_s: float = 0.0) -> LockstepWorld:
    """``build_world``'s arrays ``w`` as the loop's in-process world stage, emitting into
    the runtime's datagram buffer ``dgram``; ``sched`` the injected faults. Lockstep
    flights and the lockstep daemon both build it here, so they fly the same world.
    ``record_datagrams`` (at most 100000) sizes its record of the accepted datagrams;
    ``pause_tolerance_s`` the backend's (the overload rule judges an injected stall)."""
    faults = WorldFaults(sched, new_stream(int(cfg["sim"]["seed"]), STREAM_FAULTS),
                         np.zeros(512, np.uint8), np.zeros(3), np.zeros(3))
    n_rec = min(max(0, int(record_datagrams)), MAX_RECORDED_DATAGRAMS)
    return LockstepWorld(world_bundle(w, dgram), w["emu"], faults, safe_monitor_new(),
                         overload_from_config(cfg, pause_tolerance_s),
                         int(round(cfg["sim"]["dt_s"] * 1e9)),
                         float(cfg["safety"]["outputs_safe_V"]),
                         new_replay_record(n_rec, dgram.shape[0], 0))
