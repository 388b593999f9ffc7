"""Vicon UDP backend over real loopback sockets (ephemeral, bounded); ``hil-vicon``:
tests/cli/test_vicon.py."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest

from drivers.mocap import source as mcs
from drivers.mocap import vicon_wire as w
from drivers.mocap.vicon_udp import TS_KERNEL, TS_MONOTONIC, ViconUDPSource
from hil.core.config import load_config
from tests.support.vicon import encode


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


def test_defaults_are_loopback_port_51001():
    """Left out, bind/port/allowlist are the shipped [vicon] ones: loopback, 51001."""
    vicon = load_config()["vicon"]
    assert (vicon["bind"], vicon["port"], vicon["allowlist"]) == ("127.0.0.1", 51001,
                                                                   "127.0.0.1")
    with ViconUDPSource(port=0) as src:  # port 0: the shipped 51001 may be taken here
        assert src.address[0] == "127.0.0.1"
        assert "127.0.0.1" in src.allowlist and "10.0.0.1" not in src.allowlist
        assert src.pos_bound_m == vicon["pos_bound_m"]
        assert src.state[w.ST_WINDOW] == vicon["frame_window"]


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
    assert st.params[ve.P_RATE_HZ] == 250.0 and st.ints[ve.I_BLOCK_SIZE] == 256
    with mcs.connect("vicon_udp", VICON_SECTION) as src:
        assert "10.9.8.7" in src.allowlist and "11.0.0.1" not in src.allowlist
        assert src.state[w.ST_WINDOW] == 1000 and src.pos_bound_m == 5.0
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
