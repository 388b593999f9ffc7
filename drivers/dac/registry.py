"""DAC backends by name: built-ins imported lazily, third-party ones via entry points.

Modelled on python-can's interface registry: a backend name maps to
``"module:Class"`` and the module is imported only when that backend is asked for.
A separate distribution adds a backend without editing this project by declaring::

    [project.entry-points."hil.dac_drivers"]
    myboard = "myboard_hil.dac:MyBoardDac"

Built-in names win over entry points of the same name.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any

from drivers.dac.base import DacDriver

ENTRY_POINT_GROUP = "hil.dac_drivers"

BUILTIN_BACKENDS: dict[str, str] = {
    "null": "drivers.dac.null:NullDac",
    "loopback": "drivers.dac.loopback:LoopbackDac",
    "can": "drivers.dac.can:CanDac",
    "nidaq": "drivers.dac.nidaq:NidaqDac",
    "comedi": "drivers.dac.comedi:ComediDac",
}


class UnknownDriverError(KeyError):
    """No backend of that name; the message lists the available ones."""

    def __str__(self) -> str:
        return str(self.args[0])


def _entry_points() -> dict[str, Any]:
    # looked up on every call so a backend installed at run time is found
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available() -> list[str]:
    """Names of every backend that can be created (built-in and installed)."""
    return sorted(set(BUILTIN_BACKENDS) | set(_entry_points()))


def _load_target(target: str) -> type:
    module, _, attr = target.partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def driver_class(name: str) -> type[DacDriver]:
    """The backend class registered under ``name`` (imports it on first use)."""
    if name in BUILTIN_BACKENDS:
        cls = _load_target(BUILTIN_BACKENDS[name])
    else:
        eps = _entry_points()
        if name not in eps:
            raise UnknownDriverError(
                f"unknown DAC backend {name!r}; available: {', '.join(available())} "
                f"(third-party backends register in entry-point group {ENTRY_POINT_GROUP!r})"
            )
        try:
            cls = eps[name].load()
        except Exception as exc:
            raise ImportError(
                f"DAC backend {name!r} ({eps[name].value}) failed to load: {exc}"
            ) from exc
    if not (isinstance(cls, type) and issubclass(cls, DacDriver)):
        raise TypeError(f"DAC backend {name!r} resolves to {cls!r}, not a DacDriver subclass")
    return cls


def sim_board_class(name: str) -> type | None:
    """The simulated board backend ``name`` declares (``DacDriver.sim_board``), or None.

    Imported only here, when a rig asks: the driver layer names its board, never imports it.
    """
    target = driver_class(name).sim_board
    return None if target is None else _load_target(target)


def create(name: str, **kwargs: Any) -> DacDriver:
    """Instantiate backend ``name`` (UNCONFIGURED); kwargs go to its constructor."""
    return driver_class(name)(**kwargs)
