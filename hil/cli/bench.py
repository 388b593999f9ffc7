"""``hil-bench``: the latency benchmark tool (kernel, pacing, pose->drive, closed loop, RTF).

Why a tool of its own: users compare our loop with their xPC rig, so the numbers have
to come from one command, side by side in one run on their machine, with the method
written down (docs/benchmarks.md). The measurements live in ``hil.tools.bench``; this
module sequences them, prints the table and writes the JSON. Progress goes to stderr,
the table to stdout.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

from hil.cli.errors import ArgumentParser, Outputs, guarded
from hil.core import jsonsafe
from hil.core.config import ConfigError
from hil.core.pacing_bench import format_table as pacing_table

PARTS = ("kernel", "lockstep", "pacing", "preflight", "realtime", "closed_loop")

EPILOG = """\
examples:
  hil-bench --quick --json bench.json     # under 60 s on a 2-core machine
  hil-bench                               # longer runs (4 s per pacing run, 10 s flight)
  hil-bench --quick --skip realtime       # leave a part out (its keys are null)
  hil-bench --io-loopback                 # the bring-up test: a step and the drive
                                          # waveform out through the DAC, read back
  hil-bench --scope-cost --runs 3         # real-time hovers without / with the scope

Nothing here changes the machine: cyclictest is used if installed (Debian rt-tests)
and reported as unavailable otherwise. SCHED_FIFO runs are bounded (<= 5 s each).
"""


def build_parser() -> argparse.ArgumentParser:
    """The command line (separate so the docs and tests can render it)."""
    p = ArgumentParser(
        prog="hil-bench",
        description="Latency benchmarks of the HIL runtime, side by side in one run.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="short runs (under 60 s in total)")
    p.add_argument("--json", type=Path, metavar="PATH", help="write the results as JSON")
    p.add_argument("--skip", action="append", default=[], choices=PARTS,
                   help="leave a part out (repeatable)")
    p.add_argument("--io-loopback", action="store_true",
                   help="instead of the benchmarks: the bring-up test (a step and the drive "
                   "waveform written through the DAC at the loop's rate and read back on an "
                   "analog input: output latency, jitter, waveform error; a card's backend "
                   "reads the input its loopback_input key names, the loopback backend the "
                   "world's simulated one, docs/lab.md)")
    p.add_argument("--scope-cost", action="store_true",
                   help="instead of the benchmarks: real-time hovers side by side without "
                   "and with the live scope and a client on every channel (TET p99, wake "
                   "p99.9, overruns, skipped; medians and ratios; needs the 'scope' extra, "
                   "docs/scope.md)")
    p.add_argument("--runs", type=int, default=3, metavar="N",
                   help="--scope-cost: pairs of flights (1..20, default 3; --quick: 1)")
    p.add_argument("--duration", type=float, default=10.0, metavar="S",
                   help="--scope-cost: seconds per flight (1..120, default 10; --quick: 2)")
    p.add_argument("--full-rate", default="/command/wrench,/error", metavar="TOPICS",
                   help="--scope-cost: topics sent every tick (default %(default)s)")
    p.add_argument("--channel", choices=("bias", "left", "right"), default="left",
                   help="--io-loopback: the DAC channel wired back (default left)")
    p.add_argument("--config", action="append", default=[], metavar="TOML",
                   help="--io-loopback: rig config overlay (repeatable)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="--io-loopback: override one config key")
    return p


def _f(v: Any, fmt: str = ".1f") -> str:
    """A number formatted, or '-' for a missing one."""
    return "-" if v is None else format(v, fmt)


def _pcts(d: dict[str, Any] | None) -> str:
    """'p50 .. p99 .. p99.9 .. max .. (n)' of a percentile dict, or 'n/a'."""
    if not d:
        return "n/a"
    return (f"p50 {_f(d.get('p50'))}  p99 {_f(d.get('p99'))}  p99.9 {_f(d.get('p999'))}  "
            f"max {_f(d.get('max'))} µs  (n={d.get('count', '?')})")


def format_report(res: dict[str, Any]) -> str:
    """The human-readable table of one ``hil.tools.bench.run_all`` result."""
    m = res["machine"]
    lines = [
        f"hil-bench{' --quick' if res.get('quick') else ''}: {m['cpu_model']}, {m['cores']} "
        f"cores, kernel {m['kernel']}, virt {m['virtualization']}, clocksource "
        f"{m['clocksource']}, sched_rt_runtime_us {m['sched_rt_runtime_us']}, load "
        f"{m['loadavg_at_start']}",
        "",
    ]
    k = res.get("kernel")
    if k:
        o = k["outputs"]
        same = ("bit-identical" if o["bit_identical"] else
                f"same (codes/causes identical, rows within {o['max_rel_diff']:.1e} rel)"
                if o["same_outputs"] else "DIFFERENT")
        lines += [
            f"kernel tick (runtime_tick, volts, DAC write incl.; {k['ticks']} ticks "
            f"{k['flight']}, {k['controller']})",
            f"  compiled {k['compiled_ns'] / 1000:.2f} µs (min {k['compiled_ns_min'] / 1000:.2f})"
            f"   interpreted NumPy/Python {k['numpy_ns'] / 1000:.1f} µs   speedup "
            f"{k['speedup']:.0f}x   outputs {same}",
        ]
    else:
        lines.append("kernel tick: skipped")
    ls = res.get("lockstep_rtf")
    lines.append(
        f"lockstep RTF ({ls['duration_s']:g} s {ls['flight']}, best of "
        f"{len(ls['runs_volts'])}): wrench {ls['wrench']:.0f}   volts {ls['volts']:.0f}"
        if ls else "lockstep RTF: skipped")
    lines.append("")
    if res.get("pacing"):
        lines.append("wake latency, 100 µs period (dummy work 10 µs), beside cyclictest:")
        lines.append(pacing_table(res))
        ct = res.get("pacing_settings", {}).get("cyclictest", {})
        for cls, note in ct.items():
            if "unavailable" in note:
                lines.append(f"  cyclictest ({cls}): unavailable: {note['unavailable']}")
    else:
        lines.append("pacing: skipped")
    pf = res.get("preflight")
    if pf:
        lines.append(pf["verdict"])
        chosen = pf.get("pacing")
        picked = next((c for c in pf["candidates"] if c.get("holds")), None)
        ct_late = [r["cyclictest_us"].get("late_fraction") for r in res.get("pacing") or []
                   if r.get("cyclictest_us") and r["fifo"]]
        ct_txt = f"{ct_late[0]:.1e}" if ct_late and ct_late[0] is not None else "n/a"
        if chosen and picked:
            lines.append(f"  chosen {chosen['strategy']} missed {picked['overrun_fraction']:.1e} "
                         f"of deadlines; cyclictest (FIFO) woke later than period - work "
                         f"for {ct_txt} of its wakes")
        elif pf.get("refusal"):
            lines.append(f"  {pf['refusal']}")
    lines.append("")
    rf = res.get("realtime_flight")
    if rf:
        lines.append(f"real-time {rf['flight']} {rf['duration_s']:g} s on the loopback world "
                     f"({rf['pacing']['strategy']}, FIFO "
                     f"{'yes' if rf['fifo_applied'] else 'no'}): overrun fraction "
                     f"{rf['overrun_fraction']:.1e}, outputs safe {rf['outputs_safe']}")
        lines.append(f"  pose->drive (sendto -> DAC write)  {_pcts(res.get('pose_to_drive_us'))}")
        if res.get("pose_to_drive_unavailable"):
            lines.append(f"    ({res['pose_to_drive_unavailable']})")
        lines.append(f"  pose age (receive -> DAC write)   {_pcts(res.get('pose_age_us'))}")
        lines.append(f"  loop wake                         {_pcts(rf['wake_us'])}")
        lines.append(f"  loop TET                          {_pcts(rf['tet_us'])}")
    else:
        lines.append("real-time flight: skipped")
    cl = res.get("closed_loop_ms")
    lines.append("closed loop (step in the world -> actuators): "
                 + (f"{cl} ms" if cl is not None else f"n/a ({res.get('closed_loop_reason')})"))
    lines.append("")
    lines.append("targets (benchmarks, not tests):")
    for name, t in (res.get("targets") or {}).items():
        met = {True: "met", False: "NOT met", None: "not measured"}[t.get("met")]
        extra = {k: v for k, v in t.items() if k not in ("value", "met")}
        lines.append(f"  {name:36} {_f(t.get('value'), '.4g'):>10}  {met}"
                     + (f"  {extra}" if extra else ""))
    lines.append(f"({res['seconds']['total']:.1f} s: "
                 + ", ".join(f"{k} {v:.1f}" for k, v in res["seconds"].items() if k != "total")
                 + ")")
    return "\n".join(lines)


def _io_loopback(args: argparse.Namespace, progress) -> int:
    """hil-bench --io-loopback: the bring-up test; exit 1 when its verdict fails."""
    from drivers.dac import registry as dac_registry
    from hil.core.config import load_config
    from hil.rig.preflight import PreflightRefused
    from hil.rig.rig import RigError
    from hil.tools.io_loopback import format_report as io_report
    from hil.tools.io_loopback import run_io_loopback

    cfg = load_config(args.config or None, overrides=args.set)
    try:  # a card's backend reads back on the analog input its config names
        dac_registry.driver_class(cfg["dac"]["backend"])  # an unknown name: one line
        res = run_io_loopback(cfg, args.channel, progress)
    except dac_registry.UnknownDriverError as exc:
        print(f"hil-bench: error: dac.backend: {exc.args[0]}", file=sys.stderr)
        return 2
    except (RigError, PreflightRefused) as exc:
        msg = str(exc).removeprefix("io-loopback: ")
        print(f"hil-bench: error: --io-loopback: {msg}", file=sys.stderr)
        return 2
    print(io_report(res))
    return _write_json(args.json, res, progress, 0 if all(res["verdict"].values()) else 1)


def _scope_cost(args: argparse.Namespace, progress) -> int:
    """hil-bench --scope-cost: pairs of real-time hovers without and with the scope."""
    import tempfile

    from hil.core.config import load_config
    from hil.scope.address import scope_address
    from hil.scope.publisher import full_rate_topics
    from hil.tools.scope_cost import format_scope_cost, run_scope_cost

    runs, duration = (1, 2.0) if args.quick else (args.runs, args.duration)
    if not 1 <= runs <= 20:
        raise ConfigError("--runs", f"must be in [1, 20], got {runs}")
    if not (math.isfinite(duration) and 1.0 <= duration <= 120.0):
        raise ConfigError("--duration", f"must be in [1, 120] s, got {duration}")
    scope_address("", load_config())  # the SDK is there
    full_rate_topics(args.full_rate)  # each a topic the scope sends
    with tempfile.TemporaryDirectory() as tmp:
        res = run_scope_cost(runs, duration, args.full_rate, Path(tmp), progress)
    print(format_scope_cost(res))
    return _write_json(args.json, res, progress, 0)


def _check_json_path(path: Path | None) -> None:
    """Before minutes of measuring: a --json that names a directory is refused (its
    missing parent folders are made at the end)."""
    if path is not None and path.is_dir():
        raise ConfigError("--json", f"{path} is a directory; give a file name")


def _write_json(path: Path | None, res: dict, progress, code: int) -> int:
    """The results as JSON, whole or not at all; a failed write is one line and exit 1
    (the measurements ran; their record was lost)."""
    if path is None:
        return code
    out = Outputs("hil-bench")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"hil-bench: error: --json {path}: {exc.strerror or exc}", file=sys.stderr)
        return max(code, 1)
    if out.write(path, jsonsafe.dumps(res, indent=2) + "\n"):
        progress(f"wrote {path}")
    if out.failed:
        print("hil-bench: the benchmarks ran to their end; their JSON was not written",
              file=sys.stderr)
        return max(code, 1)
    return code


@guarded("hil-bench")
def main(argv: list[str] | None = None) -> int:
    """Run every part, print the table, write the JSON; 0 on success."""
    args = build_parser().parse_args(argv)
    from hil.tools.bench import run_all

    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    _check_json_path(args.json)
    if args.io_loopback:
        return _io_loopback(args, progress)
    if args.scope_cost:
        try:
            return _scope_cost(args, progress)
        except (ConfigError, ValueError) as exc:
            print(f"hil-bench: error: {exc}", file=sys.stderr)
            return 2
    res = run_all(args.quick, progress, tuple(args.skip))
    print(format_report(res))
    for r in res.get("pacing") or []:
        for w in r.get("warnings") or []:
            print(f"warning [{r['strategy']}, fifo={r['fifo']}]: {w}", file=sys.stderr)
    return _write_json(args.json, res, progress, 0)


if __name__ == "__main__":
    sys.exit(main())
