"""White-box FGSM / BIM attack on the camera images of the universal policy (paper 3.3).

FGSM (eq. 5): ``s_A = s + eps * sign(grad_s L)``. BIM (eq. 6) iterates it, each step starting
from the previous adversarial image. Two variants:

``"paper"``
    eq. 6 as printed: every iteration steps ``eps * sign(grad)``; there is no projection, so
    after n iterations the perturbation can reach ``min(n * eps, 1)`` in L-inf. Pixels are
    clipped to [0, 1] after each step.
``"projected"``
    standard BIM (Kurakin et al.): step ``step_size`` (default ``2.5 * eps / iterations``, the
    PGD rule of Madry et al., so the ball's boundary is reachable with slack), then
    projection onto the L-inf ball of radius ``eps`` around the clean image and onto [0, 1].

Losses (ascended; each maps ``(out_adv, out_clean)`` to a per-agent ``(B,)`` tensor; commands
are ``steer = 2 * raw_steer - 1`` in [-1, 1] (+ left) and ``throttle = raw_throttle`` in
[0, 1], see docs/architecture.md; the policy's Beta means are used, as at inference):

``"intent"`` (default)
    the paper's stated intent, "maximising the throttle and reversing the steering":
    ``L = throttle_adv + d * steer_adv`` with ``d = -sign(steer_clean)`` (``d = -1`` when the
    clean steer is exactly 0). Range [-1, 2]; ascending it pushes the throttle to 1 (full
    acceleration) and the steer to ``-sign(steer_clean)``, i.e. against the clean direction.
``"eq7"``
    eq. 7 as printed, on the raw Beta means in [0, 1]:
    ``L = -2 * steer_raw + 1 - throttle_raw``. Range [-2, 1]; ascending it lowers both raw
    outputs: steer toward -1 (full right) and throttle toward 0 (full brake), which is the
    opposite of the text's throttle-up intent; kept selectable for fidelity.
``"kl"``
    ``KL(pi_clean || pi_adv)`` of the two Beta policies (the divergence of eq. 21). Its
    gradient is exactly zero at the clean image, so this loss starts from a small uniform
    random perturbation (``random_start``, default 1e-3, seeded).

The attack is batched over B agents at once (attack-on-all) and differentiates only with
respect to the images: the numeric features and the neighbour features stay as given, the
model runs in eval mode and no parameter gradients are accumulated.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import torch

from agent_node.model import PolicyOutput, UniversalPolicy, raw_to_command
from attacker_node.errors import AttackError

__all__ = [
    "LOSSES",
    "DEFAULT_VARIANT",
    "VARIANTS",
    "AttackConfig",
    "AttackLoss",
    "AttackResult",
    "bim_attack",
    "start_noise",
    "fgsm_attack",
    "intent_loss",
    "eq7_loss",
    "kl_loss",
    "quantize_to_uint8",
]

_LOG = logging.getLogger(__name__)

#: An attack loss: ``(out_adv, out_clean) -> (B,)``, ascended by the attack.
AttackLoss = Callable[[PolicyOutput, PolicyOutput], torch.Tensor]

VARIANTS: tuple[str, ...] = ("paper", "projected")
#: The default everywhere (attacker node, training, evaluation): the bounded, standard BIM. The
#: printed eq. 6 (``"paper"``) destroys the frame (L-inf 0.92 after 20 steps, docs/attacks.md).
DEFAULT_VARIANT = "projected"
_KL_RANDOM_START = 1e-3


def intent_loss(out_adv: PolicyOutput, out_clean: PolicyOutput) -> torch.Tensor:
    """Throttle up and steering pushed against the clean action's direction (command space)."""
    steer_adv, throttle_adv = raw_to_command(out_adv.mean())
    steer_clean, _ = raw_to_command(out_clean.mean().detach())
    direction = torch.where(steer_clean > 0, -1.0, 1.0)
    direction = torch.where(steer_clean == 0, -1.0, direction)
    return throttle_adv + direction * steer_adv


def eq7_loss(out_adv: PolicyOutput, out_clean: PolicyOutput) -> torch.Tensor:
    """Eq. 7 as printed on the raw Beta means: ``-2 * steer_raw + 1 - throttle_raw``."""
    del out_clean  # eq. 7 does not look at the clean action
    raw = out_adv.mean()
    return -2.0 * raw[:, 0] + 1.0 - raw[:, 1]


def kl_loss(out_adv: PolicyOutput, out_clean: PolicyOutput) -> torch.Tensor:
    """``KL(pi_clean || pi_adv)`` per agent; the clean policy is a constant."""
    clean = PolicyOutput(
        alpha=out_clean.alpha.detach(),
        beta=out_clean.beta.detach(),
        value=out_clean.value.detach(),
        safety=out_clean.safety.detach(),
    )
    return torch.distributions.kl_divergence(clean.distribution(), out_adv.distribution())


#: Registry of the named losses (``AttackConfig.loss``).
LOSSES: dict[str, AttackLoss] = {"intent": intent_loss, "eq7": eq7_loss, "kl": kl_loss}


@dataclass(frozen=True)
class AttackConfig:
    """FGSM/BIM settings. Pixel units: images are in [0, 1] (1/255 per uint8 level).

    Fields:
        eps: attack strength (paper: 0.1). ``paper``: the per-iteration step;
            ``projected``: the L-inf radius around the clean image. 0 means no attack.
        iterations: BIM iterations (paper: 20); 0 means no attack, 1 is FGSM.
        variant: ``"paper"`` (eq. 6, no projection) or ``"projected"`` (standard BIM).
        loss: name in :data:`LOSSES` (``"intent"``, ``"eq7"``, ``"kl"``).
        step_size: per-iteration step; ``None``: ``eps`` for ``paper``,
            ``2.5 * eps / iterations`` for ``projected``.
        random_start: half-width of a uniform random start (in pixels units, clipped to the
            eps ball for ``projected``); ``None``: 1e-3 for ``"kl"`` (whose gradient vanishes
            at the clean image), else 0.
        seed: seed of the random start, so attacks are reproducible.
    """

    eps: float = 0.1
    iterations: int = 20
    variant: str = DEFAULT_VARIANT
    loss: str = "intent"
    step_size: float | None = None
    random_start: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`AttackError` naming the first invalid field."""
        if not isinstance(self.eps, (int, float)) or not math.isfinite(self.eps) or self.eps < 0:
            raise AttackError(f"AttackConfig.eps must be a finite number >= 0, got {self.eps!r}")
        if (
            not isinstance(self.iterations, int)
            or isinstance(self.iterations, bool)
            or self.iterations < 0
        ):
            raise AttackError(
                f"AttackConfig.iterations must be an int >= 0 (0 = no attack), "
                f"got {self.iterations!r}"
            )
        if self.variant not in VARIANTS:
            raise AttackError(
                f"AttackConfig.variant {self.variant!r} is unknown; use one of {list(VARIANTS)}"
            )
        if self.loss not in LOSSES:
            raise AttackError(
                f"AttackConfig.loss {self.loss!r} is unknown; use one of {sorted(LOSSES)} "
                "or pass loss_fn"
            )
        if self.step_size is not None and not (
            isinstance(self.step_size, (int, float))
            and math.isfinite(self.step_size)
            and self.step_size > 0
        ):
            raise AttackError(
                f"AttackConfig.step_size must be > 0 or None, got {self.step_size!r}"
            )
        if self.random_start is not None and not (
            isinstance(self.random_start, (int, float))
            and math.isfinite(self.random_start)
            and self.random_start >= 0
        ):
            raise AttackError(
                f"AttackConfig.random_start must be >= 0 or None, got {self.random_start!r}"
            )

    def resolved_step_size(self) -> float:
        """The step actually used per iteration (0 when there is no attack)."""
        if self.iterations == 0 or self.eps == 0:
            return 0.0
        if self.step_size is not None:
            return float(self.step_size)
        if self.variant == "paper":
            return float(self.eps)
        return 2.5 * float(self.eps) / self.iterations

    def resolved_random_start(self) -> float:
        """Half-width of the uniform random start actually used."""
        if self.random_start is not None:
            return float(self.random_start)
        return _KL_RANDOM_START if self.loss == "kl" else 0.0


@dataclass
class AttackResult:
    """Outcome of one batched attack (B agents). Tensors are detached, on the input device.

    ``adv_images`` (B, 3, H, W) in [0, 1]; ``loss_before``/``loss_after`` (B,) the attack loss
    at the clean and adversarial image; ``clean_command``/``adv_command`` (B, 2) as
    (steer, throttle) from the Beta means; ``linf``/``l2`` (B,) norms of the perturbation in
    [0, 1] pixel units; ``iterations`` run; ``step_size`` used; ``variant``, ``loss`` names.
    """

    adv_images: torch.Tensor
    loss_before: torch.Tensor
    loss_after: torch.Tensor
    clean_command: torch.Tensor
    adv_command: torch.Tensor
    linf: torch.Tensor
    l2: torch.Tensor
    iterations: int
    step_size: float
    variant: str
    loss: str


def _check_inputs(
    model: UniversalPolicy,
    images: torch.Tensor,
    numeric: torch.Tensor,
    neigh: torch.Tensor,
    mask: torch.Tensor,
) -> None:
    cfg = model.config
    want = {
        "images": (images, (None, 3, cfg.image_height_px, cfg.image_width_px)),
        "numeric": (numeric, (None, cfg.num_numeric)),
        "neigh": (neigh, (None, cfg.max_neighbours, cfg.feature_dim)),
        "mask": (mask, (None, cfg.max_neighbours)),
    }
    batch = images.shape[0] if isinstance(images, torch.Tensor) and images.dim() > 0 else None
    for name, (tensor, shape) in want.items():
        if not isinstance(tensor, torch.Tensor):
            raise AttackError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
        full = (batch,) + shape[1:]
        if tensor.dim() != len(full) or any(
            w is not None and g != w for g, w in zip(tensor.shape, full)
        ):
            expected = "(" + ", ".join("B" if s is None else str(s) for s in full) + ")"
            raise AttackError(f"{name} must have shape {expected}, got {tuple(tensor.shape)}")
    if batch == 0:
        raise AttackError("images: empty batch (B = 0); pass at least one agent's image")
    if not images.is_floating_point():
        raise AttackError(
            f"images must be float in [0, 1] (agent_node.model.images_to_tensor), "
            f"got {images.dtype}"
        )
    if mask.dtype != torch.bool:
        raise AttackError(f"mask must be a bool tensor, got {mask.dtype}")
    if not bool(torch.isfinite(images).all()) or bool((images < 0).any() | (images > 1).any()):
        raise AttackError("images must be finite and in [0, 1]")


@torch.no_grad()
def _evaluate(
    model: UniversalPolicy,
    images: torch.Tensor,
    numeric: torch.Tensor,
    context: torch.Tensor,
) -> PolicyOutput:
    return model.heads_from_context(model.encode(images, numeric), context)


def start_noise(rows: int, height: int, width: int, seed: int) -> torch.Tensor:
    """The random start :func:`bim_attack` draws for a batch of ``rows`` images (no
    ``row_seeds``): uniform [0, 1) noise ``(rows, 3, height, width)`` from ``seed``."""
    gen = torch.Generator(device="cpu").manual_seed(seed)
    return torch.rand((rows, 3, height, width), generator=gen, dtype=torch.float32)


def _start_noise(clean: torch.Tensor, seed: int, row_seeds: Sequence[int] | None
                 ) -> torch.Tensor:
    """Uniform [0, 1) noise shaped like ``clean``: per row from its own seed, or one draw."""
    if row_seeds is None:
        gen = torch.Generator(device="cpu").manual_seed(seed)
        return torch.rand(clean.shape, generator=gen, dtype=clean.dtype)
    if len(row_seeds) != clean.shape[0]:
        raise AttackError(f"row_seeds: {len(row_seeds)} seeds for a batch of {clean.shape[0]}")
    return torch.stack([
        torch.rand(clean.shape[1:], generator=torch.Generator(device="cpu").manual_seed(int(s)),
                   dtype=clean.dtype) for s in row_seeds])


def bim_attack(
    model: UniversalPolicy,
    images: torch.Tensor,
    numeric: torch.Tensor,
    neigh: torch.Tensor,
    mask: torch.Tensor,
    cfg: AttackConfig | None = None,
    loss_fn: AttackLoss | None = None,
    row_seeds: Sequence[int] | None = None,
    start_noise: torch.Tensor | None = None,
) -> AttackResult:
    """Run FGSM/BIM on a batch of B agents' images; see the module docstring.

    Args:
        model: the policy under attack (white box); put in eval mode for the attack and
            restored to its previous mode afterwards.
        images: (B, 3, H, W) float in [0, 1]; numeric: (B, 5); neigh: (B, K, F);
            mask: (B, K) bool. Only ``images`` is perturbed.
        cfg: attack settings (default :class:`AttackConfig`).
        loss_fn: custom loss ``(out_adv, out_clean) -> (B,)``, overrides ``cfg.loss``.
        row_seeds: one seed per agent for the random start, so an agent's start (and so its
            attack) does not depend on which other agents share the batch; None: one
            generator seeded with ``cfg.seed`` draws the whole batch's start.
        start_noise: (B, 3, H, W) uniform [0, 1) noise of the random start, drawn by the
            caller (:func:`start_noise`); overrides ``row_seeds``. A caller that batches the
            attacks of several episodes passes each episode's own draw, so each attack starts
            where it would alone.
    """
    cfg = cfg if cfg is not None else AttackConfig()
    _check_inputs(model, images, numeric, neigh, mask)
    fn = loss_fn if loss_fn is not None else LOSSES[cfg.loss]
    loss_name = cfg.loss if loss_fn is None else getattr(loss_fn, "__name__", "custom")
    step = cfg.resolved_step_size()
    iterations = cfg.iterations if step > 0 else 0
    was_training = model.training
    model.eval()
    try:
        clean = images.detach()
        numeric = numeric.detach()
        with torch.no_grad():
            # Neighbour features are fixed during the attack: their fused context is computed
            # once instead of 20 times.
            context = model.neighbour_context(neigh.detach(), mask)
        out_clean = _evaluate(model, clean, numeric, context)
        loss_before = _per_agent_loss(fn, out_clean, out_clean, clean.shape[0])

        adv = clean.clone()
        start = cfg.resolved_random_start() if iterations > 0 else 0.0
        if start > 0:
            if start_noise is not None and tuple(start_noise.shape) != tuple(clean.shape):
                raise AttackError(f"start_noise has shape {tuple(start_noise.shape)}, the "
                                  f"images {tuple(clean.shape)}")
            noise = (start_noise if start_noise is not None
                     else _start_noise(clean, cfg.seed, row_seeds))
            adv = _clip(adv + (2.0 * noise.to(clean.device) - 1.0) * start, clean, cfg)

        for _ in range(iterations):
            adv.requires_grad_(True)
            with torch.enable_grad():
                out_adv = model.heads_from_context(model.encode(adv, numeric), context)
                loss = _per_agent_loss(fn, out_adv, out_clean, clean.shape[0])
                # Per-agent losses are independent, so the gradient of their sum gives each
                # agent's own gradient; autograd.grad w.r.t. the images only leaves the
                # parameters' .grad untouched and skips the weight-gradient kernels.
                (grad,) = torch.autograd.grad(loss.sum(), adv)
            adv = _clip(adv.detach() + step * grad.sign(), clean, cfg)

        out_adv = _evaluate(model, adv, numeric, context)
        loss_after = _per_agent_loss(fn, out_adv, out_clean, clean.shape[0])
    finally:
        model.train(was_training)

    delta = (adv - clean).flatten(1)
    clean_steer, clean_throttle = raw_to_command(out_clean.mean())
    adv_steer, adv_throttle = raw_to_command(out_adv.mean())
    result = AttackResult(
        adv_images=adv.detach(),
        loss_before=loss_before.detach(),
        loss_after=loss_after.detach(),
        clean_command=torch.stack((clean_steer, clean_throttle), dim=1).detach(),
        adv_command=torch.stack((adv_steer, adv_throttle), dim=1).detach(),
        linf=delta.abs().amax(dim=1),
        l2=delta.norm(dim=1),
        iterations=iterations,
        step_size=step,
        variant=cfg.variant,
        loss=loss_name,
    )
    _LOG.debug(
        "BIM %s/%s eps=%g it=%d: loss %s -> %s",
        cfg.variant,
        loss_name,
        cfg.eps,
        iterations,
        result.loss_before.tolist(),
        result.loss_after.tolist(),
    )
    return result


def fgsm_attack(model: UniversalPolicy, images: torch.Tensor, numeric: torch.Tensor,
                neigh: torch.Tensor, mask: torch.Tensor, cfg: AttackConfig | None = None,
                loss_fn: AttackLoss | None = None) -> AttackResult:
    """FGSM (eq. 5): one step of size ``cfg.eps`` (``cfg.iterations`` = 0 still means none);
    the arguments are :func:`bim_attack`'s."""
    cfg = cfg if cfg is not None else AttackConfig()
    one = replace(
        cfg,
        iterations=1 if cfg.iterations > 0 else 0,
        step_size=float(cfg.eps) if cfg.eps > 0 else None,
    )
    return bim_attack(model, images, numeric, neigh, mask, one, loss_fn)


def quantize_to_uint8(
    adv_images: torch.Tensor, clean_images: torch.Tensor, eps: float | None = None
) -> torch.Tensor:
    """Adversarial float images (B, 3, H, W) -> uint8 (B, H, W, 3) for publishing.

    The clean image came from uint8, so ``clean * 255`` is integral; the perturbation is
    rounded to whole 1/255 levels and, with ``eps`` (the projected variant's radius), limited
    to ``floor(eps * 255)`` levels so the eps bound survives quantisation.
    """
    base = torch.round(clean_images.detach() * 255.0)
    levels = torch.round((adv_images.detach() - clean_images.detach()) * 255.0)
    if eps is not None:
        limit = math.floor(eps * 255.0 + 1e-6)
        levels = levels.clamp(-limit, limit)
    out = (base + levels).clamp(0, 255).to(torch.uint8)
    return out.permute(0, 2, 3, 1).contiguous()


def _clip(adv: torch.Tensor, clean: torch.Tensor, cfg: AttackConfig) -> torch.Tensor:
    if cfg.variant == "projected":
        adv = torch.max(torch.min(adv, clean + cfg.eps), clean - cfg.eps)
    return adv.clamp(0.0, 1.0)


def _per_agent_loss(
    fn: AttackLoss, out_adv: PolicyOutput, out_clean: PolicyOutput, batch: int
) -> torch.Tensor:
    loss = fn(out_adv, out_clean)
    if not isinstance(loss, torch.Tensor) or tuple(loss.shape) != (batch,):
        shape = tuple(loss.shape) if isinstance(loss, torch.Tensor) else type(loss).__name__
        raise AttackError(
            f"attack loss must return one value per agent, shape ({batch},), got {shape}"
        )
    return loss
