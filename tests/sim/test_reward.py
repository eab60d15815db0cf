"""Reward eq. 36-39 branch by branch, and every terminal case through the environment."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_node.core.config import SimConfig
from sim_node.core.env import IntersectionEnv, Status, VehicleCommand
from sim_node.core.reward import (
    angle_factor,
    deviation_factor,
    step_reward,
    terminal_reward,
    velocity_factor,
)

CFG = SimConfig()  # v_min 4, v_max 8, deviation_max 2.5 m, angle_max pi/3
BRAKE = VehicleCommand(steer=0.0, throttle=0.0)


def test_velocity_factor_has_three_pieces() -> None:
    assert velocity_factor(2.0, CFG) == pytest.approx(0.5)  # v / v_min
    assert velocity_factor(0.0, CFG) == 0.0
    assert velocity_factor(4.0, CFG) == 1.0
    assert velocity_factor(6.0, CFG) == 1.0
    assert velocity_factor(8.0, CFG) == 1.0
    assert velocity_factor(9.5, CFG) == pytest.approx(0.5)  # 1 - (v - v_max) / 3
    assert velocity_factor(14.0, CFG) == pytest.approx(-1.0)  # eq. 37 is not clipped


def test_deviation_and_angle_factors() -> None:
    assert deviation_factor(0.0, CFG) == 1.0
    assert deviation_factor(1.25, CFG) == pytest.approx(0.5)
    assert deviation_factor(-1.25, CFG) == pytest.approx(0.5)  # distance: sign does not matter
    assert angle_factor(math.pi / 6, CFG) == pytest.approx(0.5)
    assert angle_factor(-math.pi / 6, CFG) == pytest.approx(0.5)


def test_step_reward_is_the_product_plus_terminal() -> None:
    r = step_reward(2.0, 1.25, math.pi / 6, Status.ACTIVE, CFG)
    assert r == pytest.approx(0.5 * 0.5 * 0.5)
    assert step_reward(6.0, 0.0, 0.0, Status.GOAL, CFG) == pytest.approx(1.0 + 20.0)
    assert terminal_reward(Status.COLLISION_VEHICLE, CFG) == -100.0
    assert terminal_reward(Status.COLLISION_OTHER, CFG) == -50.0
    assert terminal_reward(Status.OFF_ROUTE, CFG) == -50.0
    assert terminal_reward(Status.TIME_LIMIT, CFG) == 0.0
    # Past the limit the shaping term is 0, so the terminal transition is exactly -50.
    assert step_reward(6.0, 3.0, 0.0, Status.OFF_ROUTE, CFG) == pytest.approx(-50.0)


def _expected(obs, status: Status) -> float:
    f = obs.features
    return step_reward(float(f[1]), float(f[3]), float(f[4]), status, CFG)


def _brake_all(env: IntersectionEnv) -> dict[int, VehicleCommand]:
    return {i: BRAKE for i in env.agent_ids}


def test_goal_gives_plus_20_once_then_zero(make_env) -> None:
    env = make_env(scenario="S1", render_images=False)
    env.reset(seed=1)
    seen_goal = {}
    while not env.episode_done:
        res = env.step(env.autopilot_commands())
        for vid, obs in res.observations.items():
            if obs.done and vid not in seen_goal:
                assert obs.status == Status.GOAL
                assert res.rewards[vid] == pytest.approx(_expected(obs, Status.GOAL))
                assert res.rewards[vid] > 19.0
                seen_goal[vid] = env.tick
            elif obs.done:
                assert res.rewards[vid] == 0.0  # nothing after done
                assert not env.is_live(vid)  # removed from the world
    assert set(seen_goal) == {1, 2, 3}


def _lane_pose(env: IntersectionEnv, vid: int, ahead_m: float = 0.0):
    route = env.route(vid)
    s = route.entry_s_m - 12.0 + ahead_m
    return route.pose_at(s)


def test_vehicle_collision_gives_minus_100_to_both(make_env) -> None:
    env = make_env(scenario="S1", render_images=False)
    env.reset(seed=2)
    # Put agent 3 across agent 1's lane 3 m ahead of it: the boxes overlap.
    x, y, yaw = _lane_pose(env, 1)
    env.place_vehicle(1, x, y, yaw, speed_mps=0.0)
    env.place_vehicle(3, x + 3.0, y, yaw + math.pi / 2)
    res = env.step(_brake_all(env))
    for vid in (1, 3):
        obs = res.observations[vid]
        assert obs.status == Status.COLLISION_VEHICLE and obs.done
        assert res.rewards[vid] == pytest.approx(_expected(obs, Status.COLLISION_VEHICLE))
        assert res.rewards[vid] <= -99.0
    assert res.observations[2].status == Status.ACTIVE


def test_driving_into_the_kerb_gives_minus_50(make_env) -> None:
    env = make_env(scenario="S1", geometry=0, render_images=False)
    env.reset(seed=3)
    res = None
    for _ in range(100):
        # Agent 1 steers gently right: it reaches the right kerb before the deviation limit.
        cmds = {1: VehicleCommand(steer=-0.12, throttle=0.8), 2: BRAKE, 3: BRAKE}
        res = env.step(cmds)
        if res.dones[1]:
            break
    assert res is not None
    obs = res.observations[1]
    assert obs.status == Status.COLLISION_OTHER
    assert abs(obs.features[3]) < CFG.deviation_max_m
    assert res.rewards[1] == pytest.approx(_expected(obs, Status.COLLISION_OTHER))
    assert res.info.statuses[0] == Status.COLLISION_OTHER


def test_deviation_limit_gives_minus_50(make_env) -> None:
    env = make_env(scenario="S1", render_images=False)
    env.reset(seed=4)
    x, y, yaw = _lane_pose(env, 1)
    # 2.7 m to the left of the lane centre (into the empty opposite lane), heading along it.
    env.place_vehicle(1, x - 2.7 * math.sin(yaw), y + 2.7 * math.cos(yaw), yaw, speed_mps=5.0)
    res = env.step(_brake_all(env))
    obs = res.observations[1]
    assert obs.status == Status.OFF_ROUTE and obs.features[3] > CFG.deviation_max_m
    assert res.rewards[1] == pytest.approx(-50.0)


def test_angle_limit_gives_minus_50(make_env) -> None:
    env = make_env(scenario="S1", render_images=False)
    env.reset(seed=5)
    x, y, yaw = _lane_pose(env, 1)
    env.place_vehicle(1, x, y, yaw + math.radians(75), speed_mps=0.0)
    res = env.step(_brake_all(env))
    obs = res.observations[1]
    assert obs.status == Status.OFF_ROUTE and abs(obs.features[4]) > CFG.angle_max_rad
    assert abs(obs.features[3]) < CFG.deviation_max_m
    assert res.rewards[1] == pytest.approx(-50.0)


def test_time_limit_ends_the_episode_without_terminal_reward(make_env) -> None:
    env = make_env(scenario="S1", render_images=False, max_ticks=5)
    env.reset(seed=6)
    cmds = {i: VehicleCommand(steer=0.0, throttle=0.7) for i in env.agent_ids}
    for _ in range(4):
        res = env.step(cmds)
        assert not res.info.episode_done
    res = env.step(cmds)
    assert res.info.episode_done and all(res.dones.values())
    for vid, obs in res.observations.items():
        assert obs.status == Status.TIME_LIMIT
        assert res.rewards[vid] == pytest.approx(_expected(obs, Status.TIME_LIMIT))
        assert -1.0 <= res.rewards[vid] <= 1.0
    np.testing.assert_array_equal(res.info.statuses, [Status.TIME_LIMIT] * 3)
