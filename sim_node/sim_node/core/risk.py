"""Collision risk between agents: the paper's eq. 8 (pairwise), eq. 9 (total) and eq. 15 (credit).

Pure numpy, importable alone. The model (section 3.4): each vehicle is a circle whose diameter is
its diagonal, moving at constant speed and heading. Over the horizon ``[0, H]`` vehicle B sweeps
a corridor (a capsule of radius r_B around the segment from its position to where it will be at
``t = H``). The conflict zone is where the two swept corridors overlap. Vehicle A is *in the
zone* at time t when its circle overlaps B's corridor, i.e. when its centre is closer than
``R = r_A + r_B`` to B's future path segment (its circle then lies inside its own corridor, so
the overlap lies in both). That set of times is an interval ``[t1, t3]`` because the distance
from a point moving on a line to a convex set is convex in time; B's interval ``[t4, t2]`` is
found the same way against A's segment. Then (eq. 8, union taken as the span from the first
entry to the last exit, as the paper's text says)::

    P = |[t1, t3] ∩ [t4, t2]| / (max(t3, t2) - min(t1, t4))

Degenerate cases (defined here, tested in tests/sim/test_risk.py):

- Only future times count: both intervals are clipped to ``[0, H]``; an empty interval gives 0.
- Circles already overlapping (centre distance < R, identical positions included): P = 1, the
  contact is happening now.
- Diverging paths (the crossing point lies behind a vehicle): that vehicle never comes within R
  of the other's future segment, its interval is empty and P = 0.
- Parallel or same-line paths: handled by the same capsule test, no special case. Corridors that
  are R or more apart never overlap (P = 0); a vehicle closing in on another along the same line
  gets the overlap of the two occupancy intervals.
- A stopped vehicle (speed < 1e-6 m/s) sweeps no corridor, only its circle: it is either in the
  zone for the whole horizon (its circle overlaps the other's corridor) or never.
- Both intervals reduced to single instants (zero span): P = 0.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

#: Speeds below this count as stopped (m/s).
STOPPED_SPEED_MPS = 1e-6
_EPS = 1e-12

Interval = tuple[float, float] | None


def _slab(alpha: float, beta: float, lo: float, hi: float) -> Interval:
    """Times t with lo < alpha + beta * t < hi (all times, none, or an interval)."""
    if abs(beta) < _EPS:
        return (-math.inf, math.inf) if lo < alpha < hi else None
    a, b = (lo - alpha) / beta, (hi - alpha) / beta
    return (min(a, b), max(a, b))


def _intersect(a: Interval, b: Interval) -> Interval:
    if a is None or b is None:
        return None
    lo, hi = max(a[0], b[0]), min(a[1], b[1])
    return (lo, hi) if lo <= hi else None


def _disk_times(p0: np.ndarray, w: np.ndarray, centre: np.ndarray, radius: float) -> Interval:
    """Times t when |p0 + w t - centre| < radius."""
    d = p0 - centre
    a = float(w @ w)
    c = float(d @ d) - radius * radius
    if a < _EPS:
        return (-math.inf, math.inf) if c < 0 else None
    b = 2.0 * float(w @ d)
    disc = b * b - 4 * a * c
    if disc <= 0:
        return None
    root = math.sqrt(disc)
    return ((-b - root) / (2 * a), (-b + root) / (2 * a))


def capsule_times(
    p0: np.ndarray, w: np.ndarray, seg_a: np.ndarray, seg_b: np.ndarray, radius: float
) -> Interval:
    """Times t (unclipped) when the point ``p0 + w t`` is closer than radius to segment a-b."""
    parts: list[Interval] = [_disk_times(p0, w, seg_a, radius), _disk_times(p0, w, seg_b, radius)]
    axis = seg_b - seg_a
    length = float(np.hypot(axis[0], axis[1]))
    if length > _EPS:
        e = axis / length
        n = np.array([-e[1], e[0]])
        rel = p0 - seg_a
        along = _slab(float(rel @ e), float(w @ e), 0.0, length)
        across = _slab(float(rel @ n), float(w @ n), -radius, radius)
        parts.append(_intersect(along, across))
    found = [p for p in parts if p is not None]
    if not found:
        return None
    # The capsule is convex, so the union of the three pieces is one interval.
    return (min(p[0] for p in found), max(p[1] for p in found))


def pairwise_risk(
    xy_a: Sequence[float], yaw_a_rad: float, speed_a_mps: float, diameter_a_m: float,
    xy_b: Sequence[float], yaw_b_rad: float, speed_b_mps: float, diameter_b_m: float,
    horizon_s: float,
) -> float:
    """P_risk of eq. 8 between vehicles A and B, in [0, 1] (see the module doc for the cases).

    Positions in metres, yaw in radians counter-clockwise from +x, speeds in m/s, diameters are
    the vehicles' diagonals in metres, horizon_s > 0 bounds the future that counts.
    """
    if horizon_s <= 0:
        raise ValueError(f"horizon_s={horizon_s} must be > 0")
    pa = np.asarray(xy_a, dtype=np.float64)
    pb = np.asarray(xy_b, dtype=np.float64)
    radius = 0.5 * (diameter_a_m + diameter_b_m)
    if float(np.hypot(*(pa - pb))) < radius:
        return 1.0
    va = max(float(speed_a_mps), 0.0)
    vb = max(float(speed_b_mps), 0.0)
    wa = (va if va >= STOPPED_SPEED_MPS else 0.0) * np.array([math.cos(yaw_a_rad),
                                                              math.sin(yaw_a_rad)])
    wb = (vb if vb >= STOPPED_SPEED_MPS else 0.0) * np.array([math.cos(yaw_b_rad),
                                                              math.sin(yaw_b_rad)])
    horizon = (0.0, float(horizon_s))
    ia = _intersect(capsule_times(pa, wa, pb, pb + wb * horizon_s, radius), horizon)
    ib = _intersect(capsule_times(pb, wb, pa, pa + wa * horizon_s, radius), horizon)
    if ia is None or ib is None:
        return 0.0
    overlap = max(0.0, min(ia[1], ib[1]) - max(ia[0], ib[0]))
    span = max(ia[1], ib[1]) - min(ia[0], ib[0])
    if span <= _EPS:
        return 0.0
    return float(min(1.0, max(0.0, overlap / span)))


def risk_matrix(
    xy: np.ndarray, yaw_rad: np.ndarray, speed_mps: np.ndarray, diameter_m: np.ndarray,
    live: np.ndarray, horizon_s: float,
) -> np.ndarray:
    """Symmetric (N, N) matrix of pairwise P_risk; zero diagonal, zero rows for dead vehicles."""
    n = len(xy)
    out = np.zeros((n, n), dtype=np.float64)
    for i in range(n):
        for j in range(i + 1, n):
            if live[i] and live[j]:
                p = pairwise_risk(xy[i], float(yaw_rad[i]), float(speed_mps[i]),
                                  float(diameter_m[i]), xy[j], float(yaw_rad[j]),
                                  float(speed_mps[j]), float(diameter_m[j]), horizon_s)
                out[i, j] = out[j, i] = p
    return out


def total_risk(p_pairs: Sequence[float] | np.ndarray) -> float:
    """Eq. 9: 1 - prod(1 - P_risk) over the given pairwise risks (0 for an empty list)."""
    p = np.asarray(p_pairs, dtype=np.float64).ravel()
    return float(1.0 - np.prod(1.0 - p)) if p.size else 0.0


def agent_total_risk(p_matrix: np.ndarray) -> np.ndarray:
    """Per-agent P_tot (eq. 9): 1 - prod over j != i of (1 - P_ij), shape (N,)."""
    p = np.asarray(p_matrix, dtype=np.float64)
    safe = 1.0 - p
    np.fill_diagonal(safe, 1.0)
    return 1.0 - np.prod(safe, axis=1)


def _upper_pairs(p_matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = p_matrix.shape[0]
    i, j = np.triu_indices(n, k=1)
    return i, j, p_matrix[i, j]


def system_risk(p_matrix: np.ndarray) -> float:
    """System P_tot: 1 - prod over all unordered pairs of (1 - P_ij)."""
    _, _, p = _upper_pairs(np.asarray(p_matrix, dtype=np.float64))
    return total_risk(p)


def credit(p_matrix: np.ndarray) -> np.ndarray:
    """Eq. 15 per agent: prod over pairs without i of (1 - P) minus prod over all pairs of (1 - P).

    That equals the system risk with agent i minus the system risk without it, so it is >= 0
    and 0 for an agent that is in no risky pair (or is done: its row is zero).
    """
    pm = np.asarray(p_matrix, dtype=np.float64)
    i_idx, j_idx, p = _upper_pairs(pm)
    all_safe = float(np.prod(1.0 - p)) if p.size else 1.0
    out = np.zeros(pm.shape[0], dtype=np.float64)
    for k in range(pm.shape[0]):
        keep = (i_idx != k) & (j_idx != k)
        without = float(np.prod(1.0 - p[keep])) if keep.any() else 1.0
        out[k] = without - all_safe
    return out
