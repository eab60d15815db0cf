"""Data-parallel training and evaluation on ``torch.distributed`` (DD-PPO style).

``torchrun --nproc-per-node N -m trainer.train ...`` (or ``trainer.reporting.evaluate``) starts N
processes; each finds its rank and the world size in the environment torchrun sets
(``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``) and joins one gloo process group
(the trainer's tensors live on the CPU; gloo also runs beside GPUs). Every rank collects its
own rollouts with its own simulator and attacker, computes the PPO gradients on them, and the
gradients are summed over the ranks, so the policy stays identical everywhere (Wijmans et al.,
DD-PPO). No process group, no reduction: a plain ``python -m trainer.train`` is the
single-process path, untouched.

The network rule: rendezvous and gloo are bound to loopback unless the user says otherwise
(:func:`init_from_env` sets ``MASTER_ADDR=127.0.0.1`` and ``GLOO_SOCKET_IFNAME=lo`` when they
are unset); for several hosts set ``MASTER_ADDR``/``--rdzv-endpoint`` and
``GLOO_SOCKET_IFNAME`` to the cluster's interface (docs/training.md).
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from trainer.errors import TrainerError
from trainer.learning import losses

__all__ = ["Dist", "SINGLE", "init_from_env"]


@dataclass(frozen=True)
class Dist:
    """This process's place in the world: rank, world size, and the reductions it needs.

    With ``world_size == 1`` every reduction returns its input unchanged (and no process group
    exists), so code written against :class:`Dist` runs the single-process path bit for bit.
    """

    rank: int = 0
    world_size: int = 1

    @property
    def active(self) -> bool:
        """Whether there is more than one rank (a process group to talk to)."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0 writes checkpoints, logs and result files."""
        return self.rank == 0

    def sum_(self, tensor: torch.Tensor) -> torch.Tensor:
        """In-place sum over the ranks (returns ``tensor``)."""
        if self.active:
            dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
        return tensor

    def sum_float(self, value: float) -> float:
        """A Python float summed over the ranks (float64 on the wire)."""
        if not self.active:
            return value
        t = torch.tensor([value], dtype=torch.float64)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return float(t.item())

    def mean_float(self, local_mean: float, local_count: float) -> float:
        """The mean over every rank's samples from each rank's mean and count (the local mean
        on one rank)."""
        if not self.active:
            return local_mean
        t = torch.tensor([local_mean * local_count, local_count], dtype=torch.float64)
        self.sum_(t)
        return float(t[0] / t[1].clamp_min(1.0))

    def normalise(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """:func:`trainer.learning.losses.normalise` with the mean and std of every rank's
        selected entries."""
        if not self.active:
            return losses.normalise(x, mask)
        sel = x[mask].double()
        stats = torch.stack((torch.tensor(float(sel.numel()), dtype=torch.float64), sel.sum(),
                             (sel * sel).sum()))
        self.sum_(stats)
        n = float(stats[0])
        if n == 0:
            return x
        mean = stats[1] / n
        if n == 1:
            return x - mean.to(x.dtype)
        std = torch.sqrt((stats[2] / n - mean * mean).clamp_min(0.0))
        return (x - mean.to(x.dtype)) / (std.to(x.dtype) + 1e-8)

    def sum_grads_(self, params: list[torch.nn.Parameter]) -> None:
        """Sum every parameter's gradient over the ranks, one flat all-reduce (None = 0)."""
        if not self.active:
            return
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        offset = 0
        for p, g in zip(params, grads, strict=True):
            n = g.numel()
            p.grad = flat[offset : offset + n].view_as(p).clone()
            offset += n

    def gather(self, obj: Any) -> list[Any]:
        """Every rank's ``obj`` in rank order (a one-element list on one rank)."""
        if not self.active:
            return [obj]
        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def broadcast_module_(self, module: torch.nn.Module) -> None:
        """Copy rank 0's parameters and buffers to every rank."""
        if not self.active:
            return
        for t in (*module.parameters(), *module.buffers()):
            dist.broadcast(t.data, src=0)

    def barrier(self) -> None:
        """Wait for every rank."""
        if self.active:
            dist.barrier()

    def close(self) -> None:
        """Leave the process group (if there is one)."""
        if self.active and dist.is_initialized():
            dist.destroy_process_group()


#: The single-process world.
SINGLE = Dist()


def init_from_env(timeout_s: float | None = None) -> Dist:
    """Join the process group torchrun describes in the environment, or return :data:`SINGLE`.

    Raises :class:`TrainerError` with one line for an inconsistent world (a non-integer or
    out-of-range ``RANK``/``WORLD_SIZE``) or a rendezvous that cannot be reached in
    ``timeout_s`` (default ``RCCMARL_DIST_TIMEOUT_S`` from the environment, else 1800 s: a rank
    waits that long for the others, e.g. while rank 0 writes a checkpoint).
    """
    if timeout_s is None:
        try:
            timeout_s = float(os.environ.get("RCCMARL_DIST_TIMEOUT_S", "1800"))
        except ValueError:
            raise TrainerError("RCCMARL_DIST_TIMEOUT_S must be a number of seconds") from None
    raw_world, raw_rank = os.environ.get("WORLD_SIZE"), os.environ.get("RANK")
    if raw_world is None and raw_rank is None:
        return SINGLE
    try:
        world = int(raw_world or "")
        rank = int(raw_rank or "")
    except ValueError:
        raise TrainerError(
            f"bad distributed environment: WORLD_SIZE={raw_world!r}, RANK={raw_rank!r} must "
            "be integers (start the command with torchrun)"
        ) from None
    if world < 1 or not 0 <= rank < world:
        raise TrainerError(
            f"bad distributed environment: RANK={rank} is not in 0..WORLD_SIZE-1 "
            f"(WORLD_SIZE={world})"
        )
    if world == 1:
        return SINGLE
    os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    if "MASTER_PORT" not in os.environ:
        raise TrainerError("bad distributed environment: MASTER_PORT is not set (use torchrun)")
    backend = "gloo"
    try:
        dist.init_process_group(backend=backend, rank=rank, world_size=world,
                                timeout=datetime.timedelta(seconds=timeout_s))
    except (RuntimeError, ValueError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise TrainerError(
            f"cannot join the process group at {os.environ['MASTER_ADDR']}:"
            f"{os.environ['MASTER_PORT']} (rank {rank} of {world}, {backend}): {first}"
        ) from None
    return Dist(rank=rank, world_size=world)
