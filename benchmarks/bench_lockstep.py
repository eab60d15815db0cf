"""Lockstep loop benchmark: sim + 3 agent nodes through DDS, as a user starts them, and the
live attack experiment: the same with the attacker node on all three cameras.

    source ros_ws/env.sh && python benchmarks/bench_lockstep.py [--ticks 300] [--scenario S1]
        [--cases plain,attack,attack-pinned,realtime,realtime-pinned,idle]
        [--attacker-threads 1] [--bound-repeats 10] [--idle-s 10] [--targets 1,2,3]

Each case starts ``ros2 run sim_node sim`` and three ``ros2 run agent_node agent`` processes on
a domain of its own (a private one claimed with the project's domain lock; loopback only),
through the project's process runner (:class:`rccmarl_common.processes.ProcessGroup`), and a
probe node that receives every clean camera frame and every control:

- ``plain``: sim + 3 agents in lockstep. Target of the agent issue: >= 30 ticks/s, no drops.
- ``attack``: + ``ros2 run attacker_node attacker`` with ``targets:=[1,2,3]`` (projected
  BIM-20, eps 0.1), the agents remapped to ``camera/image_attacked``; lockstep. Target:
  >= 10 ticks/s (the paper's 10 Hz).
- ``realtime``: the same at ``mode:=realtime rate_hz:=10``; target: no frame past the
  attacker's deadline (``deadline_s``, 0.08 s).
- ``*-pinned``: the attacker pinned to the last core and sim + agents to the others
  (``taskset``), so the attack's BLAS threads do not fight the agents' for a core.
- ``idle``: what a waiting node costs. The sim alone (waiting for agents that never come), then
  the three agents alone (waiting for a sim that never comes): each process group's CPU time
  over ``--idle-s`` seconds once it is up, in percent of one core. Target: under 5 %.

Before the cases it measures the in-process attack bound with the attacker's torch threads
(``--attacker-threads``): one tick's work on the critical path, BIM-20 on the targets' frames of
a real S1 tick batched plus the three agents' policy forwards, median of ``--bound-repeats``;
after an attack case it prints ``live attack / in-process attack bound: X.XX``.

Prints per case the latency from a clean frame's arrival to the control answering it
(p50/p99), the ticks per second (from the sim's log), the live ticks without a control
(drops), the sim's control timeouts, and for attack cases the attacker's counters (frames
attacked, past the deadline).
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import tempfile
import threading
import time

import numpy as np


def run_case(args: argparse.Namespace, case: str) -> dict[str, object]:
    """Run one case (see the module docstring) on a private domain; return its figures."""
    from rccmarl_common.processes import ProcessGroup, publisher

    attack = case != "plain"
    realtime = case.startswith("realtime")
    pinned = case.endswith("-pinned")
    logdir = tempfile.mkdtemp(prefix=f"bench_lockstep_{case}_")
    # SIGTERM stops the nodes (as before); the group claims a private domain
    group = ProcessGroup(logdir, stop_signals=(signal.SIGTERM,), stop_timeout_s=20.0)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

    import rclpy
    from rclpy.context import Context
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from rccmarl_msgs.msg import VehicleControl, VehicleState

    ctx = Context()
    rclpy.init(context=ctx, domain_id=group.domain_id)
    node = rclpy.create_node("bench_probe", context=ctx)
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

    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()

    cores = os.cpu_count() or 1
    last = str(cores - 1)
    rest = f"0-{cores - 2}" if cores > 2 else "0"

    def start(name: str, cmd: list[str], cpus: str | None = None) -> object:
        if pinned and cpus is not None and cores > 1:
            cmd = ["taskset", "-c", cpus, *cmd]
        return group.start_command(cmd, name=name)

    sim_args = ["-p", f"scenario:={args.scenario}", "-p", f"max_ticks:={args.ticks}",
                "-p", "settle_s:=1.0"]
    if realtime:
        sim_args += ["-p", "mode:=realtime", "-p", "rate_hz:=10.0"]
    try:
        sim = start("sim", ["ros2", "run", "sim_node", "sim", "--ros-args", *sim_args], rest)
        group.wait_ready([publisher("/sim/step_info", node="/sim")], 60.0, watch=[sim])
        if attack:
            start("attacker", ["ros2", "run", "attacker_node", "attacker", "--ros-args", "-p",
                               f"targets:=[{args.targets}]", "-p", "eps:=0.1", "-p",
                               "iterations:=20",
                               "-p", f"torch_threads:={args.attacker_threads}"],
                  last)
        remap = ["-r", "camera/image_raw:=camera/image_attacked"] if attack else []
        for k in (1, 2, 3):
            start(f"agent{k}", ["ros2", "run", "agent_node", "agent", "--ros-args", "-r",
                                f"__ns:=/vehicle_{k}", "-p", f"vehicle_id:={k}", *remap], rest)
        group.wait_exit(sim, 900.0)
        time.sleep(0.5)
    finally:
        group.close()  # stops every node (SIGKILL only if one hangs), releases the domain
        executor.shutdown(timeout_sec=2.0)
        spin.join(timeout=5.0)
        node.destroy_node()
        rclpy.shutdown(context=ctx)

    sim_log = open(os.path.join(logdir, "sim.log")).read()
    rate = re.search(r"ran (\d+) ticks at ([0-9.]+) ticks/s", sim_log)
    out: dict[str, object] = {"case": case, "logdir": logdir,
                              "ticks_per_s": float(rate.group(2)) if rate else float("nan")}
    with lock:
        lat = [controls[key] - t for key, t in frames.items() if key in controls]
        out["dropped"] = sum(1 for key in live if key not in controls)
        out["live"] = len(live)
    ms = np.asarray(lat) * 1e3 if lat else np.full(1, np.nan)
    out["p50_ms"], out["p99_ms"] = float(np.percentile(ms, 50)), float(np.percentile(ms, 99))
    out["timeouts"] = sum(1 for ln in sim_log.splitlines() if "no control from" in ln)
    if attack:
        att_log = open(os.path.join(logdir, "attacker.log")).read()
        m = re.search(r"frames (\d+): attacked (\d+), delayed (\d+).*?; (\d+) past the "
                      r"deadline", att_log)
        # delayed frames were attacked too, and published after their deadline
        out["attacked"] = int(m.group(2)) + int(m.group(3)) if m else -1
        out["late"] = int(m.group(4)) if m else -1
    return out


def attack_bound(args: argparse.Namespace) -> float:
    """Ticks/s of the in-process attack bound (module docstring)."""
    import statistics

    import torch

    from agent_node.checkpoint import default_checkpoint_path, load_checkpoint
    from agent_node.model import images_to_tensor
    from attacker_node.bim import AttackConfig, bim_attack
    from sim_node.core.config import SimConfig
    from sim_node.core.env import IntersectionEnv
    from trainer.rollout.step import neighbour_slots, observe

    torch.set_num_threads(args.attacker_threads)
    model = load_checkpoint(default_checkpoint_path()).model.eval()
    env = IntersectionEnv(SimConfig(scenario=args.scenario, render_images=True))
    tick = observe(env.reset(seed=0))
    env.close()
    x = images_to_tensor(tick.images)
    num = torch.from_numpy(tick.numeric)
    idx, mask = neighbour_slots(tick.positions[None], tick.alive[None],
                                model.config.max_neighbours)
    idx_t, mask_t = torch.from_numpy(idx[0]), torch.from_numpy(mask[0])
    cfg = AttackConfig(eps=0.1, iterations=20)
    sel = torch.tensor([int(t) - 1 for t in args.targets.split(",")])

    def one_tick() -> float:
        start = time.perf_counter()
        with torch.no_grad():
            feats = model.encode(x, num)
        bim_attack(model, x[sel], num[sel], feats[idx_t[sel]], mask_t[sel], cfg)
        with torch.no_grad():
            for i in range(3):  # each agent's own forward on its (attacked) frame
                model(x[i:i + 1], num[i:i + 1], feats[idx_t[i:i + 1]], mask_t[i:i + 1])
        return time.perf_counter() - start

    one_tick()
    return 1.0 / statistics.median(one_tick() for _ in range(args.bound_repeats))


def _group_cpu_s(pgid: int) -> float:
    """CPU seconds (user + system) of every live process in process group ``pgid``."""
    total = 0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid:  # field 5 of stat: the process group
            total += int(fields[11]) + int(fields[12])  # utime, stime (clock ticks)
    return total / os.sysconf("SC_CLK_TCK")


def idle_case(args: argparse.Namespace) -> list[tuple[str, float]]:
    """CPU % of one core of the waiting sim, then of each waiting agent (module docstring)."""
    from rccmarl_common.processes import ProcessGroup, publisher

    out = []
    for who in ("sim", "agents"):
        group = ProcessGroup(tempfile.mkdtemp(prefix=f"bench_idle_{who}_"),
                             stop_signals=(signal.SIGTERM,), stop_timeout_s=20.0)
        try:
            if who == "sim":
                procs = {"sim": group.start("sim", "sim_node", "sim", params={
                    "scenario": args.scenario, "start_timeout_s": 3600.0})}
                needs = [publisher("/sim/step_info", node="/sim")]
            else:
                procs = {f"agent {k}": group.start(
                    f"agent{k}", "agent_node", "agent", params={"vehicle_id": k},
                    namespace=f"/vehicle_{k}") for k in (1, 2, 3)}
                needs = [publisher(f"/vehicle_{k}/control", node=f"/vehicle_{k}/agent")
                         for k in (1, 2, 3)]
            group.wait_ready(needs, 120.0, watch=list(procs.values()))
            time.sleep(3.0)  # imports, discovery and start-up work done
            before = {name: _group_cpu_s(p.pid) for name, p in procs.items()}
            time.sleep(args.idle_s)
            for name, p in procs.items():
                out.append((name, 100.0 * (_group_cpu_s(p.pid) - before[name]) / args.idle_s))
        finally:
            group.close()
    return out


def main() -> int:
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ticks", type=int, default=300)
    parser.add_argument("--scenario", default="S1")
    parser.add_argument("--cases",
                        default="plain,attack,attack-pinned,realtime,realtime-pinned,idle")
    parser.add_argument("--idle-s", type=float, default=10.0,
                        help="seconds of the idle case's CPU measurement")
    parser.add_argument("--attacker-threads", type=int, default=1,
                        help="the attacker node's torch_threads, and the bound's")
    parser.add_argument("--bound-repeats", type=int, default=10)
    parser.add_argument("--targets", default="1,2,3",
                        help="the attacker's targets in the attack and realtime cases")
    args = parser.parse_args()
    cases = [c for c in args.cases.split(",") if c]
    known = {"plain", "attack", "attack-pinned", "realtime", "realtime-pinned", "idle"}
    if not cases or set(cases) - known:
        parser.error(f"--cases must be a comma-separated subset of {sorted(known)}")
    print(f"{args.scenario}, {args.ticks} ticks, sim + 3 agents (+ attacker on vehicle(s) "
          f"{args.targets}, projected BIM-20 eps 0.1) on {os.cpu_count()} cores")
    print(f"{'case':16s} {'ticks/s':>8s} {'p50 ms':>8s} {'p99 ms':>8s} {'drops':>6s} "
          f"{'timeouts':>8s} {'attacked':>8s} {'late':>6s}")
    bound = None
    if any(c.startswith(("attack", "realtime")) for c in cases):
        bound = attack_bound(args)
        print(f"in-process attack bound ({args.attacker_threads} thread(s)): {bound:.1f} "
              "ticks/s")
    for case in cases:
        if case == "idle":
            for name, pct in idle_case(args):
                print(f"idle: {name} waiting costs {pct:.1f} % of a core "
                      f"(over {args.idle_s:g} s)")
            continue
        r = run_case(args, case)
        print(f"{case:16s} {r['ticks_per_s']:8.1f} {r['p50_ms']:8.1f} {r['p99_ms']:8.1f} "
              f"{r['dropped']:6d} {r['timeouts']:8d} {r.get('attacked', '-')!s:>8s} "
              f"{r.get('late', '-')!s:>6s}")
        if case.startswith("attack") and bound is not None:
            print(f"live attack / in-process attack bound: {r['ticks_per_s'] / bound:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
