"""Does MAVLink telemetry disturb the 10 kHz loop? Side by side in one run.

The same daemon rig (loop + world process) is observed for the same time three
ways: no endpoint, endpoint streaming at 20 Hz, and at 50 Hz with a client pumping
every message. Reported per phase: ticks, overrun fraction, wake and TET
percentiles, from the loop's own histograms (reset between phases). Prints a table
and writes JSON (``--json PATH``).

    python benchmarks/bench_daemon_telemetry.py [--seconds S] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time

from hil.core import histogram
from hil.core.config import load_config
from hil.core.overload import overload_summary
from hil.daemon.mavlink_endpoint import MavlinkEndpoint, open_link
from hil.daemon.rig import RigVehicle


def _reset(rig: RigVehicle) -> tuple[dict, int]:
    histogram.hist_reset(rig.h_wake)
    histogram.hist_reset(rig.h_tet)
    return overload_summary(rig.ov), int(rig.dctl[8])


def _phase(rig: RigVehicle, seconds: float) -> dict:
    ov0, _ = _reset(rig)
    time.sleep(seconds)
    ov1 = overload_summary(rig.ov)
    ticks = ov1["ticks"] - ov0["ticks"]
    missed = (ov1["overruns"] - ov0["overruns"]) + (ov1["skipped"] - ov0["skipped"])
    sched = ticks + ov1["skipped"] - ov0["skipped"]
    return {"ticks": ticks, "overrun_fraction": missed / sched if sched else 0.0,
            "wake_us": histogram.summary(rig.h_wake), "tet_us": histogram.summary(rig.h_tet)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    fifo = 50 if os.geteuid() == 0 else 0
    cfg = load_config(overrides=[f"executive.fifo_priority={fifo}", "executive.mlockall=false",
                                 "vicon.port=0"])
    rig = RigVehicle(cfg, log_dir="/tmp/hil-bench-flights").start()
    rows = []
    try:
        time.sleep(0.5)
        rows.append({"phase": "no telemetry", **_phase(rig, args.seconds)})
        for hz in (20.0, 50.0):
            client = open_link("udpin:127.0.0.1:0", 255, 190)
            port = client.port.getsockname()[1]
            ep = MavlinkEndpoint(rig, f"udpout:127.0.0.1:{port}", cfg=cfg, telemetry_hz=hz)
            ep.start()
            got = [0]
            stop = threading.Event()

            def pump(c=client, g=got, s=stop):
                while not s.is_set():
                    if c.recv_match(blocking=True, timeout=0.05) is not None:
                        g[0] += 1

            th = threading.Thread(target=pump, daemon=True)
            th.start()
            rows.append({"phase": f"telemetry {hz:.0f} Hz", **_phase(rig, args.seconds),
                         "messages_received": None})
            stop.set()
            th.join()
            rows[-1]["messages_received"] = got[0]
            ep.stop()
            client.close()
    finally:
        rig.close()
    print(f"{'phase':<18} {'ticks':>7} {'overrun':>9} {'wake p99':>9} {'p99.9':>8} "
          f"{'TET p99':>8} {'msgs':>6}")
    for r in rows:
        print(f"{r['phase']:<18} {r['ticks']:>7} {r['overrun_fraction']:>9.1e} "
              f"{r['wake_us']['p99']:>9.2f} {r['wake_us']['p999']:>8.2f} "
              f"{r['tet_us']['p99']:>8.2f} {str(r.get('messages_received') or '-'):>6}")
    base = rows[0]["overrun_fraction"]
    for r in rows[1:]:
        r["overrun_fraction_minus_baseline"] = r["overrun_fraction"] - base
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "seconds": args.seconds, "fifo": fifo}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
