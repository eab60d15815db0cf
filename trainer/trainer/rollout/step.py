"""One in-process multi-agent tick, shared by the collector, the evaluation and behaviour cloning.

A tick of the in-process environment (``sim_node.core.env``) for the shared policy: the
observations of every vehicle stacked in vehicle-id order (:func:`observe`), the policy's
step on them (:func:`policy_step`: encode every agent, the nearest live neighbours' features,
the heads), the live vehicles' commands (:func:`commands`) and a step-info field in the same
vehicle order (:func:`in_vehicle_order`). Each caller keeps only its own part: the collector
samples actions and stores rows, the evaluation attacks the encoded features through the
``features`` hook of :func:`policy_step` and scores the episode, behaviour cloning labels the
states with the autopilot.

Pure (numpy, torch; no ROS).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from agent_node.model import PolicyOutput, UniversalPolicy, images_to_tensor

__all__ = ["FeaturesHook", "PolicyStep", "SharedHook", "TickView", "attacked_features",
           "commands", "in_vehicle_order", "neighbour_slots", "observe", "policy_step",
           "vehicle_order"]


def neighbour_slots(
    positions: npt.NDArray[np.floating], alive: npt.NDArray[np.bool_], max_neighbours: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Batched :func:`agent_node.model.order_neighbours`: slots nearest first, done masked.

    ``positions (M, N, 2)``, ``alive (M, N)`` -> ``idx (M, N, K)``, ``mask (M, N, K)``. Agent
    ``n``'s slots hold the other alive agents of the same tick sorted by distance (a stable
    sort, so ties keep vehicle order as ``order_neighbours`` does); missing slots are masked.
    """
    m, n = alive.shape
    pos = positions.astype(np.float64)
    dist = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)  # (M, N, N)
    dist = np.where(alive[:, None, :], dist, np.inf)
    dist[:, np.arange(n), np.arange(n)] = np.inf
    order = np.argsort(dist, axis=-1, kind="stable")
    k_have = min(max_neighbours, max(n - 1, 0))
    idx = np.zeros((m, n, max_neighbours), dtype=np.int64)
    mask = np.zeros((m, n, max_neighbours), dtype=np.bool_)
    if k_have > 0:
        idx[:, :, :k_have] = order[:, :, :k_have]
        mask[:, :, :k_have] = np.isfinite(np.take_along_axis(dist, order[:, :, :k_have], -1))
    return idx, mask


@dataclass(frozen=True)
class TickView:
    """The observations of one tick, stacked in the order of ``vids``."""

    vids: list[int]
    images: npt.NDArray[np.uint8]  # (N, H, W, 3)
    numeric: npt.NDArray[np.float32]  # (N, 5)
    positions: npt.NDArray[np.float32]  # (N, 2)
    yaw_rad: npt.NDArray[np.float64]  # (N,)
    alive: npt.NDArray[np.bool_]  # (N,) not done


def observe(obs: Mapping[int, Any], vids: Sequence[int] | None = None) -> TickView:
    """Stack the env's per-vehicle observations (``vids`` default: the sorted ids)."""
    order = sorted(obs) if vids is None else list(vids)
    return TickView(
        vids=order,
        images=np.stack([obs[v].image for v in order]),
        numeric=np.stack([obs[v].features for v in order]).astype(np.float32),
        positions=np.array([[obs[v].x_m, obs[v].y_m] for v in order], np.float32),
        yaw_rad=np.array([obs[v].yaw_rad for v in order], np.float64),
        alive=np.array([not obs[v].done for v in order], bool),
    )


@dataclass
class PolicyStep:
    """What the shared policy computed for one tick (no gradients)."""

    out: PolicyOutput  # the heads on ``features`` (the features actually shared)
    x: torch.Tensor  # (N, 3, H, W) float images
    numeric: torch.Tensor  # (N, 5)
    clean_features: torch.Tensor  # (N, F) encoded from the observed images
    features: torch.Tensor  # (N, F) as used: clean, or what the ``features`` hook made
    idx: torch.Tensor  # (N, K) neighbour slots (nearest live first)
    mask: torch.Tensor  # (N, K) True = a live neighbour in the slot
    #: (N, F) what the neighbours heard of each agent's features: ``features``, or what the
    #: ``shared`` hook made of them (a V2V attack on the channel); None means ``features``
    shared: torch.Tensor | None = None

    @property
    def heard(self) -> torch.Tensor:
        """(N, F) each agent's features as its neighbours heard them."""
        return self.features if self.shared is None else self.shared

    @property
    def neighbours(self) -> torch.Tensor:
        """(N, K, F) the neighbours' features each agent's heads saw."""
        return self.heard[self.idx]


#: ``features(x, numeric, clean_features, idx, mask) -> features``: e.g. an attack that
#: replaces some agents' features with those of their attacked images
FeaturesHook = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
                        torch.Tensor]
#: ``shared(features, idx, mask) -> heard``: what the neighbours hear of each agent's
#: features (an attack on the V2V channel; each agent itself still acts on ``features``)
SharedHook = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def policy_step(model: UniversalPolicy, tick: TickView,
                features: FeaturesHook | None = None,
                shared: SharedHook | None = None) -> PolicyStep:
    """Encode every agent, give each its nearest live neighbours' features, run the heads.

    ``features`` may change the encoded features before they are shared (an attack: the
    attacked agent both acts on and broadcasts the features of its attacked image).
    ``shared`` may then change what the neighbours hear of them (an attack on the channel).
    """
    with torch.no_grad():
        x = images_to_tensor(tick.images)
        num = torch.from_numpy(tick.numeric)
        clean = model.encode(x, num)
        idx, mask = neighbour_slots(tick.positions[None], tick.alive[None],
                                    model.config.max_neighbours)
        idx_t, mask_t = torch.from_numpy(idx[0]), torch.from_numpy(mask[0])
    used = clean if features is None else features(x, num, clean, idx_t, mask_t)
    heard = None if shared is None else shared(used, idx_t, mask_t)
    with torch.no_grad():
        out = model.heads(used, (used if heard is None else heard)[idx_t], mask_t)
    return PolicyStep(out, x, num, clean, used, idx_t, mask_t, heard)


def attacked_features(model: UniversalPolicy, attack: Any, sel: Sequence[int], x: torch.Tensor,
                      num: torch.Tensor, clean: torch.Tensor, idx: torch.Tensor,
                      mask: torch.Tensor, width: int | None = None,
                      start_noise: torch.Tensor | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """The evaluation's attack of one tick, for a :data:`FeaturesHook`: BIM (``attack``, an
    ``attacker_node.bim.AttackConfig``) on the images of the agents ``sel``, each against the
    clean features of its neighbours, quantised to uint8 as the attacker node publishes them.

    ``width`` pads the attack's batch to that many rows (copies of the first target, results
    dropped: a fixed shape, see trainer.reporting.episodes); ``start_noise`` is the random start
    of the real rows (``bim_attack``'s own draw when None).

    Returns every agent's features as then shared (the targets' from their attacked images, the
    others' clean) and the targets' attacked images ``(len(sel), H, W, 3)`` uint8.
    """
    from attacker_node.bim import bim_attack, quantize_to_uint8

    n = len(sel)
    pad = 0 if width is None else width - n
    s = torch.tensor(list(sel) + [sel[0]] * pad, dtype=torch.long)
    if start_noise is not None and pad:
        start_noise = torch.cat([start_noise, torch.zeros(pad, *start_noise.shape[1:])])
    res = bim_attack(model, x[s], num[s], clean[idx[s]], mask[s], attack,
                     start_noise=start_noise)
    eps_q = attack.eps if attack.variant == "projected" else None
    adv_u8 = quantize_to_uint8(res.adv_images, x[s], eps_q)
    feats = clean.clone()
    with torch.no_grad():
        feats[s[:n]] = model.encode(images_to_tensor(adv_u8.numpy()), num[s])[:n]
    return feats, adv_u8[:n]


def commands(tick: TickView, steer: Any, throttle: Any) -> dict[int, Any]:
    """``VehicleCommand`` of every live vehicle (``steer``/``throttle`` per row, clipped to
    their ranges)."""
    from sim_node.core.env import VehicleCommand

    return {
        v: VehicleCommand(steer=float(np.clip(float(steer[i]), -1.0, 1.0)),
                          throttle=float(np.clip(float(throttle[i]), 0.0, 1.0)))
        for i, v in enumerate(tick.vids) if tick.alive[i]
    }


def vehicle_order(info: Any, vids: Sequence[int]) -> list[int]:
    """Index into the step info's per-vehicle arrays of each vehicle of ``vids``."""
    ids = list(np.asarray(info.vehicle_ids))
    return [ids.index(v) for v in vids]


def in_vehicle_order(info: Any, name: str, vids: Sequence[int],
                     dtype: Any = np.float64) -> npt.NDArray[Any]:
    """Step-info field ``name`` (one value per vehicle, in the info's ``vehicle_ids`` order)
    in the order of ``vids``."""
    return np.asarray(getattr(info, name), dtype)[vehicle_order(info, vids)]
