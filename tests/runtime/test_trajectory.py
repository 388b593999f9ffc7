"""Minimum-snap planner and compiled reference evaluation."""

from __future__ import annotations

from math import factorial

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.runtime.min_snap import plan_min_snap, plan_rest_to_rest, poly_derivative, snap_cost
from hil.runtime.trajectory import (
    constant_reference,
    eval_reference,
    eval_reference_many,
    sample_reference,
)

W3 = np.array([[0.0, 0.0, 0.10], [0.06, 0.08, 0.12], [0.12, 0.0, 0.10]])
W5 = np.array(
    [[0.0, 0.0, 0.1], [0.05, 0.02, 0.12], [0.08, -0.04, 0.09], [0.02, -0.1, 0.11], [-0.05, 0, 0.1]]
)
T5 = np.array([0.4, 0.7, 0.3, 0.9])


def _scale(w: np.ndarray, times: np.ndarray, d: int) -> float:
    """Natural size of the d-th derivative, for relative tolerances."""
    span = float(np.ptp(w, axis=0).max()) or 1.0
    return span / float(times.min()) ** d


def _eval(coef: np.ndarray, knots: np.ndarray, t: float) -> np.ndarray:
    out = np.zeros((5, 3))
    eval_reference(coef, knots, t, out)
    return out


CASES = [
    (W3, np.array([0.5, 0.5]), 2.0),
    (W3, np.array([0.3, 1.1]), 0.0),
    (W5, T5, 1.25),
    (W3[[0, 2]], np.array([0.8]), 0.0),
]


@pytest.mark.parametrize("w,times,t0", CASES)
def test_boundary_derivatives_zero(w: np.ndarray, times: np.ndarray, t0: float) -> None:
    coef, knots = plan_min_snap(w, times, t0)
    m = len(times)
    for d in range(1, 5):
        tol = 1e-9 * _scale(w, times, d)
        assert np.allclose(poly_derivative(coef, 0, 0.0, d), 0.0, atol=tol)
        assert np.allclose(poly_derivative(coef, m - 1, times[-1], d), 0.0, atol=tol)
        # and through the compiled evaluator just inside the span (not its clamp branch)
        eps = 1e-9 * times.min()
        inside0 = _eval(coef, knots, knots[0] + eps)[d]
        inside1 = _eval(coef, knots, knots[-1] - eps)[d]
        assert np.allclose(inside0, 0.0, atol=1e-3 * _scale(w, times, d))
        assert np.allclose(inside1, 0.0, atol=1e-3 * _scale(w, times, d))


@pytest.mark.parametrize("w,times,t0", CASES)
def test_waypoints_hit_at_their_times(w: np.ndarray, times: np.ndarray, t0: float) -> None:
    coef, knots = plan_min_snap(w, times, t0)
    assert np.allclose(knots, t0 + np.concatenate(([0.0], np.cumsum(times))))
    for k in range(len(w)):
        assert np.allclose(_eval(coef, knots, knots[k])[0], w[k], atol=1e-10)
    for k in range(len(times)):  # each segment ends on the next waypoint
        assert np.allclose(poly_derivative(coef, k, times[k], 0), w[k + 1], atol=1e-10)


@pytest.mark.parametrize("w,times,t0", CASES)
def test_continuity_at_interior_knots(w: np.ndarray, times: np.ndarray, t0: float) -> None:
    coef, knots = plan_min_snap(w, times, t0)
    for k in range(1, len(times)):
        for d in range(5):
            left = poly_derivative(coef, k - 1, times[k - 1], d)
            right = poly_derivative(coef, k, 0.0, d)
            assert np.allclose(left, right, rtol=0, atol=1e-8 * _scale(w, times, d)), (k, d)
        # the interior derivatives are free, not pinned to zero: velocity there is not 0
        assert np.linalg.norm(poly_derivative(coef, k, 0.0, 1)) > 1e-3 * _scale(w, times, 1)


def test_eval_matches_left_and_right_limits_at_knot() -> None:
    coef, knots = plan_min_snap(W3, np.array([0.5, 0.5]), 2.0)
    eps = 1e-9
    lo = _eval(coef, knots, knots[1] - eps)
    hi = _eval(coef, knots, knots[1] + eps)
    at = _eval(coef, knots, knots[1])
    for d in range(5):
        tol = 1e-5 * _scale(W3, np.array([0.5]), d)
        assert np.allclose(lo[d], at[d], atol=tol) and np.allclose(hi[d], at[d], atol=tol)


@pytest.mark.parametrize("w,times,t0", CASES[:3])
def test_snap_strictly_lower_than_rest_to_rest(w: np.ndarray, times: np.ndarray, t0: float) -> None:
    coef, knots = plan_min_snap(w, times, t0)
    naive_coef, naive_knots = plan_rest_to_rest(w, times, t0)
    # the baseline really is a valid competitor: same waypoints, times, end conditions
    for k in range(len(w)):
        assert np.allclose(_eval(naive_coef, naive_knots, naive_knots[k])[0], w[k])
    assert np.allclose(naive_knots, knots)
    j_opt = snap_cost(coef, knots)
    j_naive = snap_cost(naive_coef, naive_knots)
    assert j_opt < j_naive
    assert j_opt < 0.9 * j_naive  # not a rounding-level win


def test_snap_cost_matches_quadrature() -> None:
    coef, knots = plan_min_snap(W3, np.array([0.4, 0.6]))
    t = np.linspace(knots[0], knots[-1], 200001)
    snap = sample_reference(coef, knots, t)[:, 4]
    quad = np.trapezoid(np.sum(snap**2, axis=1), t)
    assert quad == pytest.approx(snap_cost(coef, knots), rel=1e-4)


def _hermite(d0: np.ndarray, d1: np.ndarray, tseg: float) -> np.ndarray:
    """Degree-9 segment (3, 10) with derivatives 0..4 given at both ends (5, 3)."""
    rows = []
    for tau in (0.0, tseg):
        for d in range(5):
            r = np.zeros(10)
            for i in range(d, 10):
                r[i] = factorial(i) / factorial(i - d) * tau ** (i - d)
            rows.append(r)
    return np.linalg.solve(np.array(rows), np.vstack([d0, d1])).T


def test_minimum_over_free_interior_derivatives() -> None:
    """Any other choice of the interior derivatives (Richter et al.'s free variables) costs more."""
    times = T5
    coef, knots = plan_min_snap(W5, times)
    j_opt = snap_cost(coef, knots)
    m = len(times)
    # derivatives 0..4 at each knot of the optimum
    derivs = [np.array([poly_derivative(coef, 0, 0.0, d) for d in range(5)])]
    for k in range(m):
        derivs.append(np.array([poly_derivative(coef, k, times[k], d) for d in range(5)]))
    rng = np.random.default_rng(3)
    for _ in range(20):
        pert = [x.copy() for x in derivs]
        for k in range(1, m):
            for d in range(1, 5):
                pert[k][d] += rng.normal(0.0, 1e-2 * _scale(W5, times, d), 3)
        trial = np.array([_hermite(pert[k], pert[k + 1], times[k]) for k in range(m)])
        assert snap_cost(trial, knots) > j_opt
    # and rebuilding from the optimum's own derivatives reproduces it (sanity of the above)
    same = np.array([_hermite(derivs[k], derivs[k + 1], times[k]) for k in range(m)])
    assert snap_cost(same, knots) == pytest.approx(j_opt, rel=1e-7)


def test_axes_are_independent() -> None:
    w = W3.copy()
    coef_a, _ = plan_min_snap(w, np.array([0.5, 0.5]))
    w[1, 1] += 0.05
    coef_b, _ = plan_min_snap(w, np.array([0.5, 0.5]))
    assert np.allclose(coef_a[:, 0], coef_b[:, 0]) and np.allclose(coef_a[:, 2], coef_b[:, 2])
    assert not np.allclose(coef_a[:, 1], coef_b[:, 1])


def test_eval_outside_span_holds_end_positions() -> None:
    coef, knots = plan_min_snap(W3, np.array([0.5, 0.5]), 2.0)
    for t in (-1.0, 0.0, 1.99, knots[0]):
        out = _eval(coef, knots, t)
        assert np.allclose(out[0], W3[0], atol=1e-12)
        assert np.all(out[1:] == 0.0)
    for t in (knots[-1], 3.2, 100.0):
        out = _eval(coef, knots, t)
        assert np.allclose(out[0], W3[-1], atol=1e-12)
        assert np.all(out[1:] == 0.0)


def test_constant_reference_unchanged() -> None:
    coef, knots = constant_reference(np.array([0.01, -0.02, 0.1]), 0.5, 4.0)
    assert coef.shape == (1, 3, 10) and knots.tolist() == [0.5, 4.0]
    for t in (0.0, 1.0, 9.0):
        out = _eval(coef, knots, t)
        assert np.allclose(out[0], [0.01, -0.02, 0.1]) and np.all(out[1:] == 0.0)


def test_batch_eval_matches_single() -> None:
    coef, knots = plan_min_snap(W5, T5, 1.0)
    t = np.linspace(0.0, 4.0, 333)
    out = np.zeros((t.shape[0], 5, 3))
    eval_reference_many(coef, knots, t, out)
    for k in (0, 50, 100, 200, 332):
        assert np.array_equal(out[k], _eval(coef, knots, t[k]))
    assert np.array_equal(sample_reference(coef, knots, t), out)


@pytest.mark.parametrize(
    "w,times",
    [
        (W3[:1], np.array([])),
        (W3, np.array([0.5])),
        (W3, np.array([0.5, 0.0])),
        (W3, np.array([0.5, -1.0])),
        (W3[:, :2], np.array([0.5, 0.5])),
    ],
)
def test_planner_rejects_bad_input(w: np.ndarray, times: np.ndarray) -> None:
    with pytest.raises(ValueError):
        plan_min_snap(w, times)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(2, 5),
    seed=st.integers(0, 2**31 - 1),
)
def test_properties_random_waypoints(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    w = rng.uniform(-0.1, 0.1, (n, 3))
    times = rng.uniform(0.1, 2.0, n - 1)
    coef, knots = plan_min_snap(w, times, 0.3)
    for k in range(n):
        assert np.allclose(_eval(coef, knots, knots[k])[0], w[k], atol=1e-9)
    for d in range(1, 5):
        tol = 1e-7 * _scale(w, times, d)
        assert np.allclose(poly_derivative(coef, 0, 0.0, d), 0.0, atol=tol)
        assert np.allclose(poly_derivative(coef, n - 2, times[-1], d), 0.0, atol=tol)
        for k in range(1, n - 1):
            left = poly_derivative(coef, k - 1, times[k - 1], d)
            assert np.allclose(left, poly_derivative(coef, k, 0.0, d), atol=tol)
    naive = plan_rest_to_rest(w, times, 0.3)
    assert snap_cost(coef, knots) <= snap_cost(*naive) * (1 + 1e-9)
    if n > 2:
        assert snap_cost(coef, knots) < snap_cost(*naive)
