"""The shipped Foxglove layout (``configs/foxglove/hil.json``), built with the SDK's own
layout types so it names only topics the scope sends: position against reference
per axis, the error's envelope, the 3-D view, the wrench, the estimates, parameters.

``python -m hil.scope.layout`` prints it; the test holds the shipped file to it."""

from __future__ import annotations

import sys

import foxglove.layouts as fl

from hil.scope.signals import BY_TOPIC

LAYOUT_FILE = ("foxglove", "hil.json")  # under configs/


def _series(topic: str, field: str, part: str = "last", label: str | None = None,
            dashed: bool = False) -> fl.PlotSeries:
    if field not in BY_TOPIC[topic].names:
        raise KeyError(f"{topic} has no field {field}")
    return fl.PlotSeries(value=f"{topic}.{part}.{field}", label=label or f"{topic} {field}",
                         line_style="dashed" if dashed else None)


def _axis(ax: str) -> fl.PlotPanel:
    return fl.PlotPanel(title=f"{ax}: position vs reference (m)", config=fl.PlotConfig(paths=[
        _series("/pose/true", ax, label="true"),
        _series("/pose/estimated", ax, label="estimated"),
        _series("/reference", ax, label="reference", dashed=True)]))


def _envelope(topic: str, fields: tuple[str, ...], title: str) -> fl.PlotPanel:
    paths = []
    for f in fields:
        paths += [_series(topic, f, "max", f"{f} max", dashed=True),
                  _series(topic, f, "last", f),
                  _series(topic, f, "min", f"{f} min", dashed=True)]
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths))


def shipped_layout() -> fl.Layout:
    """Three columns: the robot in 3-D and its parameters; position per axis and the
    error's envelope; the wrench, the thrust and tilt estimates, the torque offsets."""
    def col(*panels, weights=None) -> fl.SplitContainer:
        w = weights or [1] * len(panels)
        return fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=p, content=c) for p, c in zip(w, panels, strict=True)])

    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=col(
            fl.ThreeDeePanel(title="arena: true (orange), estimated (green), reference"),
            fl.ParametersPanel(title="parameters (the daemon's)"), weights=[3, 1])),
        fl.SplitItem(proportion=2, content=col(
            _axis("x"), _axis("y"), _axis("z"),
            _envelope("/error", ("x", "y", "z"), "error, true - reference (m)"))),
        fl.SplitItem(proportion=2, content=col(
            _envelope("/command/wrench", ("thrust",), "thrust command (m/s^2)"),
            _envelope("/command/wrench", ("tau_x", "tau_y", "tau_z"), "torques (N m)"),
            fl.PlotPanel(title="estimates T_o, eps", config=fl.PlotConfig(paths=[
                _series("/estimates/thrust_and_tilt", f) for f in
                ("thrust_offset", "eps_x", "eps_y")])),
            fl.PlotPanel(title="torque-offset estimates (N m)", config=fl.PlotConfig(paths=[
                _series("/estimates/torque_offset", f) for f in ("x", "y", "z")])))),
    ]))


def layout_json() -> str:
    return shipped_layout().to_json() + "\n"


if __name__ == "__main__":
    sys.stdout.write(layout_json())
