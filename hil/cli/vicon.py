"""``hil-vicon``: stream or listen to the Vicon Tracker UDP object stream, for rig setup.

``stream`` sends a scripted motion in Tracker's format through the emulator (noise,
loss, latency... as configured); ``listen`` validates what arrives with the runtime's
own parser and prints each accepted frame and, at the end, the reject counts. Both use
loopback unless told otherwise.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import socket
import sys
import time
from collections.abc import Sequence

from drivers.mocap import vicon_wire as wire
from hil.cli.errors import ArgumentParser, guarded

PROG = "hil-vicon"
MAX_UDP_PAYLOAD = 65507


def _endpoint(text: str) -> tuple[str, int]:
    host, sep, port_s = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    try:
        port = int(port_s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port must be an integer, got {port_s!r}") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 1..65535, got {port}")
    try:
        ip = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
    except socket.gaierror:
        raise argparse.ArgumentTypeError(f"cannot resolve host {host!r}") from None
    addr = ipaddress.ip_address(ip)
    if addr.is_multicast or ip == "255.255.255.255" or addr.is_unspecified:
        raise argparse.ArgumentTypeError(f"{ip} is not a unicast address; use a unicast host")
    return ip, port


def _number(kind: type, lo: float, hi: float, what: str):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{what} must be in [{lo:g}, {hi:g}], got {text}")
        return v

    return parse


def _object_name(text: str) -> str:
    """1..23 bytes: Tracker's ItemName is 24 bytes NUL-padded, and C clients expect the
    NUL (a 24-byte name would leave none)."""
    try:
        wire.name_bytes(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if len(text.encode("utf-8")) > wire.NAME_SIZE - 1:
        raise argparse.ArgumentTypeError(
            f"object name must be at most {wire.NAME_SIZE - 1} bytes (a NUL must end it), "
            f"got {len(text.encode('utf-8'))}")
    return text


def _port(text: str) -> int:
    return _number(int, 0, 65535, "port")(text)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for docs and tests)."""
    p = ArgumentParser(
        prog=PROG,
        description="Vicon Tracker UDP object stream tools (emulator sender, validating listener).",
    )
    sub = p.add_subparsers(dest="cmd", metavar="{stream,listen}")
    sub.required = True
    prob = _number(float, 0.0, 1.0, "probability")
    s = sub.add_parser(
        "stream",
        help="send a scripted motion as Tracker datagrams",
        description="Send a scripted motion in Tracker's UDP format, paced on the wall clock.",
    )
    s.add_argument("--dest", type=_endpoint, default=("127.0.0.1", wire.DEFAULT_PORT),
                   metavar="HOST:PORT", help="destination (default 127.0.0.1:51001)")
    s.add_argument("--object", type=_object_name, action="append", metavar="NAME",
                   help="object name, repeatable (default robobee)")
    s.add_argument("--rate", type=_number(float, 1.0, 2000.0, "--rate"), default=500.0,
                   metavar="HZ", help="camera frame rate, 1..2000 Hz (default 500)")
    s.add_argument("--duration", type=_number(float, 1e-3, 86400.0, "--duration"),
                   default=10.0, metavar="S", help="seconds to stream (default 10)")
    s.add_argument("--block-size", type=_number(int, 0, MAX_UDP_PAYLOAD, "--block-size"),
                   default=512, metavar="B",
                   help="Tracker Data Block Size: pad datagrams to B bytes; 0 = no padding")
    s.add_argument("--motion", choices=("hover", "circle", "figure8"), default="hover",
                   help="scripted motion (default hover)")
    s.add_argument("--radius", type=_number(float, 0.0, 100.0, "--radius"), default=0.1,
                   metavar="M", help="circle/figure8 size in metres (default 0.1)")
    s.add_argument("--period", type=_number(float, 0.01, 3600.0, "--period"), default=4.0,
                   metavar="S", help="motion period in seconds (default 4)")
    s.add_argument("--height", type=_number(float, -100.0, 100.0, "--height"), default=0.1,
                   metavar="M", help="height in metres (default 0.1)")
    s.add_argument("--seed", type=int, default=1, help="noise/impairment seed (default 1)")
    s.add_argument("--pos-noise-m", type=_number(float, 0.0, 1.0, "--pos-noise-m"),
                   default=2.5e-5, metavar="M", help="position noise std (default 2.5e-5)")
    s.add_argument("--rot-noise-rad", type=_number(float, 0.0, 1.0, "--rot-noise-rad"),
                   default=1e-4, metavar="RAD", help="orientation noise std (default 1e-4)")
    s.add_argument("--loss", type=prob, default=0.0, metavar="P", help="datagram loss rate")
    s.add_argument("--duplication", type=prob, default=0.0, metavar="P",
                   help="duplication rate")
    s.add_argument("--reorder", type=prob, default=0.0, metavar="P", help="reordering rate")
    s.add_argument("--occlusion", type=prob, default=0.0, metavar="P",
                   help="per-object occlusion onset rate")
    s.add_argument("--latency-ms", type=_number(float, 0.0, 1000.0, "--latency-ms"),
                   default=0.0, metavar="MS", help="fixed latency (default 0)")
    s.add_argument("--jitter-ms", type=_number(float, 0.0, 1000.0, "--jitter-ms"),
                   default=0.0, metavar="MS", help="uniform extra latency 0..MS (default 0)")
    s.add_argument("--first-frame", type=_number(int, 0, 2**32 - 1, "--first-frame"),
                   default=0, metavar="N", help="FrameNumber of the first frame (default 0)")
    s.add_argument("--bind", default=None, metavar="IP",
                   help="source address (default 127.0.0.1 for a loopback destination, "
                   "else chosen by the OS)")

    li = sub.add_parser(
        "listen",
        help="validate and print received frames",
        description="Receive Tracker datagrams, validate them with the runtime's parser, "
        "print each accepted frame, then the reject counts.",
    )
    li.add_argument("--port", type=_port, default=wire.DEFAULT_PORT,
                    help="UDP port (default 51001)")
    li.add_argument("--bind", default="127.0.0.1", metavar="IP",
                    help="address to bind (default 127.0.0.1)")
    li.add_argument("--allow", action="append", metavar="IP[/N]",
                    help="allowed source address or network, repeatable (default 127.0.0.1)")
    li.add_argument("--object", type=_object_name, action="append", metavar="NAME",
                    help="report only this object, repeatable (default all)")
    li.add_argument("--count", type=_number(int, 1, 2**62, "--count"), default=None,
                    metavar="N", help="stop after N accepted frames")
    li.add_argument("--timeout", type=_number(float, 0.0, 1e9, "--timeout"), default=None,
                    metavar="S", help="stop after S seconds in total")
    li.add_argument("--pos-bound-m", type=_number(float, 1e-3, 1e6, "--pos-bound-m"),
                    default=10.0, metavar="M", help="reject |position| above M (default 10)")
    li.add_argument("--json", action="store_true", help="JSON lines instead of text")
    return p  # fmt: skip


def _stream(args: argparse.Namespace) -> int:
    from firmware_sim import vicon_emulator as ve

    names = args.object or ["robobee"]
    dest = args.dest
    bind = args.bind
    if bind is None:
        bind = "127.0.0.1" if ipaddress.ip_address(dest[0]).is_loopback else None
    try:
        st = ve.make_emulator(
            names, rate_hz=args.rate, block_size=args.block_size,
            pos_noise_m=args.pos_noise_m, rot_noise_rad=args.rot_noise_rad,
            loss=args.loss, duplication=args.duplication, reorder=args.reorder,
            occlusion=args.occlusion, latency_s=args.latency_ms * 1e-3,
            jitter_s=args.jitter_ms * 1e-3, seed=args.seed, first_frame=args.first_frame,
        )  # fmt: skip
        pose_fn = ve.scripted_pose_fn(args.motion, args.radius, args.period, args.height)
        sender = ve.RealTimeSender(st, dest, pose_fn, bind=bind)
    except (ValueError, OSError) as exc:
        print(f"{PROG} stream: error: {exc}", file=sys.stderr)
        return 2
    try:
        sender.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        sender.close()
    summary = ve.stats_dict(st)
    summary["sent"] = sender.sent
    summary["send_errors"] = sender.send_errors
    print(json.dumps({"stream": f"{dest[0]}:{dest[1]}", **summary}), file=sys.stderr)
    return 0


def _frame_lines(src, as_json: bool) -> list[str]:
    lines = []
    for name, body in src.rigid_bodies.items():
        pos = [float(v) for v in body.position]
        quat = [float(v) for v in body.quaternion]
        if as_json:
            rec = {
                "frame": src.frame_number,
                "object": name,
                "position_m": pos,
                "quaternion_wxyz": quat,
                "t_recv_ns": src.timestamp_ns,
                "clock": src.last_ts_kind,
            }
            if body.occluded:
                rec["repeated"] = True
            lines.append(json.dumps(rec))
        else:
            p = " ".join(f"{v:+.5f}" for v in pos)
            q = " ".join(f"{v:+.5f}" for v in quat)
            lines.append(f"frame {src.frame_number:10d}  {name:<24s}  pos_m {p}  quat_wxyz {q}")
    return lines


def _listen(args: argparse.Namespace) -> int:
    from drivers.mocap.vicon_udp import ViconUDPSource

    try:
        src = ViconUDPSource(
            bind=args.bind,
            port=args.port,
            allowlist=args.allow or ["127.0.0.1"],
            objects=args.object or (),
            pos_bound_m=args.pos_bound_m,
        )
    except (ValueError, OSError) as exc:
        print(f"{PROG} listen: error: {exc}", file=sys.stderr)
        return 2
    got = 0
    rc = 0
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    try:
        while args.count is None or got < args.count:
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                break
            wait = 0.5 if remaining is None else min(0.5, remaining)
            if not src.wait_for_next_frame(wait) or not src.rigid_bodies:
                continue
            got += 1
            for line in _frame_lines(src, args.json):
                print(line, flush=True)
        if args.count is not None and got < args.count:
            print(f"{PROG} listen: timed out with {got} of {args.count} frames", file=sys.stderr)
            rc = 1
    except KeyboardInterrupt:
        rc = 130
    finally:
        summary = src.counter_summary()
        src.close()
    if args.json:
        print(json.dumps({"frames": got, "counters": summary}), flush=True)
    else:
        rejects = " ".join(f"{k}={summary[k]}" for k in wire.REJECT_NAMES)
        print(f"frames={got} accepted={summary['accepted']} absent={summary['absent']} "
              f"rejects: {rejects}", flush=True)  # fmt: skip
    return rc


@guarded("hil-vicon")
def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``hil-vicon``; returns the exit status (2 for bad arguments)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0), or a bad argument, said in one line (2)
        return int(exc.code or 0)
    return _stream(args) if args.cmd == "stream" else _listen(args)


if __name__ == "__main__":
    sys.exit(main())
