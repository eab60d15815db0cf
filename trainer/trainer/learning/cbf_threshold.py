"""``python -m trainer.cbf_threshold``: C2's threshold ``eps_safe`` from measured safety values.

C2 (eq. 24-25) per row is ``dh/dt + omega (h - eps_safe)``; its multiplier beta moves by the
minibatch mean of C2 (:func:`trainer.learning.losses.dual_ascent`). With Table 1's
``eps_safe = 0.1`` the mean is positive from the first iteration on (h sits well above 0.1), so
beta falls to 0 and C2 never acts. The protocol (docs/protocol.md, "Tuning budget") sets the
threshold from the distribution of the safety head's h on clean training episodes of the start,
so that the constraint can bind. This command measures it:

    python -m trainer.cbf_threshold --checkpoint runs/warm/ckpt_last.pt --episodes 16 --seed 0

It collects ``--episodes`` clean episodes with the training collector (Beta samples, the
checkpoint's own recorded h, as a training iteration collects them; episode seeds drawn from
``--seed`` as ``TrainConfig.seed`` draws them), builds the training batch with
``eps_safe = 0`` and prints the quantiles of h and of the margin ``(dh/dt + omega h) / omega``
over the rows where C2 is defined. A threshold ``e`` gives a mean C2 of ``omega (mean margin -
e)``: the printed "zero-mean threshold" is where beta starts to move, and a threshold above
a row's margin makes C2 bind on that row. The checkpoint must have a fitted safety head (a
behaviour clone's is untrained: measure after R-CCMARL's critic warm-up, ``--stop-after 2``).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from trainer.cli import existing_file, guarded, load_policy, positive_int
from trainer.errors import TrainerError

__all__ = ["QUANTILES", "main", "measure_margins"]

#: quantiles printed for h and the margin
QUANTILES = (0.05, 0.1, 0.25, 0.5, 0.75, 0.9)


def measure_margins(
    model: Any, episodes: int, seed: int, scenario: str = "S1", omega: float = 1.0,
    dt_s: float = 0.1, max_ticks: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """h and the margin ``(dh/dt + omega h) / omega`` of every row of clean training episodes."""
    from trainer.learning.config import TrainConfig
    from trainer.learning.ppo import build_batch
    from trainer.rollout.collector import Collector

    cfg = TrainConfig(method="rccmarl", seed=seed, scenario=scenario, omega=omega, dt_s=dt_s,
                      eps_safe=0.0, episodes_per_iter=episodes, memory_size=10**9,
                      max_ticks=max_ticks, num_threads=1, model=model.config)
    collector = Collector(model, cfg)
    try:
        eps, _ = collector.collect(episodes, cfg.memory_size)
    finally:
        collector.close()
    batch = build_batch(eps, cfg)
    ok = batch.cbf_valid.numpy()
    return batch.safety.numpy()[ok], batch.cbf.numpy()[ok] / omega


@guarded("python -m trainer.cbf_threshold")
def main(argv: list[str] | None = None) -> int:
    """CLI entry point; see the module docstring."""
    parser = argparse.ArgumentParser(
        prog="python -m trainer.cbf_threshold",
        description="Measure the safety head's h on clean training episodes and the C2 "
        "threshold eps_safe at which C2's mean is zero.")
    parser.add_argument("--checkpoint", required=True, type=existing_file)
    parser.add_argument("--episodes", type=positive_int, default=16)
    parser.add_argument("--seed", type=int, default=0,
                        help="collector seed (episode seeds are drawn from it, as in training)")
    parser.add_argument("--scenario", default="S1")
    parser.add_argument("--omega", type=float, default=1.0, help="CBF gain (1/s)")
    parser.add_argument("--max-ticks", type=positive_int, default=None)
    parser.add_argument("--out", default=None, help="also write the figures as JSON here")
    args = parser.parse_args(argv)
    if not args.omega > 0:
        parser.error(f"--omega must be > 0, got {args.omega}")
    ck = load_policy(args.checkpoint)
    h, margin = measure_margins(ck.model, args.episodes, args.seed, args.scenario,
                                args.omega, max_ticks=args.max_ticks)
    if h.size == 0:
        raise TrainerError("no row with a next safety value: the episodes were empty")
    report = {
        "checkpoint": str(args.checkpoint), "checkpoint_id": ck.checkpoint_id,
        "episodes": args.episodes, "seed": args.seed, "scenario": args.scenario,
        "omega": args.omega, "rows": int(h.size),
        "h_mean": float(h.mean()),
        "h_quantiles": {str(q): float(np.quantile(h, q)) for q in QUANTILES},
        "margin_mean": float(margin.mean()),
        "margin_quantiles": {str(q): float(np.quantile(margin, q)) for q in QUANTILES},
    }
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    log = logging.getLogger(__name__)
    log.info("%s (%s): %d rows of %d clean episodes from seed %d", args.checkpoint,
             ck.checkpoint_id, h.size, args.episodes, args.seed)
    for name, key in (("h", "h"), ("margin (dh/dt + omega h) / omega", "margin")):
        qs = "  ".join(f"q{int(float(q) * 100)} {v:.4f}"
                       for q, v in report[f"{key}_quantiles"].items())
        log.info("%s: mean %.4f  %s", name, report[f"{key}_mean"], qs)
    log.info("zero-mean threshold: eps_safe = %.4f (mean C2 = omega (%.4f - eps_safe))",
             report["margin_mean"], report["margin_mean"])
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
