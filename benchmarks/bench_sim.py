"""Benchmark of the simulation core against highway-env, in-process, side by side.

Run: ``python benchmarks/bench_sim.py [--seconds 8]`` (with sim_node/ importable, e.g.
``PYTHONPATH=sim_node``). It prints, for S1 and S2 with all 3 cameras rendered:

- ticks/s of IntersectionEnv.step (resets included; the agents' autopilot commands are
  computed outside the timed region, the S2 traffic autopilot inside it, since it is part of
  the simulation);
- where the time of a tick goes: camera rendering, pybullet (moving boxes + contact queries),
  traffic autopilot, risk, and the Python rest of step;
- the cost of one 160x80 frame with pybullet's ER_TINY_RENDERER on the same scene, which is
  why the core renders with its own OpenCV renderer;
- highway-env's ``intersection-multi-agent-v1`` with 3 controlled vehicles, policy and
  simulation frequency 10 Hz, a MultiAgentObservation of GrayscaleObservation 160x80
  (stack 1; highway-env has no RGB image observation, grayscale is the closest), continuous
  actions held at zero, and the ratio of the two.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections import defaultdict
from typing import Any, Callable

import numpy as np

from sim_node.core import env as env_mod
from sim_node.core.config import SimConfig
from sim_node.core.env import IntersectionEnv

HIGHWAY_CONFIG: dict[str, Any] = {
    "controlled_vehicles": 3,
    "observation": {
        "type": "MultiAgentObservation",
        "observation_config": {
            "type": "GrayscaleObservation",
            "observation_shape": (160, 80),
            "stack_size": 1,
            "weights": [0.2989, 0.5870, 0.1140],
            "scaling": 1.75,
        },
    },
    "action": {"type": "MultiAgentAction", "action_config": {"type": "ContinuousAction"}},
    "policy_frequency": 10,
    "simulation_frequency": 10,
}


class SectionTimer:
    """Accumulates wall time of wrapped callables by section name."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - t0
        return timed


def bench_core(scenario: str, seconds: float) -> dict[str, float]:
    """Ticks/s of the core with cameras, and the share of each section."""
    env = IntersectionEnv(SimConfig(scenario=scenario, render_images=True))
    timer = SectionTimer()
    # Instrument instance methods (patched on the instances, so nothing global changes).
    renderer = env._renderer  # noqa: SLF001 - benchmark instrumentation
    renderer.render = timer.wrap("render", renderer.render)  # type: ignore[method-assign]
    world = env._world  # noqa: SLF001
    world.place = timer.wrap("pybullet", world.place)  # type: ignore[method-assign]
    world.contacts = timer.wrap("pybullet", world.contacts)  # type: ignore[method-assign]
    world.park = timer.wrap("pybullet", world.park)  # type: ignore[method-assign]
    orig_risk = env_mod.risk_mod.risk_matrix
    env_mod.risk_mod.risk_matrix = timer.wrap("risk", orig_risk)  # type: ignore[assignment]
    ticks, step_s, reset_s, seed = 0, 0.0, 0.0, 0
    agent_ctrl_s = 0.0
    try:
        t_end = time.perf_counter() + seconds
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            env.reset(seed=seed)
            reset_s += time.perf_counter() - t0
            seed += 1
            # Traffic autopilot calls happen inside step: time them via the env's Autopilot.
            ap = env._autopilot  # noqa: SLF001 - a fresh Autopilot per layout
            if not hasattr(ap, "_bench_wrapped"):
                ap.command = timer.wrap("autopilot", ap.command)  # type: ignore[method-assign]
                ap._bench_wrapped = True  # type: ignore[attr-defined]
            while not env.episode_done and time.perf_counter() < t_end:
                a0 = time.perf_counter()
                before = timer.seconds["autopilot"]
                actions = env.autopilot_commands()
                # agent control is the caller's, not the simulator's: keep it out
                timer.seconds["autopilot"] = before
                t0 = time.perf_counter()
                agent_ctrl_s += t0 - a0
                env.step(actions)
                step_s += time.perf_counter() - t0
                ticks += 1
    finally:
        env_mod.risk_mod.risk_matrix = orig_risk  # type: ignore[assignment]
        env.close()
    total = step_s + reset_s
    sections = {k: v for k, v in timer.seconds.items()}
    sections["rest"] = total - sum(sections.values())
    out = {"ticks": ticks, "ticks_per_s": ticks / total, "ms_per_tick": 1e3 * total / ticks,
           "episodes": seed, "agent_ctrl_ms": 1e3 * agent_ctrl_s / ticks}
    out.update({f"share_{k}": v / total for k, v in sections.items()})
    out.update({f"ms_{k}": 1e3 * v / ticks for k, v in sections.items()})
    return out


def bench_tiny_renderer(frames: int = 30) -> float:
    """ms per 160x80 frame of pybullet ER_TINY_RENDERER on the S1 scene (boxes + ground)."""
    import pybullet
    from pybullet_utils.bullet_client import BulletClient

    from sim_node.core.layout import build_layout

    layout = build_layout("S1", 0)
    c = BulletClient(connection_mode=pybullet.DIRECT)
    try:
        ground = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=[70, 70, 0.01],
                                     rgbaColor=[0.3, 0.3, 0.3, 1])
        c.createMultiBody(0, -1, ground, [0, 0, -0.01])
        for b in layout.boxes:
            vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=b.half_extents,
                                      rgbaColor=[*(ch / 255 for ch in b.color), 1])
            c.createMultiBody(0, -1, vis, b.center, c.getQuaternionFromEuler([0, 0, b.yaw_rad]))
        for k in range(3):
            vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=[2.25, 0.9, 0.75],
                                      rgbaColor=[1, 0, 0, 1])
            c.createMultiBody(0, -1, vis, [10 + 8 * k, -1.75, 0.75])
        view = c.computeViewMatrix([-20, -1.75, 1.6], [0, -1.75, 0.0], [0, 0, 1])
        proj = c.computeProjectionMatrixFOV(2 * math.degrees(math.atan(0.5)), 2.0, 0.15, 100)
        c.getCameraImage(160, 80, view, proj, renderer=pybullet.ER_TINY_RENDERER)
        t0 = time.perf_counter()
        for _ in range(frames):
            c.getCameraImage(160, 80, view, proj, renderer=pybullet.ER_TINY_RENDERER)
        return 1e3 * (time.perf_counter() - t0) / frames
    finally:
        c.disconnect()


def bench_highway(seconds: float) -> dict[str, float] | None:
    """Ticks/s of highway-env intersection-multi-agent-v1 (None if it is not installed)."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    try:
        import gymnasium as gym
        import highway_env  # noqa: F401 - registers the environments
    except ImportError:
        return None
    env = gym.make("intersection-multi-agent-v1", config=dict(HIGHWAY_CONFIG))
    zeros = tuple(np.zeros(2, np.float32) for _ in range(3))
    ticks, seed, elapsed = 0, 0, 0.0
    obs_shape = None
    try:
        t0 = time.perf_counter()
        obs, _ = env.reset(seed=seed)
        obs_shape = obs[0].shape
        t_end = t0 + seconds
        while time.perf_counter() < t_end:
            _, _, term, trunc, _ = env.step(zeros)
            ticks += 1
            # The multi-agent env returns one terminated flag per agent (a tuple is truthy).
            ended = any(term) if isinstance(term, tuple) else bool(term)
            if ended or bool(trunc):
                seed += 1
                env.reset(seed=seed)
        elapsed = time.perf_counter() - t0
    finally:
        env.close()
    return {"ticks": ticks, "ticks_per_s": ticks / elapsed, "episodes": seed + 1,
            "obs_shape": obs_shape}  # type: ignore[dict-item]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="wall time per measurement")
    args = parser.parse_args()
    print(f"measuring {args.seconds:.0f} s each (machine load matters: run them side by side)")
    hw = bench_highway(args.seconds)
    results = {s: bench_core(s, args.seconds) for s in ("S1", "S2")}
    tiny = bench_tiny_renderer()
    own = results["S1"]["ms_render"] / 3  # ms per frame: 3 cameras per tick
    print()
    print("highway-env intersection-multi-agent-v1 config:", HIGHWAY_CONFIG)
    if hw is None:
        print("highway-env: not installed (pip install highway-env)")
    else:
        print(f"highway-env: {hw['ticks_per_s']:8.1f} ticks/s  ({hw['ticks']} ticks, "
              f"{hw['episodes']} episodes, obs per agent {hw['obs_shape']})")
    for s, r in results.items():
        line = (f"rccmarl {s}: {r['ticks_per_s']:8.1f} ticks/s  ({r['ticks']} ticks, "
                f"{r['episodes']} episodes, {r['ms_per_tick']:.2f} ms/tick, 3 RGB cameras)")
        if hw is not None:
            line += f"  ratio vs highway-env: {r['ticks_per_s'] / hw['ticks_per_s']:.1f}x"
        print(line)
    print()
    print("where a tick's time goes (ms per tick, share of step+reset time):")
    for s, r in results.items():
        parts = ", ".join(f"{k} {r['ms_' + k]:.2f} ({100 * r['share_' + k]:.0f}%)"
                          for k in ("render", "pybullet", "autopilot", "risk", "rest"))
        print(f"  {s}: {parts}; agents' own autopilot (outside step) {r['agent_ctrl_ms']:.2f}")
    print()
    print(f"one 160x80 frame: own OpenCV renderer {own:.3f} ms, pybullet ER_TINY_RENDERER "
          f"{tiny:.2f} ms (same S1 scene, flat ground, no lane texture)")


if __name__ == "__main__":
    main()
