"""PPO update on synthetic episodes: every method runs, terms are finite, errors are clear."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from agent_node.model import ModelConfig, UniversalPolicy
from attacker_node.bim import intent_loss
from rccmarl_common.contract import Status
from trainer.bags.schema import EpisodeData
from trainer.errors import ConfigError, DataError
from trainer.learning import losses, ppo
from trainer.learning.config import METHODS, TrainConfig
from trainer.learning.methods import get_method, pgd_images
from trainer.rollout.step import neighbour_slots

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
        num_threads=1, target_kl=None,  # the fake log-probs are not the tiny model's
        critic_warmup_iters=0,
    )
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]


def test_neighbour_slots_nearest_first_and_masked() -> None:
    pos = np.array([[[0.0, 0.0], [5.0, 0.0], [1.0, 0.0]]])
    alive = np.array([[True, True, True]])
    idx, mask = neighbour_slots(pos, alive, 2)
    assert idx[0].tolist() == [[2, 1], [2, 0], [0, 1]]
    assert mask.all()
    alive = np.array([[True, True, False]])
    idx, mask = neighbour_slots(pos, alive, 2)
    assert idx[0, 0, 0] == 1 and mask[0, 0].tolist() == [True, False]


def test_build_batch_masks_and_bootstrap_only_rows() -> None:
    cfg = tiny_config("mappo")
    batch = ppo.build_batch([fake_episode(0), fake_episode(1)], cfg)
    assert batch.num_frames == 10
    # agent 0: terminal row 3 valid, dead row 4 invalid; agents 1-2: cut row 4 invalid.
    assert batch.valid[:5, 0].tolist() == [True, True, True, True, False]
    assert batch.valid[:5, 1].tolist() == [True, True, True, True, False]
    # C2 needs the next safety value: the terminal row has it (absorbing), the cut row not.
    assert batch.cbf_valid[:5, 0].tolist() == [True, True, True, True, False]
    assert batch.cbf_valid[:5, 1].tolist() == [True, True, True, True, False]
    # A dead row's stored action (zeros) is replaced by an interior point: finite log-prob.
    assert batch.actions[4, 0].tolist() == [0.5, 0.5]


def test_terminal_row_cbf_uses_the_absorbing_safety() -> None:
    cfg = tiny_config("rccmarl")
    ep = fake_episode(0)
    batch = ppo.build_batch([ep], cfg)
    # Agent 0 collides in row 3: h_next = 0 (unsafe absorbing state).
    h = float(ep.safety[3, 0])
    expect = (0.0 - h) / cfg.dt_s + cfg.omega * (h - cfg.eps_safe)
    assert float(batch.cbf[3, 0]) == pytest.approx(expect, rel=1e-5)
    ep.status[3, 0] = Status.GOAL
    batch = ppo.build_batch([ep], cfg)
    expect = (1.0 - h) / cfg.dt_s + cfg.omega * (h - cfg.eps_safe)
    assert float(batch.cbf[3, 0]) == pytest.approx(expect, rel=1e-5)


@pytest.mark.parametrize("method", METHODS)
def test_every_method_updates_with_finite_terms(method: str) -> None:
    torch.manual_seed(0)
    cfg = tiny_config(method)
    model = UniversalPolicy(TINY_MODEL)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    batch = ppo.build_batch([fake_episode(0), fake_episode(1)], cfg)
    mult = ppo.Multipliers(cfg.alpha_init, cfg.beta_init)
    before = [p.detach().clone() for p in model.parameters()]
    stats = ppo.ppo_update(model, opt, batch, cfg, mult, torch.Generator().manual_seed(0))
    for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction"):
        assert np.isfinite(stats[key]), (key, stats)
    if method in ("risk_only", "rccmarl"):
        assert np.isfinite(stats["safety_loss"])
    if method == "rccmarl":
        for key in ("reg", "c1", "c_pi", "c2", "alpha", "beta", "attack_linf"):
            assert np.isfinite(stats[key]), key
        # The fresh attack used its budget, and projection kept it inside (C1 >= 0).
        assert 0.5 * cfg.attack_eps < stats["attack_linf"] <= cfg.attack_eps + 1e-6
        assert stats["c1"] >= -1e-6
        assert stats["reg"] > 0.0
        assert 0.0 <= mult.alpha <= cfg.multiplier_max
        assert 0.0 <= mult.beta <= cfg.multiplier_max
    if method == "ernie":
        assert stats["ernie_reg"] >= 0.0
    changed = any(not torch.equal(a, b) for a, b in zip(before, model.parameters()))
    assert changed


def test_the_attack_budget_ramp_sets_the_training_attacks_eps() -> None:
    from trainer.learning.config import TrainConfig

    cfg = TrainConfig(method="rccmarl", attack_eps=0.1, attack_eps_ramp_iters=4,
                      critic_warmup_iters=2)
    # iterations 0-1 fit the critic; the k-th actor iteration (2, 3, ...) attacks with k/4 eps
    got = [round(cfg.train_attack_eps(i), 6) for i in range(8)]
    assert got == [0.025, 0.025, 0.025, 0.05, 0.075, 0.1, 0.1, 0.1]
    assert TrainConfig(method="rccmarl").train_attack_eps(0) == 0.1, "no ramp by default"
    # the update attacks within the iteration's budget, not the final one
    tiny = tiny_config("rccmarl")
    model = UniversalPolicy(TINY_MODEL)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    batch = ppo.build_batch([fake_episode(0), fake_episode(1)], tiny)
    stats = ppo.ppo_update(model, opt, batch, tiny, ppo.Multipliers(0.01, 0.01),
                           torch.Generator().manual_seed(0), attack_eps=0.02)
    assert stats["train_eps"] == 0.02
    assert 0.01 < stats["attack_linf"] <= 0.02 + 1e-6


def test_multipliers_stay_in_their_box() -> None:
    cfg = tiny_config("rccmarl", lagrange_lr=1e3, mu_pi=0.0, multiplier_max=2.0)
    model = UniversalPolicy(TINY_MODEL)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    batch = ppo.build_batch([fake_episode(0), fake_episode(1)], cfg)
    mult = ppo.Multipliers(0.01, 0.01)
    ppo.ppo_update(model, opt, batch, cfg, mult, torch.Generator().manual_seed(0))
    # mu_pi = 0: any divergence violates C_pi, and the huge step would overshoot without the cap.
    assert mult.alpha == 2.0
    assert 0.0 <= mult.beta <= 2.0


def test_critic_warmup_moves_only_the_critic_and_safety_heads() -> None:
    cfg = tiny_config("rccmarl", critic_warmup_epochs=3)
    model = UniversalPolicy(TINY_MODEL)
    batch = ppo.build_batch([fake_episode(0), fake_episode(1)], cfg)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    stats = ppo.fit_critic(model, batch, cfg, torch.Generator().manual_seed(0))
    moved = {n for n, p in model.named_parameters() if not torch.equal(before[n], p)}
    assert moved and all(n.startswith(("critic.", "safety_net.")) for n in moved), moved
    assert {n for n in before if n.startswith(("critic.", "safety_net."))} == moved
    assert stats["critic_only"] == 1.0 and "policy_loss" not in stats
    # The fit is real: the heads explain the (noisy) returns better than before.
    assert stats["warmup_explained_variance"] > stats["explained_variance"]


def test_target_kl_stops_the_epochs_early() -> None:
    cfg = tiny_config("mappo", update_epochs=20, num_minibatches=2, target_kl=1e-4)
    model = UniversalPolicy(TINY_MODEL)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    batch = ppo.build_batch([fake_episode(0), fake_episode(1)], cfg)
    stats = ppo.ppo_update(model, opt, batch, cfg, ppo.Multipliers(0, 0),
                           torch.Generator().manual_seed(0))
    assert stats["kl_stop"] == 1.0
    assert stats["minibatch_steps"] < 40
    assert np.isfinite(stats["approx_kl"])


def _image_policy():
    """A tiny R-CCMARL config, a model whose actor depends on the image, two frames' images."""
    torch.manual_seed(0)
    cfg = tiny_config("rccmarl")
    model = UniversalPolicy(TINY_MODEL)
    # A non-trivial actor so the policy depends on the image.
    for p in model.actor.parameters():
        torch.nn.init.normal_(p, std=0.5)
    batch = ppo.build_batch([fake_episode(0)], cfg)
    x = torch.from_numpy(batch.images[:2].reshape(-1, 80, 160, 3)).permute(0, 3, 1, 2) / 255.0
    num = batch.numeric[:2].reshape(-1, 5)
    idx, mask = batch.neigh_idx[:2], batch.neigh_mask[:2]

    def policy_fn(img: torch.Tensor) -> ppo.PolicyOutput:
        return ppo.forward_frames(model, img, num, idx, mask)[0]

    return cfg, model, x, policy_fn


def test_perturbation_constraint_has_a_gradient_on_the_actor() -> None:
    """The KL term on fresh adversarial states reaches the actor head (C1 as printed did not)."""
    _cfg, model, x, policy_fn = _image_policy()

    clean = policy_fn(x)
    adv = pgd_images(policy_fn, x, clean, intent_loss, 0.1, 2, None,
                     torch.Generator().manual_seed(0))
    assert float((adv - x).abs().max()) <= 0.1 + 1e-6
    out_adv = policy_fn(adv)
    d = losses.kl_regulariser(clean.alpha, clean.beta, out_adv.alpha, out_adv.beta).mean()
    d.backward()
    grad = sum(float(p.grad.abs().sum()) for p in model.actor.parameters())
    assert grad > 0.0


def test_unknown_method_lists_valid_ones() -> None:
    with pytest.raises(ConfigError, match="mappo"):
        TrainConfig(method="sac")
    with pytest.raises(ConfigError, match="rccmarl"):
        get_method("sac")


def test_kl_training_attack_finds_worse_states_than_its_random_start() -> None:
    """The default training attack climbs the regulariser's own KL from its random start."""
    from attacker_node.bim import kl_loss

    cfg, _model, x, policy_fn = _image_policy()
    assert cfg.train_attack_loss == "kl"

    with torch.no_grad():
        clean = policy_fn(x)

    def kl_at(steps: int) -> float:
        adv = pgd_images(policy_fn, x, clean, kl_loss, 0.1, steps, None,
                         torch.Generator().manual_seed(0))  # same random start for both
        assert float((adv - x).abs().max()) <= 0.1 + 1e-6
        with torch.no_grad():
            out = policy_fn(adv)
        return float(losses.beta_kl(clean.alpha, clean.beta, out.alpha, out.beta).mean())

    assert kl_at(2) > kl_at(0) > 0.0


def test_the_action_form_constrains_the_mean_action_distance() -> None:
    cfg = tiny_config("rccmarl", reg_form="action", mu_pi=0.05)
    model = UniversalPolicy(TINY_MODEL)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    batch = ppo.build_batch([fake_episode(0), fake_episode(1)], cfg)
    stats = ppo.ppo_update(model, opt, batch, cfg, ppo.Multipliers(0.01, 0.01),
                           torch.Generator().manual_seed(0))
    assert 0.0 < stats["reg"] <= 2 ** 0.5
    assert stats["c_pi"] == pytest.approx(cfg.mu_pi - stats["reg"], abs=1e-3)


def test_stored_adversaries_are_the_regularisers_s_a() -> None:
    """train_attack_source "stored" (Algorithm 1 lines 7, 9, 14): the regulariser compares the
    policy on the collector's stored frames, not on a fresh attack: stored copies of the clean
    frames give D = 0, stored perturbed frames a D > 0 and their own L-inf."""
    cfg = tiny_config("rccmarl", train_attack_source="stored", reg_form="action")
    episodes = [fake_episode(0), fake_episode(1)]
    batch = ppo.build_batch(episodes, cfg)
    assert batch.adv_images is not None and batch.adv_mask is not None
    assert batch.adv_images.shape == batch.images.shape and bool(batch.adv_mask.all())

    def update(b: ppo.Batch) -> dict[str, float]:
        torch.manual_seed(0)
        model = UniversalPolicy(TINY_MODEL)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        return ppo.ppo_update(model, opt, b, cfg, ppo.Multipliers(0.01, 0.01),
                              torch.Generator().manual_seed(0))

    perturbed = update(batch)
    stored_linf = float(np.abs(batch.adv_images.astype(int) - batch.images.astype(int)).max())
    assert perturbed["reg"] > 0.0
    assert perturbed["attack_linf"] == pytest.approx(stored_linf / 255.0, abs=1e-6)
    same = ppo.build_batch(
        [dataclasses.replace(ep, adv_images=ep.images.copy()) for ep in episodes], cfg)
    assert update(same)["reg"] == pytest.approx(0.0, abs=1e-6)
    assert update(same)["attack_linf"] == 0.0
    # Ticks without a stored adversary (adv_mask False) are never used.
    masked = [dataclasses.replace(ep, extra={**ep.extra, "adv_mask": np.arange(5) % 2 == 0})
              for ep in episodes]
    assert int(ppo.build_batch(masked, cfg).adv_mask.sum()) == 6  # type: ignore[union-attr]
    # Episodes without stored frames cannot train it: a clear error, not a silent fresh attack.
    bare = ppo.build_batch([fake_episode(0, adv=False)], cfg)
    assert bare.adv_images is None
    with pytest.raises(DataError, match="needs the collector's adversarial frames"):
        update(bare)
    with pytest.raises(ConfigError, match="train_attack_source must be one of"):
        tiny_config("rccmarl", train_attack_source="cached")
    with pytest.raises(ConfigError, match="attack_eps_ramp_iters must be 0"):
        tiny_config("rccmarl", train_attack_source="stored", attack_eps_ramp_iters=3)
