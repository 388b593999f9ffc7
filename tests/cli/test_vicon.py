"""hil-vicon: stream decodes with a plain struct reader, listen prints JSON frames and
reject counts or times out, one-line argument errors, --help."""

from __future__ import annotations

import contextlib
import io
import json
import math
import socket
import struct
import threading
import time

import pytest

from hil.cli import vicon as cli
from tests.support.vicon import encode, free_port


def plain_struct_reader(data: bytes) -> tuple[int, list[tuple]]:
    """A reader written from the byte table alone, independent of our parser."""
    frame, count = struct.unpack("<IB", data[:5])
    items, off = [], 5
    for _ in range(count):
        item = struct.unpack("<BH24s6d", data[off : off + 75])
        items.append(item)
        off += 75
    return frame, items


def test_stream_datagrams_decode_with_a_plain_struct_reader(capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(5.0)
        port = rx.getsockname()[1]
        rc = cli.main(["stream", "--dest", f"127.0.0.1:{port}", "--object", "bee",
                       "--duration", "0.2", "--block-size", "256", "--motion", "circle",
                       "--rate", "200"])  # fmt: skip
        assert rc == 0
        frames = []
        rx.settimeout(0.2)
        with contextlib.suppress(TimeoutError):
            while len(frames) < 1000:
                data, addr = rx.recvfrom(4096)
                assert addr[0] == "127.0.0.1" and len(data) == 256
                assert data[80:] == b"\0" * 176
                frames.append(plain_struct_reader(data))
    report = json.loads(capsys.readouterr().err.strip().splitlines()[-1])
    # 0.2 s at 200 Hz: 40 frame slots, each sent or (a loaded machine woke the pacer a
    # whole frame late, or past the end) reported skipped; on loopback every sent one
    # arrives
    assert len(frames) == report["sent"] > 0
    assert 39 <= report["sent"] + report["skipped"] <= 41
    numbers = [f for f, _ in frames]
    # consecutive frame numbers, except where the emulator reported a frame it skipped
    # (its pacing woke a whole frame late: a shared machine pausing)
    assert numbers == sorted(set(numbers)) and numbers[0] == 0
    assert numbers[-1] + 1 - len(numbers) <= report["skipped"]
    for _, items in frames:
        item_id, size, name, x, y, z, rx_, ry, rz = items[0]
        assert (item_id, size, name.rstrip(b"\0")) == (0, 72, b"bee")
        assert math.hypot(x, y) == pytest.approx(100.0, abs=1.0)  # 0.1 m circle, in mm
        assert z == pytest.approx(100.0, abs=1.0)
        assert all(math.isfinite(v) for v in (rx_, ry, rz))


def test_listen_prints_json_frames_and_reject_counts(capsys):
    port = free_port()
    result = {}

    def listen():
        result["rc"] = cli.main(["listen", "--port", str(port), "--count", "5",
                                 "--timeout", "10", "--json"])  # fmt: skip

    t = threading.Thread(target=listen)
    t.start()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.bind(("127.0.0.1", 0))
        deadline = time.monotonic() + 10
        frame = 100
        while t.is_alive() and time.monotonic() < deadline:
            tx.sendto(b"\x00\x01", ("127.0.0.1", port))  # a short one each round
            tx.sendto(encode(frame, {"bee": (0.0, 0.0, 0.5, 0, 0, 0)}), ("127.0.0.1", port))
            frame += 1
            time.sleep(0.02)
    t.join(timeout=10)
    assert not t.is_alive() and result["rc"] == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    frames, summary = lines[:-1], lines[-1]
    assert len(frames) == 5
    assert [f["frame"] for f in frames] == sorted(f["frame"] for f in frames)
    assert frames[0]["object"] == "bee" and frames[0]["position_m"] == [0.0, 0.0, 0.5]
    assert frames[0]["quaternion_wxyz"] == [1.0, 0.0, 0.0, 0.0]
    # each good frame follows a short one; the listener may bind between the two of the
    # first round, so at least 4 short ones reach it
    assert summary["frames"] == 5 and summary["counters"]["short_header"] >= 4


def test_listen_times_out_with_status_1(capsys):
    rc = cli.main(["listen", "--port", str(free_port()), "--count", "1", "--timeout", "0.2"])
    captured = capsys.readouterr()
    assert rc == 1 and "timed out with 0 of 1" in captured.err
    assert captured.out.startswith("frames=0") and "frame_not_advancing=0" in captured.out


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["stream", "--dest", "nohostport"], "HOST:PORT"),
        (["stream", "--dest", "127.0.0.1:99999"], "port must be in"),
        (["stream", "--dest", "239.1.2.3:51001"], "not a unicast"),
        (["stream", "--rate", "3000"], "--rate must be in"),
        (["stream", "--object", "x" * 30], "object name"),
        (["stream", "--block-size", "64", "--duration", "0.01"], "block_size"),
        (["listen", "--count", "0"], "--count must be in"),
        (["listen", "--port", "abc"], "port must be a number"),
        ([], "required"),
    ],
)
def test_bad_arguments_give_one_line_error_and_status_2(argv, needle, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1


def test_help_exits_0():
    with contextlib.redirect_stdout(io.StringIO()) as out:
        assert cli.main(["stream", "--help"]) == 0
    assert "--dest HOST:PORT" in out.getvalue() and "--block-size" in out.getvalue()


def test_stream_refuses_a_name_that_leaves_no_nul(capsys):
    try:
        rc = cli.main(["stream", "--object", "x" * 24, "--duration", "0.01"])
    except SystemExit as e:  # argparse's own exit
        rc = e.code
    assert rc == 2
    assert "at most 23 bytes" in capsys.readouterr().err
