"""``hil-replay LOG``: re-run a recorded real-time flight offline and check it bit for bit."""

from __future__ import annotations

import json
import sys

from hil.cli.errors import ArgumentParser, guarded


@guarded("hil-replay")
def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(
        prog="hil-replay",
        description="Replay a hil-run recording through the kernel offline. Exit 0 if every "
        "recorded output row is reproduced bit for bit, 1 if not (the first difference is "
        "printed), 2 if the file cannot be read.")
    p.add_argument("log", help="recording written by hil-run --log")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    args = p.parse_args(argv)
    from hil.rig.replay import RecordingError, load_recording, replay

    try:
        data = load_recording(args.log)
        _, rep = replay(data)
    except RecordingError as exc:
        print(f"hil-replay: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rep.__dict__))
    else:
        print(f"{args.log}: {rep.message}")
    return 0 if rep.identical else 1


if __name__ == "__main__":
    sys.exit(main())
