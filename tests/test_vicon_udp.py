"""Vicon UDP backend and ``hil-vicon`` over real loopback sockets (ephemeral, bounded)."""

from __future__ import annotations

import contextlib
import io
import json
import math
import socket
import struct
import threading
import time

import numpy as np
import pytest

from drivers.mocap import source as mcs
from drivers.mocap import vicon_wire as w
from drivers.mocap.vicon_udp import TS_KERNEL, TS_MONOTONIC, ViconUDPSource
from hil.cli import vicon as cli
from hil.core.config import load_config


def encode(frame: int, poses: dict[str, tuple], block: int = 256) -> bytes:
    names = np.stack([w.name_bytes(n) for n in poses])
    arr = np.array([poses[n] for n in poses], dtype=float)
    buf = np.zeros(2048, dtype=np.uint8)
    n = w.encode_datagram(buf, frame, names, arr, np.ones(len(poses), dtype=np.bool_), block)
    return buf[:n].tobytes()


@pytest.fixture
def sender():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    yield s
    s.close()


@pytest.fixture
def receiver():
    src = ViconUDPSource(port=0, objects=["bee"])
    yield src
    src.close()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_defaults_are_loopback_port_51001():
    """Left out, bind/port/allowlist are the shipped [vicon] ones: loopback, 51001."""
    vicon = load_config()["vicon"]
    assert (vicon["bind"], vicon["port"], vicon["allowlist"]) == ("127.0.0.1", 51001,
                                                                   "127.0.0.1")
    with ViconUDPSource(port=0) as src:  # port 0: the shipped 51001 may be taken here
        assert src.address[0] == "127.0.0.1"
        assert "127.0.0.1" in src.allowlist and "10.0.0.1" not in src.allowlist
        assert src.pos_bound_m == vicon["pos_bound_m"]
        assert src.state[w.VS_WINDOW] == vicon["frame_window"]


def test_receive_frame_with_pose_quaternion_and_kernel_timestamp(receiver, sender):
    rot = (0.0, 0.0, math.pi / 2)
    sender.sendto(encode(11, {"wand": (1, 1, 1, 0, 0, 0), "bee": (0.1, 0.2, 0.3, *rot)}),
                  receiver.address)  # fmt: skip
    before = time.time_ns()
    assert receiver.wait_for_next_frame(timeout=2.0)
    assert receiver.frame_number == 11
    assert set(receiver.rigid_bodies) == {"bee"}  # filtered to the configured object
    bee = receiver.rigid_body("bee")
    np.testing.assert_allclose(bee.position, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(bee.quaternion, [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)],
                               atol=1e-12)  # fmt: skip
    assert receiver.rigid_body("wand") is None
    assert receiver.has_timestamps and not receiver.has_latency
    if receiver.timestamp_kind == TS_KERNEL:  # Linux: SO_TIMESTAMPNS, CLOCK_REALTIME
        assert receiver.last_ts_kind == TS_KERNEL
        assert abs(receiver.timestamp_ns - before) < 5e9
    assert receiver.counter_summary()["accepted"] == 1


def test_monotonic_fallback_is_flagged(sender):
    with ViconUDPSource(port=0, kernel_timestamps=False) as src:
        sender.sendto(encode(1, {"bee": (0, 0, 0, 0, 0, 0)}), src.address)
        assert src.wait_for_next_frame(2.0)
        assert src.last_ts_kind == TS_MONOTONIC == src.timestamp_kind
        assert abs(src.timestamp_ns - time.clock_gettime_ns(time.CLOCK_MONOTONIC)) < 5e9
        assert set(src.rigid_bodies) == {"bee"}  # no object filter: everything


def test_source_not_in_allowlist_is_rejected_and_counted(sender):
    with ViconUDPSource(port=0, allowlist=["10.1.2.3", "192.168.0.0/16"]) as src:
        for i in range(3):
            sender.sendto(encode(i, {"bee": (0, 0, 0, 0, 0, 0)}), src.address)
        assert not src.wait_for_next_frame(timeout=0.3)
        assert src.reject_counts()["source"] == 3
        assert src.frame_number == -1 and not src.rigid_bodies


def test_garbage_is_counted_and_valid_frames_still_get_through(receiver, sender):
    good = encode(5, {"bee": (0.5, 0, 0, 0, 0, 0)})
    for data in (b"\x01\x02", good[:60], encode(4, {"bee": (50.0, 0, 0, 0, 0, 0)}), good, good):
        sender.sendto(data, receiver.address)
    assert receiver.wait_for_next_frame(2.0) and receiver.frame_number == 5
    assert not receiver.wait_for_next_frame(0.3)  # the duplicate is refused
    counts = receiver.reject_counts()
    assert counts["short_header"] == 1 and counts["item_size_overrun"] == 1
    assert counts["out_of_bound"] == 1 and counts["frame_not_advancing"] == 1


def test_registry_connects_by_name_and_accepts_new_backends():
    assert "vicon_udp" in mcs.available_backends()
    with mcs.connect("vicon_udp", {"port": 0, "object": "bee"}) as src:
        assert isinstance(src, ViconUDPSource) and src.objects == ("bee",)
    with pytest.raises(ValueError, match="unknown motion-capture backend"):
        mcs.connect("nope")
    with pytest.raises(ValueError, match="unknown vicon_udp option"):
        mcs.connect("vicon_udp", {"prot": 1})

    class Fake(mcs.MotionCaptureSource):
        def wait_for_next_frame(self, timeout=None):
            return True

        @property
        def rigid_bodies(self):
            R = np.eye(3)
            return {"cf1": mcs.RigidBody("cf1", np.zeros(3), R, mcs.matrix_to_quaternion(R))}

        @property
        def frame_number(self):
            return 1

    mcs.register_backend("fake_test", lambda cfg: Fake())
    src = mcs.connect("fake_test")
    assert src.wait_for_next_frame() and src.rigid_body("cf1").quaternion[0] == 1.0


VICON_SECTION = {**load_config()["vicon"], **{
    "bind": "127.0.0.1", "port": 0, "allowlist": "127.0.0.1, 10.0.0.0/8", "object": "bee",
    "pos_bound_m": 5.0, "frame_window": 1000, "rate_hz": 250.0, "block_size": 256,
    "loss": 0.0, "latency_s": 0.0, "jitter_s": 0.0,
}}  # fmt: skip


def test_one_config_section_builds_receiver_and_emulator(sender):
    from drivers.mocap.vicon_udp import EMULATOR_KEYS
    from firmware_sim import vicon_emulator as ve

    # the receiver ignores exactly the emulator's keys: the [vicon] ones, and two options
    # of make_emulator that the config does not carry
    assert set(ve._CONFIG_KEYS) | {"reorder_hold_s", "first_frame"} == EMULATOR_KEYS
    st = ve.emulator_from_config(VICON_SECTION, seed=1)
    assert st.params[ve.EP_RATE_HZ] == 250.0 and st.ints[ve.EI_BLOCK_SIZE] == 256
    with mcs.connect("vicon_udp", VICON_SECTION) as src:
        assert "10.9.8.7" in src.allowlist and "11.0.0.1" not in src.allowlist
        assert src.state[w.VS_WINDOW] == 1000 and src.pos_bound_m == 5.0
        pos, rot, vis = np.zeros((1, 3)), np.eye(3)[None], np.ones(1, dtype=np.bool_)
        buf = np.zeros(512, dtype=np.uint8)
        ve.capture(st, 0.0, pos, rot, vis)
        n = ve.release(st, 0.0, buf)
        sender.sendto(buf[:n].tobytes(), src.address)
        assert src.wait_for_next_frame(2.0) and set(src.rigid_bodies) == {"bee"}


def test_matrix_to_quaternion_matches_rotation_for_all_branches():
    rng = np.random.default_rng(1)
    for angles in [(0, 0, 0), (math.pi, 0, 0), (0, math.pi, 0), (0, 0, math.pi)] + [
        tuple(rng.uniform(-3, 3, 3)) for _ in range(50)
    ]:
        R = np.zeros((3, 3))
        w.euler_xyz_to_matrix(*angles, R)
        qw, qx, qy, qz = mcs.matrix_to_quaternion(R)
        Rq = np.array([
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ])  # fmt: skip
        np.testing.assert_allclose(Rq, R, atol=1e-12)
        assert qw >= 0


# ---- hil-vicon ----------------------------------------------------------------------------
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
    assert 20 <= len(frames) <= 41
    numbers = [f for f, _ in frames]
    report = json.loads(capsys.readouterr().err.strip().splitlines()[-1])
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
