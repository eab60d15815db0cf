"""Bag benchmarks: recorder throughput and CPU at the lockstep rate, and pure write/read speed.

Recorder: ``python -m trainer.record`` runs as its own process; this process publishes what the
live system publishes per tick for 3 vehicles (160x80 rgb8 image + state + features + control
each, plus /sim/step_info and /clock: 14 messages, ~116 KiB) at 30 and 100 ticks/s. Figures:
messages/s and MB/s written, messages lost, and the recorder's CPU cost as process CPU seconds
per wall second of stream (utime + stime of all its threads from /proc/<pid>/stat, from the
first tick until it has drained the last, divided by the publishing time; 1.0 = one core).

Run: ``python benchmarks/bench_bags.py [--seconds 4] [--rates 30 100]`` in a shell that did
``source ros_ws/env.sh``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# The network rule: loopback only (env.sh sets it too).
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import trainer  # noqa: E402
from trainer.bags.bagio import write_episodes  # noqa: E402
from trainer.bags.dataset import load_episodes  # noqa: E402
from trainer.bags.schema import EpisodeData  # noqa: E402

VEHICLES = (1, 2, 3)
FEATURE_DIM = 64


def proc_cpu_s(pid: int) -> float:
    """utime + stime of a process in seconds, from /proc/<pid>/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_recorder(rate_hz: float, seconds: float, workdir: Path) -> dict[str, float]:
    """Publish at ``rate_hz`` ticks/s for ``seconds`` into a recorder process; return figures."""
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image

    from rccmarl_common.processes import ProcessGroup
    from rccmarl_msgs.msg import EncodedFeatures, StepInfo, VehicleControl, VehicleState

    out = workdir / f"rec_{int(rate_hz)}"
    env = {"PYTHONPATH": os.pathsep.join(
        [str(Path(trainer.__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])}
    # the project's process runner, on a private domain (never the shell's)
    group = ProcessGroup(workdir / f"logs_{int(rate_hz)}", require_ros2=False, env=env)
    rec = group.start_command([sys.executable, "-m", "trainer.record", "--ros-args", "-p",
                               f"output:={out}", "-p", "discovery_period_s:=0.1"],
                              name="record")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=group.domain_id)
    node = rclpy.create_node("bench_pub", context=ctx)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    image = Image(height=80, width=160, encoding="rgb8", step=480,
                  data=np.random.default_rng(0).integers(0, 256, 38400, np.uint8).tobytes())
    pubs = {"/clock": node.create_publisher(Clock, "/clock", qos),
            "/sim/step_info": node.create_publisher(StepInfo, "/sim/step_info", qos)}
    for k in VEHICLES:
        pubs[f"img{k}"] = node.create_publisher(Image, f"/vehicle_{k}/camera/image_raw", qos)
        pubs[f"st{k}"] = node.create_publisher(VehicleState, f"/vehicle_{k}/state", qos)
        pubs[f"fe{k}"] = node.create_publisher(EncodedFeatures, f"/vehicle_{k}/features", qos)
        pubs[f"ct{k}"] = node.create_publisher(VehicleControl, f"/vehicle_{k}/control", qos)
    deadline = time.monotonic() + 30
    while not all(p.get_subscription_count() for p in pubs.values()):
        if time.monotonic() > deadline:
            group.close()
            raise RuntimeError("recorder did not subscribe within 30 s")
        time.sleep(0.05)
    feats = EncodedFeatures(features=np.zeros(FEATURE_DIM, np.float32).tolist())
    info = StepInfo(vehicle_ids=list(VEHICLES), reward=[0.0] * 3, done=[False] * 3,
                    status=[0] * 3, p_tot=[0.0] * 3, credit=[0.0] * 3, pairwise_risk=[0.0] * 9,
                    control_timed_out=[False] * 3)
    n_ticks = int(rate_hz * seconds)
    sent = 0
    cpu0, wall0 = proc_cpu_s(rec.pid), time.monotonic()
    for tick in range(n_ticks):
        due = wall0 + tick / rate_hz
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        stamp = node.get_clock().now().to_msg()
        pubs["/clock"].publish(Clock(clock=stamp))
        for k in VEHICLES:
            image.header.stamp = stamp
            pubs[f"img{k}"].publish(image)
            pubs[f"st{k}"].publish(VehicleState(vehicle_id=k, tick=tick))
        info.tick = tick
        pubs["/sim/step_info"].publish(info)
        for k in VEHICLES:
            feats.vehicle_id, feats.tick = k, tick
            pubs[f"fe{k}"].publish(feats)
            pubs[f"ct{k}"].publish(VehicleControl(vehicle_id=k, tick=tick))
        sent += 14
    achieved_s = time.monotonic() - wall0
    for p in pubs.values():
        p.wait_for_all_acked(Duration(seconds=5))
    time.sleep(0.3)  # let the recorder drain its queues
    cpu1 = proc_cpu_s(rec.pid)
    group.stop(rec, timeout_s=30.0)  # SIGINT: the recorder closes the bag and reports
    group.close()
    summary = rec.log()
    node.destroy_node()
    rclpy.shutdown(context=ctx)
    recorded = int(summary.split("recorded ", 1)[1].split()[0])
    size = sum(p.stat().st_size for p in out.glob("*"))
    return {"rate_hz": rate_hz, "achieved_hz": n_ticks / achieved_s, "sent": sent,
            "recorded": recorded, "lost": sent - recorded,
            "msgs_per_s": recorded / achieved_s, "mb_per_s": size / 1e6 / achieved_s,
            "cpu_per_wall_s": (cpu1 - cpu0) / achieved_s, "bag_mb": size / 1e6}


def bench_pure(workdir: Path, episodes: int = 4, ticks: int = 50) -> dict[str, float]:
    """write_episodes / load_episodes speed for 3-vehicle episodes (no ROS)."""
    rng = np.random.default_rng(0)
    n = len(VEHICLES)
    eps = []
    for e in range(episodes):
        z = np.zeros((ticks, n), np.float32)
        eps.append(EpisodeData(
            episode=e, seed=e, scenario="S1", vehicle_ids=np.array(VEHICLES),
            images=rng.integers(0, 256, (ticks, n, 80, 160, 3), dtype=np.uint8),
            numeric=np.zeros((ticks, n, 5), np.float32), positions=np.zeros((ticks, n, 2),
                                                                            np.float32),
            raw_actions=np.full((ticks, n, 2), 0.5, np.float32), log_probs=z, values=z,
            safety=z, rewards=z, dones=np.zeros((ticks, n), bool),
            alive=np.ones((ticks, n), bool), p_tot=z, credit=z,
            p_tot_system=np.zeros(ticks, np.float32), status=np.zeros((ticks, n), np.uint8)))
    t0 = time.perf_counter()
    summary = write_episodes(workdir / "pure", eps)
    t1 = time.perf_counter()
    res = load_episodes(workdir / "pure")
    t2 = time.perf_counter()
    assert len(res.episodes) == episodes
    rows = episodes * ticks
    return {"ticks": rows, "bag_mb": summary.size_bytes / 1e6,
            "write_ticks_per_s": rows / (t1 - t0), "read_ticks_per_s": rows / (t2 - t1),
            "write_mb_per_s": summary.size_bytes / 1e6 / (t1 - t0),
            "read_mb_per_s": summary.size_bytes / 1e6 / (t2 - t1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--rates", type=float, nargs="*", default=[30.0, 100.0])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_bags_") as tmp:
        p = bench_pure(Path(tmp))
        print(f"write_episodes: {p['write_ticks_per_s']:.0f} ticks/s "
              f"({p['write_mb_per_s']:.0f} MB/s); load_episodes: {p['read_ticks_per_s']:.0f} "
              f"ticks/s ({p['read_mb_per_s']:.0f} MB/s); {p['ticks']} ticks x 3 vehicles, "
              f"{p['bag_mb']:.1f} MB")
        print("recorder (3 vehicles, 14 msgs/tick, ~116 KiB/tick), "
              f"{args.seconds:.0f} s per rate:")
        print(f"{'ticks/s':>8} {'achieved':>9} {'msgs/s':>8} {'MB/s':>7} {'lost':>6} "
              f"{'CPU s/s':>8} {'bag MB':>7}")
        for rate in args.rates:
            r = bench_recorder(rate, args.seconds, Path(tmp))
            print(f"{r['rate_hz']:>8.0f} {r['achieved_hz']:>9.1f} {r['msgs_per_s']:>8.0f} "
                  f"{r['mb_per_s']:>7.2f} {r['lost']:>6.0f} {r['cpu_per_wall_s']:>8.2f} "
                  f"{r['bag_mb']:>7.1f}")


if __name__ == "__main__":
    main()
