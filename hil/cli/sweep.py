"""``hil-sweep``: Monte-Carlo and parameter sweeps of lockstep flights."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from hil.cli.errors import ArgumentParser, guarded
from hil.core import jsonsafe
from hil.core.files import write_atomic
from hil.tools.sweep import engines, summary
from hil.tools.sweep.results import open_store
from hil.tools.sweep.spec import SpecError, Sweep, load_spec

EPILOG = """\
examples:
  hil-sweep configs/sweeps/latency.toml                  # all cores, sweeps/latency/
  hil-sweep configs/sweeps/table1.toml --workers 2 --plot
  hil-sweep SPEC.toml --resume                            # finish an interrupted sweep
  hil-sweep SPEC.toml --engine dask                       # a LocalCluster on 127.0.0.1
  hil-sweep SPEC.toml --engine dask --scheduler tcp://10.0.0.5:8786
  hil-sweep SPEC.toml --dry-run                           # how many runs, nothing flown

Each run is one lockstep flight, identified by a hash of its resolved config; its row
goes to OUT/runs.jsonl the moment it ends, so a killed sweep loses only the runs in
flight and --resume flies only what is missing. The per-cell table (mean ± std, p95,
max of each metric; cut-offs counted, not averaged) is printed and written to
OUT/summary.json. The spec format is in docs/sweeps.md.
"""


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="hil-sweep", description="Fly a sweep of lockstep flights (robots, seeds, "
        "config grids and random draws) on this machine's cores or a Dask cluster, and "
        "aggregate the errors per cell.", epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("spec", help="the sweep spec (TOML; see docs/sweeps.md)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: the CPUs this process may use)")
    p.add_argument("--engine", choices=engines.ENGINES, default="local",
                   help="local worker processes (default) or dask (pip install '.[sweep]')")
    p.add_argument("--scheduler", metavar="ADDR",
                   help="dask: a running scheduler's address (default: a LocalCluster "
                   "started on 127.0.0.1)")
    p.add_argument("--out", metavar="DIR", help="results directory (default: sweeps/NAME)")
    p.add_argument("--resume", action="store_true",
                   help="finish the sweep already in --out: fly only the runs not on file")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key for every run (after the spec's set)")
    p.add_argument("--plot", action="store_true",
                   help="also write error-vs-parameter and per-cell distribution figures "
                   "(pip install '.[plot]')")
    p.add_argument("--dry-run", action="store_true", help="expand the spec and stop")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


class Progress:
    """done/total, rate and ETA on stderr: redrawn in place on a terminal, a line every
    few seconds otherwise (a CI log)."""

    def __init__(self, total: int, quiet: bool) -> None:
        self.total, self.quiet = total, quiet
        self.done = self.errors = self.cutoffs = 0
        self.t0 = time.monotonic()
        self.last = 0.0
        self.tty = sys.stderr.isatty()

    def update(self, row: dict[str, Any], force: bool = False) -> None:
        self.done += 1
        self.errors += row.get("error") is not None
        self.cutoffs += bool(row.get("cutoff"))
        self.show(force)

    def show(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.quiet or (not force and now - self.last < (0.5 if self.tty else 5.0)):
            return
        self.last = now
        rate = self.done / max(now - self.t0, 1e-9)
        left = (self.total - self.done) / rate if rate > 0 else float("inf")
        eta = time.strftime("%H:%M:%S", time.gmtime(left)) if left != float("inf") else "-"
        msg = (f"hil-sweep: {self.done}/{self.total} runs, {self.cutoffs} cut off, "
               f"{self.errors} raised, {rate:.1f} runs/s, ETA {eta}")
        print(("\r" + msg) if self.tty else msg, end="" if self.tty else "\n",
              file=sys.stderr, flush=True)

    def finish(self) -> None:
        self.show(force=True)
        if self.tty and not self.quiet:
            print(file=sys.stderr)


def _write_summary(sweep: Sweep, out: Path, rows: dict, workers: int, engine: str,
                   wall_s: float, complete: bool) -> list[dict]:
    cells = summary.summarize(sweep, rows)
    doc = {"name": sweep.name, "description": sweep.description, "runs": len(sweep.runs),
           "on_file": sum(1 for r in sweep.runs if r.run_id in rows), "complete": complete,
           "engine": engine, "workers": workers, "wall_s": wall_s, "swept": sweep.swept,
           "over": sweep.over, "metrics": sweep.metrics, "cells": cells}
    write_atomic(out / "summary.json", jsonsafe.dumps(doc, indent=1, default=str))
    return cells


@guarded("hil-sweep")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        sweep = load_spec(args.spec, args.set)
    except SpecError as exc:
        print(f"hil-sweep: error: {exc}", file=sys.stderr)
        return 2
    allowed = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    workers = args.workers if args.workers is not None else allowed
    if not 1 <= workers <= engines.MAX_WORKERS:
        print(f"hil-sweep: error: --workers must be 1..{engines.MAX_WORKERS}", file=sys.stderr)
        return 2
    if args.scheduler and args.engine != "dask":
        print("hil-sweep: error: --scheduler needs --engine dask", file=sys.stderr)
        return 2
    out = Path(args.out or Path("sweeps") / sweep.name)
    if args.dry_run:
        print(f"{sweep.name}: {len(sweep.runs)} runs ({len(sweep.flights)} flights x "
              f"{len(sweep.runs) // max(1, len(sweep.flights))} configs), swept "
              f"{', '.join(sweep.swept) or 'nothing'}; results would go to {out}")
        return 0
    try:
        store = open_store(out, args.resume)
    except FileExistsError as exc:
        print(f"hil-sweep: error: {exc}", file=sys.stderr)
        return 2
    todo = [r for r in sweep.runs if r.run_id not in store.rows]
    if not args.quiet:
        print(f"hil-sweep: {sweep.name}: {len(sweep.runs)} runs, {len(sweep.runs) - len(todo)}"
              f" on file, {len(todo)} to fly on {workers} {args.engine} worker(s) -> {out}",
              file=sys.stderr)
    progress = Progress(len(todo), args.quiet)

    def on_row(row: dict[str, Any]) -> None:
        store.append(row)
        progress.update(row)

    def on_term(signum, frame):  # SIGINT/SIGTERM: stop, keep what is on file
        raise KeyboardInterrupt

    # both explicitly: a sweep started from a script's background job inherits SIGINT
    # ignored, and Ctrl-C must still stop it
    old_term = signal.signal(signal.SIGTERM, on_term)
    old_int = signal.signal(signal.SIGINT, on_term)
    t0 = time.monotonic()
    interrupted = False
    try:
        if args.engine == "dask":
            engines.run_dask(todo, workers, on_row, args.scheduler)
        else:
            engines.run_local(todo, workers, on_row)
    except KeyboardInterrupt:
        interrupted = True
    except RuntimeError as exc:
        print(f"\nhil-sweep: error: {exc}", file=sys.stderr)
        store.close()
        return 2
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
        progress.finish()
    wall = time.monotonic() - t0
    rows = store.rows
    store.close()
    complete = all(r.run_id in rows for r in sweep.runs)
    cells = _write_summary(sweep, out, rows, workers, args.engine, wall, complete)
    if interrupted:
        print(f"hil-sweep: interrupted: {progress.done} runs recorded this time; "
              f"hil-sweep {args.spec} --out {out} --resume finishes it", file=sys.stderr)
        return 130
    print(summary.table(sweep, cells))
    if args.plot:
        try:
            for path in summary.plot(sweep, cells, out, rows):
                print(f"hil-sweep: wrote {path}", file=sys.stderr)
        except RuntimeError as exc:
            print(f"hil-sweep: error: {exc}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
