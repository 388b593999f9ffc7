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
        "recorded output row is reproduced bit for bit and every figure the summary claims "
        "that replay recomputes agrees, 1 if not (the first difference, or the claims that "
        "differ, are printed), 2 if the file cannot be read.",
        epilog="The sha256 a recording carries detects corruption and edits; it is no "
        "signature (anyone who edits the file can recompute it). A recording written with "
        "hil-run --log-key is signed (HMAC-SHA256 over the digest with the lab's key); "
        "--key checks that signature.")
    p.add_argument("log", help="recording written by hil-run --log")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--key", metavar="FILE", default=None,
                   help="the lab's key file (32 bytes raw or hex, mode 0600): the recording "
                        "must be signed with it")
    p.add_argument("--force", action="store_true",
                   help="replay an older (v1) recording, whose digest covers its arrays "
                        "only, not the config and flight it replays with")
    args = p.parse_args(argv)
    from hil.core.keys import KeyFileError, load_key
    from hil.rig.replay import RecordingError, load_recording, replay

    try:
        key = load_key(args.key) if args.key else None
        data = load_recording(args.log)
        _, rep = replay(data, key=key, force=args.force)
    except KeyFileError as exc:
        print(f"hil-replay: error: --key {exc}", file=sys.stderr)
        return 2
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
