"""Kinematic bicycle model with steering-angle, steering-rate, acceleration and brake limits."""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim_node.core.config import SimConfig


@dataclass
class VehicleState:
    """Mutable state of one vehicle: pose of the body centre, speed, front-wheel angle, pedals."""

    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float = 0.0
    wheel_angle_rad: float = 0.0
    steer_cmd: float = 0.0  # last applied steer command [-1, 1]
    throttle_cmd: float = 0.5  # last applied pedal [0, 1]


def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def pedal_to_accel(throttle: float, cfg: SimConfig) -> float:
    """Contract pedal: u = 2 * throttle - 1; u > 0 accelerates u * accel_max, u < 0 brakes."""
    u = 2.0 * throttle - 1.0
    return u * cfg.max_accel_mps2 if u >= 0 else u * cfg.max_brake_mps2


def step_vehicle(state: VehicleState, steer: float, throttle: float, cfg: SimConfig) -> None:
    """Advance one tick of ``cfg.dt_s`` in place.

    The wheel angle moves towards ``steer * max_steer`` at most ``max_steer_rate * dt``; speed
    changes by the pedal's acceleration and never goes negative (braking stops, it does not
    reverse). Position integrates the centre-of-gravity bicycle model (slip angle beta, CG midway
    between the axles) with the midpoint heading, which is exact enough at 10 Hz.
    """
    dt = cfg.dt_s
    target = steer * cfg.max_steer_rad
    max_delta = cfg.max_steer_rate_rad_s * dt
    state.wheel_angle_rad += min(max(target - state.wheel_angle_rad, -max_delta), max_delta)
    v0 = state.speed_mps
    v1 = min(max(v0 + pedal_to_accel(throttle, cfg) * dt, 0.0), cfg.max_speed_mps)
    v = 0.5 * (v0 + v1)
    lr = cfg.wheelbase_m / 2
    beta = math.atan(0.5 * math.tan(state.wheel_angle_rad))
    yaw_rate = v * math.sin(beta) / lr
    yaw_mid = state.yaw_rad + 0.5 * yaw_rate * dt
    state.x_m += v * math.cos(yaw_mid + beta) * dt
    state.y_m += v * math.sin(yaw_mid + beta) * dt
    state.yaw_rad = wrap_angle(state.yaw_rad + yaw_rate * dt)
    state.speed_mps = v1
    state.steer_cmd = steer
    state.throttle_cmd = throttle
