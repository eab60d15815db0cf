"""Pure-core tests of attacker_node.bim: bounds, direction, no-op cases, batching, errors."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from agent_node.model import ModelConfig, PolicyOutput, UniversalPolicy
from attacker_node.bim import (
    AttackConfig,
    _start_noise,
    bim_attack,
    fgsm_attack,
    quantize_to_uint8,
    start_noise,
)
from attacker_node.errors import AttackError

B = 4


@pytest.fixture(scope="module")
def model() -> UniversalPolicy:
    """A fixed seeded model whose actor output is not squashed to ~uniform (init gain 0.01),
    so attacks move the actions measurably."""
    torch.manual_seed(11)
    net = UniversalPolicy(ModelConfig())
    last = net.actor[-1]
    assert isinstance(last, nn.Linear)
    nn.init.orthogonal_(last.weight, gain=1.0)
    with torch.no_grad():
        net.attention1.gamma.fill_(0.5)
        net.attention2.gamma.fill_(0.5)
    return net.train()  # the attack must switch to eval itself and restore this


@pytest.fixture(scope="module")
def batch() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(3)
    images = torch.rand(B, 3, 80, 160, generator=gen) * 0.8 + 0.1
    images[0, :, :10] = 0.0  # saturated regions exercise the [0, 1] clip
    images[1, :, -10:] = 1.0
    numeric = torch.tensor([[0.5, 6.0, 0.1, -0.3, 0.05]]).repeat(B, 1)
    neigh = torch.rand(B, 2, 64, generator=gen) * 2 - 1
    mask = torch.tensor([[True, True], [True, False], [False, False], [True, True]])
    return images, numeric, neigh, mask


def test_projected_bound_and_pixel_range(model: UniversalPolicy, batch: tuple) -> None:
    cfg = AttackConfig(eps=0.03, iterations=6, variant="projected")
    res = bim_attack(model, *batch, cfg)
    delta = res.adv_images - batch[0]
    assert delta.abs().max() <= 0.03 + 1e-6
    assert torch.allclose(res.linf, delta.flatten(1).abs().amax(1))
    assert torch.allclose(res.l2, delta.flatten(1).norm(dim=1))
    assert res.adv_images.min() >= 0 and res.adv_images.max() <= 1
    assert res.step_size == pytest.approx(2.5 * 0.03 / 6) and res.iterations == 6
    assert model.training  # mode restored
    assert all(p.grad is None for p in model.parameters())  # no parameter gradients


def test_paper_bound_and_pixel_range(model: UniversalPolicy, batch: tuple) -> None:
    cfg = AttackConfig(eps=0.01, iterations=5, variant="paper")
    res = bim_attack(model, *batch, cfg)
    assert (res.linf <= 5 * 0.01 + 1e-6).all()
    assert (res.linf > 0.01 + 1e-6).any()  # unprojected: it does exceed one step
    assert res.adv_images.min() >= 0 and res.adv_images.max() <= 1
    assert res.step_size == pytest.approx(0.01)


def test_intent_attack_raises_throttle_and_reverses_steer(
    model: UniversalPolicy, batch: tuple
) -> None:
    res = bim_attack(model, *batch, AttackConfig(eps=0.05, iterations=5, variant="projected"))
    assert (res.loss_after > res.loss_before).all()
    clean, adv = res.clean_command, res.adv_command
    assert (adv[:, 1] - clean[:, 1]).mean() > 0  # throttle up
    against = -torch.sign(clean[:, 0])
    assert (against * (adv[:, 0] - clean[:, 0])).mean() > 0  # steer against clean direction
    assert adv.min() >= -1 and adv.max() <= 1


def test_eq7_attack_lowers_steer_and_throttle(model: UniversalPolicy, batch: tuple) -> None:
    res = bim_attack(model, *batch, AttackConfig(eps=0.05, iterations=5, loss="eq7"))
    assert (res.loss_after > res.loss_before).all()
    assert (res.adv_command - res.clean_command).mean(0).lt(0).all()


def test_kl_attack_moves_the_policy(model: UniversalPolicy, batch: tuple) -> None:
    res = bim_attack(model, *batch, AttackConfig(eps=0.05, iterations=4, loss="kl"))
    assert torch.equal(res.loss_before, torch.zeros(B))
    assert (res.loss_after > 1e-4).all()


@pytest.mark.parametrize(
    "cfg",
    [AttackConfig(eps=0.0), AttackConfig(iterations=0), AttackConfig(eps=0.0, loss="kl")],
)
def test_no_attack_leaves_image_unchanged(
    model: UniversalPolicy, batch: tuple, cfg: AttackConfig
) -> None:
    res = bim_attack(model, *batch, cfg)
    assert torch.equal(res.adv_images, batch[0])
    assert res.iterations == 0 and (res.linf == 0).all()
    assert torch.equal(res.clean_command, res.adv_command)


def test_batched_equals_per_image(model: UniversalPolicy, batch: tuple) -> None:
    cfg = AttackConfig(eps=0.02, iterations=3, variant="projected")
    together = bim_attack(model, *batch, cfg)
    for i in range(B):
        alone = bim_attack(model, *(t[i : i + 1] for t in batch), cfg)
        # Sign steps are discrete: allow a vanishing fraction of pixels whose gradient is
        # ~0 and whose sign can flip with the batched kernels' rounding.
        differ = (alone.adv_images[0] - together.adv_images[i]).abs() > 1e-6
        assert differ.float().mean() < 1e-3
        assert torch.allclose(alone.adv_command[0], together.adv_command[i], atol=1e-4)


def test_a_rows_random_start_comes_from_its_own_seed(model: UniversalPolicy, batch: tuple
                                                      ) -> None:
    """With row seeds a frame's start is the same alone or in a batch; with one batch seed it
    depends on its place in the batch."""
    images = batch[0]
    together = _start_noise(images, 0, [11, 12, 13, 14][:B])
    for i in range(B):
        assert torch.equal(_start_noise(images[i : i + 1], 0, [11 + i]), together[i : i + 1])
    one_draw = _start_noise(images, 0, None)
    assert not torch.equal(_start_noise(images[1:2], 0, None)[0], one_draw[1])
    cfg = AttackConfig(eps=0.02, iterations=2, variant="projected", loss="kl")
    a = bim_attack(model, *batch, cfg, row_seeds=list(range(B)))
    b = bim_attack(model, *batch, cfg, row_seeds=list(range(B)))
    assert torch.equal(a.adv_images, b.adv_images)
    with pytest.raises(AttackError, match="row_seeds: 1 seeds for a batch of"):
        bim_attack(model, *batch, cfg, row_seeds=[0])


def test_a_callers_start_noise_is_the_start_it_would_draw(model: UniversalPolicy,
                                                         batch: tuple) -> None:
    """start_noise() is the batch's own draw; passed in, it gives the same attack."""
    assert torch.equal(start_noise(B, 80, 160, 5), _start_noise(batch[0], 5, None))
    cfg = AttackConfig(eps=0.02, iterations=2, variant="projected", loss="kl", seed=5)
    own = bim_attack(model, *batch, cfg)
    given = bim_attack(model, *batch, cfg, start_noise=start_noise(B, 80, 160, 5))
    assert torch.equal(own.adv_images, given.adv_images)
    other = bim_attack(model, *batch, cfg, start_noise=start_noise(B, 80, 160, 6))
    assert not torch.equal(own.adv_images, other.adv_images)
    with pytest.raises(AttackError, match="start_noise has shape"):
        bim_attack(model, *batch, cfg, start_noise=start_noise(1, 80, 160, 5))


def test_inputs_other_than_images_untouched(model: UniversalPolicy, batch: tuple) -> None:
    copies = [t.clone() for t in batch]
    bim_attack(model, *batch, AttackConfig(iterations=2))
    assert all(torch.equal(a, b) for a, b in zip(copies, batch))


def test_fgsm_is_one_eps_step(model: UniversalPolicy, batch: tuple) -> None:
    res = fgsm_attack(model, *batch, AttackConfig(eps=0.02, iterations=20))
    assert res.iterations == 1 and res.step_size == pytest.approx(0.02)
    assert (res.linf <= 0.02 + 1e-6).all() and (res.linf > 0.019).all()


def test_custom_loss(model: UniversalPolicy, batch: tuple) -> None:
    def brake(out_adv: PolicyOutput, out_clean: PolicyOutput) -> torch.Tensor:
        return -out_adv.mean()[:, 1]

    res = bim_attack(model, *batch, AttackConfig(eps=0.05, iterations=3), loss_fn=brake)
    assert res.loss == "brake" and (res.adv_command[:, 1] < res.clean_command[:, 1]).all()

    def bad(out_adv: PolicyOutput, out_clean: PolicyOutput) -> torch.Tensor:
        return out_adv.mean().sum()

    with pytest.raises(AttackError, match=r"one value per agent, shape \(4,\)"):
        bim_attack(model, *batch, AttackConfig(iterations=1), loss_fn=bad)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"eps": -0.1}, "eps"),
        ({"eps": float("nan")}, "eps"),
        ({"iterations": -1}, "iterations"),
        ({"variant": "pgd"}, "variant 'pgd'"),
        ({"loss": "collide"}, "loss 'collide'"),
        ({"step_size": 0.0}, "step_size"),
        ({"random_start": -1.0}, "random_start"),
    ],
)
def test_bad_config(kwargs: dict, match: str) -> None:
    with pytest.raises(AttackError, match=match):
        AttackConfig(**kwargs)


def test_bad_shapes(model: UniversalPolicy, batch: tuple) -> None:
    images, numeric, neigh, mask = batch
    with pytest.raises(AttackError, match="images must have shape"):
        bim_attack(model, images[:, :, :40], numeric, neigh, mask)
    with pytest.raises(AttackError, match="numeric must have shape"):
        bim_attack(model, images, numeric[:2], neigh, mask)
    with pytest.raises(AttackError, match="neigh must have shape"):
        bim_attack(model, images, numeric, neigh[:, :1], mask)
    with pytest.raises(AttackError, match="mask must be a bool"):
        bim_attack(model, images, numeric, neigh, mask.float())
    with pytest.raises(AttackError, match=r"in \[0, 1\]"):
        bim_attack(model, images * 255, numeric, neigh, mask)


def test_quantize_keeps_projected_bound(model: UniversalPolicy, batch: tuple) -> None:
    clean = torch.round(batch[0] * 255) / 255
    cfg = AttackConfig(eps=0.1, iterations=3, variant="projected")
    res = bim_attack(model, clean, *batch[1:], cfg)
    out = quantize_to_uint8(res.adv_images, clean, eps=0.1)
    assert out.shape == (B, 80, 160, 3) and out.dtype == torch.uint8
    diff = out.permute(0, 3, 1, 2).float() - torch.round(clean * 255)
    assert diff.abs().max() <= 25  # floor(0.1 * 255)
