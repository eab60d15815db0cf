"""PPO update on synthetic episodes: every method runs, terms are finite, errors are clear."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agent_node.model import ModelConfig, UniversalPolicy
from trainer import ppo
from trainer.config import METHODS, TrainConfig
from trainer.errors import ConfigError, DataError
from trainer.methods import get_method
from trainer.schema import EpisodeData

TINY_MODEL = ModelConfig(
    feature_dim=16, conv_channels=(4, 4, 4, 4), cnn_hidden=16, neighbour_hidden=16,
    head_hidden=16,
)


def fake_episode(seed: int, ticks: int = 5, agents: int = 3, adv: bool = True) -> EpisodeData:
    """A small random episode: agent 0 collides at the end, the others run to the cut."""
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (ticks, agents, 80, 160, 3), dtype=np.uint8)
    alive = np.ones((ticks, agents), bool)
    dones = np.zeros((ticks, agents), bool)
    status = np.zeros((ticks, agents), np.uint8)
    dones[ticks - 2, 0] = True
    status[ticks - 2 :, 0] = 2
    alive[ticks - 1, 0] = False
    adv_images = None
    if adv:
        noise = rng.integers(-25, 26, images.shape)
        adv_images = np.clip(images.astype(int) + noise, 0, 255).astype(np.uint8)
    return EpisodeData(
        episode=seed, seed=seed, scenario="S1", vehicle_ids=np.arange(1, agents + 1),
        images=images, numeric=rng.normal(size=(ticks, agents, 5)).astype(np.float32),
        positions=rng.normal(scale=5.0, size=(ticks, agents, 2)).astype(np.float32),
        raw_actions=rng.uniform(0.05, 0.95, (ticks, agents, 2)).astype(np.float32),
        log_probs=np.zeros((ticks, agents), np.float32),
        values=rng.normal(size=(ticks, agents)).astype(np.float32),
        safety=rng.normal(size=(ticks, agents)).astype(np.float32),
        rewards=rng.normal(size=(ticks, agents)).astype(np.float32),
        dones=dones, alive=alive,
        p_tot=rng.uniform(0, 1, (ticks, agents)).astype(np.float32),
        credit=rng.uniform(0, 0.2, (ticks, agents)).astype(np.float32),
        p_tot_system=rng.uniform(0, 1, ticks).astype(np.float32), status=status,
        adv_images=adv_images, truncated=True, source="test",
    )


def tiny_config(method: str, **kw: object) -> TrainConfig:
    base: dict[str, object] = dict(
        method=method, update_epochs=1, num_minibatches=2, ernie_steps=1, model=TINY_MODEL,
        num_threads=1,
    )
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]


def test_neighbour_slots_nearest_first_and_masked() -> None:
    pos = np.array([[[0.0, 0.0], [5.0, 0.0], [1.0, 0.0]]])
    alive = np.array([[True, True, True]])
    idx, mask = ppo.neighbour_slots(pos, alive, 2)
    assert idx[0].tolist() == [[2, 1], [2, 0], [0, 1]]
    assert mask.all()
    alive = np.array([[True, True, False]])
    idx, mask = ppo.neighbour_slots(pos, alive, 2)
    assert idx[0, 0, 0] == 1 and mask[0, 0].tolist() == [True, False]


def test_build_batch_masks_and_bootstrap_only_rows() -> None:
    cfg = tiny_config("mappo")
    batch = ppo.build_batch([fake_episode(0), fake_episode(1)], cfg, get_method("mappo"))
    assert batch.num_frames == 10
    # agent 0: terminal row 3 valid, dead row 4 invalid; agents 1-2: cut row 4 invalid.
    assert batch.valid[:5, 0].tolist() == [True, True, True, True, False]
    assert batch.valid[:5, 1].tolist() == [True, True, True, True, False]
    assert batch.next_frame[4] == -1 and batch.next_frame[5] == 6


@pytest.mark.parametrize("method", METHODS)
def test_every_method_updates_with_finite_terms(method: str) -> None:
    torch.manual_seed(0)
    cfg = tiny_config(method)
    model = UniversalPolicy(TINY_MODEL)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    batch = ppo.build_batch([fake_episode(0), fake_episode(1)], cfg, get_method(method))
    mult = ppo.Multipliers(cfg.alpha_init, cfg.beta_init)
    before = [p.detach().clone() for p in model.parameters()]
    stats = ppo.ppo_update(model, opt, batch, cfg, mult, torch.Generator().manual_seed(0))
    for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction"):
        assert np.isfinite(stats[key]), (key, stats)
    if method in ("risk_only", "rccmarl"):
        assert np.isfinite(stats["safety_loss"])
    if method == "rccmarl":
        for key in ("reg", "c1", "c2", "alpha", "beta"):
            assert np.isfinite(stats[key]), key
        assert stats["c1"] < 0  # noise of ~0.06 rms exceeds mu = 0.001: violated
        assert mult.alpha > cfg.alpha_init and mult.beta >= 0.0
    if method == "ernie":
        assert stats["ernie_reg"] >= 0.0
    changed = any(not torch.equal(a, b) for a, b in zip(before, model.parameters()))
    assert changed


def test_rccmarl_without_adversarial_images_is_a_clear_error() -> None:
    cfg = tiny_config("rccmarl")
    with pytest.raises(DataError, match="adversarial images"):
        ppo.build_batch([fake_episode(0, adv=False)], cfg, get_method("rccmarl"))


def test_unknown_method_lists_valid_ones() -> None:
    with pytest.raises(ConfigError, match="mappo"):
        TrainConfig(method="sac")
    with pytest.raises(ConfigError, match="rccmarl"):
        get_method("sac")
