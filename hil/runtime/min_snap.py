"""Minimum-snap piecewise polynomials through waypoints (paper section IV).

Planned once at setup (numpy), evaluated per tick by :func:`hil.runtime.trajectory.eval_reference`.

Each axis is an independent equality-constrained QP over the coefficients of
degree-9 segments: minimise ``sum_k int_0^T_k (p_k''''(tau))^2 dtau`` subject to
the waypoint positions, derivatives 1-4 zero at the first and last waypoint, and
continuity of derivatives 0-4 at interior waypoints (whose derivatives are
otherwise free). The QP is solved in closed form via its KKT system. Each segment
is solved in normalised time ``s = tau / T_k`` so that short and long segments
give equally well-conditioned rows.

This search space (degree 9, derivatives 0-4 shared at each interior waypoint) is
the one of Richter, Bry & Roy's unconstrained formulation, so the optimum is the
same; the KKT form is simply shorter to write. Pinning the 4th derivative at the
ends is what needs degree 9 (10 end conditions on one segment).
"""

from __future__ import annotations

from math import factorial

import numpy as np

DEGREE = 9
N_COEF = DEGREE + 1
N_BOUNDARY = 4  # derivatives 1..4 pinned to zero at the start and the end
CONTINUITY = 4  # derivatives 1..4 continuous at interior waypoints (plus position)
SNAP = 4


def _falling(i: int, d: int) -> float:
    """i (i-1) ... (i-d+1): the factor d/dx^d brings down from x^i."""
    return factorial(i) / factorial(i - d) if i >= d else 0.0


def _deriv_row(d: int, s: float) -> np.ndarray:
    """Row r with r @ c = d^d/ds^d sum_i c_i s^i at s."""
    row = np.zeros(N_COEF)
    for i in range(d, N_COEF):
        row[i] = _falling(i, d) * s ** (i - d)
    return row


def _snap_gram_unit() -> np.ndarray:
    """Q with c @ Q @ c = int_0^1 (d^4/ds^4 sum_i c_i s^i)^2 ds."""
    q = np.zeros((N_COEF, N_COEF))
    for i in range(SNAP, N_COEF):
        for j in range(SNAP, N_COEF):
            p = i + j - 2 * SNAP
            q[i, j] = _falling(i, SNAP) * _falling(j, SNAP) / (p + 1)
    return q


def _check_inputs(waypoints: np.ndarray, segment_times: np.ndarray) -> tuple[int, float]:
    if waypoints.ndim != 2 or waypoints.shape[1] != 3 or waypoints.shape[0] < 2:
        raise ValueError(f"waypoints must have shape (n>=2, 3), got {waypoints.shape}")
    m = waypoints.shape[0] - 1
    if segment_times.shape != (m,):
        raise ValueError(f"segment_times must have shape ({m},), got {segment_times.shape}")
    if not np.all(np.isfinite(waypoints)) or not np.all(np.isfinite(segment_times)):
        raise ValueError("waypoints and segment_times must be finite")
    if np.any(segment_times <= 0.0):
        raise ValueError(f"segment_times must be > 0, got {segment_times.tolist()}")
    return m, float(np.mean(segment_times))


def _to_physical(cn: np.ndarray, segment_times: np.ndarray) -> np.ndarray:
    """Normalised coefficients (m, 3, N) -> coefficients of tau = s T (c_i / T^i)."""
    powers = np.arange(N_COEF)
    scale = segment_times[:, None] ** (-powers[None, :])  # (m, N)
    return cn * scale[:, None, :]


def _knots(segment_times: np.ndarray, t0: float) -> np.ndarray:
    return t0 + np.concatenate(([0.0], np.cumsum(segment_times)))


def plan_min_snap(
    waypoints: np.ndarray, segment_times: np.ndarray, t0: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-snap trajectory: ``(coef (m,3,10), knots (m+1,))`` in the eval_reference layout.

    ``waypoints`` (m+1, 3) are hit at ``knots``; ``knots[0] = t0``. Rest (derivatives
    1-4 zero) at both ends, derivatives 0-4 continuous at interior waypoints.
    """
    w = np.asarray(waypoints, dtype=np.float64)
    times = np.asarray(segment_times, dtype=np.float64).reshape(-1)
    m, t_ref = _check_inputs(w, times)
    n = m * N_COEF
    q_unit = _snap_gram_unit()

    # Cost: sum_k T_k^-7 cn_k Q cn_k (physical snap = T^-4 d4/ds4, dtau = T ds),
    # multiplied by t_ref^7 for scale; the argmin is unchanged.
    q = np.zeros((n, n))
    for k in range(m):
        sl = slice(k * N_COEF, (k + 1) * N_COEF)
        q[sl, sl] = q_unit * (t_ref / times[k]) ** (2 * SNAP - 1)

    rows: list[np.ndarray] = []
    rhs: list[np.ndarray] = []

    def add(row: np.ndarray, b: np.ndarray) -> None:
        rows.append(row)
        rhs.append(b)

    zero3 = np.zeros(3)
    # Start and end: position, and derivatives 1..4 at rest.
    for d in range(N_BOUNDARY + 1):
        r = np.zeros(n)
        r[:N_COEF] = _deriv_row(d, 0.0)
        add(r, w[0] if d == 0 else zero3)
        r = np.zeros(n)
        r[(m - 1) * N_COEF :] = _deriv_row(d, 1.0)
        add(r, w[m] if d == 0 else zero3)
    # Interior waypoints: both sides hit the position, derivatives 1..4 continuous.
    for k in range(1, m):
        a = slice((k - 1) * N_COEF, k * N_COEF)
        b = slice(k * N_COEF, (k + 1) * N_COEF)
        r = np.zeros(n)
        r[a] = _deriv_row(0, 1.0)
        add(r, w[k])
        r = np.zeros(n)
        r[b] = _deriv_row(0, 0.0)
        add(r, w[k])
        for d in range(1, CONTINUITY + 1):
            r = np.zeros(n)
            # physical: T_a^-d p_a^(d)(1) - T_b^-d p_b^(d)(0) = 0, scaled by t_ref^d
            r[a] = _deriv_row(d, 1.0) * (t_ref / times[k - 1]) ** d
            r[b] = -_deriv_row(d, 0.0) * (t_ref / times[k]) ** d
            add(r, zero3)

    a_mat = np.array(rows)
    b_mat = np.array(rhs)  # (n_con, 3): one right-hand side per axis
    n_con = a_mat.shape[0]
    kkt = np.zeros((n + n_con, n + n_con))
    kkt[:n, :n] = 2.0 * q
    kkt[:n, n:] = a_mat.T
    kkt[n:, :n] = a_mat
    full_rhs = np.zeros((n + n_con, 3))
    full_rhs[n:] = b_mat
    sol = np.linalg.solve(kkt, full_rhs)[:n]  # (n, 3)
    cn = sol.reshape(m, N_COEF, 3).transpose(0, 2, 1)
    coef = np.ascontiguousarray(_to_physical(cn, times))
    return coef, _knots(times, t0)


def plan_rest_to_rest(
    waypoints: np.ndarray, segment_times: np.ndarray, t0: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Naive baseline: one degree-9 rest-to-rest polynomial per segment.

    Same waypoints, times and end conditions as :func:`plan_min_snap` (and trivially
    C^4, everything being zero at the stops), but the robot halts at every waypoint.
    """
    w = np.asarray(waypoints, dtype=np.float64)
    times = np.asarray(segment_times, dtype=np.float64).reshape(-1)
    m, _ = _check_inputs(w, times)
    # Normalised: p(s) = w0 + (w1 - w0) h(s), h = rest-to-rest 0 -> 1 of degree 9.
    a = np.array([_deriv_row(d, s) for s in (0.0, 1.0) for d in range(N_BOUNDARY + 1)])
    b = np.zeros(N_COEF)
    b[N_BOUNDARY + 1] = 1.0  # h(1) = 1
    h = np.linalg.solve(a, b)
    cn = np.zeros((m, 3, N_COEF))
    for k in range(m):
        cn[k] = np.outer(w[k + 1] - w[k], h)
        cn[k, :, 0] += w[k]
    return np.ascontiguousarray(_to_physical(cn, times)), _knots(times, t0)


def snap_cost(coef: np.ndarray, knots: np.ndarray) -> float:
    """Exact integrated squared snap, summed over segments and axes."""
    q_unit = _snap_gram_unit()
    total = 0.0
    for k in range(coef.shape[0]):
        t = float(knots[k + 1] - knots[k])
        powers = np.arange(coef.shape[2])
        cn = coef[k] * t ** powers[None, :]  # back to normalised time
        total += float(np.einsum("ai,ij,aj->", cn, q_unit, cn)) * t ** (1 - 2 * SNAP)
    return total


def poly_derivative(coef: np.ndarray, seg: int, tau: float, d: int) -> np.ndarray:
    """d-th derivative (any d) of segment ``seg`` at local time ``tau``, per axis (3,)."""
    out = np.zeros(3)
    for i in range(d, coef.shape[2]):
        out += coef[seg, :, i] * _falling(i, d) * tau ** (i - d)
    return out
