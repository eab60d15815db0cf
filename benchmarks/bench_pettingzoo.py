"""Benchmark: ticks/s of sim_node.intersection_v0 (PettingZoo ParallelEnv) beside the core's.

Run: ``python benchmarks/bench_pettingzoo.py [--scenarios S1,S2] [--episodes 6]`` (with sim_node/
importable, e.g. after ``source ros_ws/env.sh``). Both drive the same episodes (seeds 0..E-1)
with the same pre-drawn actions (small steering noise, throttle 0.6-0.9), all 3 cameras
rendered, episodes interleaved (core, then PettingZoo, per seed) so that a busy machine slows
both alike. Only ``reset`` and ``step`` are timed; the actions are built beforehand in each
API's own form (VehicleCommand dicts for the core, numpy arrays for PettingZoo), so the
wrapper's conversions are inside the timed region. It prints both rates and their ratio
(the wrapper's aim: within 10 %).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sim_node import intersection_v0
from sim_node.core.config import SimConfig
from sim_node.core.env import IntersectionEnv, VehicleCommand


def _actions(seed: int, ticks: int) -> np.ndarray:
    """Pre-drawn (ticks, 3, 2) steer/throttle actions of one episode."""
    rng = np.random.default_rng(1000 + seed)
    out = np.empty((ticks, 3, 2), np.float32)
    out[..., 0] = rng.uniform(-0.05, 0.05, (ticks, 3))
    out[..., 1] = rng.uniform(0.6, 0.9, (ticks, 3))
    return out


def run_core(core: IntersectionEnv, seed: int, table: np.ndarray) -> tuple[int, float]:
    """Ticks and seconds of one episode driven through IntersectionEnv directly."""
    cmds = [{v: VehicleCommand(float(a[v - 1, 0]), float(a[v - 1, 1])) for v in (1, 2, 3)}
            for a in table]
    start = time.perf_counter()
    core.reset(seed=seed)
    ticks = 0
    while not core.episode_done:
        core.step(cmds[ticks])
        ticks += 1
    return ticks, time.perf_counter() - start


def run_pettingzoo(env: intersection_v0.IntersectionParallelEnv, seed: int, table: np.ndarray
                   ) -> tuple[int, float]:
    """Ticks and seconds of the same episode through the ParallelEnv."""
    names = env.possible_agents
    acts = [{n: a[k] for k, n in enumerate(names)} for a in table]
    start = time.perf_counter()
    env.reset(seed=seed)
    ticks = 0
    while env.agents:
        live = env.agents
        env.step({n: acts[ticks][n] for n in live})
        ticks += 1
    return ticks, time.perf_counter() - start


def bench(scenario: str, episodes: int, max_ticks: int) -> None:
    """Run both on one scenario, interleaved, and print ticks/s and the ratio."""
    core = IntersectionEnv(SimConfig(scenario=scenario, max_ticks=max_ticks))
    env = intersection_v0.parallel_env(scenario=scenario, max_ticks=max_ticks)
    totals = {"core": [0, 0.0], "pettingzoo": [0, 0.0]}
    try:
        run_core(core, 0, _actions(0, max_ticks))  # warm-up: layouts, caches
        run_pettingzoo(env, 0, _actions(0, max_ticks))
        for seed in range(episodes):
            table = _actions(seed, max_ticks)
            for name, result in (("core", run_core(core, seed, table)),
                                 ("pettingzoo", run_pettingzoo(env, seed, table))):
                totals[name][0] += result[0]
                totals[name][1] += result[1]
    finally:
        core.close()
        env.close()
    if totals["core"][0] != totals["pettingzoo"][0]:
        raise SystemExit(f"the two ran different episodes: {totals}")
    rate = {k: t / s for k, (t, s) in totals.items()}
    print(f"scenario {scenario}, {episodes} episodes, {totals['core'][0]} ticks each")
    print(f"  IntersectionEnv (core)       {rate['core']:8.1f} ticks/s")
    print(f"  intersection_v0 (PettingZoo) {rate['pettingzoo']:8.1f} ticks/s")
    print(f"  ratio pettingzoo / core      {rate['pettingzoo'] / rate['core']:8.3f}")


def main() -> None:
    """Benchmark every scenario asked for."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenarios", default="S1,S2", help="comma-separated: S1,S2")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--max-ticks", type=int, default=300)
    args = parser.parse_args()
    for scenario in (s.strip() for s in args.scenarios.split(",") if s.strip()):
        if scenario not in ("S1", "S2"):
            parser.error(f"--scenarios: unknown scenario {scenario!r}; use S1 and/or S2")
        bench(scenario, args.episodes, args.max_ticks)


if __name__ == "__main__":
    main()
