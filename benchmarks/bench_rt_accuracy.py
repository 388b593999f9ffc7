"""Real-time hover accuracy beside lockstep's: is a real-time flight as good as the physics?

Flies ``--runs`` real-time hovers (``hil-run --flight hover``, the shipped config at the
real-time tests' settings) through each DAC backend asked for (``loopback``, ``can``),
and, in the same run, the same hover in lockstep for noise seeds 1..``--seeds``. A
real-time flight meets the seeded noise on other ticks than lockstep (a pose that
arrives a tick later shifts every sample after it), so it is one more realisation of
the noise: each is compared with lockstep's seed 1 (the same seed) and with the seeds'
envelope (the worst per axis). Beside every flight: the machine's figures (the loop's
longest DAC hold, skipped ticks, the world's or the link's worst lateness), so an error
that is the host's shows as such.

Prints a table and writes JSON (``--json``). Timing figures are this machine's at this
moment: quote the ratios, not one flight.

    python benchmarks/bench_rt_accuracy.py [--runs 5] [--duration 30] [--dac loopback can]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

FIFO = 50 if os.geteuid() == 0 else 0
SETTINGS = [f"executive.fifo_priority={FIFO}", "executive.mlockall=false", "vicon.port=0"]
HIL_RUN = Path(sys.executable).with_name("hil-run")


def lockstep_rows(dac: str, seeds: int, duration_s: float) -> dict[str, Any]:
    """Seed 1's RMS and the envelope of seeds 1..``seeds`` through ``dac``, cm."""
    from hil.core.config import load_config
    from hil.rig.lockstep import fly, lockstep_envelope
    from hil.runtime.flight import load_flight

    cfg = load_config(overrides=[*SETTINGS, f"dac.backend={dac}"])
    flight = load_flight("hover")
    seed1 = fly(cfg, flight, None, duration_s=duration_s, sha256=False).summary["rms_cm"]
    env = lockstep_envelope(cfg, flight, range(1, seeds + 1), duration_s=duration_s)
    return {"seed1_cm": [seed1[a] for a in "xyz"], "envelope_cm": [env[a] for a in "xyz"]}


def realtime_flight(dac: str, duration_s: float, out: Path) -> dict[str, Any]:
    """One real-time hover through ``dac``: its RMS, cut-off and the machine's figures."""
    cmd = [str(HIL_RUN), "--flight", "hover", "--duration", f"{duration_s:g}", "--dac", dac,
           "--json", str(out), "--quiet"]
    for s in SETTINGS:
        cmd += ["--set", s]
    rc = subprocess.run(cmd, timeout=duration_s + 600).returncode
    if not out.exists():
        return {"rc": rc, "refused": True}
    s = json.loads(out.read_text())
    if "ticks" not in s:  # the pre-flight check refused this machine
        return {"rc": rc, "refused": True}
    ov, world = s.get("overload") or {}, s.get("world_process") or {}
    lag = (world.get("lag") or {}).get("max_ms") or 0.0
    link = s.get("link_stall_ms") or 0.0
    rms = s.get("rms_cm") or {}
    return {"rc": rc, "refused": False,
            "rms_cm": [rms.get(a) for a in "xyz"],
            "cutoff": (s.get("cutoff") or {}).get("cause"),
            "max_hold_ms": ov.get("max_hold_ms"), "skipped": ov.get("skipped"),
            "ticks": s.get("ticks"),
            "late_ms": max(float(world.get("max_late_ms") or 0.0), float(lag), float(link))}


def ratios(rms: list, ref: list) -> list[float] | None:
    if any(v is None for v in rms):
        return None
    return [r / b for r, b in zip(rms, ref, strict=True)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5, help="real-time hovers per backend (5)")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per hover (30)")
    ap.add_argument("--seeds", type=int, default=5, help="lockstep noise seeds 1..N (5)")
    ap.add_argument("--dac", nargs="+", choices=("loopback", "can"),
                    default=["loopback", "can"])
    ap.add_argument("--json", default=None, help="write the rows here")
    args = ap.parse_args(argv)
    if not 1 <= args.runs <= 50 or not 1 <= args.seeds <= 50:
        ap.error("--runs and --seeds must be 1..50")
    if not 1.0 <= args.duration <= 120.0:
        ap.error("--duration must be 1..120 s")
    say = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    result: dict[str, Any] = {"duration_s": args.duration, "seeds": args.seeds, "dac": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for dac in args.dac:
            say(f"{dac}: lockstep seeds 1..{args.seeds}")
            lock = lockstep_rows(dac, args.seeds, args.duration)
            flights = []
            for i in range(args.runs):
                f = realtime_flight(dac, args.duration, Path(tmp) / f"{dac}{i}.json")
                if not f["refused"]:
                    f["vs_seed1"] = ratios(f["rms_cm"], lock["seed1_cm"])
                    f["vs_envelope"] = ratios(f["rms_cm"], lock["envelope_cm"])
                say(f"{dac} run {i + 1}/{args.runs}: {f}")
                flights.append(f)
            result["dac"][dac] = {**lock, "flights": flights}
    fmt = lambda v: " / ".join("-" if x is None else f"{x:.3f}" for x in v) if v else "-"  # noqa: E731
    print(f"{'dac':<9} {'flight':<10} {'RMS x / y / z cm':<22} {'/ seed 1':<19} "
          f"{'/ envelope':<19} {'hold ms':>7} {'skipped':>7} {'late ms':>7}  cut-off")
    for dac, d in result["dac"].items():
        print(f"{dac:<9} {'lockstep 1':<10} {fmt(d['seed1_cm']):<22}")
        print(f"{dac:<9} {'envelope':<10} {fmt(d['envelope_cm']):<22}")
        for i, f in enumerate(d["flights"]):
            if f["refused"]:
                print(f"{dac:<9} {'rt ' + str(i + 1):<10} refused by the pre-flight check")
                continue
            print(f"{dac:<9} {'rt ' + str(i + 1):<10} {fmt(f['rms_cm']):<22} "
                  f"{fmt(f['vs_seed1']):<19} {fmt(f['vs_envelope']):<19} "
                  f"{f['max_hold_ms'] or 0.0:>7.2f} {f['skipped'] or 0:>7} {f['late_ms']:>7.2f}  "
                  f"{f['cutoff'] or 'none'}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
