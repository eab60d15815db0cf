"""The V2V attack's budget unit: each feature dimension's spread on clean episodes (issue 31).

``python -m trainer.feature_spread --checkpoint a.pt --out spread.json [--scenario S1]
[--episodes 5] [--seed 40000] [--max-ticks N]`` (also ``ros2 run trainer feature_spread``)

runs clean in-process episodes of the checkpoint (every agent acting with its Beta mean, as in
the evaluation) and writes :class:`attacker_node.v2v.FeatureSpread`: the standard deviation of
every dimension of the features the live agents shared. The attacker node reads it
(``spread_file``); ``trainer.evaluate`` measures it the same way once per checkpoint. Seeds
40000-40009 are reserved for it (docs/protocol.md, amendment of 2026-12-23): no choice and no
reported result is made on them.
"""

from __future__ import annotations

import argparse
import logging
from typing import Any

import numpy as np
import torch

from attacker_node.v2v import FeatureSpread
from trainer.cli import existing_file, guarded, load_policy, positive_int
from trainer.rollout.driver import Episode, EpisodeHooks, drive, make_env
from trainer.rollout.step import policy_step

__all__ = ["SPREAD_EPISODES", "SPREAD_SEED", "clean_features", "measure_spread", "main"]

#: the default measurement: 5 clean episodes from env seed 40000
SPREAD_EPISODES = 5
SPREAD_SEED = 40000


class _SharedFeatures(EpisodeHooks):
    """Clean episodes, every agent acting with its Beta mean; keeps what the live agents
    shared."""

    def __init__(self, model: Any) -> None:
        self.model = model
        self.rows: list[np.ndarray] = []

    def act(self, slots: list[Episode | None]) -> list[tuple[Any, Any] | None]:
        from agent_node.model import raw_to_command

        (ep,) = slots
        assert ep is not None
        step = policy_step(self.model, ep.view)
        self.rows.append(step.features[torch.from_numpy(ep.view.alive)].double().numpy())
        return [raw_to_command(step.out.mean())]


@torch.no_grad()
def clean_features(env: Any, model: Any, seeds: list[int]) -> np.ndarray:
    """(T, F): the features every live agent shared at every tick of clean episodes."""
    hooks = _SharedFeatures(model)
    drive(lambda _slot: env, seeds, hooks)
    return np.concatenate(hooks.rows, axis=0)


def measure_spread(env: Any, model: Any, checkpoint_id: str, episodes: int = SPREAD_EPISODES,
                   seed: int = SPREAD_SEED) -> FeatureSpread:
    """The :class:`FeatureSpread` of ``model`` over ``episodes`` clean episodes from ``seed``."""
    feats = clean_features(env, model, [seed + i for i in range(episodes)])
    return FeatureSpread.measure(checkpoint_id, feats, episodes, seed)


@guarded("python -m trainer.feature_spread")
def main(argv: list[str] | None = None) -> int:
    """CLI entry point; see the module docstring."""
    parser = argparse.ArgumentParser(
        prog="python -m trainer.feature_spread",
        description="Measure the per-dimension clean spread of a checkpoint's shared features "
        "(the V2V attack's budget unit).")
    parser.add_argument("--checkpoint", required=True, type=existing_file)
    parser.add_argument("--out", required=True, help="JSON file to write")
    parser.add_argument("--scenario", default="S1")
    parser.add_argument("--episodes", type=positive_int, default=SPREAD_EPISODES)
    parser.add_argument("--seed", type=int, default=SPREAD_SEED)
    parser.add_argument("--max-ticks", type=positive_int, default=None)
    args = parser.parse_args(argv)
    ck = load_policy(args.checkpoint)
    env = make_env(args.scenario, args.max_ticks)
    try:
        spread = measure_spread(env, ck.model, ck.checkpoint_id, args.episodes, args.seed)
    finally:
        env.close()
    spread.save(args.out)
    values = np.asarray(spread.spread)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger(__name__).info(
        "feature spread of %s over %d clean episodes from seed %d (%d agent ticks): median "
        "%.4f, min %.4f, max %.4f -> %s", ck.checkpoint_id, args.episodes, args.seed,
        spread.ticks, float(np.median(values)), float(values.min()), float(values.max()),
        args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
