"""The attacker's features mode (``channel:=features``): the pure core of the V2V man in the
middle (issue 31; the attack itself is :func:`attacker_node.v2v.v2v_attack`).

Per tick (keyed by the header stamp) the :class:`FeatureGate` collects every vehicle's
features message. Once all ``num_agents`` are in (or ``gather_s`` after the tick's first one:
then the tick is relayed as it came, counted ``incomplete``), :func:`attack_tick` builds
each receiver's neighbour slots exactly as an agent does (the nearest live neighbours first,
done ones left out, at most K) and perturbs what the targets send; every message then goes
out on ``/vehicle_k/features_attacked``, untargeted ones unchanged.

Pure (numpy, torch; no rclpy).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from agent_node.model import UniversalPolicy
from attacker_node.v2v import FeatureSpread, V2VAttackConfig, v2v_attack

__all__ = ["FeatureGate", "Heard", "attack_tick", "neighbour_rows"]


@dataclass(frozen=True)
class Heard:
    """One vehicle's features message of a tick, as the attack needs it."""

    vehicle_id: int
    xy: tuple[float, float]
    done: bool
    features: npt.NDArray[np.float32] | None  # None: unusable (wrong length, not finite)


def neighbour_rows(own: int, heard: Sequence[Heard], k_slots: int) -> list[int]:
    """Rows of ``heard`` in ``own``'s neighbour slots: live, usable, nearest first (a stable
    sort by distance, as :func:`agent_node.model.order_neighbours`), at most ``k_slots``."""
    ox, oy = heard[own].xy
    live = [(math.hypot(h.xy[0] - ox, h.xy[1] - oy), row) for row, h in enumerate(heard)
            if row != own and not h.done and h.features is not None]
    live.sort(key=lambda item: item[0])
    return [row for _, row in live[:k_slots]]


def attack_tick(model: UniversalPolicy, heard: Sequence[Heard], targets: Sequence[int],
                spread: FeatureSpread, cfg: V2VAttackConfig
                ) -> dict[int, npt.NDArray[np.float32]]:
    """The targets' attacked features (vehicle id -> (F,)) for one complete tick.

    A target that is done or sent unusable features is left as it came (not in the result).
    Receivers act on their own features as sent (rows of ``heard``)."""
    feat = model.config.feature_dim
    k_slots = model.config.max_neighbours
    n = len(heard)
    shared = torch.zeros(n, feat)
    for row, h in enumerate(heard):
        if h.features is not None:
            shared[row] = torch.from_numpy(np.asarray(h.features, np.float32))
    idx = torch.zeros(n, k_slots, dtype=torch.long)
    mask = torch.zeros(n, k_slots, dtype=torch.bool)
    for row, h in enumerate(heard):
        if h.done or h.features is None:
            continue  # a done vehicle does not act: it hears nothing
        for slot, other in enumerate(neighbour_rows(row, heard, k_slots)):
            idx[row, slot], mask[row, slot] = other, True
    senders = [row for row, h in enumerate(heard)
               if h.vehicle_id in targets and not h.done and h.features is not None]
    if not senders:
        return {}
    res = v2v_attack(model, shared, shared, idx, mask, senders, spread, cfg)
    return {heard[row].vehicle_id: res.shared[row].numpy().astype(np.float32)
            for row in senders}


@dataclass
class FeatureGate:
    """Collects one features message per vehicle and tick; says when a tick is complete.

    ``add`` returns the tick's messages (vehicle id order) once every vehicle sent one;
    ``overdue(now)`` those of ticks still incomplete ``gather_s`` after their first message
    (relayed as they came). A second message of a vehicle for a tick is not kept (returned
    by ``add`` as a duplicate, relayed on its own)."""

    num_agents: int
    gather_s: float
    keep_ticks: int = 16
    _ticks: dict[int, dict[int, Any]] = field(default_factory=dict)
    _first: dict[int, float] = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=lambda: {
        "messages": 0, "ticks": 0, "incomplete": 0, "duplicates": 0})

    def add(self, vehicle_id: int, key: int, msg: Any, now_s: float
            ) -> tuple[list[tuple[int, Any]] | None, bool]:
        """Keep ``msg``; return (the complete tick's messages or None, duplicate?)."""
        self.counters["messages"] += 1
        tick = self._ticks.setdefault(key, {})
        self._first.setdefault(key, now_s)
        if vehicle_id in tick:
            self.counters["duplicates"] += 1
            return None, True
        tick[vehicle_id] = msg
        if len(tick) == self.num_agents:
            self.counters["ticks"] += 1
            return self._pop(key), False
        self._forget_old()
        return None, False

    def overdue(self, now_s: float) -> list[list[tuple[int, Any]]]:
        """Ticks incomplete ``gather_s`` after their first message, oldest first."""
        late = sorted(k for k, t in self._first.items() if now_s - t >= self.gather_s)
        self.counters["incomplete"] += len(late)
        return [self._pop(k) for k in late]

    def flush(self) -> list[list[tuple[int, Any]]]:
        """Every tick still held (at shutdown), oldest first."""
        keys = sorted(self._ticks)
        self.counters["incomplete"] += len(keys)
        return [self._pop(k) for k in keys]

    def _pop(self, key: int) -> list[tuple[int, Any]]:
        self._first.pop(key, None)
        return sorted(self._ticks.pop(key, {}).items())

    def _forget_old(self) -> None:
        # a flood of stamps cannot grow the store: the oldest ticks are relayed by overdue()
        # in time; beyond keep_ticks they are dropped from the wait (their first come first)
        if len(self._ticks) > self.keep_ticks:
            self._first[min(self._ticks)] = -math.inf
