"""sim_node.core data <-> rccmarl messages: the one place the sim node builds or reads messages."""

from __future__ import annotations

import array
import math
from typing import Any

import numpy as np
from sensor_msgs.msg import Image

from rccmarl_common.contract import FRAME_ID, encode_image
from rccmarl_msgs.msg import StepInfo, TrafficState, VehicleControl, VehicleState
from sim_node.core.env import AgentObservation, StepInfoData, TrafficData, VehicleCommand
from sim_node.core.errors import SimError


def stamp_of(time_s: float) -> tuple[int, int]:
    """Simulation time in seconds -> (sec, nanosec), rounded to the nanosecond."""
    ns = int(round(time_s * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def _set_header(msg: Any, sec: int, nanosec: int) -> None:
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = nanosec
    msg.header.frame_id = FRAME_ID


def image_msg(obs: AgentObservation, sec: int, nanosec: int) -> Image:
    """The agent's camera frame as sensor_msgs/Image rgb8 (the contract's codec)."""
    msg = Image()
    _set_header(msg, sec, nanosec)
    fields = encode_image(obs.image)
    msg.height, msg.width, msg.encoding = fields.height, fields.width, fields.encoding
    msg.is_bigendian, msg.step = fields.is_bigendian, fields.step
    # array('B') takes rclpy's fast path for uint8[] (a bytes/list value is checked per item)
    msg.data = array.array("B", fields.data)
    return msg


def state_msg(obs: AgentObservation, episode: int, tick: int, sec: int, nanosec: int
              ) -> VehicleState:
    """The agent's numeric features, pose, goal and status as VehicleState."""
    msg = VehicleState()
    _set_header(msg, sec, nanosec)
    msg.vehicle_id, msg.episode, msg.tick = obs.vehicle_id, episode, tick
    f = obs.features
    msg.throttle, msg.velocity_mps, msg.steer = float(f[0]), float(f[1]), float(f[2])
    msg.center_offset_m, msg.heading_error_rad = float(f[3]), float(f[4])
    msg.x_m, msg.y_m, msg.yaw_rad = obs.x_m, obs.y_m, obs.yaw_rad
    msg.length_m, msg.width_m = obs.length_m, obs.width_m
    msg.goal_x_m, msg.goal_y_m = obs.goal_x_m, obs.goal_y_m
    msg.distance_to_goal_m, msg.route_progress = obs.distance_to_goal_m, obs.route_progress
    msg.status, msg.done = int(obs.status), bool(obs.done)
    return msg


def step_info_msg(info: StepInfoData, timed_out: list[bool], sec: int, nanosec: int, *,
                  unresponsive: list[bool] | None = None,
                  neighbours_timed_out: list[bool] | None = None,
                  foreign_writers: list[int] | None = None,
                  rejected_controls: list[int] | None = None) -> StepInfo:
    """Per-tick summary (rewards, dones, risk, fault and intruder flags) as StepInfo."""
    msg = StepInfo()
    _set_header(msg, sec, nanosec)
    msg.episode, msg.tick = info.episode, info.tick
    msg.scenario, msg.geometry, msg.seed = info.scenario, info.geometry, info.seed
    msg.vehicle_ids = [int(v) for v in info.vehicle_ids]
    msg.reward = [float(r) for r in info.rewards]
    msg.done = [bool(d) for d in info.dones]
    msg.status = [int(s) for s in info.statuses]
    msg.p_tot = [float(p) for p in info.p_tot]
    msg.credit = [float(c) for c in info.credit]
    msg.pairwise_risk = [float(p) for p in np.asarray(info.pairwise_risk).reshape(-1)]
    msg.p_tot_system = float(info.p_tot_system)
    msg.control_timed_out = list(timed_out)
    n = len(msg.vehicle_ids)
    msg.unresponsive = list(unresponsive or [False] * n)
    msg.neighbours_timed_out = list(neighbours_timed_out or [False] * n)
    msg.foreign_writers = [int(c) for c in (foreign_writers or [0] * n)]
    msg.rejected_controls = [int(c) for c in (rejected_controls or [0] * n)]
    msg.episode_done = bool(info.episode_done)
    return msg


def traffic_msg(traffic: TrafficData, episode: int, tick: int, sec: int, nanosec: int
                ) -> TrafficState:
    """The surrounding traffic in the world (ids, poses, speeds) as TrafficState."""
    msg = TrafficState()
    _set_header(msg, sec, nanosec)
    msg.episode, msg.tick = episode, tick
    msg.vehicle_ids = [int(v) for v in traffic.vehicle_ids]
    msg.x_m = [float(v) for v in traffic.xy_m[:, 0]]
    msg.y_m = [float(v) for v in traffic.xy_m[:, 1]]
    msg.yaw_rad = [float(v) for v in traffic.yaw_rad]
    msg.speed_mps = [float(v) for v in traffic.speed_mps]
    msg.length_m, msg.width_m = float(traffic.length_m), float(traffic.width_m)
    return msg


def command_from_msg(msg: VehicleControl) -> VehicleCommand:
    """A VehicleControl as a command; SimError if steer/throttle are NaN or out of range."""
    steer, throttle = float(msg.steer), float(msg.throttle)
    for name, value, lo, hi in (("steer", steer, -1.0, 1.0), ("throttle", throttle, 0.0, 1.0)):
        if not math.isfinite(value) or not lo <= value <= hi:
            raise SimError(f"{name}={value} is not a finite number in [{lo}, {hi}]")
    return VehicleCommand(steer=steer, throttle=throttle)
