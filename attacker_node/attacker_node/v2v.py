"""White-box PGD on the V2V feature channel: what a sender's neighbours hear (issue 31).

The agents share their high-level features (``agent_node.model.UniversalPolicy.encode``, in
(-1, 1) after tanh) on ``/vehicle_k/features``. A man in the middle of that topic changes the
features sender k broadcasts; every receiver hears the same changed message (one topic, one
message per tick), while sender k itself still acts on its own clean features.

Budget: an L-inf ball whose radius is measured in units of each feature dimension's clean
spread: ``|delta_d| <= eps * spread_d``, where ``spread_d`` is the standard deviation of
dimension d over clean episodes of the attacked checkpoint (:class:`FeatureSpread`, measured
once and stored with the attack settings). A dimension that never varies on clean driving
gets no budget (any change there would be visible at once). The perturbed features are also
kept inside the encoder's range [-1, 1], so a receiver cannot tell them from an encoding.

Loss: the camera attack's (``attacker_node.bim.LOSSES``: ``intent``, ``eq7``, ``kl``),
summed over the receivers that hear the attacked sender(s) this tick, ascended by PGD with
step ``2.5 * eps / iterations`` spread units (Madry et al.'s rule, as the projected BIM) and
projection onto the budget after each step. ``kl`` starts from a small uniform random point
(its gradient is exactly zero at the clean features), seeded per sender.

Pure (torch; no ROS).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from agent_node.model import PolicyOutput, UniversalPolicy
from attacker_node.bim import LOSSES, AttackLoss
from attacker_node.errors import AttackError

__all__ = ["DEFAULT_V2V_EPS", "FeatureSpread", "V2VAttackConfig", "V2VResult", "receivers_of",
           "v2v_attack"]

#: default budget: half a clean standard deviation per feature dimension
DEFAULT_V2V_EPS = 0.5
#: the encoder's output range (tanh): attacked features stay inside it
FEATURE_RANGE = (-1.0, 1.0)
_KL_RANDOM_START = 1e-2  # spread units; the kl loss's gradient vanishes at the clean point


@dataclass(frozen=True)
class V2VAttackConfig:
    """PGD settings of the feature-channel attack (units: each dimension's clean spread).

    Fields:
        eps: L-inf radius in spread units (``--v2v-eps``); 0 means no attack.
        iterations: PGD steps; 0 means no attack.
        loss: a name of ``attacker_node.bim.LOSSES``.
        step_size: per-step change in spread units; None: ``2.5 * eps / iterations``.
        random_start: half-width of the uniform random start in spread units; None: 1e-2
            for ``kl``, else 0.
        seed: seed of the random start (each sender's start is drawn from ``seed`` and its
            row, so it does not depend on the other senders).
    """

    eps: float = DEFAULT_V2V_EPS
    iterations: int = 10
    loss: str = "intent"
    step_size: float | None = None
    random_start: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        def finite_at_least(value: Any, low: float) -> bool:
            return (isinstance(value, (int, float)) and not isinstance(value, bool)
                    and math.isfinite(value) and value >= low)

        if not finite_at_least(self.eps, 0.0):
            raise AttackError(f"v2v eps must be a finite number >= 0, got {self.eps!r}")
        if not isinstance(self.iterations, int) or isinstance(self.iterations, bool) \
                or self.iterations < 0:
            raise AttackError(f"v2v iterations must be an int >= 0, got {self.iterations!r}")
        if self.loss not in LOSSES:
            raise AttackError(f"v2v loss {self.loss!r} is unknown; use one of {sorted(LOSSES)}")
        if self.step_size is not None and not (finite_at_least(self.step_size, 0.0)
                                               and self.step_size > 0):
            raise AttackError(f"v2v step_size must be > 0 or None, got {self.step_size!r}")
        if self.random_start is not None and not finite_at_least(self.random_start, 0.0):
            raise AttackError(
                f"v2v random_start must be >= 0 or None, got {self.random_start!r}")

    @property
    def active(self) -> bool:
        """Whether the settings change anything."""
        return self.eps > 0 and self.iterations > 0

    def resolved_step_size(self) -> float:
        """The step used per iteration, in spread units (0 without an attack)."""
        if not self.active:
            return 0.0
        if self.step_size is not None:
            return float(self.step_size)
        return 2.5 * float(self.eps) / self.iterations

    def resolved_random_start(self) -> float:
        """Half-width of the random start actually used, in spread units."""
        if self.random_start is not None:
            return float(self.random_start)
        return _KL_RANDOM_START if self.loss == "kl" else 0.0


@dataclass(frozen=True)
class FeatureSpread:
    """Per-dimension clean spread of one checkpoint's shared features: the budget's unit.

    ``spread`` (F,) is the standard deviation of every feature dimension over ``ticks`` agent
    features of ``episodes`` clean episodes starting at env seed ``seed``, of the checkpoint
    ``checkpoint_id``.
    """

    checkpoint_id: str
    spread: tuple[float, ...]
    episodes: int
    seed: int
    ticks: int

    @classmethod
    def measure(cls, checkpoint_id: str, features: npt.ArrayLike, episodes: int,
                seed: int) -> FeatureSpread:
        """The spread of ``features`` (T, F): clean features as shared, one row per agent and
        tick."""
        arr = np.asarray(features, np.float64)
        if arr.ndim != 2 or arr.shape[0] < 2:
            raise AttackError(f"feature spread needs at least 2 feature rows (T, F), got shape "
                              f"{arr.shape}")
        if not np.isfinite(arr).all():
            raise AttackError("feature spread: the clean features are not all finite")
        return cls(checkpoint_id, tuple(float(s) for s in arr.std(axis=0)), int(episodes),
                   int(seed), int(arr.shape[0]))

    def tensor(self) -> torch.Tensor:
        """``spread`` as a float32 tensor (F,)."""
        return torch.tensor(self.spread, dtype=torch.float32)

    def digest(self) -> str:
        """A short hash of the spread values (names the budget in evaluation records)."""
        blob = json.dumps([round(s, 9) for s in self.spread]).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the spread as JSON (what ``spread_file`` / ``--v2v-spread`` read)."""
        Path(path).write_text(json.dumps(self.to_json(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> FeatureSpread:
        """Read a spread file; a missing or damaged file is named as such."""
        p = Path(path)
        if not p.is_file():
            raise AttackError(f"feature spread file {p} does not exist")
        try:
            d = json.loads(p.read_text())
            out = cls(str(d["checkpoint_id"]), tuple(float(s) for s in d["spread"]),
                      int(d["episodes"]), int(d["seed"]), int(d["ticks"]))
        except (ValueError, KeyError, TypeError) as exc:
            raise AttackError(f"feature spread file {p} is damaged "
                              f"({type(exc).__name__}: {exc})") from None
        if not out.spread or not all(math.isfinite(s) and s >= 0 for s in out.spread):
            raise AttackError(f"feature spread file {p} is damaged (spread values must be "
                              "finite and >= 0)")
        return out


@dataclass
class V2VResult:
    """Outcome of one feature-channel attack on one tick.

    ``shared`` (N, F): every agent's features as its neighbours hear them (the senders'
    perturbed, the rest as given). ``receivers``: the rows whose heads heard an attacked
    sender; ``loss_before``/``loss_after`` (R,) their attack loss at the given and at the
    attacked features; ``linf_units`` (S,) each sender's largest change in spread units.
    """

    shared: torch.Tensor
    receivers: list[int]
    loss_before: torch.Tensor
    loss_after: torch.Tensor
    linf_units: torch.Tensor


def receivers_of(senders: Sequence[int], idx: torch.Tensor, mask: torch.Tensor) -> list[int]:
    """Rows whose live neighbour slots (``idx`` (N, K), ``mask`` (N, K)) hold a sender."""
    if not senders:
        return []
    hears = torch.isin(idx, torch.tensor(list(senders), dtype=idx.dtype)) & mask
    return [int(j) for j in torch.nonzero(hears.any(dim=1)).flatten()]


def _loss(fn: AttackLoss, out: PolicyOutput, clean: PolicyOutput, batch: int) -> torch.Tensor:
    loss = fn(out, clean)
    if not isinstance(loss, torch.Tensor) or tuple(loss.shape) != (batch,):
        raise AttackError(f"attack loss must return one value per receiver, shape ({batch},)")
    return loss


def v2v_attack(model: UniversalPolicy, own: torch.Tensor, shared: torch.Tensor,
               idx: torch.Tensor, mask: torch.Tensor, senders: Sequence[int],
               spread: FeatureSpread | torch.Tensor, cfg: V2VAttackConfig | None = None,
               loss_fn: AttackLoss | None = None) -> V2VResult:
    """PGD on the features the ``senders`` (rows) broadcast; see the module docstring.

    Args:
        model: the policy every agent runs (white box).
        own: (N, F) the features each agent acts on itself (fixed).
        shared: (N, F) the features each agent broadcasts before the attack.
        idx, mask: (N, K) each agent's neighbour slots (rows of ``shared``) and which are live.
        senders: rows whose outgoing features are attacked.
        spread: the budget's unit per dimension, (F,).
    """
    cfg = cfg if cfg is not None else V2VAttackConfig()
    fn = loss_fn if loss_fn is not None else LOSSES[cfg.loss]
    unit = spread.tensor() if isinstance(spread, FeatureSpread) else spread.float()
    feat = model.config.feature_dim
    if tuple(unit.shape) != (feat,):
        raise AttackError(f"feature spread has {tuple(unit.shape)} values, the model shares "
                          f"{feat} features")
    if own.shape != shared.shape or own.dim() != 2 or own.shape[1] != feat:
        raise AttackError(f"own and shared features must both be (N, {feat}), got "
                          f"{tuple(own.shape)} and {tuple(shared.shape)}")
    n = shared.shape[0]
    bad = [s for s in senders if not 0 <= int(s) < n]
    if bad:
        raise AttackError(f"v2v senders {bad} are not rows of the {n} agents")
    rows = sorted({int(s) for s in senders})
    own, shared = own.detach(), shared.detach()
    recv = receivers_of(rows, idx, mask)
    if not rows or not recv or not cfg.active:
        empty = torch.zeros(0)
        return V2VResult(shared.clone(), recv, empty, empty, torch.zeros(len(rows)))
    r = torch.tensor(recv, dtype=torch.long)
    s = torch.tensor(rows, dtype=torch.long)
    budget = cfg.eps * unit  # (F,)
    low, high = FEATURE_RANGE

    def heard(delta: torch.Tensor) -> torch.Tensor:
        out = shared.clone()
        out[s] = (shared[s] + delta).clamp(low, high)
        return out

    def project(delta: torch.Tensor) -> torch.Tensor:
        delta = torch.max(torch.min(delta, budget), -budget)
        # inside the encoder's range as well: the change actually heard
        return (shared[s] + delta).clamp(low, high) - shared[s]

    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            out_clean = model.heads(own[r], shared[idx[r]], mask[r])
        loss_before = _loss(fn, out_clean, out_clean, len(recv))
        delta = torch.zeros(len(rows), feat)
        start = cfg.resolved_random_start()
        if start > 0:
            noise = torch.stack([
                torch.rand(feat, generator=torch.Generator().manual_seed(cfg.seed * 1000 + k))
                for k in rows])
            delta = project((2.0 * noise - 1.0) * start * unit)
        step = cfg.resolved_step_size() * unit
        for _ in range(cfg.iterations):
            delta.requires_grad_(True)
            with torch.enable_grad():
                feats = heard(delta)
                out = model.heads(own[r], feats[idx[r]], mask[r])
                loss = _loss(fn, out, out_clean, len(recv))
                (grad,) = torch.autograd.grad(loss.sum(), delta)
            delta = project(delta.detach() + step * grad.sign())
        final = heard(delta)
        with torch.no_grad():
            out_adv = model.heads(own[r], final[idx[r]], mask[r])
        loss_after = _loss(fn, out_adv, out_clean, len(recv))
    finally:
        model.train(was_training)
    safe = torch.where(unit > 0, unit, torch.ones_like(unit))
    units = torch.where(unit > 0, delta.abs() / safe, torch.zeros_like(delta))
    return V2VResult(final.detach(), recv, loss_before.detach(), loss_after.detach(),
                     units.amax(dim=1).detach())
