"""Hand-checked cases for trainer.learning.losses (each number below is worked out in the
comments)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trainer.learning import losses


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


def test_safety_signal_hand_case() -> None:
    # gamma = 0.9: (1 - 0.9) * (1 - P + sign * credit): P = 0.2, credit = 0.1
    #   penalise: 0.1 * (1 - 0.2 - 0.1) = 0.07;  as printed: 0.1 * (1 - 0.2 + 0.1) = 0.09
    sig = losses.safety_signal(_t([0.2]), _t([0.1]), gamma=0.9, credit_sign=-1.0)
    assert float(sig) == pytest.approx(0.07)
    sig = losses.safety_signal(_t([0.2]), _t([0.1]), gamma=0.9, credit_sign=1.0)
    assert float(sig) == pytest.approx(0.09)


def test_safety_to_go_hand_case() -> None:
    # gamma = 0.5, lam = 1 (Monte Carlo). Signal = (1 - gamma)(1 - P) = 0.5 * (0.8, 0.5, 1.0)
    # = (0.4, 0.25, 0.5); terminal (goal, absorbing safety 1) at t=2 adds gamma * 1 = 0.5:
    #   S2 = 0.5 + 0.5 = 1.0;  S1 = 0.25 + 0.5*1.0 = 0.75;  S0 = 0.4 + 0.5*0.75 = 0.775
    gamma = 0.5
    signal = losses.safety_signal(_t([0.2, 0.5, 0.0]), torch.zeros(3), gamma)
    safety = _t([0.5, 0.5, 0.5])
    res = losses.safety_to_go(
        signal, safety, _t([False, False, True], torch.bool), torch.ones(3, dtype=torch.bool),
        gamma=gamma, lam=1.0, terminal_safety=_t([0.0, 0.0, 1.0]),
    )
    torch.testing.assert_close(res.returns, _t([0.775, 0.75, 1.0]))
    torch.testing.assert_close(res.advantages, _t([0.275, 0.25, 0.5]))


def _episode_safety(ticks: int, absorbing: float, gamma: float = 0.99) -> float:
    """S_0 of a risk-free episode of ``ticks`` rows ending in a state worth ``absorbing``."""
    signal = losses.safety_signal(torch.zeros(ticks), torch.zeros(ticks), gamma)
    term = torch.zeros(ticks, dtype=torch.bool)
    term[-1] = True
    absorbing_t = torch.zeros(ticks)
    absorbing_t[-1] = absorbing
    res = losses.safety_to_go(signal, torch.zeros(ticks), term, torch.ones(ticks, dtype=bool),
                              gamma, 1.0, terminal_safety=absorbing_t)
    return float(res.returns[0])


def test_reaching_the_goal_sooner_costs_no_safety() -> None:
    # Risk-free drive to the goal: sum_{t<T} gamma^t (1 - gamma) + gamma^T * 1 = 1 for any T,
    # so a 50-tick and a 200-tick drive are equally safe (the old target paid ~55 for dawdling).
    assert _episode_safety(50, absorbing=1.0) == pytest.approx(1.0, abs=1e-5)
    assert _episode_safety(200, absorbing=1.0) == pytest.approx(1.0, abs=1e-5)
    # A collision after T ticks is worth 1 - gamma^T: strictly less safe than the goal.
    assert _episode_safety(50, absorbing=0.0) == pytest.approx(1.0 - 0.99**50, abs=1e-5)
    assert _episode_safety(50, absorbing=0.0) < _episode_safety(50, absorbing=1.0)


def test_risk_advantage_hand_case() -> None:
    adv, s_adv = _t([1.0, -1.0]), _t([0.5, 0.2])
    torch.testing.assert_close(losses.risk_advantage(adv, s_adv), _t([1.5, -0.8]))
    torch.testing.assert_close(losses.risk_advantage(adv, s_adv, risk_coef=0.5), _t([1.25, -0.9]))


def _policy_step(adv_fn: object, lr: float = 0.05) -> tuple[float, float]:
    """One policy-gradient step on a two-action (Bernoulli) policy; returns P(risky) before/after.

    ``adv_fn(actions) -> advantages`` for a batch where action 1 is "risky", action 0 not.
    """
    logit = torch.zeros((), requires_grad=True)
    actions = torch.tensor([1, 0, 1, 0, 1, 0])
    dist = torch.distributions.Bernoulli(logits=logit.expand(6))
    old = dist.log_prob(actions.float()).detach()
    adv = adv_fn(actions)  # type: ignore[operator]
    pg = losses.ppo_clip_loss(dist.log_prob(actions.float()), old, adv, clip_coef=0.2)
    pg.loss.backward()
    before = float(torch.sigmoid(logit.detach()))
    with torch.no_grad():
        logit -= lr * logit.grad  # type: ignore[operator]
    return before, float(torch.sigmoid(logit.detach()))


def test_policy_gradient_moves_away_from_the_action_that_raises_credit() -> None:
    # Two actions with the same reward and the same P_tot afterwards (0.3); the risky one (1)
    # leads to a state where the agent itself adds credit 0.3 to the system risk, the other to
    # one where the risk is someone else's (credit 0). Each row ends in a goal-like absorbing
    # state (safety 1), so only the post-action credit tells the actions apart.
    gamma = 0.99

    def adv_fn_for(sign: float) -> object:
        def adv_fn(actions: torch.Tensor) -> torch.Tensor:
            credit_next = torch.where(actions == 1, 0.3, 0.0)
            signal = losses.safety_signal(torch.full((6,), 0.3), credit_next, gamma,
                                          credit_sign=sign)
            ones = torch.ones(6, dtype=torch.bool)
            saf = losses.safety_to_go(signal[None], torch.zeros(1, 6), ones[None], ones[None],
                                      gamma, 0.95, terminal_safety=torch.ones(1, 6))
            reward_adv = torch.zeros(6)  # equal rewards
            return losses.risk_advantage(
                reward_adv, losses.normalise(saf.advantages[0], ones), risk_coef=0.5)
        return adv_fn

    before, after = _policy_step(adv_fn_for(-1.0))  # penalise (default)
    assert after < before
    before, after = _policy_step(adv_fn_for(1.0))  # as printed: rewards the risky action
    assert after > before


def test_cbf_signal_hand_case() -> None:
    # h falls 0.9 -> 0.5 in dt = 0.1 s: dh/dt = -4; omega (h - eps) = 1.0 * (0.9 - 0.1) = 0.8
    c2 = losses.cbf_signal(_t([0.9, 0.5]), _t([0.5, 0.55]), dt_s=0.1, omega=1.0, eps_safe=0.1)
    torch.testing.assert_close(c2, _t([-4.0 + 0.8, 0.5 + 0.4]))
    assert float(c2[0]) < 0.0 <= float(c2[1])


def test_constrained_advantage_steers_the_actor_toward_c2() -> None:
    # Equal objective advantages; action 1 violates the CBF (C2 = -3), action 0 satisfies it.
    def adv_fn(actions: torch.Tensor) -> torch.Tensor:
        c2 = torch.where(actions == 1, -3.0, 1.0)
        ones = torch.ones(6, dtype=torch.bool)
        return losses.constrained_advantage(torch.zeros(6), losses.normalise(c2, ones), 1.0)

    before, after = _policy_step(adv_fn)
    assert after < before
    # Hand case: (A + beta A_c) / (1 + beta) with beta = 3: (1 + 3 * 2) / 4 = 1.75
    out = losses.constrained_advantage(_t([1.0]), _t([2.0]), 3.0)
    assert float(out) == pytest.approx(1.75)


def test_masked_mean_ignores_inf_in_unselected_rows() -> None:
    x = torch.tensor([1.0, 3.0, float("inf")], requires_grad=True)
    m = losses.masked_mean(x, _t([True, True, False], torch.bool))
    m.backward()
    assert m.item() == 2.0
    assert torch.isfinite(x.grad).all()  # type: ignore[union-attr]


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


def test_dual_ascent_projected_and_directional() -> None:
    assert losses.dual_ascent(0.01, -0.5, 0.01, 10.0) == pytest.approx(0.015)  # violated: up
    assert losses.dual_ascent(0.01, 0.5, 0.01, 10.0) == pytest.approx(0.005)  # satisfied: down
    assert losses.dual_ascent(0.01, 2.0, 0.01, 10.0) == 0.0  # never negative
    assert losses.dual_ascent(9.99, -5.0, 0.01, 10.0) == 10.0  # never above the cap
    m = 0.0
    for _ in range(10):
        m = losses.dual_ascent(m, 3.0, 0.1, 10.0)
        assert m >= 0.0


def test_explained_variance() -> None:
    y = _t([1.0, 2.0, 3.0])
    assert losses.explained_variance(y, y) == pytest.approx(1.0)
    assert math.isnan(losses.explained_variance(y, _t([1.0, 1.0, 1.0])))


def test_mean_regulariser_ignores_width_and_sees_the_mean() -> None:
    """--reg-form mean: a wider attacked Beta of the same mean costs nothing, a moved mean does."""
    a, b = torch.tensor([[20.0, 30.0]]), torch.tensor([[30.0, 10.0]])
    wide = losses.kl_regulariser(a, b, a / 4, b / 4, mean_only=True)
    assert float(wide) == pytest.approx(0.0, abs=1e-6)
    assert float(losses.kl_regulariser(a, b, a / 4, b / 4)) > 0.1  # the full KL charges width
    moved = losses.kl_regulariser(a, b, a * 1.2, b, mean_only=True)
    assert float(moved) > 0.1
    # and it equals the full KL against the re-made Beta (mean of the attacked, width of clean)
    k = a + b
    m = (a * 1.2) / (a * 1.2 + b)
    assert float(moved) == pytest.approx(float(losses.kl_regulariser(a, b, m * k, (1 - m) * k)))


def test_mean_action_distance_is_the_distance_of_the_mean_actions():
    # clean means (0.5, 0.8): Beta(5, 5), Beta(8, 2); attacked means (0.5, 0.5) -> distance 0.3,
    # whatever the concentrations (Beta(50, 50) is as far as Beta(1, 1))
    a_c, b_c = torch.tensor([[5.0, 8.0]]), torch.tensor([[5.0, 2.0]])
    for k in (1.0, 50.0):
        a_q, b_q = torch.tensor([[k, k]]), torch.tensor([[k, k]])
        d = losses.mean_action_distance(a_c, b_c, a_q, b_q, eps=0.0)
        assert float(d) == pytest.approx(0.3, abs=1e-6)
    same = losses.mean_action_distance(a_c, b_c, a_c * 3.0, b_c * 3.0)
    assert float(same) == pytest.approx(0.0, abs=1e-9), "same means: 0, widening changes nothing"
    # unlike the KL of eq. 21, a tiny shift of a concentrated policy stays tiny
    a_t, b_t = torch.tensor([[500.0, 500.0]]), torch.tensor([[500.0, 500.0]])
    shifted_a = torch.tensor([[510.0, 500.0]])
    d_act = float(losses.mean_action_distance(a_t, b_t, shifted_a, b_t, eps=0.0))
    d_kl = float(losses.kl_regulariser(a_t, b_t, shifted_a, b_t, eps=0.0))
    assert d_act == pytest.approx(510 / 1010 - 0.5, rel=1e-3) and d_kl > 20 * d_act
