"""``hil-sim``: fly the simulated robot in lockstep (deterministic, faster than real time)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drivers.dac import registry as dac_registry
from drivers.dac.registry import available as dac_backends
from hil.cli.errors import ArgumentParser, Outputs, guarded, writable
from hil.core import jsonsafe
from hil.core.config import ConfigError, RigConfig, load_config
from hil.runtime import flightlog
from hil.scope.address import ScopeUnavailable, add_scope_arguments, is_mcap, scope_address
from hil.tools import estimates_store

EPILOG = """\
examples:
  hil-sim --flight hover --estimates none --seed 1 --json out.json
  hil-sim --flight traj_1s --controller single_loop --log traj.npy
  hil-sim --flight hover --set vicon.latency_s=0.008 --set sim.robot_seed=3
  hil-sim --flight hover --dac can      # through the CAN amplifier board's simulation

The per-tick log (--log) is a structured .npy: np.load(path)["pos"] etc.
Estimates persist per robot between flights (default store: %s); use
--estimates none for a cold start that saves nothing.
"""


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="hil-sim",
        description="Fly one lockstep simulated HIL flight (plant + mocap + compiled kernel) "
        "and report RMS tracking error against the paper's Table I.",
        epilog=EPILOG % estimates_store.default_path(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--flight", default="hover",
                   help="shipped flight name (hover, hover2, traj_1s, traj_1_5s, traj_2s) "
                   "or a path to a flight TOML (default: hover)")
    p.add_argument("--duration", type=float, help="simulated seconds (default: the flight's)")
    p.add_argument("--seed", type=int, help="noise seed (default from config: sim.seed)")
    p.add_argument("--robot-seed", type=int,
                   help="draws the robot's unknown offsets (default: sim.robot_seed)")
    p.add_argument("--controller", choices=("single_loop", "cascaded"),
                   help="flight controller (default: controller.kind)")
    p.add_argument("--actuators", choices=("wrench", "volts"),
                   help="ideal wrench stage or the voltage-level drive path (default: config)")
    p.add_argument("--dac", choices=dac_backends(), metavar="NAME",
                   help="DAC backend, overrides dac.backend (%(choices)s); 'can' sends the "
                   "waveform parameters over a python-can virtual bus to the simulated "
                   "amplifier board ([can] section), which drives the world")
    p.add_argument("--estimates", default=None, metavar="none|PATH",
                   help="initial adaptive estimates: 'none' = cold start, save nothing; PATH = "
                   "load and save that file (default: the per-user store)")
    p.add_argument("--config", action="append", default=[], metavar="TOML",
                   help="rig config overlay (repeatable; keys must exist in the defaults)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key, e.g. --set vicon.latency_s=0.008")
    p.add_argument("--json", metavar="PATH", help="write the summary as JSON")
    p.add_argument("--log", metavar="PATH", help="write the per-tick log (.npy); PATH.mcap: "
                   "the flight as the scope's topics, for Foxglove and PlotJuggler (needs "
                   "the 'scope' extra)")
    p.add_argument("--plot", metavar="PATH.png",
                   help="draw the paper's Fig. 6/7 layout (needs the 'plot' extra)")
    p.add_argument("--table1", action="store_true",
                   help="fly the paper's five Table I rows with both controllers and print "
                   "our RMS beside the paper's (cold start; --json writes rows[])")
    p.add_argument("--inject", action="append", default=[], metavar="FAULT@T_S",
                   help="inject a fault at T_S seconds (repeatable): stale-pose, flood, "
                   "malformed, teleport, nan, flyaway, tilt, stall, sigterm, sigint, sigkill, "
                   "driver-error; parameters as FAULT@T:key=value (see docs/safety.md)")
    p.add_argument("--fault-matrix", action="store_true",
                   help="inject every fault class in turn into a hover and print the fault "
                   "matrix (detection condition, ticks to cut-off, outcome); --json writes it")
    p.add_argument("--seeds", type=int, default=3,
                   help="with --table1: seeds per row and controller (default 3)")
    add_scope_arguments(p, "serve the flight live, paced to the wall clock")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    return p


def _overrides(args: argparse.Namespace) -> list[str]:
    ov = list(args.set)
    if args.seed is not None:
        ov.append(f"sim.seed={args.seed}")
    if args.robot_seed is not None:
        ov.append(f"sim.robot_seed={args.robot_seed}")
    if args.controller:
        ov.append(f'controller.kind="{args.controller}"')
    if args.actuators:
        ov.append(f'sim.actuators="{args.actuators}"')
    if args.dac:
        ov.append(f'dac.backend="{args.dac}"')
    return ov


def format_summary(s: dict) -> str:
    """The human summary printed after a flight."""
    r = s["rms_cm"]
    lines = [
        f"flight {s['flight']} ({s['controller']}, {s['actuators']}), seed {s['seed']}, "
        f"robot {s['robot']} (robot seed {s['robot_seed']}), start {s['start']}",
        f"  RMS error  X {r['x']:.3f}  Y {r['y']:.3f}  Z {r['z']:.3f} cm   "
        f"max {s['max_err_cm']:.3f} cm  (window {s['eval_window_s'][0]:.2f}-"
        f"{s['eval_window_s'][1]:.2f} s)",
    ]
    if s.get("paper_rms_cm"):
        pr = s["paper_rms_cm"]
        lines.append(f"  paper      X {pr['x']:.3f}  Y {pr['y']:.3f}  Z {pr['z']:.3f} cm")
    c = s["cutoff"]
    lines.append("  cut-off    none" if c is None else
                 f"  CUT-OFF    {c['cause']} at t={c['t_s']:.4f} s")
    e, t = s["estimates"], s["truth"]
    lines.append(f"  estimates  T_o {e['thrust_offset_m_s2']:+.3f} "
                 f"(true {t['thrust_offset_m_s2']:+.3f}) m/s^2  "
                 f"eps_x {e['eps_x_rad']:+.4f} ({t['eps_x_rad']:+.4f})  "
                 f"eps_y {e['eps_y_rad']:+.4f} ({t['eps_y_rad']:+.4f}) rad")
    lines.append("             tau_o " + " ".join(
        f"{a * 1e6:+.3f} ({b * 1e6:+.3f})"
        for a, b in zip(e["torque_offset_N_m"], t["torque_offset_N_m"], strict=True)) + " uN m")
    link = s.get(s["dac"])  # the backend's driver-board link counters, if it has a board
    if link:
        line = dac_registry.driver_class(s["dac"]).describe(link)
        if line:
            lines.append(f"  {line}")
    lines.append(f"  {s['sim_s']:.2f} s simulated in {s['wall_s']:.3f} s wall "
                 f"(real-time factor {s['rtf']:.0f}), JIT warm-up {s['jit_s']:.2f} s")
    return "\n".join(lines)


def _fault_matrix(cfg: RigConfig, args: argparse.Namespace) -> int:
    from hil.tools.fault_matrix import format_matrix, run_fault_matrix

    res = run_fault_matrix(cfg, progress=lambda m: print(m, file=sys.stderr, flush=True))
    out = Outputs("hil-sim")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        out.write(args.json, jsonsafe.dumps(res, indent=2) + "\n")
    print(format_matrix(res))
    return out.exit_code(0 if all(r["passed"] for r in res["rows"]) else 1)


def _table1(cfg: RigConfig, args: argparse.Namespace) -> int:
    from hil.tools.table1 import format_table, run_table1

    if args.seeds < 1:
        print("hil-sim: error: --seeds must be >= 1", file=sys.stderr)
        return 2
    res = run_table1(cfg, args.seeds, progress=lambda m: print(m, file=sys.stderr, flush=True))
    out = Outputs("hil-sim")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        out.write(args.json, jsonsafe.dumps(res, indent=2) + "\n")
    print(format_table(res))
    return out.exit_code(0)


@guarded("hil-sim")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from hil.runtime.flight import FlightLimits, check_feasible, load_flight

        cfg = load_config(args.config, _overrides(args))
        if args.table1:
            return _table1(cfg, args)
        if args.fault_matrix:
            return _fault_matrix(cfg, args)
        from hil.core.faultspec import FaultDefaults, check_within, parse_injections

        # fail early
        sched = parse_injections(args.inject, cfg["sim"]["dt_s"], FaultDefaults.from_config(cfg))
        dac_registry.driver_class(cfg["dac"]["backend"]).check_config(cfg)
        flight = load_flight(args.flight)
        check_feasible(flight, FlightLimits.from_config(cfg))
        from hil.rig.assembly import flight_ticks

        n = flight_ticks(cfg, flight, args.duration)
        check_within(sched, n, cfg["sim"]["dt_s"])
        writable(args.json, "--json")
        writable(args.log, "--log")
        is_mcap(args.log)  # without the SDK: refused before the flight
        writable(args.plot, "--plot")
        robot = cfg["robot"]["name"]
        store = None if args.estimates == "none" else Path(
            args.estimates or estimates_store.default_path())
        initial = estimates_store.load(store, robot) if store else None
        scope_at = None if args.scope is None else scope_address(args.scope, cfg,
                                                                 args.scope_linger)
    except (ConfigError, ValueError, dac_registry.UnknownDriverError) as exc:
        print(f"hil-sim: error: {exc}", file=sys.stderr)
        return 2

    from hil.rig.lockstep import fly

    say = (lambda m: None) if args.quiet else print
    scope = pacer = None
    if scope_at is not None:
        from hil.scope.live import LiveScope, WallPacer

        try:
            scope = LiveScope(cfg, flight, *scope_at, say=say)
        except ScopeUnavailable as exc:
            print(f"hil-sim: error: {exc}", file=sys.stderr)
            return 2
        pacer = WallPacer(scope, cfg["sim"]["dt_s"], round(0.01 / cfg["sim"]["dt_s"]))
    try:
        result = fly(cfg, flight, initial, args.duration, injections=args.inject,
                     pace=pacer, pace_ticks=pacer.chunk_ticks if pacer else 0)
    finally:
        if scope is not None:
            scope_counts = scope.finish(args.scope_linger)
    s = result.summary
    if scope is not None:
        s["scope"] = {**scope_counts, "behind_s": pacer.behind_s}
    out = Outputs("hil-sim")  # each output whole or not at all; one failing, the rest kept
    if is_mcap(args.log):
        from hil.scope.mcap_export import export_mcap

        if out.run(lambda: export_mcap(result.rows, cfg, flight.waypoints, args.log)):
            s["log"] = str(args.log)
    elif args.log and out.run(lambda: flightlog.save(args.log, result.rows)):
        s["log"] = str(args.log)
    if args.plot:
        from hil.tools.plot import PlotUnavailable, plot_flight

        rec = flightlog.as_records(result.rows)
        try:
            if out.run(lambda: plot_flight(rec["t"], rec["pos"], rec["ref"], args.plot,
                                           title=f"{flight.name} ({s['controller']})",
                                           window=flight.eval_window_s)):
                s["plot"] = str(args.plot)
        except PlotUnavailable as exc:
            print(f"hil-sim: warning: {exc}", file=sys.stderr)
    if store and s["cutoff"] is None and out.run(
            lambda: estimates_store.save(store, robot, s["estimates"])):
        s["estimates_file"] = str(store)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        out.write(args.json, jsonsafe.dumps(s, indent=2) + "\n")
    if not args.quiet:
        print(format_summary(s))
    return out.exit_code(0 if s["cutoff"] is None else 1)


if __name__ == "__main__":
    sys.exit(main())
