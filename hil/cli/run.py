"""``hil-run``: fly in real time at 10 kHz against the loopback world (or real hardware)."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
from pathlib import Path

from drivers.dac import registry as dac_registry
from drivers.dac.registry import available as dac_backends
from hil.cli.errors import ArgumentParser, Outputs, guarded, writable
from hil.core import jsonsafe
from hil.core.config import ConfigError, RigConfig, load_config
from hil.scope.address import ScopeUnavailable, add_scope_arguments, is_mcap, scope_address
from hil.tools import estimates_store

EPILOG = """\
examples:
  hil-run --flight hover --duration 5 --json rt.json --log rt.npz
  hil-run --flight traj_1_5s --set executive.strategy="spin" --set executive.fifo_priority=0
  hil-replay rt.npz          # re-run the recorded flight offline, bit for bit
  hil-run                    # the daemon: serve MAVLink on udpout:127.0.0.1:14550
  hil-run --world lockstep   # the daemon, its simulated robot stepped in the loop itself

Before arming, a pre-flight check (about 1 s; executive.preflight_s) measures this
machine's wake latency under the flight's scheduling, picks the pacing (hybrid with a
margin from the measured tail, or spin where sleeping cannot hold the period) and
refuses to arm, exit 2, when nothing holds the overload rule. hil-run --check runs it
alone. Priority, placement and the overload rule come from [executive] in the config.
The log (--log) holds the per-tick rows, every accepted Vicon datagram with its tick,
the config and the flight, so hil-replay can reproduce the outputs exactly.
"""


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="hil-run",
        description="Run the 10 kHz HIL loop in real time: Vicon UDP in, DAC codes out. "
        "With --world loopback (default) the simulated world runs as its own process.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--flight",
                   help="shipped flight name or a flight TOML path; without it hil-run is "
                   "the daemon: it idles with outputs safe and serves MAVLink until stopped")
    p.add_argument("--mavlink", metavar="URL",
                   help="daemon: pymavlink connection string (default [mavlink] url, "
                   "udpout:127.0.0.1:14550 as PX4/ArduPilot SITL)")
    p.add_argument("--mavlink-key", metavar="FILE",
                   help="daemon: MAVLink 2 signing key file (32 bytes raw or hex, mode 0600); "
                   "unsigned or badly signed commands are then refused")
    p.add_argument("--log-dir", metavar="DIR",
                   help="daemon: where each flight's crash-safe log goes (default [recorder])")
    p.add_argument("--duration", type=float, help="seconds (default: the flight's)")
    p.add_argument("--world", choices=("loopback", "none", "lockstep"), default="loopback",
                   help="loopback: start the simulated world as its own process, on the "
                   "wall clock; none: real DAC + real Vicon; lockstep (daemon only): the "
                   "loop steps the simulated robot itself on virtual time paced to the wall "
                   "clock, so a ground station flies the full physics on a machine that "
                   "cannot hold 10 kHz (no timing measured, no overload cut-off)")
    p.add_argument("--dac", choices=dac_backends(), metavar="NAME",
                   help="DAC backend, overrides dac.backend (%(choices)s); 'can' flies "
                   "through the simulated CAN amplifier board ([can] section; with "
                   "--world none the real board on [can] interface/channel)")
    p.add_argument("--estimates", default=None, metavar="none|PATH",
                   help="initial adaptive estimates (as hil-sim; default: per-user store)")
    p.add_argument("--config", action="append", default=[], metavar="TOML",
                   help="rig config overlay (repeatable)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key")
    p.add_argument("--inject", action="append", default=[], metavar="FAULT@T_S",
                   help="inject a fault at T_S seconds (repeatable), as in hil-sim: "
                   "stale-pose, flood, malformed, teleport, nan, flyaway, tilt, stall, "
                   "sigterm, sigint, sigkill, driver-error")
    p.add_argument("--world-report", metavar="PATH",
                   help="where the world process writes its own verdict on the outputs "
                   "(useful with --inject sigkill, when this process cannot report)")
    p.add_argument("--check", action="store_true",
                   help="run the pre-flight latency check alone: measure this machine's "
                   "wake latency with the configured pacing, print the verdict and the "
                   "pacing it would fly with; exit 2 if nothing holds the period")
    p.add_argument("--json", metavar="PATH", help="write the summary as JSON")
    p.add_argument("--log", metavar="PATH", help="write the flight recording (.npz) for "
                   "replay; PATH.mcap: the flight as the scope's topics, for Foxglove and "
                   "PlotJuggler (needs the 'scope' extra)")
    p.add_argument("--log-key", metavar="FILE", default=None,
                   help="sign the --log recording with the lab's key file (32 bytes raw or "
                        "hex, mode 0600; HMAC-SHA256 over its digest), for tamper evidence: "
                        "hil-replay --key FILE checks it")
    add_scope_arguments(p, "serve the flight live (the daemon: each flight, its parameters "
                        "and commands)")
    p.add_argument("--quiet", action="store_true")
    return p


def format_summary(s: dict) -> str:
    r = s["rms_cm"]
    w, t, a = s["wake_us"], s["tet_us"], s["pose_age_us"]

    def pct(d):
        if not d or d.get("count", 0) == 0:
            return "n/a"
        return f"p50 {d['p50']:.1f}  p99 {d['p99']:.1f}  p99.9 {d['p999']:.1f}  max {d['max']:.1f}"

    lines = [
        f"real-time flight {s['flight']} ({s['controller']}), {s['ticks']} ticks, "
        f"{s['wall_s']:.2f} s wall",
        f"  RMS error  X {r['x']:.3f}  Y {r['y']:.3f}  Z {r['z']:.3f} cm   max "
        f"{s['max_err_cm']:.3f} cm",
        f"  wake  us   {pct(w)}",
        f"  TET   us   {pct(t)}",
        f"  pose age   {pct(a)}",
        f"  overruns   {s['overruns']} (+{s['skipped']} skipped), fraction "
        f"{s['overrun_fraction']:.2e}   pacing {s['pacing']['strategy']}"
        + (f" (margin {s['pacing']['margin_us']:.0f} us)"
           if s['pacing']['strategy'] == "hybrid" else "")
        + f", FIFO {s['pacing']['fifo_priority']}",
        overload_line(s.get("overload")),
        f"  datagrams  {s['datagrams']['received']} received, "
        f"{s['datagrams']['denied_source']} from denied sources",
        world_line(s.get("world_process")),
        "  cut-off    none" if s["cutoff"] is None else
        f"  CUT-OFF    {s['cutoff']['cause']} at t={s['cutoff']['t_s']:.4f} s"
        + (f" ({s['cutoff']['detail']})" if s["cutoff"].get("detail") else ""),
        f"  outputs safe at exit (seen by the world): {s['outputs_safe']}",
    ]
    if s["pacing"].get("throttle_warning"):
        lines.append(f"  warning: {s['pacing']['throttle_warning']}")
    return "\n".join(lines)


def world_line(world: dict | None) -> str:
    """How far the simulated world ran behind the wall clock, against the world-late
    cut-off's bounds (hil.rig.world_watch)."""
    lag = (world or {}).get("lag")
    if not lag:
        return "  world      no simulated world process"
    lim = lag["limits"]
    return (f"  world      lag max {lag['max_ms']:.1f} ms, newest 0.1 s {lag['recent_max_ms']:.1f}"
            f" ms (world-late past {lim['max_lag_ms']:.0f} ms, or "
            f"{lim['sustained_ms']:.0f} ms for {lim['sustained_for_ms']:.0f} ms)")


def overload_line(ov: dict | None) -> str:
    """The overload rule's two physical figures against their limits."""
    if not ov:
        return "  overload   n/a"
    lim = ov["limits"]
    hold = f"{lim['max_hold_ms']:.1f}" if lim["max_hold_ms"] else "off"
    err = f"{lim['waveform_error']:.1%}" if lim["waveform_error"] else "off"
    return (f"  overload   longest DAC hold {ov['max_hold_ms']:.1f} ms (limit {hold}), "
            f"drive error {ov['max_waveform_error']:.2%} per {lim['window_ms']:.0f} ms "
            f"(limit {err})")


def check_only(cfg: RigConfig, args: argparse.Namespace) -> int:
    """hil-run --check: the pre-flight check alone."""
    from hil.rig.preflight import check_machine

    say = (lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    dur = float(cfg["executive"]["preflight_s"]) or 1.0
    res, where = check_machine(cfg, duration_s=dur, progress=say)
    print(res.verdict)
    for c in res.candidates:
        wake = c.get("wake_us") or {}
        print(f"  {c['strategy']:6} margin {c['margin_us']:4.0f} us  FIFO {c['fifo_priority']:2}  "
              f"wake p99.9 {wake.get('p999') or float('nan'):7.1f} us  missed "
              f"{c['overrun_fraction']:.1e}  {'holds' if c['holds'] else c['why']}")
    print(f"  placement: runtime on CPUs {where.runtime}, world on {where.world}")
    if res.refusal:
        print(res.refusal, file=sys.stderr)
    out = Outputs("hil-run")
    if args.json:
        out.write(args.json, jsonsafe.dumps({"preflight": res.as_dict(),
                                             "placement": where.as_dict()},
                                            indent=2, default=str) + "\n")
    return out.exit_code(0 if res.ok else 2, flown=False)


def _log_key(args) -> bytes | None:
    """The --log-key, loaded before the flight (a bad key file is refused, not found out
    after the flight with its recording unsigned)."""
    if args.log_key is None:
        return None
    if not args.log:
        raise ConfigError("--log-key", "signs the --log recording; give --log PATH too")
    if is_mcap(args.log):
        raise ConfigError("--log-key", "signs a recording, not an MCAP export (--log "
                          "FILE.npz for replay)")
    from hil.core.keys import KeyFileError, load_key

    try:
        return load_key(args.log_key)
    except KeyFileError as exc:
        raise ConfigError("--log-key", str(exc)) from None


def _check_daemon_paths(cfg: RigConfig, args: argparse.Namespace) -> None:
    """The daemon's files, checked at start-up, not found wrong mid-flight: the log
    folder is a folder it can write, or one it can make (made at the first flight, so a
    start refused for another reason leaves nothing behind), the parameters file not a
    folder."""
    flag = "--log-dir" if args.log_dir else "recorder.directory"
    log_dir = Path(args.log_dir or cfg["recorder"]["directory"])
    if log_dir.exists() and not log_dir.is_dir():
        raise ConfigError(flag, f"{log_dir} is a file, not a folder for flight logs")
    made = []  # tried and taken back: a start refused later leaves nothing behind
    try:
        for d in reversed([log_dir, *log_dir.parents]):
            if not d.exists():
                d.mkdir()
                made.append(d)
    except OSError as exc:
        raise ConfigError(flag, f"{log_dir}: cannot be made ({exc.strerror or exc})") from None
    finally:
        for d in reversed(made):
            with contextlib.suppress(OSError):
                d.rmdir()
    if log_dir.exists() and not os.access(log_dir, os.W_OK | os.X_OK):
        raise ConfigError(flag, f"{log_dir}: not writable")
    params = cfg["mavlink"]["params_file"]
    if params and Path(params).is_dir():
        raise ConfigError("mavlink.params_file", f"{params} is a directory, not a file")
    if params and Path(params).exists() and not Path(params).is_file():
        raise ConfigError("mavlink.params_file", f"{params} is not a regular file")


def daemon(cfg: RigConfig, args: argparse.Namespace, key: bytes | None = None) -> int:
    """Serve MAVLink until SIGTERM/SIGINT; every exit leaves the outputs safe."""
    import signal
    import threading

    from hil.daemon.mavlink_endpoint import MavlinkEndpoint
    from hil.daemon.rig import RigError, RigVehicle
    from hil.rig.preflight import PreflightRefused

    m = cfg["mavlink"]
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    say = (lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    rig = RigVehicle(cfg, world=args.world, log_dir=args.log_dir or cfg["recorder"]["directory"],
                     world_report=args.world_report, progress=say)
    ep = scope = None
    try:
        if args.scope is not None:
            from hil.daemon.scope_service import DaemonScope

            scope = DaemonScope(cfg, *scope_address(args.scope, cfg), say=say)
            rig.scope_tap = scope.tap
        if not args.quiet:
            print("hil-run daemon: warming up ...", file=sys.stderr, flush=True)
        rig.start()
        url = args.mavlink if args.mavlink is not None else m["url"]
        ep = MavlinkEndpoint(rig, url, cfg=cfg, sysid=int(m["sysid"]),
                             compid=int(m["compid"]), telemetry_hz=float(m["telemetry_hz"]),
                             heartbeat_hz=float(m["heartbeat_hz"]), signing_key=key,
                             params_file=m["params_file"] or None,
                             mission_timeout_s=float(m["mission_timeout_s"]),
                             mission_retries=int(m["mission_retries"]), auto_boot=False)
        ep.start()
        ep.call(lambda lc: lc.boot()).result(timeout=5)
        if scope is not None:
            scope.attach(ep)
        if not args.quiet:
            print(f"hil-run daemon: serving MAVLink on {ep.url}", file=sys.stderr, flush=True)
        while not stop.is_set():
            stop.wait(0.2)
            if rig.errors:
                print(f"hil-run: error: {rig.errors[0]}", file=sys.stderr)
                return 1
    except (RigError, PreflightRefused, ScopeUnavailable) as exc:
        print(f"hil-run: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if ep is not None:
            ep.stop()
        rig.close()
        if scope is not None:
            scope.close()
        for s, h in old.items():
            signal.signal(s, h)
    out = Outputs("hil-run")
    if args.json:
        out.write(args.json, jsonsafe.dumps(
            {"stats": rig.stats(), "last_log": str(getattr(rig, "last_log", "")),
             "cutoff": rig.cutoff(), "takeoff": rig.last_takeoff()}, indent=2,
            default=str) + "\n")
    return out.exit_code(0)


@guarded("hil-run")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from hil.runtime.flight import FlightLimits, check_feasible, load_flight

        cfg = load_config(args.config, args.set + (
            [f'dac.backend="{args.dac}"'] if args.dac else []))
        dac_registry.driver_class(cfg["dac"]["backend"]).check_config(cfg)
        for path, flag in ((args.json, "--json"), (args.log, "--log"),
                           (args.world_report, "--world-report")):
            writable(path, flag)  # before anything is built: the flight would not save
        is_mcap(args.log)  # an MCAP export without the SDK: refused now, not after it
        if args.check:
            return check_only(cfg, args)
        if args.world == "lockstep" and args.flight is not None:
            raise ConfigError("--world", "lockstep is the daemon's (no --flight); a "
                              "lockstep flight is hil-sim's: hil-sim --flight "
                              f"{args.flight}")
        if args.scope is not None:
            scope_address(args.scope, cfg, args.scope_linger)  # refused before anything
        if args.flight is None:
            from hil.daemon.mavlink_endpoint import BadUrl, check_url
            from hil.daemon.signing import KeyFileError, load_key

            url_flag = "--mavlink" if args.mavlink is not None else "mavlink.url"
            try:  # refused before the world, the loop or a socket exists (an empty
                # --mavlink too: it is not "the config's")
                check_url(args.mavlink if args.mavlink is not None else cfg["mavlink"]["url"])
            except BadUrl as exc:
                raise ConfigError(url_flag, str(exc)) from None
            _check_daemon_paths(cfg, args)
            key_file = args.mavlink_key or cfg["mavlink"]["signing_key"]
            try:
                key = load_key(key_file) if key_file else None
            except KeyFileError as exc:
                raise ConfigError("--mavlink-key" if args.mavlink_key else
                                  "mavlink.signing_key", str(exc)) from None
            return daemon(cfg, args, key)
        log_key = _log_key(args)
        flight = load_flight(args.flight)
        check_feasible(flight, FlightLimits.from_config(cfg))
        from hil.rig.assembly import flight_ticks

        n = flight_ticks(cfg, flight, args.duration)
        from hil.core.faultspec import FaultDefaults, check_within, parse_injections

        # fail early: a fault that would never fire, or a stall past the end, too
        sched = parse_injections(args.inject, cfg["sim"]["dt_s"], FaultDefaults.from_config(cfg))
        check_within(sched, n, cfg["sim"]["dt_s"])
        robot = cfg["robot"]["name"]
        store = None if args.estimates == "none" else Path(
            args.estimates or estimates_store.default_path())
        initial = estimates_store.load(store, robot) if store else None
    except (ConfigError, ValueError, dac_registry.UnknownDriverError) as exc:
        print(f"hil-run: error: {exc}", file=sys.stderr)
        return 2

    say = (lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    # SIGINT/SIGTERM outside the flight's own handlers (JIT warm-up before it; saving the
    # log and summary after it) is deferred, never the default death that loses them
    caught: list[str] = []
    old = {sig: signal.signal(sig, lambda n, f: caught.append(signal.Signals(n).name))
           for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _fly_and_save(args, cfg, flight, initial, store, robot, say, caught, log_key)
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _fly_and_save(args, cfg: RigConfig, flight, initial, store, robot: str, say,
                  caught: list[str], log_key: bytes | None) -> int:
    from hil.rig.preflight import PreflightRefused
    from hil.rig.realtime import FlightStopped, RealtimeError, fly_realtime, save_recording

    scope = None
    if args.scope is not None:
        from hil.scope.live import LiveScope

        try:
            scope = LiveScope(cfg, flight, *scope_address(args.scope, cfg, args.scope_linger),
                              say=say)
        except (ScopeUnavailable, ValueError) as exc:
            print(f"hil-run: error: {exc}", file=sys.stderr)
            return 2
    try:
        res = fly_realtime(cfg, flight, initial, args.duration, world=args.world, progress=say,
                           injections=args.inject, world_report_path=args.world_report,
                           pending_signal=lambda: caught[0] if caught else None,
                           watch_rows=scope.feed if scope is not None else None)
    except FlightStopped as exc:
        print(f"hil-run: {exc}", file=sys.stderr)
        out = Outputs("hil-run")
        if args.json:
            out.write(args.json, jsonsafe.dumps(
                {"signal": exc.signal, "stopped_before_arming": True,
                 "world_process": {"pid": exc.world_pid}}, indent=2) + "\n")
        return out.exit_code(0, flown=False)
    except (RealtimeError, PreflightRefused) as exc:
        print(f"hil-run: error: {exc}", file=sys.stderr)
        if args.json and isinstance(exc, PreflightRefused):
            Outputs("hil-run").write(args.json, jsonsafe.dumps(
                {"preflight": exc.result.as_dict()}, indent=2, default=str) + "\n")
        return 2
    finally:
        scope_counts = scope.finish(args.scope_linger) if scope is not None else None
    s = res.summary
    if scope_counts is not None:
        s["scope"] = scope_counts
    out = Outputs("hil-run")  # each output whole or not at all; one failing, the rest kept
    if is_mcap(args.log):
        from hil.scope.mcap_export import export_mcap

        if out.run(lambda: export_mcap(res.rows, cfg, flight.waypoints, args.log)):
            s["log"] = str(args.log)
    elif args.log and out.run(lambda: save_recording(args.log, cfg, flight, initial, res,
                                                     key=log_key)):
        s["log"] = str(args.log)
    if caught and s["signal"] is None:
        s["signal_after_flight"] = caught[0]  # came while the flight was being saved
    if store and s["cutoff"] is None and s["signal"] is None:
        out.run(lambda: estimates_store.save(store, robot, s["estimates"]))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        out.write(args.json, jsonsafe.dumps(s, indent=2, default=str) + "\n")
    if not args.quiet:
        print(format_summary(s))
    if s["signal"] is not None or (caught and s["cutoff"] is None):
        return out.exit_code(0)  # stopped by the operator: outputs safe, log complete
    return out.exit_code(0 if s["cutoff"] is None else 1)

if __name__ == "__main__":
    sys.exit(main())
