"""Vehicle model limits, pybullet collision queries and the junction layouts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_node.core.config import SimConfig
from sim_node.core.layout import GEOMETRIES, Box, build_layout
from sim_node.core.vehicle import VehicleState, pedal_to_accel, step_vehicle
from sim_node.core.world import CollisionWorld

CFG = SimConfig()


def test_pedal_map_follows_the_contract() -> None:
    assert pedal_to_accel(1.0, CFG) == CFG.max_accel_mps2
    assert pedal_to_accel(0.5, CFG) == 0.0
    assert pedal_to_accel(0.0, CFG) == -CFG.max_brake_mps2
    assert pedal_to_accel(0.75, CFG) == pytest.approx(0.5 * CFG.max_accel_mps2)


def test_speed_never_negative_and_capped() -> None:
    st = VehicleState(0.0, 0.0, 0.0, speed_mps=1.0)
    step_vehicle(st, 0.0, 0.0, CFG)  # full brake: 1 m/s - 0.6 m/s
    assert st.speed_mps == pytest.approx(1.0 - CFG.max_brake_mps2 * CFG.dt_s)
    for _ in range(5):
        step_vehicle(st, 0.0, 0.0, CFG)
    assert st.speed_mps == 0.0
    x = st.x_m
    step_vehicle(st, 0.0, 0.0, CFG)
    assert st.x_m == x  # braking at rest does not reverse
    for _ in range(200):
        step_vehicle(st, 0.0, 1.0, CFG)
    assert st.speed_mps == CFG.max_speed_mps


def test_steering_angle_and_rate_limits() -> None:
    st = VehicleState(0.0, 0.0, 0.0, speed_mps=5.0)
    step_vehicle(st, 1.0, 0.5, CFG)
    assert st.wheel_angle_rad == pytest.approx(CFG.max_steer_rate_rad_s * CFG.dt_s)
    for _ in range(20):
        step_vehicle(st, 1.0, 0.5, CFG)
    assert st.wheel_angle_rad == pytest.approx(CFG.max_steer_rad)
    assert st.yaw_rad > 0 and st.y_m > 0  # positive steer turns left
    st2 = VehicleState(0.0, 0.0, 0.0, speed_mps=5.0)
    for _ in range(20):
        step_vehicle(st2, -1.0, 0.5, CFG)
    assert st2.yaw_rad < 0 and st2.y_m < 0


def test_straight_line_kinematics() -> None:
    st = VehicleState(1.0, 2.0, math.pi / 2, speed_mps=4.0)
    step_vehicle(st, 0.0, 0.5, CFG)
    assert st.x_m == pytest.approx(1.0) and st.y_m == pytest.approx(2.4)


def test_pybullet_contacts_between_vehicles_and_with_a_kerb() -> None:
    world = CollisionWorld()
    try:
        kerb = Box((0.0, -3.0, 0.125), 0.0, (10.0, 0.2, 0.125), (200, 200, 200), "kerb")
        world.build([kerb])
        for vid in (1, 2, 3):
            world.add_vehicle(vid, 4.5, 1.8, 1.5)
        world.place(1, 0.0, 0.0, 0.0)
        world.place(2, 4.0, 0.5, 0.3)  # overlaps vehicle 1's front
        world.place(3, -20.0, 0.0, 0.0)
        hv, ho = world.contacts({1: (0.0, 0.0), 2: (4.0, 0.5), 3: (-20.0, 0.0)})
        assert hv == {1: {2}, 2: {1}, 3: set()} and ho == set()
        world.place(2, 6.0, 0.0, 0.0)  # 1.5 m gap: no contact
        world.place(3, 0.0, -2.0, 0.0)  # side 0.9 m from centre line -> reaches y = -2.9
        hv, ho = world.contacts({1: (0.0, 0.0), 2: (6.0, 0.0), 3: (0.0, -2.0)})
        assert hv[2] == set() and ho == {3}
        world.park(3)
        hv, ho = world.contacts({1: (0.0, 0.0), 2: (6.0, 0.0)})
        assert ho == set()
    finally:
        world.close()


@pytest.mark.parametrize("geometry", [0, 1])
def test_s1_geometries_differ_and_routes_conflict(geometry: int) -> None:
    layout = build_layout("S1", geometry)
    g = layout.geometry
    assert g.arm_names == ("E", "W", "S")
    r1, r2, r3 = (layout.build_route(*p) for p in (("W", "E"), ("E", "S"), ("S", "W")))
    # Agent 2's and 3's left turns cross agent 1's straight path inside the junction.
    for other in (r2, r3):
        d = np.hypot(*(r1.points[:, None, :] - other.points[None, :, :]).transpose(2, 0, 1))
        assert d.min() < 0.5
    # Routes are smooth enough for the steering limit (radius >= wheelbase / tan(max_steer)).
    min_radius = CFG.wheelbase_m / math.tan(CFG.max_steer_rad)
    for r in (r1, r2, r3):
        assert r.curvature_per_m.max() < 1.0 / min_radius
    assert any(b.kind == "kerb" for b in layout.boxes)
    assert any(b.kind == "building" for b in layout.boxes)
    a, b = GEOMETRIES["S1"]
    assert a.arm_angles_rad != b.arm_angles_rad and a.lane_width_m != b.lane_width_m


def test_static_obstacles_stay_off_the_lanes() -> None:
    for scenario, n in (("S1", 2), ("S2", 1)):
        for k in range(n):
            layout = build_layout(scenario, k)
            for arm in layout.geometry.arm_names:
                for to in layout.geometry.arm_names:
                    if to == arm:
                        continue
                    pts = layout.build_route(arm, to).points
                    for box in layout.boxes:
                        c = np.array(box.center[:2])
                        reach = math.hypot(box.half_extents[0], box.half_extents[1])
                        if np.hypot(*(pts - c).T).min() < reach:
                            # Only long kerb segments may come this close; check exactly.
                            ca, sa = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
                            local = (pts - c) @ np.array([[ca, -sa], [sa, ca]])
                            inside = (np.abs(local[:, 0]) < box.half_extents[0] + 0.9) & (
                                np.abs(local[:, 1]) < box.half_extents[1] + 0.9)
                            assert not inside.any(), (scenario, k, arm, to, box)
