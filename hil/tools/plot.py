"""Flight plots in the paper's Fig. 6/7 layout (needs the ``plot`` extra, matplotlib).

Top: the 3D path (blue) against the reference (red), with their projections on the
walls and floor (grey solid: flown; dashed: reference). Bottom: X, Y, Z against time.
matplotlib is imported only when a plot is drawn, and through the Agg canvas
directly, so the runtime neither needs it nor has its global backend changed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hil.core.files import atomic_output

FLOWN = "tab:blue"
REFERENCE = "tab:red"
SHADOW = "0.6"


class PlotUnavailable(ImportError):
    """matplotlib is missing: install the ``plot`` extra."""


def _matplotlib() -> tuple[Any, Any]:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise PlotUnavailable("plotting needs matplotlib: pip install 'robobee-hil[plot]'") from exc
    return Figure, FigureCanvasAgg


def _check(t: np.ndarray, pos: np.ndarray, ref: np.ndarray) -> None:
    if t.ndim != 1 or pos.shape != (t.shape[0], 3) or ref.shape != (t.shape[0], 3):
        raise ValueError(
            f"expected t (N,), pos (N, 3), ref (N, 3); got {t.shape}, {pos.shape}, {ref.shape}"
        )
    if t.shape[0] < 2:
        raise ValueError("need at least two samples to plot")


def plot_flight(
    t: np.ndarray,
    pos: np.ndarray,
    ref: np.ndarray,
    path: str | Path,
    title: str | None = None,
    window: tuple[float, float] | None = None,
) -> Path:
    """Write a Fig. 6/7-style PNG of a flight; returns the path written.

    ``t`` (N,) s, ``pos`` and ``ref`` (N, 3) m. ``window`` shades the RMS window on
    the time panels.
    """
    t = np.asarray(t, dtype=np.float64)
    pos = np.asarray(pos, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    _check(t, pos, ref)
    figure_cls, canvas_cls = _matplotlib()

    p_cm = pos * 100.0
    r_cm = ref * 100.0
    fig = figure_cls(figsize=(7.0, 8.5))
    canvas_cls(fig)
    grid = fig.add_gridspec(4, 1, height_ratios=[2.6, 1, 1, 1], hspace=0.45)

    ax3 = fig.add_subplot(grid[0], projection="3d")
    both = np.vstack([p_cm, r_cm])
    lo = both.min(axis=0)
    hi = both.max(axis=0)
    pad = np.maximum(0.1 * (hi - lo), 0.5)
    lo, hi = lo - pad, hi + pad
    # Projections: floor (z = lo), back wall (y = hi), side wall (x = lo).
    for data, style in ((p_cm, "-"), (r_cm, "--")):
        x, y, z = data.T
        ax3.plot(x, y, np.full_like(z, lo[2]), style, color=SHADOW, lw=0.8)
        ax3.plot(x, np.full_like(y, hi[1]), z, style, color=SHADOW, lw=0.8)
        ax3.plot(np.full_like(x, lo[0]), y, z, style, color=SHADOW, lw=0.8)
    ax3.plot(*r_cm.T, color=REFERENCE, lw=1.5, label="reference")
    ax3.plot(*p_cm.T, color=FLOWN, lw=1.0, label="flown")
    ax3.set_xlim(lo[0], hi[0])
    ax3.set_ylim(lo[1], hi[1])
    ax3.set_zlim(lo[2], hi[2])
    ax3.set_xlabel("X (cm)")
    ax3.set_ylabel("Y (cm)")
    ax3.set_zlabel("Z (cm)")
    ax3.legend(loc="upper left", fontsize=8)
    if title:
        ax3.set_title(title)

    first = None
    for a, label in enumerate("XYZ"):
        ax = fig.add_subplot(grid[a + 1], sharex=first)
        first = first or ax
        if window is not None:
            ax.axvspan(window[0], window[1], color="0.92", lw=0)
        ax.plot(t, r_cm[:, a], "--", color=REFERENCE, lw=1.2)
        ax.plot(t, p_cm[:, a], color=FLOWN, lw=0.9)
        ax.set_ylabel(f"{label} (cm)")
        ax.grid(True, lw=0.3)
    ax.set_xlabel("time (s)")

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fmt = out.suffix.lstrip(".").lower() or "png"
    with atomic_output(out) as fh:  # whole or not at all
        fig.savefig(fh, dpi=110, format=fmt)
    return out
