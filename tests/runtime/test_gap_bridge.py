"""Pose gaps (hil/runtime/gap_bridge.py): the estimator's rates survive an occlusion.

The case that cut off a healthy flight: the robot turning at 20 rad/s about z, a 500 Hz
pose stream, five frames missing (a 10 ms hole, 12 ms between real frames). Held, the
filters' input stands still through the hole and the resumed frame is a step the size
of the whole gap's turn: the yaw rate estimate overshoots (54 rad/s was seen). Bridged,
the input carries on with the rate estimated when the gap began.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.core.config import load_config
from hil.runtime.estimator import (
    ES_N,
    ES_OMEGA,
    ES_POS,
    ES_VEL,
    estimator_params,
    estimator_reset,
    estimator_state,
    estimator_update,
)
from hil.runtime.gap_bridge import bridge_pose, gap_params, gap_state

DT = 1e-4
TICKS_PER_FRAME = 20  # 500 Hz
RATE = 20.0  # rad/s about z
SPEED = 0.3  # m/s along x


def _pose_at(t: float) -> np.ndarray:
    a = RATE * t
    c, s = math.cos(a), math.sin(a)
    p = np.zeros(12)
    p[0] = SPEED * t
    p[2] = 0.1
    p[3:12] = [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0]
    return p


def _fly_through_a_gap(bridge: bool, missing: range) -> tuple[np.ndarray, np.ndarray]:
    """Yaw rate and x velocity estimates per tick over 0.2 s with frames ``missing``."""
    cfg = load_config(overrides=[f"estimator.bridge_gaps={str(bridge).lower()}"])
    fp, fs, est = estimator_params(cfg, DT), estimator_state(), np.zeros(ES_N)
    gp, gs, bridged = gap_params(cfg, DT), gap_state(), np.zeros(12)
    pose = _pose_at(0.0)
    estimator_reset(fs, pose[0:3], pose[3:12])
    last = 0
    wz, vx = [], []
    for k in range(2000):
        if k % TICKS_PER_FRAME == 0 and k // TICKS_PER_FRAME not in missing:
            pose, last = _pose_at(k * DT), k
        if bridge_pose(gp, gs, k, last, True, pose, est, bridged):
            estimator_update(fp, fs, bridged[0:3], bridged[3:12], est)
        else:
            estimator_update(fp, fs, pose[0:3], pose[3:12], est)
        wz.append(est[ES_OMEGA + 2])
        vx.append(est[ES_VEL])
    return np.array(wz), np.array(vx)


GAP = range(50, 55)  # frames 50-54 missing: ticks 1000-1099
AFTER = slice(1100, 1400)  # from the resumed frame on


def test_held_pose_overshoots_after_the_gap():
    wz, vx = _fly_through_a_gap(False, GAP)
    assert wz[AFTER].max() > 1.3 * RATE  # the failure this module exists for
    assert abs(vx[AFTER] - SPEED).max() > 0.3 * SPEED


def test_bridged_rates_stay_within_20_percent_through_and_after_the_gap():
    wz, vx = _fly_through_a_gap(True, GAP)
    steady = slice(600, 1000)  # settled, before the gap
    assert np.abs(wz[steady] - RATE).max() < 0.05 * RATE
    assert np.abs(wz[1000:1400] - RATE).max() < 0.2 * RATE
    assert np.abs(vx[1000:1400] - SPEED).max() < 0.2 * SPEED


def test_without_gaps_bridging_changes_nothing():
    a = _fly_through_a_gap(True, range(0))
    b = _fly_through_a_gap(False, range(0))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_bridge_waits_a_frame_and_a_half_and_never_before_the_first_frame():
    cfg = load_config()
    gp, gs, out = gap_params(cfg, DT), gap_state(), np.zeros(12)
    est = np.zeros(ES_N)
    pose = _pose_at(0.0)
    assert not bridge_pose(gp, gs, 500, 0, False, pose, est, out)  # no frame yet
    assert not bridge_pose(gp, gs, 30, 0, True, pose, est, out)  # 1.5 frames: still on time
    est[ES_VEL] = 1.0
    assert bridge_pose(gp, gs, 31, 0, True, pose, est, out)  # the gap begins: v = 1 m/s
    est[ES_VEL] = 5.0
    est[ES_POS] = 5.0  # neither is the source now: the last frame and the gap's start are
    assert bridge_pose(gp, gs, 40, 0, True, pose, est, out)
    assert out[0] == pytest.approx(pose[0] + 1.0 * (40 - TICKS_PER_FRAME / 2) * DT)
