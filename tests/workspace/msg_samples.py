"""Populated sample of every rccmarl message, and a publisher of them for the DDS round trip.

Run as a script (``python msg_samples.py``) it publishes each sample on ``/samples/<Type>``
every 0.1 s until interrupted, and serves ``/samples/reset`` (ResetEpisode), in its own
process: the test receives them in another.
"""

from __future__ import annotations

import math
from typing import Any


def samples() -> dict[str, Any]:
    """One message of each type with every field set to a distinctive value."""
    from rccmarl_msgs.msg import (
        AttackReport,
        EncodedFeatures,
        StepInfo,
        TrafficState,
        VehicleControl,
        VehicleState,
    )

    def header(msg: Any, sec: int) -> Any:
        msg.header.stamp.sec = sec
        msg.header.stamp.nanosec = 123_000_000
        msg.header.frame_id = "map"
        return msg

    st = header(VehicleState(), 11)
    st.vehicle_id, st.episode, st.tick = 2, 3, 41
    st.throttle, st.velocity_mps, st.steer = 0.75, 6.5, -0.25
    st.center_offset_m, st.heading_error_rad = -0.5, 0.125
    st.x_m, st.y_m, st.yaw_rad = 12.345678901, -98.7654321, math.pi / 3
    st.length_m, st.width_m = 4.5, 1.875
    st.goal_x_m, st.goal_y_m = -30.25, 40.5
    st.distance_to_goal_m, st.route_progress = 55.5, 0.375
    st.status, st.done = VehicleState.STATUS_COLLISION_VEHICLE, True

    ctl = header(VehicleControl(), 12)
    ctl.vehicle_id, ctl.episode, ctl.tick = 3, 3, 41
    ctl.steer, ctl.throttle = 0.5, 0.875
    ctl.raw_action = [0.75, 0.875]
    ctl.log_prob, ctl.value, ctl.safety = -1.5, 12.25, 0.625
    ctl.deterministic, ctl.neighbours_used, ctl.neighbours_timed_out = True, 2, True
    ctl.checkpoint_id = "abc123def456"

    feat = header(EncodedFeatures(), 13)
    feat.vehicle_id, feat.episode, feat.tick = 1, 3, 41
    feat.checkpoint_id = "abc123def456"
    feat.x_m, feat.y_m, feat.done = 1.5, -2.5, True
    feat.features = [0.5 * i - 3.0 for i in range(64)]

    info = header(StepInfo(), 14)
    info.episode, info.tick, info.scenario, info.geometry, info.seed = 3, 41, "S2", 1, -7
    info.vehicle_ids = [1, 2, 3]
    info.reward = [0.5, -100.0, 20.0]
    info.done = [False, True, True]
    info.status = [0, 2, 1]
    info.p_tot = [0.25, 0.5, 0.125]
    info.credit = [0.0625, 0.125, 0.25]
    info.pairwise_risk = [0.0, 0.25, 0.0, 0.25, 0.0, 0.5, 0.0, 0.5, 0.0]
    info.p_tot_system = 0.625
    info.control_timed_out = [False, False, True]
    info.episode_done = True

    rep = header(AttackReport(), 15)
    rep.vehicle_id, rep.episode, rep.tick = 2, 3, 41
    rep.variant, rep.loss = "projected", "intent"
    rep.eps, rep.step_size, rep.iterations = 0.125, 0.015625, 20
    rep.linf, rep.l2 = 0.125, 9.5
    rep.loss_before, rep.loss_after = 0.25, 1.75
    rep.steer_clean, rep.steer_attacked = 0.25, -0.75
    rep.throttle_clean, rep.throttle_attacked = 0.5, 1.0
    rep.duration_ms = 42.5
    rep.outcome, rep.shadow = AttackReport.OUTCOME_DELAYED, True

    traffic = header(TrafficState(), 16)
    traffic.episode, traffic.tick = 3, 41
    traffic.vehicle_ids = [101, 104, 107]
    traffic.x_m = [1.25, -30.5, 49.0]
    traffic.y_m = [-1.75, 12.125, 0.5]
    traffic.yaw_rad = [0.0, -1.5, 3.125]  # float32: exactly representable values
    traffic.speed_mps = [7.0, 0.0, 3.5]
    traffic.length_m, traffic.width_m = 4.5, 1.875

    return {
        "TrafficState": traffic,
        "VehicleState": st,
        "VehicleControl": ctl,
        "EncodedFeatures": feat,
        "StepInfo": info,
        "AttackReport": rep,
    }


def main() -> None:
    """Publish every sample repeatedly and serve the reset service, until interrupted."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from rccmarl_msgs.srv import ResetEpisode

    rclpy.init()
    node = rclpy.create_node("sample_publisher")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pubs = [
        (node.create_publisher(type(msg), f"/samples/{name}", qos), msg)
        for name, msg in samples().items()
    ]

    def reset(req: Any, resp: Any) -> Any:
        resp.success = True
        resp.message = f"reset to {req.scenario} seed {req.seed}"
        resp.episode = 9
        resp.seed = req.seed
        return resp

    node.create_service(ResetEpisode, "/samples/reset", reset)
    node.create_timer(0.1, lambda: [pub.publish(msg) for pub, msg in pubs])
    node.get_logger().info("publishing samples")
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
