"""A DAC backend's simulated board: the driver and the board that stands in for its hardware.

A backend whose hardware is a board of its own (``DacDriver.sim_board``: the ``can``
backend's amplifier board, ``firmware_sim.can_board``) flies in simulation through that
board: ``hil-sim`` (lockstep, no threads) and ``hil-run`` (the board on its own thread in
the runtime's process, its outputs in a loopback endpoint the world process reads) both
build the pair here, connected by the backend's ``sim_link`` (for ``can``: a python-can
``virtual`` channel of the flight's own). A backend without one is read by the world
directly (its ``out_buf``), or by nothing (``hil-run --world none``: real hardware).

What a simulated board offers (``firmware_sim.can_board.CanBoard`` is the one there is):
``from_config(cfg, out=..., **link)``, ``out_buf`` (the ring the world reads),
``warm(realtime)``, ``step(n)`` (lockstep), ``start(...)``/``stop()`` (real time),
``airborne_start(params)``, ``counters()`` and ``close()``.
"""

from __future__ import annotations

import numpy as np

from drivers.dac import registry as dac_registry
from drivers.dac.waveform import state_params
from hil.core.config import RigConfig


def has_board(cfg: RigConfig) -> bool:
    """Does the configured backend fly through a simulated board of its own?"""
    return dac_registry.driver_class(cfg["dac"]["backend"]).sim_board is not None


def open_with_board(cfg: RigConfig, threaded: bool, out=None):
    """The configured backend's driver and its simulated board, connected.

    The driver is UNCONFIGURED, the board not started; ``threaded=False`` leaves the
    driver's Python side to the executive (``poll``, lockstep). ``out`` is the board's
    output (a ``LoopbackEndpoint`` for a world in another process; default an
    in-process ring).
    """
    name = cfg["dac"]["backend"]
    cls = dac_registry.driver_class(name)
    board_cls = dac_registry.sim_board_class(name)
    if board_cls is None:
        raise ValueError(f"DAC backend {name!r} has no simulated board")
    link = cls.sim_link(cfg)
    drv = cls.from_config(cfg, threaded=threaded, **link)
    board = board_cls.from_config(cfg, out=out, **link)
    board.warm(realtime=threaded)  # compiled (or loaded from the cache) before any clock
    return drv, board


def board_airborne(board, dstate: np.ndarray, pring: np.ndarray) -> None:
    """Simulation-only airborne start of the board, after the driver armed.

    The board takes the ARM off its link (lockstep; in real time the loop sends it with
    its first setpoint and the board does this at that ARM) and starts with the
    prerolled drive's waveform parameters -- what the tick would publish into the
    driver's parameter ring ``pring`` now -- already reached, as the runtime's drive and
    the world's amplifier are prerolled, so the flight does not start with a dropout
    while the first parameters ramp in.
    """
    board.step(0)
    board.airborne_start(state_params(dstate, pring))
