"""Training throughput on this machine (2 CPU cores by default); prints figures.

1. samples/s through one PPO epoch (MAPPO) on a batch collected in-process;
2. in-process collection samples/s (sim + rendering + policy, no ROS);
3. samples/s of an R-CCMARL iteration (collection with BIM adversarial states + update)
   against a MAPPO iteration on the same data, in the same run.

Run: ``python benchmarks/bench_train.py [--ticks 40] [--attack-iterations 20] [--threads 2]``
(with the repository's pytest.ini paths on PYTHONPATH, e.g.
``PYTHONPATH=sim_node:agent_node:attacker_node:trainer``). The default model is the real one.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

from agent_node.model import ModelConfig
from trainer.collector import Collector
from trainer.config import TrainConfig
from trainer.methods import get_method
from trainer.ppo import Multipliers, build_batch, ppo_update
from trainer.train import _seeded_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=40, help="max ticks per episode")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--attack-iterations", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    base = TrainConfig(
        method="rccmarl", max_ticks=args.ticks, attack_iterations=args.attack_iterations,
        update_epochs=1, num_minibatches=4, num_threads=args.threads, model=ModelConfig(),
    )
    model = _seeded_model(base.model, 0)
    print(f"threads {args.threads}, {args.episodes} episodes x <= {args.ticks} ticks, "
          f"S1, BIM {args.attack_iterations} iterations ({base.attack_variant})")

    # -- collection: clean only, then with adversarial states --------------------------
    collector = Collector(model, dataclasses.replace(base, method="mappo"))
    episodes, st = collector.collect(args.episodes)
    collector.close()
    print(f"collect (clean):        {st.samples:5d} samples in {st.wall_s:6.2f} s "
          f"= {st.samples_per_s:7.1f} samples/s")
    collector = Collector(model, base)
    adv_episodes, st_adv = collector.collect(args.episodes)
    collector.close()
    print(f"collect (+ BIM states): {st_adv.samples:5d} samples in {st_adv.wall_s:6.2f} s "
          f"= {st_adv.samples_per_s:7.1f} samples/s (attack {st_adv.attack_s:.2f} s)")

    # -- one PPO epoch per method on the same (adversarial-carrying) data ---------------
    times: dict[str, float] = {}
    for method in ("mappo", "risk_only", "rccmarl", "ernie"):
        cfg = dataclasses.replace(base, method=method)
        m = _seeded_model(cfg.model, 0)
        opt = torch.optim.Adam(m.parameters(), lr=cfg.lr_start, eps=cfg.adam_eps)
        batch = build_batch(adv_episodes, cfg, get_method(method))
        start = time.perf_counter()
        stats = ppo_update(m, opt, batch, cfg, Multipliers(0.01, 0.01),
                           torch.Generator().manual_seed(0))
        times[method] = time.perf_counter() - start
        print(f"PPO epoch {method:9s}: {batch.num_samples:5d} samples in {times[method]:6.2f} s "
              f"= {stats['update_samples_per_s']:7.1f} samples/s")

    # -- whole iterations: collection + one epoch ----------------------------------------
    n = st_adv.samples
    mappo_iter = st.wall_s * n / max(st.samples, 1) + times["mappo"]
    rcc_iter = st_adv.wall_s + times["rccmarl"]
    print(f"iteration MAPPO  (collect + 1 epoch): {n / mappo_iter:7.1f} samples/s")
    print(f"iteration R-CCMARL (collect + BIM + 1 epoch): {n / rcc_iter:7.1f} samples/s "
          f"({rcc_iter / mappo_iter:.1f}x the MAPPO time)")


if __name__ == "__main__":
    main()
