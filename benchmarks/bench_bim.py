"""Benchmark: BIM-20 attack time by batch size (the curve batched evaluation rests on), policy
forward latency, the FLOP bound, and the attacker node's end-to-end per-frame latency.

Run from the repository root::

    PYTHONPATH=agent_node:attacker_node:rccmarl_common python benchmarks/bench_bim.py
        [--threads 2] [--device cpu|cuda] [--repeats 30] [--checkpoint PATH]
        [--batches 1,3,6,12,24] [--contiguous] [--peak-gflops 150] [--no-node]
        [--node-ticks 40]

For every batch size B it times the policy forward and BIM-20 on B frames (channels_last
images, as ``images_to_tensor`` gives every caller; ``--contiguous`` for NCHW), then prints
the curve of milliseconds per frame with the GFLOP/s each reaches against the FLOP bound: the
encoder's and heads' multiply-adds counted by hooks, one BIM iteration counted as a forward
and the input-gradient backward (the same multiply-adds; weight gradients are not computed).

Target (docs/model.md): BIM-20 on one 160x80 frame and on 3 batched frames each under 100 ms
on 2 CPU cores, so the attacker keeps up with the 10 Hz lockstep simulation.

Node latency (skipped with ``--no-node`` or when there is no ``ros2`` on PATH, i.e. outside
``source ros_ws/env.sh``): starts ``ros2 run attacker_node attacker`` with ``targets:=[2]`` and
then ``targets:=[1,2,3]`` (paper BIM-20, eps 0.1) on a private ROS domain, publishes a
synthetic tick (3 frames + 3 states) at a time from this process and measures, per frame, the
wall time from publishing the clean frame on ``camera/image_raw`` to receiving it on
``camera/image_attacked`` (targeted: attacked; untargeted: relayed).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from typing import Any

import torch
from timing import time_ms

from agent_node.checkpoint import default_checkpoint_path, load_checkpoint
from attacker_node.bim import DEFAULT_VARIANT, VARIANTS, AttackConfig, bim_attack


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    parser.add_argument("--variant", default=DEFAULT_VARIANT, choices=VARIANTS)
    parser.add_argument("--loss", default="intent")
    parser.add_argument(
        "--contiguous", action="store_true",
        help="NCHW-contiguous images instead of the channels_last (NHWC) layout that "
        "images_to_tensor gives every caller (evaluation, attacker node, training)")
    parser.add_argument("--batches", default="1,3,6,12,24",
                        help="batch sizes of the BIM curve (comma-separated)")
    parser.add_argument("--peak-gflops", type=float, default=150.0,
                        help="the cores' fp32 peak for the FLOP bound (2 AVX2-FMA cores)")
    parser.add_argument("--no-node", action="store_true", help="skip the node latency")
    parser.add_argument("--node-ticks", type=int, default=40, help="ticks per node run")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    cfg_iterations = 20
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    loaded = load_checkpoint(args.checkpoint or default_checkpoint_path(), map_location=device)
    model = loaded.model
    layout = torch.contiguous_format if args.contiguous else torch.channels_last
    params = sum(p.numel() for p in model.parameters())
    print(
        f"device={device} torch={torch.__version__} threads={torch.get_num_threads()} "
        f"checkpoint={loaded.checkpoint_id} ({loaded.method}) params={params} "
        f"channels_last={not args.contiguous}"
    )
    fwd_flops = _forward_flops(model, device)
    # one BIM iteration: a forward and the input-gradient backward (same multiply-adds; the
    # weight gradients are not computed); plus the clean and the final forward
    bim_flops = (2 * cfg_iterations + 2) * fwd_flops
    print(f"encoder + heads forward: {fwd_flops / 1e6:.1f} MFLOP per frame; BIM-"
          f"{cfg_iterations}: {bim_flops / 1e9:.2f} GFLOP per frame; at "
          f"{args.peak_gflops:g} GFLOP/s the bound is {bim_flops / args.peak_gflops / 1e6:.1f} "
          "ms per frame")
    cfg = AttackConfig(eps=0.1, iterations=cfg_iterations, variant=args.variant, loss=args.loss)
    gen = torch.Generator().manual_seed(0)
    curve = []
    for batch in (int(b) for b in args.batches.split(",")):
        images = torch.rand(batch, 3, 80, 160, generator=gen).to(device, memory_format=layout)
        numeric = torch.tensor([[0.5, 6.0, 0.0, 0.2, 0.05]]).repeat(batch, 1).to(device)
        neigh = (torch.rand(batch, 2, 64, generator=gen) * 2 - 1).to(device)
        mask = torch.ones(batch, 2, dtype=torch.bool, device=device)

        def forward() -> object:
            with torch.inference_mode():
                return model(images, numeric, neigh, mask)

        def attack() -> object:
            return bim_attack(model, images, numeric, neigh, mask, cfg)

        fwd = time_ms(forward, args.repeats * 5, sync)
        att = time_ms(attack, max(3, args.repeats * 3 // max(batch, 3)), sync)
        curve.append((batch, att[0] / batch))
        print(f"forward       batch={batch}: median {fwd[0]:7.2f} ms  p90 {fwd[1]:7.2f} ms")
        print(
            f"BIM-20 {cfg.variant:<9} batch={batch}: median {att[0]:7.2f} ms  p90 {att[1]:7.2f} ms"
            f"  ({'OK' if att[1] < 100 else 'OVER'} vs 100 ms)"
        )
    print("BIM-20 per frame by batch size: " + ", ".join(
        f"B={b}: {ms:.1f} ms ({bim_flops / ms / 1e6:.1f} GFLOP/s, "
        f"{100 * bim_flops / ms / 1e6 / args.peak_gflops:.0f} % of peak)" for b, ms in curve))
    if not args.no_node:
        if shutil.which("ros2") is None:
            print("node latency: skipped (no ros2 on PATH; source ros_ws/env.sh)")
        else:
            for targets in ((2,), (1, 2, 3)):
                _node_latency(targets, args.node_ticks, args.variant, args.loss)
    return 0


def _forward_flops(model: Any, device: torch.device) -> float:
    """FLOPs (2 per multiply-add) of one frame's encoder and heads, counted by hooks on the
    convolutions and linear layers."""
    total = [0.0]

    def conv(mod: Any, _inp: Any, out: torch.Tensor) -> None:
        k = mod.kernel_size[0] * mod.kernel_size[1] * mod.in_channels // mod.groups
        total[0] += 2.0 * k * out[0].numel()

    def linear(mod: Any, _inp: Any, out: torch.Tensor) -> None:
        total[0] += 2.0 * mod.in_features * out[0].numel()

    hooks = [m.register_forward_hook(conv if isinstance(m, torch.nn.Conv2d) else linear)
             for m in model.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    cfg = model.config
    try:
        with torch.no_grad():
            model(torch.rand(1, 3, cfg.image_height_px, cfg.image_width_px, device=device),
                  torch.zeros(1, cfg.num_numeric, device=device),
                  torch.zeros(1, cfg.max_neighbours, cfg.feature_dim, device=device),
                  torch.ones(1, cfg.max_neighbours, dtype=torch.bool, device=device))
    finally:
        for h in hooks:
            h.remove()
    return total[0]


def _pct(samples: list[float], q: float) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


def _node_latency(targets: tuple[int, ...], ticks: int, variant: str, loss: str) -> None:
    """Frame in -> frame out of the attacker node, per frame, one tick at a time."""
    import numpy as np
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from rccmarl_common.processes import ProcessGroup
    from rccmarl_msgs.msg import AttackReport, VehicleState

    # the project's process runner, on a private domain claimed with its lock
    nodes = ProcessGroup(tempfile.mkdtemp(prefix="bench_bim_node_"))
    nodes.start("attacker", "attacker_node", "attacker", params={
        "targets": list(targets), "variant": variant, "loss": loss, "eps": 0.1,
        "iterations": 20})
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    ctx = Context()
    rclpy.init(context=ctx, domain_id=nodes.domain_id)
    node = rclpy.create_node("bench_attacker_latency", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    ids = (1, 2, 3)
    arrived: dict[tuple[int, int], float] = {}
    durations: list[float] = []

    def on_frame(vid: int, msg: Any) -> None:
        arrived[(vid, msg.header.stamp.sec)] = time.perf_counter()

    img_pubs = {k: node.create_publisher(Image, f"/vehicle_{k}/camera/image_raw", qos)
                for k in ids}
    st_pubs = {k: node.create_publisher(VehicleState, f"/vehicle_{k}/state", qos) for k in ids}
    for k in ids:
        node.create_subscription(Image, f"/vehicle_{k}/camera/image_attacked",
                                 lambda m, k=k: on_frame(k, m), qos)
    node.create_subscription(AttackReport, "/attacker/report",
                             lambda m: durations.append(m.duration_ms), qos)

    def spin_until(cond: Callable[[], bool], timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > end:
                return False
            ex.spin_once(timeout_sec=0.002)
        return True

    rng = np.random.default_rng(0)
    sent: dict[tuple[int, int], float] = {}
    try:
        ok = spin_until(lambda: all(p.get_subscription_count() > 0 for p in img_pubs.values())
                        and all(node.count_publishers(f"/vehicle_{k}/camera/image_attacked")
                                for k in ids), 60.0)
        if not ok:
            print(f"node latency targets={list(targets)}: the attacker did not come up")
            return
        warm = 5
        for sec in range(1, ticks + warm + 1):
            frames = {}
            for k in ids:
                msg = Image(height=80, width=160, encoding="rgb8", step=480)
                msg.data = rng.integers(0, 256, 80 * 160 * 3, dtype=np.uint8).tobytes()
                msg.header.stamp.sec = sec
                frames[k] = msg
            for k in ids:
                sent[(k, sec)] = time.perf_counter()
                img_pubs[k].publish(frames[k])
            for k in ids:
                st = VehicleState(vehicle_id=k, tick=sec, velocity_mps=4.0, x_m=5.0 * k)
                st.header.stamp.sec = sec
                st_pubs[k].publish(st)
            spin_until(lambda: all((k, sec) in arrived for k in ids), 2.0)
            time.sleep(0.02)  # the sim's stepping, roughly
    finally:
        nodes.close()  # SIGINT, SIGKILL after 10 s; releases the domain
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    for label, group in (("attacked", targets), ("relayed", tuple(set(ids) - set(targets)))):
        lat = [(arrived[(k, s)] - sent[(k, s)]) * 1e3 for (k, s) in sent
               if k in group and s > warm and (k, s) in arrived]
        if lat:
            print(f"node targets={str(list(targets)):<9} {label:<8} frame in->out: median "
                  f"{statistics.median(lat):7.2f} ms  p90 {_pct(lat, 0.9):7.2f} ms  "
                  f"max {max(lat):7.2f} ms  ({len(lat)} frames)")
    missing = sum(1 for key in sent if key not in arrived)
    if durations:
        print(f"node targets={str(list(targets)):<9} report duration_ms (batch attack): median "
              f"{statistics.median(durations[warm:] or durations):7.2f} ms; "
              f"frames lost: {missing}")


if __name__ == "__main__":
    raise SystemExit(main())
