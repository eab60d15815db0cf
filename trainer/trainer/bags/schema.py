"""The per-vehicle, per-tick experience schema shared by bags, the collector and the trainers.

One :class:`EpisodeData` holds one episode of ``T`` ticks for ``N`` agent vehicles, all arrays
indexed ``[t, n]`` with ``n`` following ``vehicle_ids``. It is what the dataset reader makes of
a bag (recorded live or by the in-process collector) and what the PPO-family trainers consume,
so both paths see exactly the same thing.

Timing convention: row ``t`` holds the observation at tick ``t``, the action taken on it, and
the reward / done / status of the transition ``t -> t + 1`` (the reward arrives in the step
info of tick ``t + 1``). The risk fields ``p_tot``, ``credit`` and ``p_tot_system`` of row ``t``
are those of the state the action led to, s_{t+1} (Algorithm 1 line 8), so that a risk-aware
objective depends on the action; the risk of the first state is kept in ``extra``
(:func:`initial_risk_extra`), and :func:`pre_action_risk` gives the per-state series.
``alive[t, n]`` says the vehicle was still acting at tick ``t``; rows after a vehicle is done
are kept (the arrays stay rectangular) but carry ``alive = False`` and must be masked out of
every loss.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rccmarl_common.contract import Status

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
    p_tot: np.ndarray  # (T, N) float32, eq. 9 of s_{t+1} (after the action of row t)
    credit: np.ndarray  # (T, N) float32, eq. 15 of s_{t+1}
    p_tot_system: np.ndarray  # (T,) float32, system risk of s_{t+1}
    status: np.ndarray  # (T, N) uint8, VehicleState.STATUS_* after the transition
    adv_images: np.ndarray | None = None  # (T, N, 80, 160, 3) uint8 adversarial frames, if any
    truncated: bool = False  # episode ended by the time limit / end of data, not by all dones
    source: str = ""  # where it came from (bag path, "collector")
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    #: (T, N) bool, the vehicle was stopped by the time limit in the transition t -> t+1, as
    #: the sim said (``StepResult.truncations``, passed by the collector); None where the
    #: episode was read back from a bag (:attr:`truncated_rows` reads ``status`` then)
    truncations: np.ndarray | None = None

    @property
    def truncated_rows(self) -> np.ndarray:
        """(T, N) bool: a truncation in the transition t -> t+1 (part of ``dones``; a learner
        bootstraps it): the sim's own, or for a recorded episode its time-limit status, the
        one place a recorded episode's ends are classified."""
        if self.truncations is not None:
            return np.asarray(self.truncations, bool)
        return np.asarray(self.dones, bool) & (np.asarray(self.status) == int(Status.TIME_LIMIT))

    @property
    def terminations(self) -> np.ndarray:
        """(T, N) bool: the vehicle ended in a terminal state (goal, collision, off route) in
        the transition t -> t+1; ``dones`` without the truncations."""
        return np.asarray(self.dones, bool) & ~self.truncated_rows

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
        if self.truncations is not None:
            expect["truncations"] = (t, n)
        if self.adv_images is not None:
            expect["adv_images"] = (t, n, *IMAGE_SHAPE)
        for name, shape in expect.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(
                    f"EpisodeData.{name} has shape {got}, expected {shape} "
                    f"(T={t} ticks, N={n} agents)"
                )


#: ``extra`` keys of the risk of the episode's first state (tick 0, before any action).
INITIAL_RISK_KEYS = ("p_tot_initial", "credit_initial", "p_tot_system_initial")


def initial_risk_extra(p_tot: np.ndarray, credit: np.ndarray, p_tot_system: float
                       ) -> dict[str, np.ndarray]:
    """The ``extra`` entries holding the risk of tick 0 (see the module docstring)."""
    return {
        "p_tot_initial": np.asarray(p_tot, np.float32),
        "credit_initial": np.asarray(credit, np.float32),
        "p_tot_system_initial": np.asarray(p_tot_system, np.float32),
    }


def pre_action_risk(ep: EpisodeData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(p_tot, credit, p_tot_system)`` of the state *at* each row's tick, (T, N) and (T,).

    Row 0 comes from the initial-risk extras (zeros when an episode has none), row t > 0 from
    the post-action risk of row t - 1. This is the series the sim reports in each tick's step
    info, which evaluation metrics sum over the ticks a vehicle acts.
    """
    n = ep.num_agents
    first = [np.asarray(ep.extra.get(k, np.zeros(n if i < 2 else ())), np.float32)
             for i, k in enumerate(INITIAL_RISK_KEYS)]
    p_tot = np.concatenate([first[0][None], np.asarray(ep.p_tot, np.float32)[:-1]], axis=0)
    credit = np.concatenate([first[1][None], np.asarray(ep.credit, np.float32)[:-1]], axis=0)
    p_sys = np.concatenate([first[2].reshape(1), np.asarray(ep.p_tot_system, np.float32)[:-1]])
    return p_tot, credit, p_sys
