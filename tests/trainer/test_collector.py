"""In-process collector on the real sim core: shapes, masks, adversarial frames, seeding."""

from __future__ import annotations

import numpy as np
import pytest

from agent_node.model import UniversalPolicy
from trainer.collector import Collector
from trainer.train import _seeded_model

from test_ppo import TINY_MODEL, tiny_config

pytest.importorskip("pybullet")


def _collect(method: str, episodes: int = 1, **kw: object) -> tuple[list, object]:
    cfg = tiny_config(method, max_ticks=4, attack_iterations=1, **kw)
    collector = Collector(_seeded_model(TINY_MODEL, 0), cfg)
    try:
        return collector.collect(episodes)
    finally:
        collector.close()


def test_collects_valid_episodes_with_bootstrap() -> None:
    episodes, stats = _collect("mappo", episodes=2)
    assert len(episodes) == 2 and stats.samples > 0
    for ep in episodes:
        ep.validate()
        assert ep.adv_images is None
        assert ep.num_ticks <= 4 and ep.source == "collector"
        assert ep.extra["bootstrap_values"].shape == (ep.num_agents,)
        assert np.all(np.isfinite(ep.log_probs[ep.alive]))
        assert np.all((ep.raw_actions[ep.alive] > 0) & (ep.raw_actions[ep.alive] < 1))
    assert episodes[0].seed != episodes[1].seed


def test_adversarial_frames_every_k_ticks() -> None:
    episodes, stats = _collect("rccmarl", adv_every_k_ticks=2)
    ep = episodes[0]
    assert ep.adv_images is not None
    mask = ep.extra["adv_mask"]
    assert mask.tolist() == [t % 2 == 0 for t in range(ep.num_ticks)]
    # ticks without an attack carry the clean frames; attacked ones differ somewhere
    assert np.array_equal(ep.adv_images[~mask], ep.images[~mask])
    assert not np.array_equal(ep.adv_images[mask], ep.images[mask])
    assert stats.adv_frames > 0


def test_same_seed_same_experience_and_memory_cap() -> None:
    a, _ = _collect("mappo")
    b, _ = _collect("mappo")
    assert np.array_equal(a[0].raw_actions, b[0].raw_actions)
    assert np.array_equal(a[0].images, b[0].images)
    cfg = tiny_config("mappo", max_ticks=4)
    collector = Collector(UniversalPolicy(TINY_MODEL), cfg)
    try:
        eps, st = collector.collect(3, max_samples=5)
    finally:
        collector.close()
    assert st.samples >= 5 and len(eps) == 1 and eps[0].truncated


def test_collected_bag_trains_offline(tmp_path) -> None:  # type: ignore[no-untyped-def]
    pytest.importorskip("rosbags")
    from trainer.collector import write_bag
    from trainer.train import Trainer

    episodes, _ = _collect("rccmarl")
    write_bag(tmp_path / "bag", episodes)
    cfg = tiny_config("rccmarl", iterations=1, episodes_per_iter=1)
    trainer = Trainer(cfg, tmp_path / "run", data=[tmp_path / "bag"], progress=False)
    history = trainer.train()
    assert np.isfinite(history[0]["policy_loss"]) and "c2" in history[0]
