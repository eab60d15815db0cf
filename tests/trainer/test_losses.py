"""Hand-checked cases for trainer.losses (each number below is worked out in the comments)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trainer import losses


def _t(values: list[float] | list[bool], dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return torch.tensor(values, dtype=dtype)


def test_gae_done_and_truncation_hand_case() -> None:
    # gamma = lam = 0.5, so gamma * lam = 0.25. Two agents as columns.
    # Agent A: terminal at t=2, dead at t=3.
    #   t2: delta = 3 - 1.5 = 1.5                          A = 1.5
    #   t1: delta = 2 + 0.5*1.5 - 1 = 1.75                 A = 1.75 + 0.25*1.5 = 2.125
    #   t0: delta = 1 + 0.5*1 - 0.5 = 1.0                  A = 1 + 0.25*2.125 = 1.53125
    # Agent B: alive throughout, episode cut after t=3 with no bootstrap: t3 is bootstrap-only.
    #   t2: delta = 3 + 0.5*2 - 1.5 = 2.5                  A = 2.5
    #   t1: delta = 1.75                                   A = 1.75 + 0.25*2.5 = 2.375
    #   t0: delta = 1.0                                    A = 1 + 0.25*2.375 = 1.59375
    rewards = torch.tensor([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0], [0.0, 4.0]])
    values = torch.tensor([[0.5, 0.5], [1.0, 1.0], [1.5, 1.5], [2.0, 2.0]])
    terminals = torch.tensor([[False, False], [False, False], [True, False], [False, False]])
    alive = torch.tensor([[True, True], [True, True], [True, True], [False, True]])
    res = losses.gae(rewards, values, terminals, alive, gamma=0.5, lam=0.5)
    expect_adv = torch.tensor([[1.53125, 1.59375], [2.125, 2.375], [1.5, 2.5], [0.0, 0.0]])
    torch.testing.assert_close(res.advantages, expect_adv)
    torch.testing.assert_close(res.returns[:3], expect_adv[:3] + values[:3])
    assert res.valid.tolist() == [[True, True], [True, True], [True, True], [False, False]]


def test_gae_truncation_with_bootstrap_value() -> None:
    # Agent B again, now with V(s_T) = 4 for the state after the last row:
    #   t3: delta = 4 + 0.5*4 - 2 = 4                      A = 4
    #   t2: A = 2.5 + 0.25*4 = 3.5;  t1: 1.75 + 0.25*3.5 = 2.625;  t0: 1 + 0.25*2.625 = 1.65625
    rewards = _t([1.0, 2.0, 3.0, 4.0])
    values = _t([0.5, 1.0, 1.5, 2.0])
    terminals = torch.zeros(4, dtype=torch.bool)
    alive = torch.ones(4, dtype=torch.bool)
    res = losses.gae(
        rewards, values, terminals, alive, gamma=0.5, lam=0.5, bootstrap_values=torch.tensor(4.0)
    )
    torch.testing.assert_close(res.advantages, _t([1.65625, 2.625, 3.5, 4.0]))
    assert bool(res.valid.all())


def test_gae_terminal_last_row_is_valid_without_bootstrap() -> None:
    res = losses.gae(
        _t([1.0, 5.0]), _t([0.0, 1.0]), _t([False, True], torch.bool),
        torch.ones(2, dtype=torch.bool), gamma=0.9, lam=1.0,
    )
    # t1: 5 - 1 = 4; t0: 1 + 0.9*1 - 0 + 0.9*4 = 5.5
    torch.testing.assert_close(res.advantages, _t([5.5, 4.0]))
    torch.testing.assert_close(res.returns, _t([5.5, 5.0]))


def test_safety_to_go_hand_case() -> None:
    # reward = 1 - P_tot = (0.8, 0.5, 1.0), terminal at t=2, gamma = 0.5, lam = 1 (Monte Carlo):
    #   S2 = 1.0;  S1 = 0.5 + 0.5*1.0 = 1.0;  S0 = 0.8 + 0.5*0.5 + 0.25*1.0 = 1.3
    p_tot = _t([0.2, 0.5, 0.0])
    safety = _t([1.0, 1.0, 1.0])
    res = losses.safety_to_go(
        p_tot, safety, _t([False, False, True], torch.bool), torch.ones(3, dtype=torch.bool),
        gamma=0.5, lam=1.0,
    )
    torch.testing.assert_close(res.returns, _t([1.3, 1.0, 1.0]))
    torch.testing.assert_close(res.advantages, _t([0.3, 0.0, 0.0]))


def test_risk_advantage_and_credit_hand_case() -> None:
    adv, s_adv, credit = _t([1.0, -1.0]), _t([0.5, 0.2]), _t([0.1, 0.3])
    torch.testing.assert_close(losses.risk_advantage(adv, s_adv, credit), _t([1.6, -0.5]))
    torch.testing.assert_close(
        losses.risk_advantage(adv, s_adv, credit, credit_sign=-1.0), _t([1.4, -1.1])
    )


def test_safety_loss_masks_rows() -> None:
    mask = _t([1, 1, 0], torch.bool)
    loss = losses.safety_loss(_t([1.0, 3.0, 100.0]), _t([0.0, 1.0, 0.0]), mask)
    assert float(loss) == pytest.approx((1.0 + 4.0) / 2)


def test_ppo_clip_hand_case() -> None:
    # ratios 1.5, 0.5, 1.1 with A = 1, 1, -1 and eps = 0.2:
    #   min(1.5, 1.2) = 1.2;  min(0.5, 0.8) = 0.5;  min(-1.1, -1.1) = -1.1  -> mean 0.2
    old = torch.zeros(3)
    new = torch.log(_t([1.5, 0.5, 1.1]))
    res = losses.ppo_clip_loss(new, old, _t([1.0, 1.0, -1.0]), clip_coef=0.2)
    assert float(res.loss) == pytest.approx(-0.2)
    assert float(res.clip_fraction) == pytest.approx(2.0 / 3.0)
    kl = np.mean([r - 1 - math.log(r) for r in (1.5, 0.5, 1.1)])
    assert float(res.approx_kl) == pytest.approx(kl, rel=1e-5)


def test_value_loss_plain_and_clipped() -> None:
    new, ret, old = _t([2.0]), _t([0.0]), _t([1.0])
    assert float(losses.value_loss(new, ret)) == pytest.approx(2.0)
    # clipped value 1 + 0.2 = 1.2: max(4, 1.44) = 4 -> 2.0
    assert float(losses.value_loss(new, ret, None, old, 0.2)) == pytest.approx(2.0)


def _beta_logpdf(x: np.ndarray, a: float, b: float) -> np.ndarray:
    log_norm = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
    return log_norm + (a - 1) * np.log(x) + (b - 1) * np.log1p(-x)


def test_beta_kl_matches_numeric_integral() -> None:
    x = np.linspace(1e-7, 1.0 - 1e-7, 400_001)
    kl = losses.beta_kl(
        torch.tensor([[2.0, 4.0]]), torch.tensor([[3.0, 1.5]]),
        torch.tensor([[1.2, 2.5]]), torch.tensor([[1.7, 2.5]]),
    )
    # dim 0: Beta(2, 3) || Beta(1.2, 1.7);  dim 1: Beta(4, 1.5) || Beta(2.5, 2.5); KL adds up.
    x_params = [((2.0, 3.0), (1.2, 1.7)), ((4.0, 1.5), (2.5, 2.5))]
    numeric = 0.0
    for (ap, bp), (aq, bq) in x_params:
        logp, logq = _beta_logpdf(x, ap, bp), _beta_logpdf(x, aq, bq)
        numeric += float(np.trapezoid(np.exp(logp) * (logp - logq), x))
    assert kl.shape == (1,)
    assert float(kl[0]) == pytest.approx(numeric, rel=1e-4, abs=1e-6)


def test_regulariser_zero_for_identical_inputs_with_finite_gradient() -> None:
    a = torch.tensor([[2.0, 3.0]], requires_grad=True)
    b = torch.tensor([[1.5, 4.0]], requires_grad=True)
    reg = losses.kl_regulariser(a, b, a.detach().clone(), b.detach().clone())
    assert float(reg.detach()) == 0.0
    reg.sum().backward()
    assert a.grad is not None and torch.isfinite(a.grad).all()
    # Different distributions: positive and equal to sqrt(0.5 KL + eps) - sqrt(eps).
    kl = losses.beta_kl(a, b, a + 1.0, b)
    reg2 = losses.kl_regulariser(a, b, a + 1.0, b, eps=1e-6)
    expect = math.sqrt(0.5 * float(kl.detach()) + 1e-6) - 1e-3
    assert float(reg2.detach()) == pytest.approx(expect, rel=1e-5)


def test_perturbation_constraint_rms_and_l2() -> None:
    clean = torch.zeros(2, 3, 4, 5)
    adv = clean + 0.1
    c1 = losses.perturbation_constraint(adv, clean, mu=0.001)
    torch.testing.assert_close(c1, torch.full((2,), 0.001 - 0.1))
    c1_l2 = losses.perturbation_constraint(adv, clean, mu=0.001, scale="l2")
    torch.testing.assert_close(c1_l2, torch.full((2,), 0.001 - 0.1 * math.sqrt(60.0)))


def test_cbf_constraint_sign_hand_case() -> None:
    # h(s) = 2 * s0 + s1 (linear), so grad h = (2, 1). Moving along +s0 raises h -> C2 > 0.
    s_t = torch.tensor([[0.0, 0.0], [0.0, 0.0]], requires_grad=True)
    s_next = torch.tensor([[0.1, 0.0], [-0.1, 0.0]])  # sample 0 moves up h, sample 1 down
    h = 2.0 * s_t[:, 0] + s_t[:, 1]
    (grad,) = losses.state_gradient(h, (s_t,))
    torch.testing.assert_close(grad.detach(), torch.tensor([[2.0, 1.0], [2.0, 1.0]]))
    c2 = losses.cbf_constraint(
        h, (grad,), (s_t,), (s_next,), dt_s=0.1, omega=0.5, eps_safe=0.1
    )
    # dot = grad . ds / dt = +-2; omega (h - eps) = 0.5 * (0 - 0.1) = -0.05
    torch.testing.assert_close(c2.detach(), torch.tensor([2.0 - 0.05, -2.0 - 0.05]))
    assert float(c2[0].detach()) >= 0.0 > float(c2[1].detach())


def test_dual_ascent_projected_and_directional() -> None:
    assert losses.dual_ascent(0.01, -0.5, lr=0.01) == pytest.approx(0.015)  # violated: up
    assert losses.dual_ascent(0.01, 0.5, lr=0.01) == pytest.approx(0.005)  # satisfied: down
    assert losses.dual_ascent(0.01, 2.0, lr=0.01) == 0.0  # never negative
    m = 0.0
    for _ in range(10):
        m = losses.dual_ascent(m, 3.0, lr=0.1)
        assert m >= 0.0


def test_lagrangian_signs() -> None:
    # A violated constraint (C < 0) with a positive multiplier must raise the loss.
    base = losses.lagrangian_policy_loss(_t([1.0]), _t([0.5]), _t([0.0]), _t([0.0]), 1.0, 1.0)
    worse = losses.lagrangian_policy_loss(_t([1.0]), _t([0.5]), _t([-1.0]), _t([-2.0]), 1.0, 1.0)
    assert float(base) == pytest.approx(1.5)
    assert float(worse) == pytest.approx(4.5)


def test_explained_variance() -> None:
    y = _t([1.0, 2.0, 3.0])
    assert losses.explained_variance(y, y) == pytest.approx(1.0)
    assert math.isnan(losses.explained_variance(y, _t([1.0, 1.0, 1.0])))
