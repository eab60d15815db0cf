"""Data types of the environment API (re-exported by sim_node.core.env)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_node.core.reward import Status

__all__ = ["VehicleCommand", "AgentObservation", "StepInfoData", "StepResult", "Status",
           "TrafficData"]


@dataclass(frozen=True)
class VehicleCommand:
    """One control command: steer in [-1, 1] (+ left), throttle pedal in [0, 1] (0.5 coasts)."""

    steer: float
    throttle: float


@dataclass(frozen=True)
class AgentObservation:
    """What one agent observes at one tick (fields as in docs/architecture.md).

    ``features`` = [throttle, velocity_mps, steer, center_offset_m, heading_error_rad] float32.
    """

    vehicle_id: int
    image: np.ndarray
    features: np.ndarray
    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float
    width_m: float
    speed_mps: float
    goal_x_m: float
    goal_y_m: float
    distance_to_goal_m: float
    route_progress: float
    status: int
    done: bool


@dataclass(frozen=True)
class StepInfoData:
    """Per-tick summary; arrays are indexed like vehicle_ids (the agents, ascending)."""

    episode: int
    tick: int
    scenario: str
    geometry: int
    seed: int
    vehicle_ids: np.ndarray  # (N,) int64
    pairwise_risk: np.ndarray  # (N, N) float64, zero diagonal
    p_tot: np.ndarray  # (N,)
    p_tot_system: float
    credit: np.ndarray  # (N,)
    statuses: np.ndarray  # (N,) int64 (Status values)
    rewards: np.ndarray  # (N,) float64, reward of the transition into this tick
    dones: np.ndarray  # (N,) bool
    episode_done: bool


@dataclass(frozen=True)
class StepResult:
    """What IntersectionEnv.step returns. Per agent after the step, as PettingZoo separates
    them: ``terminations`` (ended by a terminal event: goal, collision, off route),
    ``truncations`` (stopped by the time limit: not a terminal state, a learner bootstraps)
    and ``dones`` (either). A vehicle done earlier stays so."""

    observations: dict[int, AgentObservation]
    rewards: dict[int, float]
    dones: dict[int, bool]
    info: StepInfoData
    terminations: dict[int, bool]
    truncations: dict[int, bool]


@dataclass(frozen=True)
class TrafficData:
    """The surrounding (autopilot) traffic in the world at one tick; arrays are indexed alike.

    Only vehicles that are in the world (spawned, not done) are listed; S1 has none.
    """

    vehicle_ids: np.ndarray  # (M,) int64, 101..107
    xy_m: np.ndarray  # (M, 2) float64 world position of the body centre
    yaw_rad: np.ndarray  # (M,) float64, counter-clockwise from +x
    speed_mps: np.ndarray  # (M,) float64
    length_m: float
    width_m: float
