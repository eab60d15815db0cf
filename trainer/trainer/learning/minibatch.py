"""A minibatch of whole ticks, the policy's forward pass on it, and the running statistics of an
update: what :func:`trainer.learning.ppo.ppo_update` and the methods' loss terms
(:mod:`trainer.learning.methods`) share.

A :class:`Minibatch` is a view of a :class:`trainer.learning.ppo.Batch` at some tick indices,
flattened to agent rows (``m`` ticks x ``N`` agents -> ``m*N`` rows) where the losses read
rows; the neighbour slots keep their ``(m, N, K)`` shape (the forward pass gathers each
agent's neighbours from the same tick). :class:`Step` is one minibatch step's state as a
method's term needs it: the model, the settings, the minibatch, its clean policy outputs, the
multipliers and the random stream.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import torch

from agent_node.model import PolicyOutput, UniversalPolicy, images_to_tensor
from trainer.learning.config import TrainConfig
from trainer.learning.distributed import Dist

if TYPE_CHECKING:
    from trainer.learning.ppo import Batch, Multipliers

__all__ = ["Minibatch", "StatLog", "Step", "forward_frames", "frames_to_tensor"]


def frames_to_tensor(images: npt.NDArray[np.uint8]) -> torch.Tensor:
    """uint8 ``(m, N, H, W, 3)`` -> float ``(m*N, 3, H, W)`` in [0, 1]."""
    return images_to_tensor(images.reshape(-1, *images.shape[2:]))


def forward_frames(
    model: UniversalPolicy,
    images: torch.Tensor,
    numeric: torch.Tensor,
    neigh_idx: torch.Tensor,
    neigh_mask: torch.Tensor,
    detach_neighbours: bool = False,
) -> tuple[PolicyOutput, torch.Tensor]:
    """Policy outputs of all agents of ``m`` frames: encode every image, then the heads.

    ``images (m*N, 3, H, W)`` float, ``numeric (m*N, 5)``, ``neigh_idx / neigh_mask (m, N, K)``.
    Each agent's neighbour slots are gathered from the same frame's freshly encoded features.
    Returns the flattened ``PolicyOutput`` (m*N) and the features ``(m, N, F)``.
    """
    m, n, k = neigh_idx.shape
    feats = model.encode(images, numeric).view(m, n, -1)
    neigh = feats[torch.arange(m)[:, None, None], neigh_idx]  # (m, N, K, F)
    if detach_neighbours:
        neigh = neigh.detach()
    out = model.heads(
        feats.reshape(m * n, -1), neigh.reshape(m * n, k, -1), neigh_mask.reshape(m * n, k)
    )
    return out, feats


@dataclass(frozen=True)
class Minibatch:
    """The ticks ``inds`` of a batch: images as float rows, every per-agent field as rows."""

    inds: torch.Tensor  # (m,) tick indices into the batch
    images: torch.Tensor  # (m*N, 3, H, W) in [0, 1]
    numeric: torch.Tensor  # (m*N, 5)
    neigh_idx: torch.Tensor  # (m, N, K)
    neigh_mask: torch.Tensor  # (m, N, K)
    valid: torch.Tensor  # (m*N,) bool
    actions: torch.Tensor  # (m*N, 2)
    logprobs: torch.Tensor  # (m*N,)
    values: torch.Tensor  # (m*N,)
    advantages: torch.Tensor  # (m*N,)
    returns: torch.Tensor  # (m*N,)
    safety_advantages: torch.Tensor  # (m*N,)
    safety_returns: torch.Tensor  # (m*N,)
    cbf: torch.Tensor  # (m*N,)
    cbf_valid: torch.Tensor  # (m*N,) bool
    #: the batch, for the stored adversarial frames of these ticks (R-CCMARL "stored")
    batch: Batch = field(repr=False)

    @classmethod
    def of(cls, batch: Batch, inds: torch.Tensor) -> Minibatch:
        """The view of ``batch`` at tick indices ``inds``."""
        def rows(t: torch.Tensor) -> torch.Tensor:
            return t[inds].reshape(-1)

        return cls(
            inds=inds, images=frames_to_tensor(batch.images[inds.numpy()]),
            numeric=batch.numeric[inds].reshape(-1, batch.numeric.shape[-1]),
            neigh_idx=batch.neigh_idx[inds], neigh_mask=batch.neigh_mask[inds],
            valid=rows(batch.valid), actions=batch.actions[inds].reshape(-1, 2),
            logprobs=rows(batch.logprobs), values=rows(batch.values),
            advantages=rows(batch.advantages), returns=rows(batch.returns),
            safety_advantages=rows(batch.safety_advantages),
            safety_returns=rows(batch.safety_returns), cbf=rows(batch.cbf),
            cbf_valid=rows(batch.cbf_valid), batch=batch,
        )

    @property
    def num_ticks(self) -> int:
        """Ticks ``m`` in the minibatch."""
        return int(self.neigh_idx.shape[0])

    @property
    def num_agents(self) -> int:
        """Agents ``N`` of each tick."""
        return int(self.neigh_idx.shape[1])

    def rows_of(self, ticks: torch.Tensor) -> torch.Tensor:
        """The agent rows of the minibatch's ``ticks`` (every agent of each, in order)."""
        return (ticks[:, None] * self.num_agents + torch.arange(self.num_agents)).reshape(-1)

    def adv_mask(self) -> torch.Tensor:
        """(m,) bool: the ticks with a stored adversary."""
        assert self.batch.adv_mask is not None
        return self.batch.adv_mask[self.inds]

    def stored_adversaries(self, ticks: torch.Tensor) -> torch.Tensor:
        """The stored adversarial frames of the minibatch's ``ticks`` as float rows."""
        assert self.batch.adv_images is not None
        return frames_to_tensor(self.batch.adv_images[self.inds[ticks].numpy()])


class StatLog:
    """Running means of an update's scalars, by name."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def __call__(self, name: str, value: torch.Tensor | float) -> None:
        self.sums[name] = self.sums.get(name, 0.0) + float(
            value.detach() if isinstance(value, torch.Tensor) else value)
        self.counts[name] = self.counts.get(name, 0) + 1

    def means(self) -> dict[str, float]:
        """Each scalar's mean over its logged values."""
        return {name: total / max(self.counts[name], 1) for name, total in self.sums.items()}


@dataclass
class Step:
    """One minibatch step as a method's loss term sees it."""

    model: UniversalPolicy
    cfg: TrainConfig
    mb: Minibatch
    out: PolicyOutput  # the policy on the clean minibatch (with gradients)
    multipliers: Multipliers
    generator: torch.Generator  # the update's random stream (shuffles, attack starts)
    world: Dist
    eps: float  # the training attacks' budget this iteration
    log: StatLog

    def policy(self, ticks: torch.Tensor | None = None) -> Callable[[torch.Tensor], PolicyOutput]:
        """``images -> PolicyOutput`` of the minibatch's state (of all its ticks, or of the
        minibatch's ``ticks``) with its images replaced by the argument."""
        mb = self.mb
        if ticks is None:
            numeric, idx, mask = mb.numeric, mb.neigh_idx, mb.neigh_mask
        else:
            numeric = mb.numeric[mb.rows_of(ticks)]
            idx, mask = mb.neigh_idx[ticks], mb.neigh_mask[ticks]

        def policy_fn(x: torch.Tensor) -> PolicyOutput:
            return forward_frames(self.model, x, numeric, idx, mask)[0]

        return policy_fn
