"""Risk (eq. 8, 9, 15) on worked geometry; see sim_node.core.risk for the case definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_node.core.risk import (
    agent_total_risk,
    credit,
    pairwise_risk,
    risk_matrix,
    system_risk,
    total_risk,
)

H = 5.0  # horizon, s
D = 4.0  # diameters of 4 m -> R = 4 m: numbers below are easy to check by hand
EAST, NORTH, WEST = 0.0, math.pi / 2, math.pi


def risk(a: tuple, b: tuple) -> float:
    """a, b = (x, y, yaw, speed); both vehicles 4 m in diameter."""
    return pairwise_risk(a[:2], a[2], a[3], D, b[:2], b[2], b[3], D, H)


def test_perpendicular_crossing_at_equal_times_is_certain() -> None:
    # Both 20 m from the crossing at 10 m/s: both in the zone during [1.6, 2.4] s.
    assert risk((-20, 0, EAST, 10), (0, -20, NORTH, 10)) == pytest.approx(1.0)


def test_unequal_arrival_times_give_the_hand_computed_ratio() -> None:
    # A in the zone [1.6, 2.4] s, B (25 m away) [2.1, 2.9] s: overlap 0.3 s, span 1.3 s.
    assert risk((-20, 0, EAST, 10), (0, -25, NORTH, 10)) == pytest.approx(0.3 / 1.3)


def test_well_separated_arrival_times_give_zero() -> None:
    # B arrives [3.6, 4.4] s, after A has left at 2.4 s: disjoint intervals.
    assert risk((-20, 0, EAST, 10), (0, -40, NORTH, 10)) == 0.0


def test_crossing_beyond_the_horizon_gives_zero() -> None:
    assert risk((-200, 0, EAST, 10), (0, -200, NORTH, 10)) == 0.0


def test_risk_is_symmetric() -> None:
    a, b = (-20, 0, EAST, 10), (0, -25, NORTH, 7)
    assert risk(a, b) == pytest.approx(risk(b, a))


def test_parallel_lanes_far_apart_give_zero() -> None:
    assert risk((-20, 0, EAST, 10), (-20, 10, EAST, 10)) == 0.0
    assert risk((-20, 0, EAST, 10), (20, 10, WEST, 10)) == 0.0


def test_same_line_closing_in_gives_the_interval_overlap() -> None:
    # A (10 m/s) behind B (5 m/s) on one line. A is within 4 m of B's future segment
    # [0, 25] m while its x is in (-4, 29): t in [1.6, 4.9]; B is within A's segment the whole
    # horizon [0, 5]. P = 3.3 / 5.
    assert risk((-20, 0, EAST, 10), (0, 0, EAST, 5)) == pytest.approx(3.3 / 5.0)


def test_diverging_paths_give_zero() -> None:
    # The crossing point (0, 0) is behind A: B never comes within 4 m of A's future path.
    assert risk((5, 0, EAST, 10), (0, -20, NORTH, 10)) == 0.0
    # Driving away from each other on one line.
    assert risk((10, 0, EAST, 10), (-10, 0, WEST, 10)) == 0.0


def test_stopped_vehicle_in_the_path_is_in_the_zone_for_the_whole_horizon() -> None:
    # B stopped at the origin: B's interval is [0, 5]; A passes within 4 m during [1.6, 2.4].
    assert risk((-20, 0, EAST, 10), (0, 0, NORTH, 0.0)) == pytest.approx(0.8 / 5.0)


def test_stopped_vehicle_off_the_path_is_never_in_the_zone() -> None:
    assert risk((-20, 0, EAST, 10), (0, 10, NORTH, 0.0)) == 0.0
    assert risk((-20, 0, EAST, 0.0), (0, 10, NORTH, 0.0)) == 0.0


def test_identical_or_overlapping_positions_give_one() -> None:
    assert risk((3, 4, EAST, 5), (3, 4, NORTH, 0)) == 1.0
    assert risk((0, 0, EAST, 0), (3, 0, WEST, 0)) == 1.0  # 3 m apart < R = 4 m


def test_risk_stays_in_unit_interval_on_random_cases() -> None:
    rng = np.random.default_rng(3)
    for _ in range(300):
        a = (*rng.uniform(-30, 30, 2), rng.uniform(-math.pi, math.pi), rng.uniform(0, 12))
        b = (*rng.uniform(-30, 30, 2), rng.uniform(-math.pi, math.pi), rng.uniform(0, 12))
        assert 0.0 <= risk(a, b) <= 1.0


def test_bad_horizon_is_rejected() -> None:
    with pytest.raises(ValueError, match="horizon"):
        pairwise_risk((0, 0), 0, 1, 4, (9, 9), 0, 1, 4, 0.0)


P = np.array([[0.0, 0.5, 0.2], [0.5, 0.0, 0.0], [0.2, 0.0, 0.0]])


def test_total_risk_eq9() -> None:
    assert total_risk([0.5, 0.2]) == pytest.approx(0.6)
    assert total_risk([]) == 0.0
    np.testing.assert_allclose(agent_total_risk(P), [1 - 0.5 * 0.8, 0.5, 0.2])
    assert system_risk(P) == pytest.approx(1 - 0.5 * 0.8 * 1.0)


def test_credit_eq15_on_a_hand_checked_three_agent_case() -> None:
    # all pairs: (1-.5)(1-.2)(1-0) = 0.4; without 1: (1-P23) = 1; without 2: 0.8; without 3: 0.5
    np.testing.assert_allclose(credit(P), [1.0 - 0.4, 0.8 - 0.4, 0.5 - 0.4])
    # = system risk with the agent minus system risk without it
    assert credit(P)[0] == pytest.approx(system_risk(P) - 0.0)


def test_risk_matrix_ignores_dead_vehicles() -> None:
    xy = np.array([[-20.0, 0.0], [0.0, -20.0], [0.0, -25.0]])
    yaw = np.array([EAST, NORTH, NORTH])
    speed = np.array([10.0, 10.0, 10.0])
    live = np.array([True, False, True])
    m = risk_matrix(xy, yaw, speed, np.full(3, D), live, H)
    assert m[0, 1] == m[1, 0] == m[1, 2] == 0.0
    assert m[0, 2] == pytest.approx(0.3 / 1.3)
    assert np.all(np.diag(m) == 0.0)
    assert credit(m)[1] == 0.0
