"""Aggregate a sweep's rows per cell: mean, std, p95 and max of each metric.

A cell is a flight and one value of every swept key that is not aggregated over
(``sweep.over``, by default the seeds). A run that was cut off or raised has no
full-window error: it is counted, not averaged. Values are taken in run-id order, so
the figures do not depend on the order the runs finished in (an interrupted and
resumed sweep gives the same table as an uninterrupted one).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from hil.tools.sweep.spec import Sweep


def metric(row: dict[str, Any], name: str) -> float | None:
    cur: Any = row
    for part in name.split("."):
        cur = cur.get(part) if isinstance(cur, dict) else None
    return float(cur) if isinstance(cur, int | float) and math.isfinite(cur) else None


def _cell_key(sweep: Sweep, flight: str, params: dict[str, Any]) -> tuple:
    return (flight, *((k, params.get(k)) for k in sweep.swept if k not in sweep.over))


def _stats(v: Sequence[float]) -> dict[str, float | None]:
    if not v:
        return {"mean": None, "std": None, "p95": None, "max": None}
    a = np.array(v, dtype=float)
    return {"mean": float(np.mean(a)), "std": float(np.std(a)),
            "p95": float(np.percentile(a, 95)), "max": float(np.max(a))}


def _paper_cells(flight: str) -> dict[str, float] | None:
    """The paper's Table I cell of a flight (None: not one of the paper's)."""
    from hil.runtime.flight import load_flight

    try:
        f = load_flight(flight)
    except (OSError, ValueError):
        return None
    return dict(zip("xyz", f.paper_rms_cm, strict=True)) if f.paper_rms_cm else None


def _against_paper(rs: list[dict[str, Any]], paper: dict[str, float] | None
                   ) -> dict[str, Any] | None:
    """Each run (robot) against the paper's cells: how many are within every cell, and
    which fail which (a mean within the paper hides no robot outside it)."""
    if paper is None:
        return None
    from hil.tools.table1 import robot_verdicts

    flown = [r for r in rs if r.get("error") is None]
    verdicts = robot_verdicts(flown, paper)
    verdicts += [{"robot_seed": r.get("robot_seed"), "seed": r.get("seed"),
                  "fails": ["error"]} for r in rs if r.get("error") is not None]
    return {"paper_rms_cm": paper, "within": sum(not v["fails"] for v in verdicts),
            "failing": [v for v in verdicts if v["fails"]]}


def summarize(sweep: Sweep, rows: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One entry per cell of ``sweep`` (in spec order) over the rows of its runs; for a
    flight of the paper's Table I, each run judged against its cells too."""
    cells: dict[tuple, list[dict[str, Any]]] = {}
    for run in sweep.runs:
        cells.setdefault(_cell_key(sweep, run.flight, run.params), [])
    for run in sorted(sweep.runs, key=lambda r: r.run_id):
        row = rows.get(run.run_id)
        if row is not None:
            cells[_cell_key(sweep, run.flight, run.params)].append(row)
    out = []
    papers: dict[str, dict[str, float] | None] = {}
    for key, rs in cells.items():
        if key[0] not in papers:
            papers[key[0]] = _paper_cells(key[0])
        ok = [r for r in rs if r.get("error") is None and r.get("cutoff") is None]
        causes: dict[str, int] = {}
        for r in rs:
            if r.get("cutoff"):
                c = str(r["cutoff"].get("cause"))
                causes[c] = causes.get(c, 0) + 1
        out.append({
            "flight": key[0], "params": dict(key[1:]), "runs": len(rs),
            "cutoffs": sum(causes.values()), "cutoff_causes": causes,
            "errors": sum(1 for r in rs if r.get("error") is not None),
            "metrics": {m: _stats([x for r in ok if (x := metric(r, m)) is not None])
                        for m in sweep.metrics},
            "paper": _against_paper(rs, papers[key[0]]),
        })
    return out


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.3g}"


def table(sweep: Sweep, cells: list[dict[str, Any]]) -> str:
    """The per-cell table as text (metric: mean ± std, p95, max)."""
    keys = [k for k in sweep.swept if k not in sweep.over]
    head = ["flight", *keys, "runs", "cut", "err", "in paper", *sweep.metrics]
    lines = []
    for c in cells:
        paper = c.get("paper")
        vals = [c["flight"], *(str(c["params"].get(k)) for k in keys), str(c["runs"]),
                str(c["cutoffs"]), str(c["errors"]),
                "-" if paper is None else f"{paper['within']}/{c['runs']}"]
        for m in sweep.metrics:
            s = c["metrics"][m]
            vals.append(f"{_fmt(s['mean'])}±{_fmt(s['std'])} (p95 {_fmt(s['p95'])}, "
                        f"max {_fmt(s['max'])})")
        lines.append(vals)
    widths = [max(len(h), *(len(r[i]) for r in lines)) if lines else len(h)
              for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:{w}s}}" for w in widths)
    out = [fmt.format(*head), *(fmt.format(*r) for r in lines)]
    failing = []
    for c in cells:
        where = " ".join([c["flight"], *(f"{k}={c['params'].get(k)}" for k in keys)])
        for v in (c.get("paper") or {}).get("failing", []):
            failing.append(f"  {where}: robot {v['robot_seed']} (seed {v['seed']}) exceeds "
                           f"{', '.join(v['fails'])}")
    if failing:
        out += ["runs outside the paper's Table I cells:", *failing]
    return "\n".join(out)


def plot(sweep: Sweep, cells: list[dict[str, Any]], directory,
         rows: dict[str, dict[str, Any]] | None = None) -> list[str]:
    """Each metric's cell mean against each numeric swept key, one line per flight and
    controller (one PNG per key), and with ``rows`` each metric's distribution per
    cell (``distributions.png``, box plots over the runs not cut off); paths returned."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise RuntimeError("--plot needs matplotlib: pip install '.[plot]'") from exc
    from pathlib import Path

    d = Path(directory)
    written = []
    keys = [k for k in sweep.swept if k not in sweep.over and k != "controller.kind"]
    for key in keys:
        xs = [c["params"][key] for c in cells]
        if not all(isinstance(x, int | float) for x in xs):
            continue
        fig, axes = plt.subplots(1, len(sweep.metrics), figsize=(4 * len(sweep.metrics), 3.2),
                                 squeeze=False)
        for ax, m in zip(axes[0], sweep.metrics, strict=True):
            groups: dict[tuple, list[tuple[float, float]]] = {}
            for c in cells:
                g = (c["flight"], c["params"].get("controller.kind", ""))
                mean = c["metrics"][m]["mean"]
                if mean is not None:
                    groups.setdefault(g, []).append((c["params"][key], mean))
            for (flight, ctl), pts in groups.items():
                pts.sort()
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o",
                        label=f"{flight} {ctl}".strip())
            ax.set_xlabel(key)
            ax.set_ylabel(m)
            ax.grid(alpha=0.3)
        axes[0][0].legend(fontsize=7)
        fig.tight_layout()
        out = d / f"{key.replace('.', '_')}.png"
        fig.savefig(out, dpi=110)
        plt.close(fig)
        written.append(str(out))
    if rows:
        per_cell: dict[tuple, list[dict[str, Any]]] = {}
        for run in sorted(sweep.runs, key=lambda r: r.run_id):
            row = rows.get(run.run_id)
            if row is not None and row.get("error") is None and row.get("cutoff") is None:
                per_cell.setdefault(_cell_key(sweep, run.flight, run.params), []).append(row)
        labels = [" ".join([k[0], *(str(v) for _, v in k[1:])]) for k in per_cell]
        fig, axes = plt.subplots(len(sweep.metrics), 1, squeeze=False,
                                 figsize=(max(6.0, 0.45 * len(labels) + 2), 2.6 * len(
                                     sweep.metrics)))
        for ax, m in zip(axes[:, 0], sweep.metrics, strict=True):
            data = [[x for r in rs if (x := metric(r, m)) is not None]
                    for rs in per_cell.values()]
            ax.boxplot([d or [float("nan")] for d in data])
            ax.set_ylabel(m)
            ax.set_xticks(range(1, len(labels) + 1), labels, rotation=70, fontsize=6)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        out = d / "distributions.png"
        fig.savefig(out, dpi=110)
        plt.close(fig)
        written.append(str(out))
    return written
