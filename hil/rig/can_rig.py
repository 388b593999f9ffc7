"""The ``can`` DAC backend's simulated rig: driver and amplifier board on one bus.

``hil-sim --dac can`` (lockstep, no threads) and ``hil-run --dac can`` (the board on its
own thread in the runtime's process, its outputs in a loopback endpoint the world
process reads) both build it here. On python-can's ``virtual`` interface every bus of a
channel name in the process is connected, so each simulated flight gets a channel of
its own; a real interface (``socketcan``) keeps the configured channel and has no
simulated board (``hil-run --world none``).
"""

from __future__ import annotations

import itertools
import os

import numpy as np

from drivers.dac import can_protocol as P
from drivers.dac import ring
from hil.core.config import section

_channels = itertools.count()

def can_channel(cfg: dict) -> str:
    """The bus channel of one simulated flight: made unique in this process on virtual."""
    c = section(cfg, "can")
    chan = str(c["channel"])
    if c["interface"] == "virtual":
        chan = f"{chan}-{os.getpid()}-{next(_channels)}"
    return chan


def open_can(cfg: dict, threaded: bool, out=None):
    """``CanDac`` and the simulated ``CanBoard`` from config, on the same bus channel.

    The driver is UNCONFIGURED, the board not started; ``out`` is the board's output (a
    ``LoopbackEndpoint`` for a world in another process; default an in-process ring).
    """
    from drivers.dac.can import CanDac
    from firmware_sim.can_board import CanBoard, board_synth

    chan = can_channel(cfg)
    drv = CanDac.from_config(cfg, channel=chan, threaded=threaded)
    board = CanBoard.from_config(cfg, channel=chan, out=out)
    # compile (or load from the cache) the board's synthesis now, not in its first step
    board_synth(board.bp, board.bs.copy(), 0, ring.new_ring(3, 4, [0, 0, 0]),
                np.zeros(3, np.int64))
    if threaded:
        board.warm()  # and its real-time loop
    return drv, board


def board_airborne(board, dstate: np.ndarray, pring: np.ndarray) -> None:
    """Simulation-only airborne start of the board, after the driver armed.

    The board takes the ARM off the bus and starts with the prerolled drive's waveform
    parameters -- the words the driver's setpoint ring ``pring`` publishes, quantised as
    a SETPOINT carries them -- already reached, as the runtime's drive and the world's
    amplifier are prerolled, so the flight does not start with a dropout while the
    first setpoint ramps in.
    """
    board.step(0)
    o = P.PUB_TARGET if pring[P.H_PUB_SRC] == P.PUB_TARGET else P.PUB_ACTIVE
    words = (o, o + 1, o + 2, o + 3, 8)  # hil.runtime.drive: V_amp, u_roll, u_pitch, u_yaw; S_BIAS
    raw = [P.quantize(i, float(dstate[j])) for i, j in enumerate(words)]
    board.airborne_start(P.setpoint_values(raw))
