"""Which loss terms each training method uses, and ERNIE's adversarial regulariser.

One switch, ``TrainConfig.method``, selects the terms; network, hyper-parameters and seeds are
shared, so the methods differ only here:

=============  ====  ============  =========  ===================  =============
method         PPO   safety MSE +  KL reg.    C1, C2 + dual ascent  ERNIE reg.
                     risk adv. +   (eq. 21)   (eq. 24-35)
                     credit
=============  ====  ============  =========  ===================  =============
``mappo``      yes   -             -          -                     -
``risk_only``  yes   yes           -          -                     -
``rccmarl``    yes   yes           yes        yes                   -
``ernie``      yes   -             -          -                     yes
=============  ====  ============  =========  ===================  =============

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

from trainer.config import METHODS
from trainer.errors import ConfigError
from trainer.losses import beta_kl

__all__ = ["MethodSpec", "ernie_regulariser", "get_method"]


@dataclass(frozen=True)
class MethodSpec:
    """The loss terms a method switches on (see the module table)."""

    name: str
    risk: bool  # safety network MSE (eq. 13) + risk advantage and credit (eq. 14)
    kl_regulariser: bool  # sqrt(0.5 KL(clean || attacked)) on stored adversarial images
    constraints: bool  # C1, C2 with alpha, beta dual ascent
    ernie: bool  # ERNIE's adversarial smoothness regulariser

    @property
    def needs_adv_images(self) -> bool:
        """Whether the experience must carry adversarial images beside the clean ones."""
        return self.kl_regulariser or self.constraints


_SPECS: dict[str, MethodSpec] = {
    "mappo": MethodSpec("mappo", risk=False, kl_regulariser=False, constraints=False, ernie=False),
    "risk_only": MethodSpec(
        "risk_only", risk=True, kl_regulariser=False, constraints=False, ernie=False
    ),
    "rccmarl": MethodSpec(
        "rccmarl", risk=True, kl_regulariser=True, constraints=True, ernie=False
    ),
    "ernie": MethodSpec("ernie", risk=False, kl_regulariser=False, constraints=False, ernie=True),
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


#: ``images (B, 3, H, W) in [0, 1] -> (alpha, beta)`` each ``(B, 2)``: the policy on a
#: (possibly perturbed) batch, with everything else of the state held fixed.
PolicyFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def ernie_regulariser(
    policy_fn: PolicyFn,
    images: torch.Tensor,
    clean_alpha: torch.Tensor,
    clean_beta: torch.Tensor,
    eps: float,
    steps: int,
    step_size: float | None,
    generator: torch.Generator,
) -> torch.Tensor:
    """ERNIE's per-sample regulariser ``KL(pi(s) || pi(s + delta*))`` -> ``(B,)``.

    ``delta*`` maximises the KL inside ``||delta||_inf <= eps`` (and ``s + delta`` in [0, 1]):
    uniform random start (the KL's gradient is 0 at ``delta = 0``), then ``steps`` signed
    gradient ascent steps of ``step_size`` (default ``2.5 * eps / steps``), each projected.
    The search is done on detached copies (no parameter gradients); the returned KL is
    differentiable w.r.t. the parameters through both ``clean_*`` and ``policy_fn``.
    """
    clean = images.detach()
    if eps <= 0.0:
        return torch.zeros(images.shape[0], dtype=images.dtype, device=images.device)
    step = step_size if step_size is not None else 2.5 * eps / max(steps, 1)
    noise = torch.rand(clean.shape, generator=generator, dtype=clean.dtype).to(clean.device)
    adv = (clean + (2.0 * noise - 1.0) * eps).clamp(0.0, 1.0)
    ca, cb = clean_alpha.detach(), clean_beta.detach()
    for _ in range(steps):
        adv.requires_grad_(True)
        with torch.enable_grad():
            alpha, beta = policy_fn(adv)
            dist = beta_kl(ca, cb, alpha, beta)
            (grad,) = torch.autograd.grad(dist.sum(), adv)
        adv = adv.detach() + step * grad.sign()
        adv = torch.max(torch.min(adv, clean + eps), clean - eps).clamp(0.0, 1.0)
    alpha, beta = policy_fn(adv.detach())
    return beta_kl(clean_alpha, clean_beta, alpha, beta)
