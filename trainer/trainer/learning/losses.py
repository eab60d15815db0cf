"""The loss terms of MAPPO, risk-only, R-CCMARL and ERNIE as pure functions on tensors.

Every function here takes tensors and returns tensors, knows nothing about models, batches or
episodes, and is small enough to check by hand (tests/trainer/test_losses.py does). Equation
numbers are the paper's (section 3.5). Sign conventions and their derivation are written out
in ``docs/training.md``; in short, every ``*_loss`` is a quantity to MINIMISE, constraints are
"satisfied when >= 0" (as in eq. 26) and multipliers are projected onto ``>= 0``.

Time layout: arrays passed to :func:`gae` / :func:`safety_to_go` are indexed ``[t, ...]``
(ticks first, any trailing dims such as agents), following ``trainer.bags.schema.EpisodeData``:
row ``t`` holds the observation at tick ``t``, the action on it and the reward of ``t -> t+1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch.distributions import Beta, Independent, kl_divergence

__all__ = [
    "GAEResult",
    "PPOClipResult",
    "beta_kl",
    "cbf_signal",
    "constrained_advantage",
    "dual_ascent",
    "entropy_mean",
    "explained_variance",
    "gae",
    "kl_regulariser",
    "masked_mean",
    "normalise",
    "ppo_clip_loss",
    "risk_advantage",
    "safety_loss",
    "safety_signal",
    "safety_to_go",
    "value_loss",
]


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of ``x`` over the entries where ``mask`` is True (0 when nothing is selected).

    Rows of done vehicles stay in the rectangular arrays (``alive = False``) and must not count,
    so every loss averages through here. An empty selection gives 0 (not NaN) so a minibatch
    without, say, any valid CBF pair contributes nothing instead of poisoning the step.
    """
    if mask is None:
        return x.mean()
    # where(), not x * mask: an inf in an unselected row (a done vehicle's log-prob) would
    # turn into NaN as inf * 0.
    selected = torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device))
    return selected.sum() / mask.to(x.dtype).sum().clamp_min(1.0)


def normalise(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``(x - mean) / std`` over the selected entries (unselected ones are left meaningless).

    Per-minibatch advantage normalisation as in CleanRL; fewer than two selected entries give
    a shift only (no std to divide by).
    """
    sel = x[mask]
    if sel.numel() == 0:
        return x
    if sel.numel() == 1:
        return x - sel.mean()
    return (x - sel.mean()) / (sel.std(unbiased=False) + 1e-8)


# --------------------------------------------------------------------------- advantages


@dataclass
class GAEResult:
    """Output of :func:`gae`: all ``(T, ...)`` like its inputs.

    ``valid`` marks rows that have a usable target. A row is invalid when the vehicle was not
    alive, or when its transition was cut (truncation) and no bootstrap value exists for the
    next state: such a row only lends its value to the row before it.
    """

    advantages: torch.Tensor
    returns: torch.Tensor
    valid: torch.Tensor


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    terminals: torch.Tensor,
    alive: torch.Tensor,
    gamma: float,
    lam: float,
    bootstrap_values: torch.Tensor | None = None,
) -> GAEResult:
    """Generalised advantage estimation (Schulman et al. 2016) with alive masks and truncation.

    Args:
        rewards: ``(T, ...)`` reward of the transition ``t -> t+1``.
        values: ``(T, ...)`` V(s_t) (the behaviour policy's critic, as CleanRL).
        terminals: ``(T, ...)`` bool, the transition ``t -> t+1`` ended the vehicle's episode
            for real (collision, off route, goal): the next value is 0. A time-limit end is
            NOT terminal (pass it as False): it is a truncation and is bootstrapped.
        alive: ``(T, ...)`` bool, the vehicle acted at tick ``t``.
        gamma, lam: discount and GAE lambda.
        bootstrap_values: ``(...)`` V(s_T), the value of the state after the last row, used
            for rows alive and non-terminal at ``t = T-1``. Without it those rows become
            bootstrap-only (invalid), as a bag recorded live has no state after its end.

    Per row: ``next = 0`` if terminal, ``values[t+1]`` if the vehicle is alive at ``t+1``,
    ``bootstrap_values`` at the end if given, else the row is invalid (truncated without a next
    state). ``delta = r + gamma * next - V``; ``A_t = delta + gamma * lam * A_{t+1}`` where the
    continuation exists (alive at t+1, not terminal); ``returns = A + V``.
    """
    if not (rewards.shape == values.shape == terminals.shape == alive.shape):
        raise ValueError(
            "gae: rewards, values, terminals, alive must share one shape, got "
            f"{tuple(rewards.shape)}, {tuple(values.shape)}, {tuple(terminals.shape)}, "
            f"{tuple(alive.shape)}"
        )
    num_t = rewards.shape[0]
    alive_b = alive.to(torch.bool)
    term_b = terminals.to(torch.bool) & alive_b
    advantages = torch.zeros_like(values)
    valid = torch.zeros_like(alive_b)
    last_adv = torch.zeros_like(values[0])
    for t in reversed(range(num_t)):
        if t + 1 < num_t:
            has_next = alive_b[t + 1] & ~term_b[t]
            next_value = values[t + 1]
        else:
            has_next = torch.zeros_like(alive_b[t])
            next_value = torch.zeros_like(values[t])
        if t + 1 == num_t and bootstrap_values is not None:
            boot = alive_b[t] & ~term_b[t]
            next_value = torch.where(boot, bootstrap_values.to(values.dtype), next_value)
            row_valid = alive_b[t]
        else:
            row_valid = alive_b[t] & (term_b[t] | has_next)
        next_value = torch.where(term_b[t], torch.zeros_like(next_value), next_value)
        delta = rewards[t] + gamma * next_value - values[t]
        cont = has_next.to(values.dtype)
        adv_t = delta + gamma * lam * cont * last_adv
        adv_t = torch.where(row_valid, adv_t, torch.zeros_like(adv_t))
        advantages[t] = adv_t
        valid[t] = row_valid
        # An invalid row breaks the chain: the row before it bootstraps from values[t] only.
        last_adv = adv_t
    returns = torch.where(valid, advantages + values, torch.zeros_like(values))
    return GAEResult(advantages=advantages, returns=returns, valid=valid)


def safety_signal(
    p_tot_next: torch.Tensor,
    credit_next: torch.Tensor,
    gamma: float,
    credit_sign: float = -1.0,
    credit_coef: float = 1.0,
) -> torch.Tensor:
    """Per-step safety reward of eq. 12 on the post-action state, scaled so S lies in [0, 1].

    ``c_t = (1 - gamma) * (1 - P_tot(s_{t+1}) + credit_sign * credit_coef * Credit(s_{t+1}))``.
    Both risk terms are those of the state the action led to (Algorithm 1 line 8), so the
    signal depends on the action. ``credit_sign = -1`` (default) penalises the risk agent i adds
    (eq. 15 is >= 0 and grows with it); ``+1`` is eq. 14 as printed. The ``(1 - gamma)`` factor
    makes a state that is safe forever worth exactly 1 (``sum_t gamma^t (1 - gamma) = 1``), so
    ``eps_safe`` of C2 is a threshold on a [0, 1] scale.
    """
    return (1.0 - gamma) * (1.0 - p_tot_next + credit_sign * credit_coef * credit_next)


def safety_to_go(
    signal: torch.Tensor,
    safety: torch.Tensor,
    terminals: torch.Tensor,
    alive: torch.Tensor,
    gamma: float,
    lam: float,
    terminal_safety: torch.Tensor | None = None,
    bootstrap_safety: torch.Tensor | None = None,
) -> GAEResult:
    """Safety-to-go S_t of eq. 12: GAE over the safety signal with S_theta as values.

    ``signal`` is :func:`safety_signal` of each row. A terminal row ends in an *absorbing*
    state whose safety-to-go is ``terminal_safety`` (1 at the goal: safe for ever after; 0 after
    a collision or leaving the route), added as ``gamma * terminal_safety`` to that row's signal.
    This is what removes the survival bonus: with every per-step signal at its safe value
    ``1 - gamma``, reaching the goal after any number of ticks gives S = 1, the same as never
    ending, so finishing costs no future safety (tests/trainer/test_losses.py works one out).

    Eq. 12 as printed, ``sum_j (gamma lam)^j ((1 - P_tot) + gamma S_theta(s_{t+1}))``, lacks the
    ``- S_theta(s_t)`` of a TD residual; its stated intent ("GAE ... similar to the critic
    network") is the GAE target computed here: ``returns`` = S_t (the eq. 13 MSE target) and
    ``advantages`` = ``S_t - S_theta`` (the risk advantage term of eq. 14).
    """
    rewards = signal
    if terminal_safety is not None:
        term = terminals.to(torch.bool) & alive.to(torch.bool)
        rewards = signal + gamma * torch.where(
            term, terminal_safety.to(signal.dtype), torch.zeros_like(signal)
        )
    return gae(rewards, safety, terminals, alive, gamma, lam, bootstrap_safety)


def risk_advantage(
    advantages: torch.Tensor, safety_advantages: torch.Tensor, risk_coef: float = 1.0
) -> torch.Tensor:
    """Eq. 14: ``A_f = A + risk_coef * (S_t - S_theta)``.

    The credit of eq. 15 is inside ``S_t`` (:func:`safety_signal`), on the post-action state:
    added here as a separate per-row term, as eq. 14 prints it, it would be a function of the
    state before the action only, which changes no policy gradient in expectation. The sum is
    raw, as printed, with ``A`` from rewards scaled by ``TrainConfig.reward_scale`` so that
    both terms are on the scale of one episode outcome; the caller normalises the sum.
    (Normalising each term first blew tiny safety differences up to the reward's scale and
    taught a run to stand still: docs/training.md.)
    """
    return advantages + risk_coef * safety_advantages


def cbf_signal(
    h: torch.Tensor, h_next: torch.Tensor, dt_s: float, omega: float, eps_safe: float
) -> torch.Tensor:
    """C2 of eq. 24-25 per sample, along the observed motion: ``dh/dt + omega (h - eps_safe)``.

    ``h`` = S_theta(s_t) and ``h_next`` = S_theta(s_{t+1}) of the same vehicle, both as the
    behaviour policy's safety network gave them (detached: a cost signal, not a loss on h).
    ``grad_s h . (s_{t+dt} - s_t) / dt`` of eq. 24 is the first-order form of
    ``(h(s_{t+1}) - h(s_t)) / dt``; the difference itself is exact along the motion and needs
    no double backward. Satisfied when >= 0: h does not fall faster than
    ``omega (h - eps_safe)`` allows. It depends on the action through ``s_{t+1}``, so its
    advantage can steer the actor (:func:`constrained_advantage`).
    """
    return (h_next - h) / dt_s + omega * (h - eps_safe)


def constrained_advantage(
    objective_adv: torch.Tensor, constraint_adv: torch.Tensor, multiplier: float
) -> torch.Tensor:
    """PPO-Lagrangian advantage ``(A_f + beta A_C2) / (1 + beta)`` (both normalised).

    Maximising ``E[r (A_f + beta A_C2)]`` is the Lagrangian of "maximise the surrogate subject
    to E[C2] >= 0" with the constraint's advantage in place of the constraint (Ray et al.
    2019); dividing by ``1 + beta`` keeps the scale of the clipped objective fixed as the
    multiplier grows, so the clip range keeps its meaning.
    """
    return (objective_adv + multiplier * constraint_adv) / (1.0 + multiplier)


# --------------------------------------------------------------------------- PPO terms


@dataclass
class PPOClipResult:
    """Output of :func:`ppo_clip_loss` (all scalars, masked means)."""

    loss: torch.Tensor  # -E[min(r A, clip(r) A)], to minimise
    approx_kl: torch.Tensor  # E[(r - 1) - log r], the low-variance estimator (CleanRL)
    clip_fraction: torch.Tensor  # share of samples whose ratio left [1 - eps, 1 + eps]


def ppo_clip_loss(
    new_logprobs: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    clip_coef: float,
    mask: torch.Tensor | None = None,
) -> PPOClipResult:
    """PPO clipped surrogate, eq. 10 / eq. 27, negated into a loss.

    ``L_clip = E[min(r A, clip(r, 1-eps, 1+eps) A)]`` with ``r = exp(new - old)``; the paper
    writes ``min(r, clip(r)) A``, which equals this only for ``A >= 0``; the min must act on
    the products (Schulman et al. 2017) so it is pessimistic for both signs of A.
    """
    logratio = new_logprobs - old_logprobs
    ratio = logratio.exp()
    surrogate = ratio * advantages
    clipped = torch.clamp(ratio, 1.0 - clip_coef, 1.0 + clip_coef) * advantages
    loss = -masked_mean(torch.min(surrogate, clipped), mask)
    with torch.no_grad():
        approx_kl = masked_mean((ratio - 1.0) - logratio, mask)
        clip_fraction = masked_mean(((ratio - 1.0).abs() > clip_coef).to(ratio.dtype), mask)
    return PPOClipResult(loss=loss, approx_kl=approx_kl, clip_fraction=clip_fraction)


def value_loss(
    new_values: torch.Tensor,
    returns: torch.Tensor,
    mask: torch.Tensor | None = None,
    old_values: torch.Tensor | None = None,
    clip_coef: float | None = None,
) -> torch.Tensor:
    """``0.5 * E[(V - R)^2]``; with ``old_values`` and ``clip_coef``, PPO's clipped variant."""
    unclipped = (new_values - returns) ** 2
    if old_values is None or clip_coef is None:
        return 0.5 * masked_mean(unclipped, mask)
    v_clipped = old_values + torch.clamp(new_values - old_values, -clip_coef, clip_coef)
    return 0.5 * masked_mean(torch.max(unclipped, (v_clipped - returns) ** 2), mask)


def safety_loss(
    new_safety: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. 13: ``E[(S_theta(s_t) - S_t)^2]`` over valid rows (the paper's 1/T mean)."""
    return masked_mean((new_safety - targets) ** 2, mask)


def entropy_mean(entropy: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean policy entropy over valid rows (the bonus is ``-ent_coef * this``)."""
    return masked_mean(entropy, mask)


def explained_variance(pred: torch.Tensor, target: torch.Tensor) -> float:
    """``1 - Var[target - pred] / Var[target]``; NaN when the target has no variance."""
    var_y = float(torch.var(target, unbiased=False))
    if var_y == 0.0 or not math.isfinite(var_y):
        return float("nan")
    return 1.0 - float(torch.var(target - pred, unbiased=False)) / var_y


# --------------------------------------------------------------------------- robustness terms


def beta_kl(
    alpha_p: torch.Tensor, beta_p: torch.Tensor, alpha_q: torch.Tensor, beta_q: torch.Tensor
) -> torch.Tensor:
    """Closed-form ``KL(P || Q)`` of two products of Betas over the last dim -> ``(B,)``."""
    p = Independent(Beta(alpha_p, beta_p), 1)
    q = Independent(Beta(alpha_q, beta_q), 1)
    return kl_divergence(p, q)


def kl_regulariser(
    alpha_clean: torch.Tensor,
    beta_clean: torch.Tensor,
    alpha_adv: torch.Tensor,
    beta_adv: torch.Tensor,
    eps: float = 1e-6,
    mean_only: bool = False,
) -> torch.Tensor:
    """Eq. 21 per sample: ``sqrt(0.5 KL(pi(clean) || pi(attacked)) + eps) - sqrt(eps)``.

    ``d sqrt(x) / dx`` is infinite at 0, and KL is 0 wherever the attack changed nothing, so
    ``eps`` keeps the gradient finite; subtracting ``sqrt(eps)`` keeps the value exactly 0 for
    identical inputs (the bias is a constant, so gradients are unchanged). KL is clamped at 0
    against tiny negative round-off.

    ``mean_only`` (``--reg-form mean``): the attacked Beta is re-made with the clean
    concentration ``k = a + b`` (detached) and its own mean ``m = a / (a + b)``, so the term is
    0 exactly when the attacked mean equals the clean one and cannot be lowered by widening the
    attacked distribution (which the full KL rewards).
    """
    if mean_only:
        k_clean = (alpha_clean + beta_clean).detach()
        m_adv = alpha_adv / (alpha_adv + beta_adv)
        alpha_adv, beta_adv = m_adv * k_clean, (1.0 - m_adv) * k_clean
    kl = beta_kl(alpha_clean, beta_clean, alpha_adv, beta_adv).clamp_min(0.0)
    return torch.sqrt(0.5 * kl + eps) - math.sqrt(eps)


def mean_action_distance(
    alpha_clean: torch.Tensor,
    beta_clean: torch.Tensor,
    alpha_adv: torch.Tensor,
    beta_adv: torch.Tensor,
    eps: float = 1e-6,
) -> torch.Tensor:
    """``--reg-form action`` per sample: ``sqrt(|m_clean - m_adv|^2 + eps) - sqrt(eps)``, the
    Euclidean distance of the two Betas' mean raw actions ``m = a / (a + b)`` (in [0, 1]^2, so
    D is at most sqrt(2)); ``eps`` as in :func:`kl_regulariser`.

    Why (docs/training.md): the clone's Betas are so concentrated that the KL of eq. 21 is
    large for a tiny shift of the mean (D = 1.3 at eps 0.005), so C_pi = mu_pi - D with a KL
    D measures the concentration more than the attack; this D is the action deviation the
    evaluation reports (Fig. 8), on the scale of the command itself.
    """
    m_clean = alpha_clean / (alpha_clean + beta_clean)
    m_adv = alpha_adv / (alpha_adv + beta_adv)
    sq = (m_clean - m_adv).pow(2).sum(-1)
    return torch.sqrt(sq + eps) - math.sqrt(eps)


def dual_ascent(multiplier: float, constraint: float, lr: float, upper: float) -> float:
    """Eq. 35, one projected step: ``clip(m - lr * C, 0, upper)`` (the Lagrangian's slope is -C).

    A violated constraint (``C < 0``) raises the multiplier, a satisfied one lowers it; the
    projection keeps it in ``[0, upper]`` (the paper's ``alpha, beta >= 0``, plus a cap so one
    unreachable constraint cannot drown the objective).
    """
    return min(max(0.0, multiplier - lr * constraint), upper)
