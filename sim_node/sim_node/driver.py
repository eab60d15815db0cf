"""``ros2 run sim_node driver``: a rule-based driver for agent vehicles (no policy).

    ros2 run sim_node driver --ros-args -p vehicle_ids:=[1,2,3] [-p target_speed_mps:=6.0]

It answers each vehicle's ``/vehicle_k/state`` with a ``/vehicle_k/control`` for the same tick,
steering from the numeric features alone (lane keeping, speed control; it ignores other
vehicles). It is the scripted control publisher of the sim's tests and a policy-free baseline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rclpy.node import Node

from rccmarl_common import contract as wire
from rccmarl_common.auth import Authenticator, AuthError
from rccmarl_common.node_util import bad_parameter, declare_config, entry_point
from rccmarl_common.ros_qos import QOS, READER_QOS
from rccmarl_msgs.msg import VehicleControl, VehicleState
from sim_node.core.autopilot import feature_controller
from sim_node.core.errors import SimError


@dataclass(frozen=True)
class DriverConfig:
    """Parameters of the rule-based driver.

    Fields:
        vehicle_ids: vehicles to drive.
        target_speed_mps: cruise speed of the speed controller.
        authenticate: sign the controls (the sim rejects unsigned ones unless it was started
            with ``authenticate:=false``) and drive only on states the sim signed.
        auth_key_file: the run's key file ("" = $RCCMARL_AUTH_KEY_FILE).
    """

    vehicle_ids: tuple[int, ...] = (1, 2, 3)
    target_speed_mps: float = 6.0
    authenticate: bool = True
    auth_key_file: str = ""

    def __post_init__(self) -> None:
        if not self.vehicle_ids or any(v < 1 for v in self.vehicle_ids):
            raise SimError(f"vehicle_ids={list(self.vehicle_ids)} must be ids >= 1")
        if not (math.isfinite(self.target_speed_mps) and self.target_speed_mps >= 0):
            raise SimError(f"target_speed_mps={self.target_speed_mps} must be >= 0")


class DriverNode(Node):
    """Answers states with lane-keeping controls."""

    def __init__(self) -> None:
        super().__init__("driver")
        self.config = declare_config(self, DriverConfig)
        with bad_parameter(AuthError):
            self.auth = Authenticator.from_parameters(self.config.authenticate,
                                                      self.config.auth_key_file)
        self.pubs = {}
        self.rejected = 0
        for vid in self.config.vehicle_ids:
            self.pubs[vid] = self.create_publisher(
                VehicleControl, wire.vehicle_topic(vid, wire.LEAF_CONTROL), QOS)
            self.create_subscription(VehicleState, wire.vehicle_topic(vid, wire.LEAF_STATE),
                                     lambda msg, vid=vid: self.on_state(vid, msg), READER_QOS)
        self.get_logger().info(f"driving vehicles {list(self.config.vehicle_ids)}")

    def on_state(self, vid: int, msg: VehicleState) -> None:
        """Answer a live vehicle's state of a tick with a control for that tick."""
        if msg.done:
            return
        why = self.auth.check("state", msg)
        if why:
            self.rejected += 1
            self.get_logger().warning(
                f"state on {wire.vehicle_topic(vid, wire.LEAF_STATE)} rejected: {why} "
                f"(rejected so far: {self.rejected})", throttle_duration_sec=1.0)
            return
        cmd = feature_controller(
            (msg.throttle, msg.velocity_mps, msg.steer, msg.center_offset_m,
             msg.heading_error_rad), target_speed_mps=self.config.target_speed_mps)
        out = VehicleControl()
        out.header = msg.header
        out.vehicle_id, out.episode, out.tick = vid, msg.episode, msg.tick
        out.steer, out.throttle = cmd.steer, cmd.throttle
        out.raw_action = list(wire.command_to_raw(cmd.steer, cmd.throttle))
        out.deterministic = True
        out.checkpoint_id = "rule-based"
        self.auth.sign("control", out)
        self.pubs[vid].publish(out)


#: Entry point of ``ros2 run sim_node driver``.
main = entry_point(DriverNode)


if __name__ == "__main__":
    raise SystemExit(main())
