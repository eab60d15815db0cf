"""IntersectionEnv end to end: API shapes, determinism, whole episodes, images, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_node.core import autopilot
from sim_node.core.config import SimConfig
from sim_node.core.env import (
    AgentObservation,
    IntersectionEnv,
    Status,
    VehicleCommand,
    drawn_geometry,
)
from sim_node.core.errors import SimError

BRAKE = VehicleCommand(steer=0.0, throttle=0.0)


def _run(env: IntersectionEnv, seed: int, ticks: int, scenario: str | None = None):
    """Trajectory of the agents (poses, features, image bytes) under the autopilot."""
    traj = []
    obs = env.reset(seed=seed, scenario=scenario)
    traj.append({k: (o.x_m, o.y_m, o.yaw_rad, o.features.tobytes(), o.image.tobytes())
                 for k, o in obs.items()})
    for _ in range(ticks):
        if env.episode_done:
            break
        res = env.step(autopilot.drive(env))
        traj.append({k: (o.x_m, o.y_m, o.yaw_rad, o.features.tobytes(), o.image.tobytes())
                     for k, o in res.observations.items()})
    return traj


def test_reset_returns_the_contract_observation(make_env) -> None:
    env = make_env(scenario="S1")
    obs = env.reset(seed=0)
    assert sorted(obs) == [1, 2, 3]
    for vid, o in obs.items():
        assert isinstance(o, AgentObservation) and o.vehicle_id == vid
        assert o.image.shape == (80, 160, 3) and o.image.dtype == np.uint8
        assert o.features.shape == (5,) and o.features.dtype == np.float32
        assert o.status == Status.ACTIVE and not o.done
        assert 0.0 <= o.route_progress <= 0.05
        assert o.distance_to_goal_m > 20.0
        assert abs(o.features[3]) < 0.5 and abs(o.features[4]) < 0.1  # spawned in lane
    info = env.last_info
    assert info is not None and info.tick == 0 and info.scenario == "S1"
    assert info.pairwise_risk.shape == (3, 3) and info.vehicle_ids.tolist() == [1, 2, 3]


def test_step_returns_rewards_dones_and_risk_info(make_env) -> None:
    env = make_env(scenario="S1", render_images=False)
    env.reset(seed=0)
    t0 = env.sim_time_s
    res = env.step({i: VehicleCommand(steer=0.0, throttle=1.0) for i in (1, 2, 3)})
    assert env.sim_time_s == pytest.approx(t0 + 0.1)
    assert set(res.rewards) == set(res.dones) == {1, 2, 3}
    info = res.info
    assert info.tick == 1 and info.episode == 0
    assert np.allclose(info.pairwise_risk, info.pairwise_risk.T)
    assert np.all((info.p_tot >= 0) & (info.p_tot <= 1)) and 0 <= info.p_tot_system <= 1
    assert np.all(info.credit >= -1e-12)
    for k, vid in enumerate(info.vehicle_ids):
        assert info.rewards[k] == res.rewards[int(vid)]
        o = res.observations[int(vid)]
        assert o.features[0] == pytest.approx(1.0)  # applied throttle
        assert o.features[1] == pytest.approx(0.3)  # 3 m/s^2 for 0.1 s
    # sim time keeps growing across episodes
    env.reset(seed=1)
    assert env.sim_time_s > t0 + 0.1 and env.episode == 1


def test_a_time_limit_truncates_and_a_goal_terminates(make_env) -> None:
    """StepResult carries terminations and truncations apart (as PettingZoo): braking to the
    time limit truncates every agent; the autopilot's goals terminate them."""
    env = make_env(scenario="S1", render_images=False, max_ticks=3)
    env.reset(seed=0)
    for _ in range(3):
        res = env.step({i: BRAKE for i in (1, 2, 3)})
    assert res.truncations == {1: True, 2: True, 3: True}
    assert res.terminations == {1: False, 2: False, 3: False}
    assert res.dones == {1: True, 2: True, 3: True}
    env = make_env(scenario="S1", render_images=False)
    env.reset(seed=0)
    while not env.episode_done:
        res = env.step(autopilot.drive(env))
        assert not any(res.truncations.values())
        assert all(res.dones[i] == res.terminations[i] for i in (1, 2, 3))
    assert res.terminations == {1: True, 2: True, 3: True}


def test_missing_action_means_full_brake(make_env) -> None:
    env = make_env(scenario="S1", render_images=False, initial_speed_mps=5.0)
    env.reset(seed=0)
    res = env.step({1: VehicleCommand(steer=0.0, throttle=0.5)})
    assert res.observations[1].speed_mps == pytest.approx(5.0)
    assert res.observations[2].speed_mps == pytest.approx(5.0 - 0.6)
    assert res.observations[2].features[0] == 0.0


def test_same_seed_gives_identical_episodes_with_images(make_env) -> None:
    a = _run(make_env(scenario="S2"), seed=11, ticks=40)
    b = _run(make_env(scenario="S2"), seed=11, ticks=40)
    assert a == b  # poses, features and image bytes, bit for bit


def test_reset_reproduces_after_other_episodes(make_env) -> None:
    env = make_env(scenario="S1", render_images=False)
    first = _run(env, seed=5, ticks=15)
    _run(env, seed=6, ticks=15, scenario="S2")
    assert _run(env, seed=5, ticks=15) == first


def test_different_seeds_give_different_spawns(make_env) -> None:
    env = make_env(scenario="S1", render_images=False)
    spawns = set()
    geometries = set()
    for seed in range(8):
        obs = env.reset(seed=seed)
        spawns.add(tuple(round(o.x_m, 6) for o in obs.values()))
        geometries.add(env.last_info.geometry)
    assert len(spawns) == 8
    assert geometries == {0, 1}  # both S1 junctions are drawn from the seed


def test_drawn_geometry_names_the_junction_reset_builds(make_env) -> None:
    env = make_env(scenario="S1", render_images=False)
    for seed in (0, 1, 2, 3, 1000, 5000):
        env.reset(seed=seed)
        assert drawn_geometry(seed, "S1") == env.last_info.geometry
    env.reset(seed=7, scenario="S2")
    assert drawn_geometry(7, "S2") == env.last_info.geometry == 0
    with pytest.raises(SimError, match="unknown scenario 'S3'"):
        drawn_geometry(0, "S3")


@pytest.mark.parametrize("scenario,geometry", [("S1", 0), ("S1", 1), ("S2", 0)])
def test_autopilot_completes_whole_episodes(make_env, scenario: str, geometry: int) -> None:
    env = make_env(scenario=scenario, geometry=geometry, render_images=False)
    for seed in (0, 1):
        env.reset(seed=seed)
        assert env.last_info.geometry == geometry
        traffic = [v for v in env.vehicle_ids() if v > 100]
        assert len(traffic) == (7 if scenario == "S2" else 0)
        while not env.episode_done:
            res = env.step(autopilot.drive(env))
            assert np.all(np.isfinite(res.info.p_tot))
            # Surrounding vehicles never collide (with each other or anything else).
            for v in traffic:
                assert env._vehicles[v].status not in (  # noqa: SLF001 - white-box check
                    Status.COLLISION_VEHICLE, Status.COLLISION_OTHER)
        assert [o.status for o in res.observations.values()] == [Status.GOAL] * 3
        with pytest.raises(SimError, match="episode is over"):
            env.step({})


def test_s2_traffic_spawns_over_time_and_passes_through(make_env) -> None:
    env = make_env(scenario="S2", render_images=False)
    env.reset(seed=3)
    live_at_start = [v for v in env.vehicle_ids() if v > 100 and env.is_live(v)]
    assert 0 < len(live_at_start) < 7
    spawned, finished = set(live_at_start), set()
    while not env.episode_done:
        env.step(autopilot.drive(env))
        for v in env.vehicle_ids():
            if v > 100 and env.is_live(v):
                spawned.add(v)
            if v > 100 and env._vehicles[v].status == Status.GOAL:  # noqa: SLF001
                finished.add(v)
    assert len(spawned) == 7 and finished


def _blue_pixels(img: np.ndarray) -> int:
    """Pixels of agent 2's colour (40, 90, 230) under any face shading."""
    r, g, b = (img[..., k].astype(int) for k in range(3))
    return int(np.sum((r < 90) & (g < 130) & (b > 120) & (b > 2 * g)))


def test_camera_sees_the_road_and_a_car_ahead(make_env) -> None:
    env = make_env(scenario="S1", geometry=0)
    obs = env.reset(seed=0)
    img = obs[1].image
    # Road: asphalt grey in the lower half; sky on top.
    lower = img[50:].reshape(-1, 3).astype(int)
    grey = (np.abs(lower - [75, 75, 78]).sum(axis=1) < 20).mean()
    assert grey > 0.3
    assert np.all(img[0] == [135, 180, 230], axis=1).mean() > 0.3  # sky (buildings cover some)
    # Lane markings: white pixels on the ground.
    assert np.sum(np.all(img[40:] > 220, axis=2)) > 10
    # Put agent 1 before its stop line and agent 2 in the junction on its own route.
    r1, r2 = env.route(1), env.route(2)
    env.place_vehicle(1, *r1.pose_at(r1.entry_s_m - 6.0), speed_mps=0.0)
    env.place_vehicle(2, *r2.pose_at(r2.entry_s_m + 4.0), speed_mps=0.0)
    res = env.step({i: BRAKE for i in (1, 2, 3)})
    assert res.observations[2].status == Status.ACTIVE
    assert _blue_pixels(res.observations[1].image) > 100
    # Agent 3 (on the stem) does not see agent 2 in the same way from its spawn far away,
    # and agent 2 never sees itself.
    assert _blue_pixels(res.observations[2].image) < _blue_pixels(res.observations[1].image)


def test_render_images_false_gives_blank_images(make_env) -> None:
    env = make_env(scenario="S2", render_images=False)
    obs = env.reset(seed=0)
    assert obs[1].image.shape == (80, 160, 3) and not obs[1].image.any()


@pytest.mark.parametrize("kwargs,match", [
    ({"scenario": "S3"}, "scenario"),
    ({"dt_s": 0.0}, "dt_s"),
    ({"dt_s": -0.1}, "dt_s"),
    ({"image_width_px": 100}, "160x80"),
    ({"geometry": 2}, "geometry"),
    ({"scenario": "S2", "geometry": 1}, "geometry"),
    ({"v_min_mps": 9.0}, "v_min_mps"),
    ({"deviation_max_m": float("nan")}, "deviation_max_m"),
    ({"max_ticks": 0}, "max_ticks"),
    ({"traffic_count": 9}, "traffic_count"),
])
def test_bad_config_raises_sim_error(kwargs: dict, match: str) -> None:
    with pytest.raises(SimError, match=match):
        SimConfig(**kwargs)


def test_sim_error_is_a_value_error() -> None:
    assert issubclass(SimError, ValueError)


def test_bad_calls_and_actions_raise_sim_error(make_env) -> None:
    env = make_env(scenario="S1", render_images=False)
    with pytest.raises(SimError, match="reset"):
        env.step({})
    with pytest.raises(SimError, match="seed"):
        env.reset(seed=-1)
    with pytest.raises(SimError, match="scenario"):
        env.reset(seed=0, scenario="S9")
    env.reset(seed=0)
    bad = [
        ({1: VehicleCommand(steer=math.nan, throttle=0.5)}, "not finite"),
        ({1: VehicleCommand(steer=0.0, throttle=math.inf)}, "not finite"),
        ({1: VehicleCommand(steer=1.5, throttle=0.5)}, "outside"),
        ({1: VehicleCommand(steer=0.0, throttle=-0.2)}, "outside"),
        ({7: VehicleCommand(steer=0.0, throttle=0.5)}, "unknown vehicle id"),
        ({1: (0.0, 0.5)}, "VehicleCommand"),
        ([VehicleCommand(0.0, 0.5)], "dict"),
    ]
    for actions, match in bad:
        with pytest.raises(SimError, match=match):
            env.step(actions)  # type: ignore[arg-type]
    assert env.tick == 0  # nothing advanced on a rejected action
    with pytest.raises(SimError, match="unknown vehicle id"):
        env.route(42)


def test_feature_controller_keeps_the_lane_from_features_alone(make_env) -> None:
    env = make_env(scenario="S1", render_images=False)
    obs = env.reset(seed=2)
    for _ in range(25):  # agent 1 drives straight towards the junction
        cmds = {1: autopilot.feature_controller(obs[1].features, target_speed_mps=5.0)}
        res = env.step(cmds)
        obs = res.observations
    assert obs[1].status == Status.ACTIVE
    assert abs(obs[1].features[3]) < 0.3 and obs[1].speed_mps > 3.0
