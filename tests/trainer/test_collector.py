"""In-process collector on the real sim core: shapes, masks, adversarial frames, seeding."""

from __future__ import annotations

import numpy as np
import pytest
from test_ppo import TINY_MODEL, tiny_config

from agent_node.model import UniversalPolicy
from trainer.learning.train import _seeded_model
from trainer.rollout.collector import Collector

pytest.importorskip("pybullet")


def _collect(method: str, episodes: int = 1, generate_adv: bool = False, **kw: object
             ) -> tuple[list, object]:
    kw.setdefault("max_ticks", 4)
    cfg = tiny_config(method, attack_iterations=1, **kw)
    collector = Collector(_seeded_model(TINY_MODEL, 0), cfg, generate_adv=generate_adv)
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
    episodes, stats = _collect("rccmarl", generate_adv=True, adv_every_k_ticks=2)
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
    from trainer.learning.train import Trainer
    from trainer.rollout.collector import write_bag

    episodes, _ = _collect("rccmarl", generate_adv=True)
    write_bag(tmp_path / "bag", episodes)
    cfg = tiny_config("rccmarl", iterations=1, episodes_per_iter=1)
    trainer = Trainer(cfg, tmp_path / "run", data=[tmp_path / "bag"], progress=False)
    history = trainer.train()
    assert np.isfinite(history[0]["policy_loss"]) and "c2" in history[0]


def _shipped_policy_episode() -> tuple[object, object]:
    """30 ticks of the shipped policy: the vehicles come close, so the risk is not all 0."""
    from agent_node.checkpoint import default_checkpoint_path, load_checkpoint

    loaded = load_checkpoint(default_checkpoint_path())
    collector = Collector(loaded.model, tiny_config("risk_only", max_ticks=30,
                                                    model=loaded.config))
    try:
        (ep,), _ = collector.collect(1)
    finally:
        collector.close()
    assert (ep.p_tot > 0.1).any() and (ep.credit > 0).any()
    return ep, collector.sim_config


def test_risk_is_recorded_for_the_post_action_state() -> None:
    """Row t holds P_tot and credit of s_{t+1}: what executing a_t led to (Algorithm 1 l. 8)."""
    import torch

    from agent_node.model import raw_to_command
    from sim_node.core.env import IntersectionEnv, VehicleCommand
    from trainer.bags.schema import pre_action_risk

    ep, sim_config = _shipped_policy_episode()
    env = IntersectionEnv(sim_config)
    try:
        env.reset(seed=ep.seed)
        first = env.last_info
        np.testing.assert_allclose(ep.extra["p_tot_initial"], first.p_tot, atol=1e-6)
        for t in range(ep.num_ticks):
            steer, throttle = raw_to_command(torch.from_numpy(ep.raw_actions[t]))
            res = env.step({int(v): VehicleCommand(steer=float(steer[i]),
                                                   throttle=float(throttle[i]))
                            for i, v in enumerate(ep.vehicle_ids) if ep.alive[t, i]})
            np.testing.assert_allclose(ep.p_tot[t], res.info.p_tot, atol=1e-6)
            np.testing.assert_allclose(ep.credit[t], res.info.credit, atol=1e-6)
            assert ep.p_tot_system[t] == pytest.approx(res.info.p_tot_system, abs=1e-6)
    finally:
        env.close()
    pre_p, _, _ = pre_action_risk(ep)
    np.testing.assert_array_equal(pre_p[1:], ep.p_tot[:-1])


def test_bag_round_trip_keeps_post_action_risk(tmp_path) -> None:  # type: ignore[no-untyped-def]
    pytest.importorskip("rosbags")
    from trainer.bags.dataset import load_episodes
    from trainer.rollout.collector import write_bag

    ep, _ = _shipped_policy_episode()
    write_bag(tmp_path / "bag", [ep])
    (back,) = load_episodes([str(tmp_path / "bag")]).episodes
    for name in ("p_tot", "credit", "p_tot_system"):
        np.testing.assert_allclose(getattr(back, name), getattr(ep, name), atol=1e-6)
    for name in ("p_tot_initial", "credit_initial", "p_tot_system_initial"):
        np.testing.assert_allclose(back.extra[name], ep.extra[name], atol=1e-6)
