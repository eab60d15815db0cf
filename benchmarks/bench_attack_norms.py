"""How large the BIM perturbation is on real camera frames, for each variant; prints figures.

Collects one in-process S1 episode with the shipped policy (the frames an agent really sees),
attacks every agent's frame of every ``--every``-th tick with BIM (eps 0.1, 20 iterations, the
``intent`` loss, neighbours' clean features) in both variants, quantises to uint8 as the
attacker node publishes, and prints the L-inf and RMS of the perturbation (pixel units in
[0, 1]) and the share of pixels changed; then the strength of the training attack (PGD with a
uniform random start and 2 steps, the budget of the evaluation) against BIM-20, as the mean
attack loss (intent: throttle + steering against the clean direction, range [-1, 2]) and the
mean |steer| / |throttle| command change it causes. Not a timing benchmark.

Run: ``python benchmarks/bench_attack_norms.py [--ticks 60] [--every 5]`` after
``source ros_ws/env.sh``.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from agent_node.checkpoint import default_checkpoint_path, load_checkpoint
from agent_node.model import images_to_tensor
from attacker_node.bim import VARIANTS, AttackConfig, bim_attack, quantize_to_uint8
from trainer.learning.config import TrainConfig
from trainer.learning.ppo import forward_frames
from trainer.rollout.collector import Collector


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=60)
    parser.add_argument("--every", type=int, default=5)
    parser.add_argument("--eps", type=float, default=0.1)
    parser.add_argument("--iterations", type=int, default=20)
    args = parser.parse_args()
    loaded = load_checkpoint(default_checkpoint_path())
    model = loaded.model.eval()
    cfg = TrainConfig(method="mappo", max_ticks=args.ticks, model=loaded.config)
    collector = Collector(model, cfg)
    try:
        (ep,), _ = collector.collect(1)
    finally:
        collector.close()
    rows = [t for t in range(0, ep.num_ticks, args.every)]
    print(f"{len(rows)} ticks x {ep.num_agents} agents of one S1 episode (seed {ep.seed}), "
          f"BIM eps {args.eps}, {args.iterations} iterations, loss intent")
    from trainer.rollout.step import neighbour_slots

    settings = [(v, AttackConfig(eps=args.eps, iterations=args.iterations, variant=v))
                for v in VARIANTS]
    settings.append(("PGD-2 rs", AttackConfig(eps=args.eps, iterations=2, variant="projected",
                                              random_start=args.eps)))
    for variant, attack in settings:
        linf, rms, changed, loss, d_steer, d_throttle = [], [], [], [], [], []
        for t in rows:
            alive = ep.alive[t]
            x = images_to_tensor(ep.images[t])
            num = torch.from_numpy(ep.numeric[t])
            idx, mask = neighbour_slots(ep.positions[t][None], alive[None],
                                        model.config.max_neighbours)
            with torch.no_grad():
                _, feats = forward_frames(model, x, num, torch.from_numpy(idx),
                                          torch.from_numpy(mask))
            feats = feats[0]
            sel = torch.from_numpy(np.flatnonzero(alive))
            neigh = feats[torch.from_numpy(idx[0])][sel]
            res = bim_attack(model, x[sel], num[sel], neigh, torch.from_numpy(mask[0])[sel],
                             attack)
            loss += res.loss_after.tolist()
            d = (res.adv_command - res.clean_command).abs()
            d_steer += d[:, 0].tolist()
            d_throttle += d[:, 1].tolist()
            bound = attack.eps if attack.variant == "projected" else None
            adv = quantize_to_uint8(res.adv_images, x[sel], bound).numpy().astype(np.float64)
            delta = (adv - ep.images[t][sel.numpy()].astype(np.float64)) / 255.0
            flat = delta.reshape(delta.shape[0], -1)
            linf += list(np.abs(flat).max(axis=1))
            rms += list(np.sqrt((flat**2).mean(axis=1)))
            changed += list((flat != 0).mean(axis=1))
        print(f"{variant:10s}: L-inf mean {np.mean(linf):.3f} max {np.max(linf):.3f} | "
              f"RMS mean {np.mean(rms):.3f} max {np.max(rms):.3f} | "
              f"pixels changed {100 * np.mean(changed):.1f} % | loss {np.mean(loss):.3f} | "
              f"|d steer| {np.mean(d_steer):.3f} |d throttle| {np.mean(d_throttle):.3f}")


if __name__ == "__main__":
    main()
