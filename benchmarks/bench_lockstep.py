"""Lockstep loop benchmark: sim + 3 agent nodes through DDS, as a user starts them.

    source ros_ws/env.sh && python benchmarks/bench_lockstep.py [--ticks 300] [--scenario S1]

Starts ``ros2 run sim_node sim`` and three ``ros2 run agent_node agent`` processes on a domain
of its own (loopback only), and a probe node that receives every camera frame and every
control. Prints, per vehicle and overall, the latency from a camera frame's arrival to the
arrival of the control answering it (p50/p99), the lockstep ticks per second, and the count of
frames without a control (dropped messages). The target of the agent issue: >= 30 ticks/s with
no drops on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import tempfile
import threading
import time

import numpy as np


def main() -> int:
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ticks", type=int, default=300)
    parser.add_argument("--scenario", default="S1")
    args = parser.parse_args()

    domain = 100 - os.getpid() % 20
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    os.environ.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")

    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from rccmarl_msgs.msg import VehicleControl, VehicleState

    rclpy.init()
    node = rclpy.create_node("bench_probe")
    qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
    frames: dict[tuple[int, int], float] = {}
    controls: dict[tuple[int, int], float] = {}
    live: set[tuple[int, int]] = set()  # (vehicle, stamp) of ticks the vehicle had to act on
    lock = threading.Lock()

    def stamp(msg: object) -> int:
        return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec  # type: ignore

    for k in (1, 2, 3):
        node.create_subscription(
            Image, f"/vehicle_{k}/camera/image_raw",
            lambda m, k=k: frames.setdefault((k, stamp(m)), time.perf_counter()), qos)
        node.create_subscription(
            VehicleControl, f"/vehicle_{k}/control",
            lambda m, k=k: controls.setdefault((k, stamp(m)), time.perf_counter()), qos)
        node.create_subscription(
            VehicleState, f"/vehicle_{k}/state",
            lambda m, k=k: live.add((k, stamp(m))) if not m.done else None, qos)
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()

    logdir = tempfile.mkdtemp(prefix="bench_lockstep_")
    procs = []

    def start(name: str, cmd: list[str]) -> subprocess.Popen[bytes]:
        log = open(os.path.join(logdir, name + ".log"), "wb")  # noqa: SIM115
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                             start_new_session=True)
        procs.append(p)
        return p

    sim = start("sim", ["ros2", "run", "sim_node", "sim", "--ros-args", "-p",
                        f"scenario:={args.scenario}", "-p", f"max_ticks:={args.ticks}",
                        "-p", "settle_s:=1.0"])
    time.sleep(1.0)
    for k in (1, 2, 3):
        start(f"agent{k}", ["ros2", "run", "agent_node", "agent", "--ros-args", "-r",
                            f"__ns:=/vehicle_{k}", "-p", f"vehicle_id:={k}"])
    try:
        sim.wait(timeout=600)
        time.sleep(0.5)
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            p.wait(timeout=20)
        executor.shutdown(timeout_sec=2.0)
        spin.join(timeout=5.0)
        node.destroy_node()
        rclpy.shutdown()

    sim_log = open(os.path.join(logdir, "sim.log")).read()
    rate_line = [ln for ln in sim_log.splitlines() if "ticks/s wall time" in ln]
    with lock:
        lat = {k: [controls[key] - t for key, t in frames.items()
                   if key[0] == k and key in controls] for k in (1, 2, 3)}
        answered = {k: sum(1 for key in controls if key[0] == k) for k in (1, 2, 3)}
        framed = {k: sum(1 for key in frames if key[0] == k) for k in (1, 2, 3)}
    print(f"lockstep {args.scenario}, {args.ticks} ticks, sim + 3 agents on "
          f"{os.cpu_count()} cores (logs: {logdir})")
    allv = []
    for k in (1, 2, 3):
        ms = np.asarray(lat[k]) * 1e3
        allv.extend(ms.tolist())
        print(f"  vehicle {k}: frames {framed[k]}, controls {answered[k]}, frame->control "
              f"p50 {np.percentile(ms, 50):.2f} ms  p99 {np.percentile(ms, 99):.2f} ms")
    all_ms = np.asarray(allv)
    print(f"  all: p50 {np.percentile(all_ms, 50):.2f} ms  p99 {np.percentile(all_ms, 99):.2f} ms")
    # a done vehicle needs no control; a live tick without one is a dropped message
    dropped = sum(1 for key in live if key not in controls)
    print(f"  live ticks {len(live)}, live ticks without a control (drops): {dropped}")
    print("  " + (rate_line[0].split("]: ")[-1] if rate_line else "no rate line in sim log"))
    timeouts = [ln for ln in sim_log.splitlines() if "no control from" in ln]
    print(f"  sim control timeouts: {len(timeouts)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
