"""Benchmark: evaluation episodes per minute, one episode at a time and batched, in-process and
through ROS, same episode length.

Run from the repository root, after ``source ros_ws/env.sh`` (for the ROS part)::

    PYTHONPATH=sim_node:agent_node:attacker_node:trainer:rccmarl_common:$PYTHONPATH \\
        python benchmarks/bench_eval.py [--max-ticks 30] [--episodes 8] [--batch 8]
        [--ros-episodes 1] [--iterations 20] [--no-ros]

In-process (:mod:`trainer.reporting.episodes`, what ``trainer.evaluate`` runs): the same
``--episodes`` seeds under no attack and attack on all, first one episode at a time
(``--batch 1``), then ``--batch`` episodes stepped together; it prints both rates, how many
episodes end with the same status for every agent and how many are bit-identical, and the line
``vectorised/sequential speed-up, attack on all: X.XX``. Then the paper's protocol for one
checkpoint (5 conditions x 50 episodes) at ``--batch``: each of the five conditions' seconds
per episode-tick, measured on the same episodes, times the ticks of 50 full clean episodes
(the mean length of ``--episodes`` full clean episodes, measured too), printed as
``paper protocol, one checkpoint (5 conditions x 50 episodes): N.N min``.

Through ROS (skipped with ``--no-ros``): :func:`trainer.live.live_eval.run_live_eval`
(recorder, attacker, three agents and the sim as ``ros2 run`` processes, metrics from the bags)
with the same conditions, episode length, seed and attack. Two rates are printed: counting only
the episodes (the sim's own "ran N ticks at R ticks/s" wall time) and counting the whole
condition (node start-up, the sim's settle time, shutdown, reading the bag).
"""

from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from agent_node.checkpoint import default_checkpoint_path, load_checkpoint
from trainer.live.live_eval import LiveEvalConfig, run_live_eval
from trainer.reporting.episodes import EpisodeTask, episode_to_json
from trainer.reporting.evaluate import CheckpointRunner, EvalConfig

CONDITIONS = ("none", "all")
PAPER = ("none", "agent1", "agent2", "agent3", "all")
PAPER_EPISODES = 50


def _run(ck: Any, cfg: EvalConfig, cond: str, seeds: list[int]
         ) -> tuple[float, list[Any]]:
    """Wall seconds and episodes of ``seeds`` under ``cond`` (a fresh runner: sims built
    before the clock starts)."""
    runner = CheckpointRunner(ck.model, cfg)
    for i in range(cfg.batch):
        runner.episodes.env(i)
    start = time.perf_counter()
    eps = runner.run_condition(cond, [EpisodeTask(s) for s in seeds], ck.checkpoint_id)
    wall = time.perf_counter() - start
    runner.close()
    return wall, eps


def main() -> None:
    """Parse the options, run both paths, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default=str(default_checkpoint_path()))
    parser.add_argument("--max-ticks", type=int, default=30)
    parser.add_argument("--episodes", type=int, default=8, help="in-process episodes")
    parser.add_argument("--batch", type=int, default=8, help="episodes stepped together")
    parser.add_argument("--ros-episodes", type=int, default=1, help="episodes through ROS")
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-ros", action="store_true")
    parser.add_argument("--no-protocol", action="store_true",
                        help="skip the paper-protocol estimate")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    ck = load_checkpoint(args.checkpoint)
    seeds = [args.seed + i for i in range(args.episodes)]

    lines = [f"evaluation, S1, {args.max_ticks} ticks per episode, BIM-{args.iterations} "
             f"paper eps 0.1, checkpoint {Path(args.checkpoint).name}, "
             f"{torch.get_num_threads()} threads"]
    lines.append(f"{'path':<44} {'condition':<9} {'episodes':>8} {'s/episode':>10} "
                 f"{'episodes/min':>13}")
    walls: dict[tuple[int, str], float] = {}
    runs: dict[tuple[int, str], list[Any]] = {}
    for batch in (1, args.batch):
        cfg = EvalConfig(iterations=args.iterations, max_ticks=args.max_ticks, batch=batch)
        for cond in CONDITIONS:
            walls[(batch, cond)], runs[(batch, cond)] = _run(ck, cfg, cond, seeds)
            sec = walls[(batch, cond)] / args.episodes
            lines.append(f"{f'in-process, --batch {batch}':<44} {cond:<9} {args.episodes:>8} "
                         f"{sec:>10.2f} {60.0 / sec:>13.1f}")
    for cond in CONDITIONS:
        one, many = runs[(1, cond)], runs[(args.batch, cond)]
        same = sum(a.statuses == b.statuses for a, b in zip(one, many))
        bits = sum(episode_to_json(a) == episode_to_json(b) for a, b in zip(one, many))
        lines.append(f"{cond}: --batch {args.batch} vs --batch 1: every agent's status the "
                     f"same in {same}/{args.episodes} episodes, bit-identical {bits}")
    lines.append(f"vectorised/sequential speed-up, no attack: "
                 f"{walls[(1, 'none')] / walls[(args.batch, 'none')]:.2f}")
    final = [f"vectorised/sequential speed-up, attack on all: "
             f"{walls[(1, 'all')] / walls[(args.batch, 'all')]:.2f}"]
    if not args.no_protocol:
        cfg = EvalConfig(iterations=args.iterations, batch=args.batch)
        _, full = _run(ck, cfg, "none", seeds)
        length = sum(e.ticks for e in full) / len(full)
        short = replace(cfg, max_ticks=args.max_ticks)
        total = 0.0
        for cond in PAPER:
            if (args.batch, cond) in walls:
                wall, eps = walls[(args.batch, cond)], runs[(args.batch, cond)]
            else:
                wall, eps = _run(ck, short, cond, seeds)
            per_tick = wall / sum(e.ticks for e in eps)
            total += per_tick * length * PAPER_EPISODES
            lines.append(f"  {cond:<7} {per_tick * 1e3:7.1f} ms per episode-tick")
        lines.append(f"(mean full clean episode {length:.1f} ticks over {len(full)} episodes; "
                     f"--batch {args.batch})")
        final.append(f"paper protocol, one checkpoint (5 conditions x 50 episodes): "
                     f"{total / 60:.1f} min")
    if not args.no_ros:
        if shutil.which("ros2") is None:
            lines.append("through ROS: skipped (no ros2 on PATH; source ros_ws/env.sh)")
        else:
            with tempfile.TemporaryDirectory(prefix="bench_eval_") as tmp:
                live = LiveEvalConfig(
                    checkpoints=(args.checkpoint,), labels=("bench",), out=str(Path(tmp) / "r"),
                    evaluation=EvalConfig(episodes=args.ros_episodes, seed=args.seed,
                                          iterations=args.iterations, conditions=CONDITIONS,
                                          max_ticks=args.max_ticks))
                t0 = time.perf_counter()
                ser = run_live_eval(live)
                total = time.perf_counter() - t0
            n = args.ros_episodes
            for cond in CONDITIONS:
                w = ser["wall_s"][f"bench/{cond}"]
                for what, sec in (("episodes", w["episodes_s"] / n),
                                  ("with node start-up", w["wall_s"] / n)):
                    lines.append(f"{'ROS (trainer.live.live_eval), ' + what:<44} {cond:<9} {n:>8} "
                                 f"{sec:>10.2f} {60.0 / sec:>13.1f}")
            lines.append(f"(ROS total {total:.1f} s for {len(CONDITIONS)} conditions, bags "
                         "read and tables written included)")
    print("\n".join(lines + final))


if __name__ == "__main__":
    main()
