"""Which loss terms each training method uses, and ERNIE's adversarial regulariser.

One switch, ``TrainConfig.method``, selects the terms; network, hyper-parameters and seeds are
shared, so the methods differ only here:

=============  ====  ==================  ===========================  =============
method         PPO   safety MSE + risk   fresh PGD s_A, KL reg.        ERNIE reg.
                     adv. with credit    (eq. 21), C_pi, C2 (eq. 25)
                     (eq. 12-15)         + dual ascent (eq. 34-35)
=============  ====  ==================  ===========================  =============
``mappo``      yes   -                   -                             -
``risk_only``  yes   yes                 -                             -
``rccmarl``    yes   yes                 yes                           -
``ernie``      yes   -                   -                             yes
=============  ====  ==================  ===========================  =============

ERNIE (Bukharin et al., "Robust Multi-Agent Reinforcement Learning via Adversarial
Regularization", NeurIPS 2023) regularises the policy's smoothness: for every state it looks,
inside an L-inf ball of radius eps, for the perturbation that changes the policy's output
most (a few projected gradient ascent steps from a random start), then adds
``lambda * distance(pi(s), pi(s + delta*))`` to the loss. Here the distance is the KL between
the two Beta policies and the perturbation acts on the camera images (the attacked input of
this project), on all agents of a tick at once with neighbour features from the perturbed
images, exactly as R-CCMARL's attacked state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from agent_node.model import PolicyOutput
from attacker_node.bim import LOSSES as ATTACK_LOSSES
from trainer.errors import ConfigError
from trainer.learning import losses
from trainer.learning.config import METHODS
from trainer.learning.losses import beta_kl
from trainer.learning.minibatch import Step

__all__ = ["MethodSpec", "c2_advantage", "ernie_regulariser", "ernie_term", "get_method",
           "perturbation_term", "pgd_images", "policy_kl"]


@dataclass(frozen=True)
class MethodSpec:
    """The loss terms a method switches on (see the module table)."""

    name: str
    risk: bool  # safety network MSE (eq. 13) + risk advantage with credit (eq. 12-15)
    constraints: bool  # R-CCMARL: KL regulariser + perturbation and CBF constraints, dual ascent
    ernie: bool  # ERNIE's adversarial smoothness regulariser


_SPECS: dict[str, MethodSpec] = {
    "mappo": MethodSpec("mappo", risk=False, constraints=False, ernie=False),
    "risk_only": MethodSpec("risk_only", risk=True, constraints=False, ernie=False),
    "rccmarl": MethodSpec("rccmarl", risk=True, constraints=True, ernie=False),
    "ernie": MethodSpec("ernie", risk=False, constraints=False, ernie=True),
}
assert tuple(_SPECS) == METHODS


def get_method(name: str) -> MethodSpec:
    """The :class:`MethodSpec` of ``name``; an unknown name raises listing the valid ones."""
    try:
        return _SPECS[name]
    except KeyError:
        raise ConfigError(
            f"unknown training method {name!r}; valid methods: {list(METHODS)}"
        ) from None


#: ``images (B, 3, H, W) in [0, 1] -> PolicyOutput`` of the B agents: the policy on a
#: (possibly perturbed) batch, with everything else of the state held fixed.
PolicyFn = Callable[[torch.Tensor], PolicyOutput]

#: ``(out_perturbed, out_clean) -> (B,)``: what the perturbation search ascends.
SearchLoss = Callable[[PolicyOutput, PolicyOutput], torch.Tensor]


def pgd_images(
    policy_fn: PolicyFn,
    images: torch.Tensor,
    clean_out: PolicyOutput,
    loss_fn: SearchLoss,
    eps: float,
    steps: int,
    step_size: float | None,
    generator: torch.Generator,
) -> torch.Tensor:
    """Projected gradient ascent of ``loss_fn`` in the L-inf ball of ``eps`` -> images (B, ...).

    Uniform random start inside the ball (the KL's gradient is 0 at the clean image, and a
    random start makes a 1-2 step attack much stronger, Wong et al. 2020), then ``steps``
    signed steps of ``step_size`` (default ``2.5 * eps / steps``, the PGD rule), each projected
    onto the ball and [0, 1]. ``steps = 0`` is the random start alone. Only the images get
    gradients (``autograd.grad``), the parameters' ``.grad`` stay untouched; the result is
    detached. Used for R-CCMARL's fresh adversarial states and ERNIE's inner maximisation.
    """
    clean = images.detach()
    if eps <= 0.0:
        return clean
    step = step_size if step_size is not None else 2.5 * eps / max(steps, 1)
    ref = PolicyOutput(alpha=clean_out.alpha.detach(), beta=clean_out.beta.detach(),
                       value=clean_out.value.detach(), safety=clean_out.safety.detach())
    noise = torch.rand(clean.shape, generator=generator, dtype=clean.dtype).to(clean.device)
    adv = (clean + (2.0 * noise - 1.0) * eps).clamp(0.0, 1.0)
    for _ in range(steps):
        adv.requires_grad_(True)
        with torch.enable_grad():
            objective = loss_fn(policy_fn(adv), ref)
            (grad,) = torch.autograd.grad(objective.sum(), adv)
        adv = adv.detach() + step * grad.sign()
        adv = torch.max(torch.min(adv, clean + eps), clean - eps).clamp(0.0, 1.0)
    return adv.detach()


def policy_kl(out_perturbed: PolicyOutput, out_clean: PolicyOutput) -> torch.Tensor:
    """``KL(pi(s) || pi(s + delta))`` per agent: ERNIE's distance."""
    return beta_kl(out_clean.alpha, out_clean.beta, out_perturbed.alpha, out_perturbed.beta)


def ernie_regulariser(
    policy_fn: PolicyFn,
    images: torch.Tensor,
    clean_out: PolicyOutput,
    eps: float,
    steps: int,
    step_size: float | None,
    generator: torch.Generator,
) -> torch.Tensor:
    """ERNIE's per-sample regulariser ``KL(pi(s) || pi(s + delta*))`` -> ``(B,)``.

    ``delta*`` maximises the KL inside ``||delta||_inf <= eps`` (:func:`pgd_images` with the
    KL as its loss). The returned KL is differentiable w.r.t. the parameters through both
    ``clean_out`` and ``policy_fn``.
    """
    if eps <= 0.0:
        return torch.zeros(images.shape[0], dtype=images.dtype, device=images.device)
    adv = pgd_images(policy_fn, images, clean_out, policy_kl, eps, steps, step_size, generator)
    return policy_kl(policy_fn(adv), clean_out)


# ------------------------------------------------------------ the methods' terms of an update


def c2_advantage(step: Step, adv: torch.Tensor) -> tuple[torch.Tensor, float]:
    """R-CCMARL's C2 (eq. 24-25) as a PPO-Lagrangian term: the actor's advantage
    ``(A_f + beta A_C2) / (1 + beta)`` with C2's normalised values as ``A_C2`` (h detached),
    and C2's mean over every rank's valid rows (the dual ascent's input)."""
    mb, world = step.mb, step.world
    c2_value = world.mean_float(float(losses.masked_mean(mb.cbf, mb.cbf_valid)),
                                float(mb.cbf_valid.sum()))
    a_c2 = torch.where(mb.cbf_valid, world.normalise(mb.cbf, mb.cbf_valid), 0.0)
    step.log("c2", c2_value)
    return losses.constrained_advantage(adv, a_c2, step.multipliers.beta), c2_value


def perturbation_term(step: Step) -> tuple[torch.Tensor | None, float | None]:
    """R-CCMARL's regulariser (eq. 21) on the adversarial states and ``C_pi = mu_pi - D``.

    ``s_A`` of all agents of a tick (neighbours' features from the attacked images), inside
    the training attacks' budget, on a random ``adv_fraction`` of the minibatch's ticks: a
    fresh PGD against the current policy, or the collector's stored BIM adversaries (of the
    ticks that have one; Algorithm 1). The clean policy is the target (detached): D pulls the
    attacked policy toward it. Returns the loss term ``(reg_coef + alpha) D`` and C_pi's value
    over every rank (None, None: no stored adversary in these ticks on a single rank).
    """
    cfg, mb, world, generator = step.cfg, step.mb, step.world, step.generator
    stored = cfg.train_attack_source == "stored"
    cand = torch.nonzero(mb.adv_mask()).flatten() if stored else torch.arange(mb.num_ticks)
    k_ticks = max(1, round(cfg.adv_fraction * cand.numel())) if cand.numel() else 0
    if k_ticks < cand.numel():
        pick = cand[torch.randperm(cand.numel(), generator=generator)[:k_ticks]].sort()[0]
    else:
        pick = cand
    if pick.numel() == 0:  # on several ranks this rank still joins the mean of D (count 0)
        return None, (cfg.mu_pi - world.mean_float(0.0, 0.0)) if world.active else None
    rows = mb.rows_of(pick)
    sub_images, sub_valid = mb.images[rows], mb.valid[rows]
    sub_policy = step.policy(pick)
    out = step.out
    clean_alpha, clean_beta = out.alpha[rows].detach(), out.beta[rows].detach()
    if stored:
        adv_x = mb.stored_adversaries(pick)
    else:
        adv_x = pgd_images(
            sub_policy, sub_images,
            PolicyOutput(alpha=clean_alpha, beta=clean_beta, value=out.value[rows],
                         safety=out.safety[rows]),
            ATTACK_LOSSES[cfg.train_attack_loss], step.eps, cfg.train_attack_steps, None,
            generator,
        )
    out_adv = sub_policy(adv_x)
    if cfg.reg_form == "action":
        per_sample = losses.mean_action_distance(
            clean_alpha, clean_beta, out_adv.alpha, out_adv.beta, cfg.reg_eps)
    else:
        per_sample = losses.kl_regulariser(
            clean_alpha, clean_beta, out_adv.alpha, out_adv.beta, cfg.reg_eps,
            mean_only=cfg.reg_form == "mean")
    divergence = losses.masked_mean(per_sample, sub_valid)
    c_pi = cfg.mu_pi - world.mean_float(float(divergence.detach()), float(sub_valid.sum()))
    linf = float((adv_x - sub_images).abs().amax())
    step.log("reg", divergence)
    step.log("c_pi", c_pi)
    step.log("attack_linf", linf)
    step.log("c1", step.eps - linf)
    return (cfg.reg_coef + step.multipliers.alpha) * divergence, c_pi


def ernie_term(step: Step) -> torch.Tensor:
    """ERNIE's loss term ``ernie_coef * E[KL(pi(s) || pi(s + delta*))]`` over the valid rows."""
    cfg = step.cfg
    reg = losses.masked_mean(
        ernie_regulariser(step.policy(), step.mb.images, step.out, step.eps, cfg.ernie_steps,
                          cfg.ernie_step_size, step.generator),
        step.mb.valid,
    )
    step.log("ernie_reg", reg)
    return cfg.ernie_coef * reg
