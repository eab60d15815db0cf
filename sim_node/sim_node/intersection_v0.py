"""``intersection_v0``: the intersection simulator as a PettingZoo multi-agent environment.

    from sim_node import intersection_v0
    env = intersection_v0.parallel_env(scenario="S1")      # ParallelEnv
    aec = intersection_v0.env(scenario="S2")               # AEC form (PettingZoo's converter)

It is a thin layer over the same pure core as the ROS node (:class:`IntersectionEnv`; no
second simulator): agents ``vehicle_1..3`` (the core's vehicle ids), per agent an observation
``Dict(image=Box(0, 255, (80, 160, 3), uint8), features=Box((5,), float32))`` (features:
throttle, velocity m/s, steer, distance to the lane centre m, heading error rad) and an action
``Box([-1, 0], [1, 1], float32)`` = (steer, throttle pedal; 0 brakes fully, 0.5 coasts).
Rewards are eq. 36-39 as the core computes them; ``infos[agent]`` holds the agent's total risk
``risk`` (P_tot, eq. 9), its ``credit`` (eq. 15), its ``status`` name and the ``tick``.
An agent is *terminated* when the core ends it by goal, collision or leaving the route, and
*truncated* when the core's time limit (``max_ticks``) ends it; it then leaves ``agents``.

Seeding: ``reset(seed=s)`` starts the core's episode ``s`` (the same episode as
``IntersectionEnv.reset(seed=s)``); ``reset()`` without a seed draws the next episode seed from
a generator seeded by the last seed given (or by fresh entropy). ``render_mode="rgb_array"``
makes ``render()`` return the bird's-eye view (:mod:`sim_node.core.birdseye`).

Keyword arguments other than ``scenario`` and ``render_mode`` are :class:`SimConfig` fields
(``max_ticks=100``, ``geometry=1``, ``traffic_count=3``...).
"""

from __future__ import annotations

import warnings
from dataclasses import fields
from typing import Any, Mapping

import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from sim_node.core.api import AgentObservation, Status, StepInfoData
from sim_node.core.birdseye import BirdseyeConfig, BirdseyeRenderer, agent_marks, traffic_marks
from sim_node.core.config import SimConfig
from sim_node.core.env import IntersectionEnv, VehicleCommand
from sim_node.core.errors import SimError

__all__ = ["IntersectionParallelEnv", "parallel_env", "env", "agent_name", "vehicle_id"]

RENDER_MODES = ("rgb_array",)
#: Largest episode seed drawn when ``reset()`` gets none (the core takes any int >= 0).
_SEED_RANGE = 2**31 - 1


def agent_name(vehicle_id: int) -> str:
    """PettingZoo agent name of a vehicle id: ``1 -> "vehicle_1"`` (the ROS namespace too)."""
    return f"vehicle_{int(vehicle_id)}"


def vehicle_id(agent: str) -> int:
    """Inverse of :func:`agent_name`."""
    prefix, _, number = agent.partition("_")
    if prefix != "vehicle" or not number.isdigit():
        raise SimError(f"agent name {agent!r} is not of the form 'vehicle_<id>'")
    return int(number)


class IntersectionParallelEnv(ParallelEnv[str, dict[str, np.ndarray], np.ndarray]):
    """PettingZoo ParallelEnv over :class:`IntersectionEnv` (see the module docstring)."""

    metadata = {"name": "intersection_v0", "render_modes": list(RENDER_MODES),
                "render_fps": 10, "is_parallelizable": True}

    def __init__(self, scenario: str = "S1", render_mode: str | None = None,
                 **config: Any) -> None:
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise SimError(f"render_mode={render_mode!r} is not supported; use None or one of "
                           f"{RENDER_MODES}")
        known = {f.name for f in fields(SimConfig)} - {"scenario"}
        unknown = sorted(set(config) - known)
        if unknown:
            raise SimError(f"intersection_v0: unknown option(s) {unknown}; options are the "
                           f"SimConfig fields {sorted(known)}")
        if config.get("render_images") is False:
            raise SimError("intersection_v0: render_images=False is not possible, the "
                           "camera image is part of the observation")
        self.sim_config = SimConfig(scenario=scenario, **config)
        self.render_mode = render_mode
        self.core = IntersectionEnv(self.sim_config)
        self.possible_agents = [agent_name(v) for v in self.core.agent_ids]
        self.agents: list[str] = []
        self._vid = {a: vehicle_id(a) for a in self.possible_agents}
        cfg = self.sim_config
        inf = np.float32(np.inf)
        # Bounds of the 5 numeric features; the lane offset has none (the core ends an episode
        # beyond deviation_max_m, but the terminal observation may lie further out).
        feature_low = np.array([0.0, 0.0, -1.0, -inf, -np.pi], np.float32)
        feature_high = np.array([1.0, cfg.max_speed_mps, 1.0, inf, np.pi], np.float32)
        image_shape = (cfg.image_height_px, cfg.image_width_px, 3)
        self._observation_spaces = {
            a: spaces.Dict({
                "image": spaces.Box(0, 255, image_shape, np.uint8),
                "features": spaces.Box(feature_low, feature_high, (5,), np.float32),
            }) for a in self.possible_agents}
        self._action_spaces = {
            a: spaces.Box(np.array([-1.0, 0.0], np.float32), np.array([1.0, 1.0], np.float32),
                          (2,), np.float32) for a in self.possible_agents}
        self._seed_rng: np.random.Generator | None = None
        self._obs: dict[int, AgentObservation] = {}
        self._birdseye: BirdseyeRenderer | None = None

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Space[Any]:
        """The agent's observation space (the same object on every call)."""
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space[Any]:
        """The agent's action space (the same object on every call)."""
        return self._action_spaces[agent]

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict[str, Any]]]:
        """Start an episode; ``seed`` is the core's episode seed (see the module docstring).

        ``options`` may name a ``scenario`` for this episode (default: the env's).
        """
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise SimError(f"reset(seed={seed!r}): seed must be a non-negative integer")
            self._seed_rng = np.random.default_rng(int(seed))
            episode_seed = int(seed)
        else:
            if self._seed_rng is None:
                self._seed_rng = np.random.default_rng()
            episode_seed = int(self._seed_rng.integers(_SEED_RANGE))
        scenario = (options or {}).get("scenario")
        self._obs = self.core.reset(seed=episode_seed, scenario=scenario)
        self.agents = list(self.possible_agents)
        info = self.core.last_info
        assert info is not None
        return self._observations(self.agents), self._infos(self.agents, info)

    def step(self, actions: Mapping[str, Any]) -> tuple[
            dict[str, dict[str, np.ndarray]], dict[str, float], dict[str, bool],
            dict[str, bool], dict[str, dict[str, Any]]]:
        """Advance one tick (0.1 s) with one (steer, throttle) action per live agent.

        A live agent without an action brakes fully (as in the core); actions of agents that
        are done are ignored. Out-of-range or non-finite actions raise SimError.
        """
        if not self.agents:
            raise SimError("step() with no live agents: the episode is over, call reset()")
        commands = {}
        for agent, action in actions.items():
            if agent not in self._vid:
                raise SimError(f"action for unknown agent {agent!r}; agents are "
                               f"{self.possible_agents}")
            if agent not in self.agents:
                continue
            vec = np.asarray(action, dtype=np.float64).reshape(-1)
            if vec.shape != (2,):
                raise SimError(f"action of {agent} must be (steer, throttle), got shape "
                               f"{np.shape(action)}")
            commands[self._vid[agent]] = VehicleCommand(steer=float(vec[0]),
                                                       throttle=float(vec[1]))
        acting = list(self.agents)
        result = self.core.step(commands)
        self._obs = result.observations
        rewards = {a: float(result.rewards[self._vid[a]]) for a in acting}
        terminations: dict[str, bool] = {}
        truncations: dict[str, bool] = {}
        for a in acting:
            truncations[a] = bool(result.truncations[self._vid[a]])
            terminations[a] = bool(result.terminations[self._vid[a]])
        observations = self._observations(acting)
        infos = self._infos(acting, result.info)
        self.agents = [a for a in acting if not self._obs[self._vid[a]].done]
        return observations, rewards, terminations, truncations, infos

    def render(self) -> np.ndarray | None:
        """The bird's-eye view (H, W, 3) uint8 RGB with ``render_mode="rgb_array"``."""
        if self.render_mode is None:
            warnings.warn("render() without a render_mode: create the env with "
                          "render_mode='rgb_array'", stacklevel=2)
            return None
        if not self._obs:
            raise SimError("render() before reset(): call reset() first")
        if self._birdseye is None:
            self._birdseye = BirdseyeRenderer(BirdseyeConfig())
        core = self.core
        info = core.last_info
        marks = agent_marks(self._obs) + traffic_marks(core.traffic())
        return self._birdseye.render(
            core.layout, marks, routes={v: core.route(v) for v in core.agent_ids},
            goals={v: (o.goal_x_m, o.goal_y_m) for v, o in self._obs.items()},
            pairwise_risk=None if info is None else info.pairwise_risk,
            risk_ids=core.agent_ids)

    def close(self) -> None:
        """Release the simulator (its pybullet client)."""
        self.core.close()

    # ------------------------------------------------------------------ helpers
    def _observations(self, agents: list[str]) -> dict[str, dict[str, np.ndarray]]:
        out = {}
        for a in agents:
            o = self._obs[self._vid[a]]
            out[a] = {"image": o.image, "features": o.features}
        return out

    def _infos(self, agents: list[str], info: StepInfoData) -> dict[str, dict[str, Any]]:
        index = {int(v): k for k, v in enumerate(info.vehicle_ids)}
        out = {}
        for a in agents:
            k = index[self._vid[a]]
            out[a] = {"risk": float(info.p_tot[k]), "credit": float(info.credit[k]),
                      "status": Status(int(info.statuses[k])).name, "tick": int(info.tick)}
        return out


def parallel_env(scenario: str = "S1", render_mode: str | None = None,
                 **config: Any) -> IntersectionParallelEnv:
    """The ParallelEnv form (PettingZoo naming convention)."""
    return IntersectionParallelEnv(scenario=scenario, render_mode=render_mode, **config)


def env(scenario: str = "S1", render_mode: str | None = None, **config: Any) -> AECEnv:
    """The AEC form: :func:`parallel_env` through PettingZoo's ``parallel_to_aec``."""
    return parallel_to_aec(parallel_env(scenario=scenario, render_mode=render_mode, **config))
