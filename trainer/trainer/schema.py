"""The per-vehicle, per-tick experience schema shared by bags, the collector and the trainers.

One :class:`EpisodeData` holds one episode of ``T`` ticks for ``N`` agent vehicles, all arrays
indexed ``[t, n]`` with ``n`` following ``vehicle_ids``. It is what the dataset reader makes of
a bag (recorded live or by the in-process collector) and what the PPO-family trainers consume,
so both paths see exactly the same thing.

Timing convention: row ``t`` holds the observation at tick ``t``, the action taken on it, and
the reward / done of the transition ``t -> t + 1`` (the reward arrives in the step info of tick
``t + 1``). ``alive[t, n]`` says the vehicle was still acting at tick ``t``; rows after a
vehicle is done are kept (the arrays stay rectangular) but carry ``alive = False`` and must be
masked out of every loss.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

IMAGE_SHAPE = (80, 160, 3)
NUM_NUMERIC = 5


@dataclass
class EpisodeData:
    """One episode of experience for all agents (see module docstring for the layout)."""

    episode: int
    seed: int
    scenario: str
    vehicle_ids: np.ndarray  # (N,) int
    images: np.ndarray  # (T, N, 80, 160, 3) uint8, clean camera frames
    numeric: np.ndarray  # (T, N, 5) float32: throttle, velocity_mps, steer, offset_m, heading_rad
    positions: np.ndarray  # (T, N, 2) float32 world x_m, y_m (neighbour ordering)
    raw_actions: np.ndarray  # (T, N, 2) float32 in [0, 1]: the Beta sample that was executed
    log_probs: np.ndarray  # (T, N) float32, log pi_old(raw_action | obs)
    values: np.ndarray  # (T, N) float32, V_old(obs)
    safety: np.ndarray  # (T, N) float32, S_old(obs)
    rewards: np.ndarray  # (T, N) float32, reward of the transition t -> t+1
    dones: np.ndarray  # (T, N) bool, vehicle became done in the transition t -> t+1
    alive: np.ndarray  # (T, N) bool, vehicle was acting at tick t
    p_tot: np.ndarray  # (T, N) float32, eq. 9 at tick t
    credit: np.ndarray  # (T, N) float32, eq. 15 at tick t
    p_tot_system: np.ndarray  # (T,) float32
    status: np.ndarray  # (T, N) uint8, VehicleState.STATUS_* after the transition
    adv_images: np.ndarray | None = None  # (T, N, 80, 160, 3) uint8 adversarial frames, if any
    truncated: bool = False  # episode ended by the time limit / end of data, not by all dones
    source: str = ""  # where it came from (bag path, "collector")
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def num_ticks(self) -> int:
        """Number of ticks ``T`` in the episode."""
        return int(self.images.shape[0])

    @property
    def num_agents(self) -> int:
        """Number of agent vehicles ``N``."""
        return int(self.vehicle_ids.shape[0])

    def validate(self) -> None:
        """Check that every array has the shape the layout promises; raise ValueError if not."""
        t, n = self.num_ticks, self.num_agents
        expect: dict[str, tuple[int, ...]] = {
            "images": (t, n, *IMAGE_SHAPE),
            "numeric": (t, n, NUM_NUMERIC),
            "positions": (t, n, 2),
            "raw_actions": (t, n, 2),
            "log_probs": (t, n),
            "values": (t, n),
            "safety": (t, n),
            "rewards": (t, n),
            "dones": (t, n),
            "alive": (t, n),
            "p_tot": (t, n),
            "credit": (t, n),
            "p_tot_system": (t,),
            "status": (t, n),
        }
        if self.adv_images is not None:
            expect["adv_images"] = (t, n, *IMAGE_SHAPE)
        for name, shape in expect.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(
                    f"EpisodeData.{name} has shape {got}, expected {shape} "
                    f"(T={t} ticks, N={n} agents)"
                )
