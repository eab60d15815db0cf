"""Benchmark: evaluation episodes per minute in-process and through ROS, same episode length.

Run from the repository root, after ``source ros_ws/env.sh`` (for the ROS part)::

    PYTHONPATH=sim_node:agent_node:attacker_node:trainer:$PYTHONPATH \\
        python benchmarks/bench_eval.py \\
        [--max-ticks 30] [--episodes 3] [--ros-episodes 1] [--iterations 20] [--no-ros]

In-process: :func:`trainer.reporting.evaluate.evaluate_checkpoints` (no attack and attack on all).
Through ROS: :func:`trainer.live.live_eval.run_live_eval` (recorder, attacker, three agents and the
sim as ``ros2 run`` processes, metrics from the bags) with the same conditions, episode length,
seed and attack. For ROS two rates are printed: counting only the episodes (the sim's own
"ran N ticks at R ticks/s" wall time) and counting the whole condition (node start-up, the
sim's settle time, shutdown, reading the bag).
"""

from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
import time
from pathlib import Path

import torch

from agent_node.checkpoint import default_checkpoint_path
from trainer.live.live_eval import LiveEvalConfig, run_live_eval
from trainer.reporting.evaluate import EvalConfig, evaluate_checkpoints

CONDITIONS = ("none", "all")


def main() -> None:
    """Parse the options, run both paths, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default=str(default_checkpoint_path()))
    parser.add_argument("--max-ticks", type=int, default=30)
    parser.add_argument("--episodes", type=int, default=3, help="in-process episodes")
    parser.add_argument("--ros-episodes", type=int, default=1, help="episodes through ROS")
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-ros", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)

    cfg = EvalConfig(scenario="S1", episodes=args.episodes, seed=args.seed,
                     iterations=args.iterations, conditions=CONDITIONS,
                     max_ticks=args.max_ticks)
    res = evaluate_checkpoints([args.checkpoint], ["bench"], cfg, progress=False)
    lines = [f"evaluation, S1, {args.max_ticks} ticks per episode, BIM-{args.iterations} "
             f"paper eps 0.1, checkpoint {Path(args.checkpoint).name}"]
    lines.append(f"{'path':<44} {'condition':<9} {'episodes':>8} {'s/episode':>10} "
                 f"{'episodes/min':>13}")
    for cond in CONDITIONS:
        sec = res["seconds_per_episode"][f"bench/{cond}"]
        lines.append(f"{'in-process (trainer.evaluate)':<44} {cond:<9} {args.episodes:>8} "
                     f"{sec:>10.2f} {60.0 / sec:>13.1f}")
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
    print("\n".join(lines))


if __name__ == "__main__":
    main()
