"""sim_node.intersection_v0: PettingZoo's own API and seed tests, and the environment's contract
(spaces, dtypes, seeding, termination vs truncation, same trajectory as IntersectionEnv)."""

from __future__ import annotations

import contextlib
import re
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces

with warnings.catch_warnings():  # pettingzoo.test's own example envs use its old creation API
    warnings.simplefilter("ignore", DeprecationWarning)
    from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

from sim_node import intersection_v0
from sim_node.core.config import SimConfig
from sim_node.core.env import IntersectionEnv, Status, VehicleCommand
from sim_node.core.errors import SimError

README = Path(__file__).resolve().parents[2] / "README.md"
PETTINGZOO_DOC = README.parent / "docs" / "pettingzoo.md"
AGENTS = ["vehicle_1", "vehicle_2", "vehicle_3"]


@pytest.fixture
def make():
    made = []

    def factory(**kwargs):
        e = intersection_v0.parallel_env(**kwargs)
        made.append(e)
        return e

    yield factory
    for e in made:
        e.close()


@contextlib.contextmanager
def no_pettingzoo_warnings() -> Iterator[None]:
    """PettingZoo's test tools report contract problems as warnings ("Live agent was not given
    ..."): the body must raise none."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    assert [str(w.message) for w in caught if "pettingzoo" in w.filename] == []


@pytest.mark.parametrize("scenario", ["S1", "S2"])
def test_pettingzoo_parallel_api_and_seed_tests_pass(scenario: str) -> None:
    with no_pettingzoo_warnings():
        par = intersection_v0.parallel_env(scenario=scenario, max_ticks=40)
        parallel_api_test(par, num_cycles=40)
        par.close()
        parallel_seed_test(lambda: intersection_v0.parallel_env(scenario=scenario, max_ticks=40),
                           num_cycles=40)


@pytest.mark.parametrize("scenario", ["S1", "S2"])
def test_pettingzoo_aec_api_test_passes(scenario: str) -> None:
    with no_pettingzoo_warnings():
        aec = intersection_v0.env(scenario=scenario, max_ticks=40)
        api_test(aec, num_cycles=40)
        aec.close()


def test_spaces_and_dtypes(make) -> None:
    env = make(scenario="S1")
    assert env.possible_agents == AGENTS
    obs, infos = env.reset(seed=0)
    assert sorted(obs) == sorted(infos) == AGENTS
    for a in AGENTS:
        space = env.observation_space(a)
        assert isinstance(space, spaces.Dict) and set(space.spaces) == {"image", "features"}
        assert space["image"].shape == (80, 160, 3) and space["image"].dtype == np.uint8
        assert space["features"].shape == (5,) and space["features"].dtype == np.float32
        act = env.action_space(a)
        assert isinstance(act, spaces.Box) and act.dtype == np.float32
        np.testing.assert_array_equal(act.low, [-1.0, 0.0])
        np.testing.assert_array_equal(act.high, [1.0, 1.0])
        assert obs[a]["image"].dtype == np.uint8 and obs[a]["image"].shape == (80, 160, 3)
        assert obs[a]["features"].dtype == np.float32 and obs[a]["features"].shape == (5,)
        assert space.contains(obs[a])
        assert set(infos[a]) == {"risk", "credit", "status", "tick"}
        assert infos[a]["status"] == "ACTIVE" and infos[a]["tick"] == 0


def test_same_trajectory_as_the_core_for_the_same_seed(make) -> None:
    """Driving the PettingZoo env and IntersectionEnv with the same actions gives the same
    images, features, rewards, risk, credit and ends, tick for tick."""
    env = make(scenario="S2", max_ticks=60)
    core = IntersectionEnv(SimConfig(scenario="S2", max_ticks=60))
    try:
        rng = np.random.default_rng(5)
        obs, infos = env.reset(seed=11)
        core_obs = core.reset(seed=11)
        ticks = 0
        while env.agents:
            actions = {a: np.array([rng.uniform(-0.1, 0.1), rng.uniform(0.5, 1.0)], np.float32)
                       for a in env.agents}
            for a in env.agents:
                o = core_obs[int(a.split("_")[1])]
                np.testing.assert_array_equal(obs[a]["image"], o.image)
                np.testing.assert_array_equal(obs[a]["features"], o.features)
            obs, rewards, terms, truncs, infos = env.step(actions)
            res = core.step({int(a.split("_")[1]): VehicleCommand(float(v[0]), float(v[1]))
                             for a, v in actions.items()})
            core_obs = res.observations
            for k, a in enumerate(AGENTS):
                if a not in rewards:
                    continue
                assert rewards[a] == res.rewards[k + 1]
                assert infos[a]["risk"] == res.info.p_tot[k]
                assert infos[a]["credit"] == res.info.credit[k]
                assert (terms[a] or truncs[a]) == res.dones[k + 1]
                assert truncs[a] == (res.observations[k + 1].status == Status.TIME_LIMIT)
            ticks += 1
        assert core.episode_done and ticks == core.tick
    finally:
        core.close()


def test_time_limit_is_a_truncation_not_a_termination(make) -> None:
    env = make(scenario="S1", max_ticks=4)
    env.reset(seed=1)
    coast = np.array([0.0, 0.5], np.float32)  # standing still: no goal, no crash
    for _ in range(3):
        _, _, terms, truncs, _ = env.step({a: coast for a in env.agents})
        assert not any(terms.values()) and not any(truncs.values())
    _, rewards, terms, truncs, infos = env.step({a: coast for a in env.agents})
    assert truncs == dict.fromkeys(AGENTS, True) and terms == dict.fromkeys(AGENTS, False)
    assert {i["status"] for i in infos.values()} == {"TIME_LIMIT"} and env.agents == []
    with pytest.raises(SimError, match="episode is over"):
        env.step({})


def test_reset_seeding_is_reproducible(make) -> None:
    a, b = make(scenario="S1"), make(scenario="S1")
    first_a = a.reset(seed=3)[0]["vehicle_1"]["image"]
    first_b = b.reset(seed=3)[0]["vehicle_1"]["image"]
    np.testing.assert_array_equal(first_a, first_b)
    # reset() without a seed continues a sequence drawn from the last seed: same in both
    for _ in range(2):
        np.testing.assert_array_equal(a.reset()[0]["vehicle_2"]["features"],
                                      b.reset()[0]["vehicle_2"]["features"])
    c = make(scenario="S1")
    c.reset(seed=4)
    assert not np.array_equal(c.reset(seed=4)[0]["vehicle_1"]["image"], first_a)


def test_render_rgb_array_is_the_birdseye_view(make) -> None:
    env = make(scenario="S2", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.shape[2] == 3
    assert frame.shape[0] >= 400 and frame.std() > 10  # a drawn map, not a blank
    quiet = make(scenario="S1")
    quiet.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert quiet.render() is None


@pytest.mark.parametrize("kwargs, message", [
    ({"render_mode": "human"}, "render_mode='human' is not supported"),
    ({"max_tick": 5}, r"unknown option\(s\) \['max_tick'\]"),
    ({"scenario": "S3"}, "scenario='S3' is unknown"),
    ({"render_images": False}, "camera image is part of the observation"),
])
def test_bad_options_are_named(kwargs, message) -> None:
    with pytest.raises(SimError, match=message):
        intersection_v0.parallel_env(**kwargs)


def test_bad_actions_are_rejected(make) -> None:
    env = make(scenario="S1")
    env.reset(seed=0)
    with pytest.raises(SimError, match="unknown agent 'car_1'"):
        env.step({"car_1": np.zeros(2)})
    with pytest.raises(SimError, match=r"must be \(steer, throttle\)"):
        env.step({"vehicle_1": np.zeros(3)})
    with pytest.raises(SimError, match="outside"):
        env.step({"vehicle_1": np.array([2.0, 0.5])})


def _readme_block(title: str, doc: Path = README) -> str:
    """The python code block of ``doc`` (README.md) that follows ``<!-- test: title -->``."""
    text = doc.read_text(encoding="utf8")
    m = re.search(rf"<!-- test: {re.escape(title)} -->\s*```python\n(.*?)```", text, re.S)
    assert m, f"{doc.name} has no python block marked <!-- test: {title} -->"
    return m.group(1)


def test_readme_random_actions_example_runs() -> None:
    scope: dict[str, object] = {}
    exec(compile(_readme_block("pettingzoo-random"), "README.md", "exec"), scope)
    env = scope["env"]
    assert env.agents == []  # ran to the end of the episode
    assert len(_readme_block("pettingzoo-random").strip().splitlines()) == 5
    frame = env.render()  # what the README says it returns
    assert isinstance(frame, np.ndarray) and frame.shape == (600, 600, 3)


def test_readme_training_example_runs(capsys) -> None:
    exec(compile(_readme_block("pettingzoo-train", PETTINGZOO_DOC), "docs/pettingzoo.md",
                 "exec"), {})
    out = capsys.readouterr().out
    assert re.findall(r"episode \d: team return -?\d+\.\d", out), out
