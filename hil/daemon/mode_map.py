"""The daemon's flight modes by name, for pymavlink (and so MAVProxy's ``mode auto``).

pymavlink (what MAVProxy runs on) names modes only for PX4 autopilots and for
ArduPilot's vehicle types: for the daemon's ``MAV_TYPE_FLAPPING_WING`` with
``MAV_AUTOPILOT_GENERIC`` ``mode_mapping()`` is None, and MAVProxy answers every
``mode ...`` (``mode 4`` too) with "No mode mapping available". pymavlink extends its
table per vehicle type from ``~/.pymavlink/custom_mode_map.json``
(``{"<MAV_TYPE>": {"<custom_mode>": "NAME"}}``, read at import). This module writes
that entry for type 16 (MAV_TYPE_FLAPPING_WING) from the daemon's own encoding
(:func:`hil.daemon.state.mavlink_mode`), so unmodified MAVProxy shows the mode in its
prompt and sends ``mode auto`` / ``mode loiter`` / ``mode land`` as ``MAV_CMD_DO_SET_MODE`` with
param2 = the whole PX4 custom_mode, which the endpoint accepts (main mode in bits
16-23, sub mode in 24-31, the low 16 bits, the rig's own state, ignored).

Why not claim a vehicle type pymavlink already knows (a copter's ArduCopter numbers,
AUTO = 3): it is not one, and ArduCopter's small numbers in DO_SET_MODE param2 collide
with PX4's main modes there (3 is POSCTL), which MAVSDK sends. Why not claim PX4:
pymavlink's PX4 table has no AUTO, and MAVSDK and QGroundControl would expect PX4.

    python -m hil.daemon.mode_map            # print the JSON
    python -m hil.daemon.mode_map --install  # merge it into ~/.pymavlink/custom_mode_map.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from pymavlink.dialects.v20 import common as mav

from hil.core.files import read_text, write_atomic
from hil.daemon.state import Mode, State, mavlink_mode, px4_custom_mode
from hil.runtime.safety import CAUSE_NAMES

MAV_TYPE = mav.MAV_TYPE_FLAPPING_WING

#: what the prompt shows for a HEARTBEAT in each mode (AUTO: what ArduPilot's users type)
DISPLAY = {Mode.READY: "READY", Mode.TAKEOFF: "TAKEOFF", Mode.LOITER: "LOITER",
           Mode.MISSION: "AUTO", Mode.LAND: "LAND"}
#: names that only command (PX4's names), at a custom_mode no HEARTBEAT carries (state
#: bits 0 = INIT, which has no mode): ``mode mission``, ``mode hold``
ALIASES = {"MISSION": Mode.MISSION, "HOLD": Mode.LOITER}


def mode_names() -> dict[int, str]:
    """custom_mode -> name: every value a HEARTBEAT of the daemon can carry, then the
    command-only aliases. pymavlink inverts this (the last number of a name wins) for
    ``mode NAME``; every number of a name decodes to the same PX4 main and sub mode."""
    out: dict[int, str] = {}
    out[mavlink_mode(State.INIT)[1]] = "INIT"
    for code, cause in enumerate(CAUSE_NAMES):
        name = "CUTOFF" if code == 0 else f"CUTOFF_{cause.upper().replace('-', '_')}"
        out[mavlink_mode(State.CUTOFF, code, Mode.NONE)[1]] = name
    for state in (State.STANDBY, State.ARMED, State.FLYING, State.LANDING):
        for mode, name in DISPLAY.items():
            out[mavlink_mode(state, 0, mode)[1]] = name
    for name, mode in ALIASES.items():
        assert px4_custom_mode(mode) not in out
        out[px4_custom_mode(mode)] = name
    return out


def pymavlink_json() -> dict[str, dict[str, str]]:
    """The ``custom_mode_map.json`` entry for the daemon's vehicle type."""
    return {str(MAV_TYPE): {str(k): v for k, v in mode_names().items()}}


def default_path() -> Path:
    return Path(os.path.expanduser("~")) / ".pymavlink" / "custom_mode_map.json"


def install(path: Path | None = None) -> Path:
    """Merge the entry into pymavlink's file (other vehicle types are kept; an entry for
    type 16 is replaced), written whole through a temporary file."""
    path = path or default_path()
    data: dict = {}
    if path.exists():
        data = json.loads(read_text(path, "mode map"))
        if not isinstance(data, dict):
            raise ValueError(f"{path}: not a JSON object")
    data.update(pymavlink_json())
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(data, indent=1) + "\n")
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.daemon.mode_map",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--install", action="store_true",
                    help=f"merge into pymavlink's file ({default_path()})")
    ap.add_argument("--path", type=Path, default=None, help="another file to merge into")
    args = ap.parse_args(argv)
    if args.install or args.path:
        try:
            p = install(args.path)
        except (OSError, ValueError) as exc:  # an unreadable or corrupt file: one line
            print(f"mode_map: {exc}", file=sys.stderr)
            return 2
        print(f"wrote the flapping-wing (MAV_TYPE {MAV_TYPE}) modes into {p}; restart "
              "MAVProxy (pymavlink reads it at start)")
    else:
        print(json.dumps(pymavlink_json(), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
