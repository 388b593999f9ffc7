"""The fault matrix: every fault class injected into a hover, and what the rig did.

``hil-sim --fault-matrix`` flies one lockstep hover per fault (default config, voltage
path, the fault at 1.5 s) and reports for each: the detection condition, the cut-off
cause, ticks from onset to cut-off (against the closed-form expectation where the
detection is pure timing), whether the world saw the outputs go safe in time, and for
the storms that must *not* cut off a healthy flight, the rejects counted and the RMS
error kept. The table in docs/safety.md is this command's output.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from hil.core.config import RigConfig
from hil.rig.fault_expectations import DETECTION, expected_ticks
from hil.rig.lockstep import fly
from hil.runtime.flight import load_flight

ONSET_S = 1.5
DURATION_S = 3.0


def run_fault_matrix(cfg: RigConfig, progress: Callable[[str], None] | None = None,
                     flight_name: str = "hover") -> dict[str, Any]:
    """Fly each fault class once; returns ``{"rows": [...], "onset_s", "flight"}``."""
    flight = load_flight(flight_name)
    rows = []
    for i, det in enumerate(DETECTION):
        if progress:
            progress(f"[{i + 1}/{len(DETECTION)}] {det.fault} ...")
        c = cfg
        s = fly(c, flight, None, duration_s=DURATION_S,
                injections=[f"{det.fault}@{ONSET_S}"]).summary
        cut = s["cutoff"]
        world = s["world_outputs_safe"]
        exp = expected_ticks(det.fault, c)
        rej = {k: v for k, v in s["vicon"]["receiver"].items() if v and k != "accepted"}
        row: dict[str, Any] = {
            "fault": det.fault, "condition": det.condition,
            "expected_cause": det.cause, "cause": cut["cause"] if cut else None,
            "detail": cut.get("detail") if cut else None,
            "detect_ticks": cut.get("detect_ticks") if cut else None,
            "expected_ticks": list(exp) if exp else None,
            "outputs_safe": world["outputs_safe"] if world else None,
            "safe_after_ticks": world["safe_after_ticks"] if world else None,
            "rejects": rej, "rms_cm": s["rms_cm"],
        }
        if det.cause is None:
            if det.fault == "sigkill":
                ok = cut is None and bool(world and world["outputs_safe"])
                row["outcome"] = (f"runtime gone; amplifier watchdog zeroed the outputs "
                                  f"{world['safe_after_ticks']} ticks after")
            else:
                paper = flight.paper_rms_cm
                flying = cut is None and all(
                    s["rms_cm"][a] <= paper[j] for j, a in enumerate("xyz"))
                ok = flying and sum(rej.values()) > 0
                row["outcome"] = (f"kept flying on good frames; {sum(rej.values())} "
                                  f"rejected ({', '.join(sorted(rej))})")
        else:
            causes = (det.cause, *det.alt_causes)
            in_time = exp is None or (row["detect_ticks"] is not None
                                      and exp[0] <= row["detect_ticks"] <= exp[1])
            ok = bool(cut and cut["cause"] in causes and in_time and world
                      and world["outputs_safe"])
            row["outcome"] = (f"cut off ({row['cause']}); outputs safe "
                              f"{row['safe_after_ticks']} ticks later" if cut else "NOT cut off")
        row["passed"] = bool(ok)
        rows.append(row)
    return {"flight": flight_name, "onset_s": ONSET_S, "rows": rows}


def format_matrix(res: dict[str, Any]) -> str:
    """A Markdown table (the fault matrix of docs/safety.md)."""
    lines = [f"Fault matrix: lockstep {res['flight']}, fault injected at {res['onset_s']} s",
             "",
             "| fault | detection condition | cause | ticks to cut-off (expected) | outcome | ok |",
             "|---|---|---|---|---|---|"]
    for r in res["rows"]:
        ticks = "—" if r["detect_ticks"] is None else str(r["detect_ticks"])
        if r["expected_ticks"]:
            ticks += f" ({r['expected_ticks'][0]}–{r['expected_ticks'][1]})"
        cause = r["cause"] or "none"
        if r["detail"]:
            cause += f" ({r['detail']})"
        lines.append(f"| {r['fault']} | {r['condition']} | {cause} | {ticks} | {r['outcome']} "
                     f"| {'yes' if r['passed'] else 'NO'} |")
    return "\n".join(lines)
