"""Pure-core tests of agent_node.model: shapes, valid Beta, attention gating, masking, helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agent_node.errors import ModelError
from agent_node.model import (
    ModelConfig,
    PolicyOutput,
    UniversalPolicy,
    command_to_raw,
    images_to_tensor,
    order_neighbours,
    raw_to_command,
)

CFG = ModelConfig()
K, F = CFG.max_neighbours, CFG.feature_dim


@pytest.fixture(scope="module")
def model() -> UniversalPolicy:
    torch.manual_seed(0)
    return UniversalPolicy(CFG).eval()


def _inputs(batch: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(seed)
    images = torch.rand(batch, 3, 80, 160, generator=gen)
    numeric = torch.tensor([[0.6, 7.0, -0.2, 0.4, 0.1]]).repeat(batch, 1)
    neigh = torch.rand(batch, K, F, generator=gen) * 2 - 1
    mask = torch.ones(batch, K, dtype=torch.bool)
    return images, numeric, neigh, mask


def _assert_valid(out: PolicyOutput, batch: int) -> None:
    assert out.alpha.shape == (batch, 2) and out.beta.shape == (batch, 2)
    assert out.value.shape == (batch,) and out.safety.shape == (batch,)
    for t in (out.alpha, out.beta, out.value, out.safety):
        assert torch.isfinite(t).all()
    assert (out.alpha > 1).all() and (out.beta > 1).all()
    mean = out.mean()
    assert mean.shape == (batch, 2) and ((mean > 0) & (mean < 1)).all()


@pytest.mark.parametrize("batch", [1, 4])
def test_shapes_and_valid_beta(model: UniversalPolicy, batch: int) -> None:
    images, numeric, neigh, mask = _inputs(batch)
    feats = model.encode(images, numeric)
    assert feats.shape == (batch, F)
    out = model.heads(feats, neigh, mask)
    _assert_valid(out, batch)
    dist = out.distribution()
    sample = dist.sample()
    assert sample.shape == (batch, 2) and ((sample >= 0) & (sample <= 1)).all()
    assert dist.log_prob(sample).shape == (batch,)


@pytest.mark.parametrize("fill", [0.0, 1.0])
def test_constant_images_and_extreme_numeric(model: UniversalPolicy, fill: float) -> None:
    images = torch.full((4, 3, 80, 160), fill)
    numeric = torch.tensor(
        [
            [0.0, 0.0, 0.0, 0.0, 0.0],
            [1e30, 1e30, 1e30, 1e30, 1e30],
            [-1e30, -1e30, -1e30, -1e30, -1e30],
            [math.inf, -math.inf, math.inf, -math.inf, math.inf],
        ]
    )
    neigh, mask = model.empty_neighbours(4)  # 0 live neighbours
    _assert_valid(model(images, numeric, neigh, mask), 4)


def test_live_neighbour_counts(model: UniversalPolicy) -> None:
    images, numeric, neigh, _ = _inputs(3)
    mask = torch.tensor([[False, False], [True, False], [True, True]])
    _assert_valid(model(images, numeric, neigh, mask), 3)


def test_zero_gammas_make_policy_independent_of_neighbours(model: UniversalPolicy) -> None:
    images, numeric, neigh, mask = _inputs(2)
    a = model(images, numeric, neigh, mask)
    b = model(images, numeric, -3.0 * neigh, torch.tensor([[True, False], [False, False]]))
    for x, y in ((a.alpha, b.alpha), (a.beta, b.beta), (a.value, b.value)):
        assert torch.equal(x, y)


def test_gamma1_gets_gradient_and_training_makes_neighbours_matter() -> None:
    torch.manual_seed(1)
    net = UniversalPolicy(CFG)
    images, numeric, neigh, mask = _inputs(8, seed=1)
    out = net(images, numeric, neigh, mask)
    (out.value.sum() + out.mean().sum()).backward()
    assert net.attention1.gamma.grad is not None and net.attention1.gamma.grad.abs() > 0
    assert net.attention2.gamma.grad is not None and net.attention2.gamma.grad.abs() > 0

    # A target only the neighbours can explain: the value must learn to read them.
    target = 3.0 * neigh[:, 0, :4].sum(dim=1)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(5):
        opt.zero_grad()
        loss = (net(images, numeric, neigh, mask).value - target).pow(2).mean()
        loss.backward()
        opt.step()
    assert net.attention1.gamma.item() != 0.0
    with torch.no_grad():
        a = net(images, numeric, neigh, mask)
        b = net(images, numeric, -neigh, mask)
    assert (a.value - b.value).abs().max() > 1e-4
    assert (a.alpha - b.alpha).abs().max() > 0


def test_masked_slot_content_is_ignored() -> None:
    # Use non-zero gammas so the neighbour path matters at all.
    torch.manual_seed(2)
    net = UniversalPolicy(CFG).eval()
    with torch.no_grad():
        net.attention1.gamma.fill_(0.7)
        net.attention2.gamma.fill_(0.5)
    images, numeric, neigh, _ = _inputs(2, seed=2)
    mask = torch.tensor([[True, False], [False, False]])
    other = neigh.clone()
    other[0, 1] = torch.randn(F) * 50
    other[1] = float("nan")  # garbage in masked slots must not leak (no 0 * nan)
    with torch.no_grad():
        a = net(images, numeric, neigh, mask)
        b = net(images, numeric, other, mask)
        c = net(images, numeric, -neigh, torch.ones(2, 2, dtype=torch.bool))
    assert torch.equal(a.alpha, b.alpha) and torch.equal(a.value, b.value)
    assert not torch.equal(a.alpha, c.alpha)  # live slots do matter once gammas are non-zero


def test_shape_errors(model: UniversalPolicy) -> None:
    images, numeric, neigh, mask = _inputs(2)
    with pytest.raises(ModelError, match="images must have shape"):
        model.encode(images[:, :, :40], numeric)
    with pytest.raises(ModelError, match="numeric"):
        model.encode(images, numeric[:1])
    with pytest.raises(ModelError, match="mask must be a bool"):
        model(images, numeric, neigh, mask.float())
    with pytest.raises(ModelError, match="neigh"):
        model(images, numeric, neigh[:, :1], mask)


def test_config_validation_and_round_trip() -> None:
    assert ModelConfig.from_dict(CFG.to_dict()) == CFG
    with pytest.raises(ModelError, match="feature_dim"):
        ModelConfig(feature_dim=0)
    with pytest.raises(ModelError, match="multiple of"):
        ModelConfig(feature_dim=60, attention_token_dim=8)
    with pytest.raises(ModelError, match="numeric_scale"):
        ModelConfig(numeric_scale=(1.0, 1.0, 1.0, 1.0, 0.0))
    with pytest.raises(ModelError, match="unknown fields"):
        ModelConfig.from_dict({**CFG.to_dict(), "bogus": 1})


def test_command_mapping() -> None:
    raw = torch.tensor([[0.0, 0.0], [0.5, 0.5], [1.0, 1.0]])
    steer, throttle = raw_to_command(raw)
    assert steer.tolist() == [-1.0, 0.0, 1.0] and throttle.tolist() == [0.0, 0.5, 1.0]
    assert torch.allclose(command_to_raw(steer, throttle), raw)


def test_images_to_tensor() -> None:
    img = np.zeros((80, 160, 3), dtype=np.uint8)
    img[10, 20] = (255, 0, 51)
    t = images_to_tensor(img)
    assert t.shape == (1, 3, 80, 160) and t.dtype == torch.float32
    assert t[0, :, 10, 20].tolist() == pytest.approx([1.0, 0.0, 0.2])
    assert images_to_tensor(np.stack([img, img])).shape == (2, 3, 80, 160)
    with pytest.raises(ModelError, match="uint8"):
        images_to_tensor(img.astype(np.float32))
    with pytest.raises(ModelError, match="shape"):
        images_to_tensor(img[..., :2])


def test_order_neighbours() -> None:
    def feat(v: float) -> np.ndarray:
        return np.full(F, v, dtype=np.float32)

    neighbours = [
        ((10.0, 0.0), feat(1.0), False),
        ((1.0, 1.0), feat(2.0), False),
        ((0.5, 0.0), feat(3.0), True),  # done: masked even though nearest
        ((5.0, 0.0), feat(4.0), False),  # three live ones for K = 2 slots
    ]
    neigh, mask = order_neighbours((0.0, 0.0), neighbours)
    assert neigh.shape == (K, F) and mask.tolist() == [True, True]
    assert neigh[:, 0].tolist() == [2.0, 4.0]  # nearest first, farthest (10 m) dropped

    neigh, mask = order_neighbours((0.0, 0.0), [((1.0, 0.0), feat(np.nan), False)])
    assert mask.tolist() == [False, False] and not neigh.any()
    neigh, mask = order_neighbours((0.0, 0.0), [])
    assert mask.tolist() == [False, False] and not neigh.any()
    with pytest.raises(ModelError, match="feature_dim"):
        order_neighbours((0.0, 0.0), [((1.0, 0.0), np.zeros(3), False)])
