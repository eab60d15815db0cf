"""Reward of the paper's section 3.6: reward = V * D * A + r_done (eq. 36-39)."""

from __future__ import annotations

from rccmarl_common.contract import Status
from sim_node.core.config import SimConfig

__all__ = ["Status", "angle_factor", "deviation_factor", "step_reward", "terminal_reward",
           "velocity_factor"]


def velocity_factor(v_mps: float, cfg: SimConfig) -> float:
    """Eq. 37: v / v_min below v_min, 1 inside [v_min, v_max], 1 - (v - v_max) / 3 above."""
    if v_mps < cfg.v_min_mps:
        return v_mps / cfg.v_min_mps
    if v_mps <= cfg.v_max_mps:
        return 1.0
    return 1.0 - (v_mps - cfg.v_max_mps) / 3.0


def deviation_factor(deviation_m: float, cfg: SimConfig) -> float:
    """Eq. 38: 1 - deviation / deviation_max, floored at 0.

    The floor only matters on the transition that exceeds the limit; that transition is
    terminal (-50) and its shaping term is then 0 rather than a product of negative factors.
    """
    return max(0.0, 1.0 - abs(deviation_m) / cfg.deviation_max_m)


def angle_factor(angle_rad: float, cfg: SimConfig) -> float:
    """Eq. 39: 1 - angle / angle_max, floored at 0 (see deviation_factor)."""
    return max(0.0, 1.0 - abs(angle_rad) / cfg.angle_max_rad)


def terminal_reward(status: Status, cfg: SimConfig) -> float:
    """r_done for the status a vehicle ends in (0 while active and at the time limit)."""
    return {
        Status.GOAL: cfg.reward_goal,
        Status.COLLISION_VEHICLE: cfg.reward_collision_vehicle,
        Status.COLLISION_OTHER: cfg.reward_collision_other,
        Status.OFF_ROUTE: cfg.reward_off_route,
    }.get(status, 0.0)


def step_reward(v_mps: float, deviation_m: float, angle_rad: float, status: Status,
                cfg: SimConfig) -> float:
    """Reward of one transition into a state with this speed, deviation, angle and status."""
    shaping = (velocity_factor(v_mps, cfg) * deviation_factor(deviation_m, cfg)
               * angle_factor(angle_rad, cfg))
    return shaping + terminal_reward(status, cfg)
