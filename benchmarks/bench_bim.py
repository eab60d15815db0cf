"""Benchmark: BIM-20 attack time (1 frame and 3 frames batched) and policy forward latency.

Run from the repository root::

    PYTHONPATH=agent_node:attacker_node python benchmarks/bench_bim.py [--threads 2]
        [--device cpu|cuda] [--repeats 30] [--checkpoint PATH]

Target (docs/model.md): BIM-20 on one 160x80 frame and on 3 batched frames each under 100 ms
on 2 CPU cores, so the attacker keeps up with the 10 Hz lockstep simulation.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from agent_node.checkpoint import default_checkpoint_path, load_checkpoint
from attacker_node.bim import AttackConfig, bim_attack


def _time(fn: Callable[[], object], repeats: int, sync: Callable[[], None]) -> tuple[float, float]:
    for _ in range(3):  # warm-up: allocator, kernel selection
        fn()
    sync()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        samples.append((time.perf_counter() - start) * 1e3)
    samples.sort()
    p90 = samples[min(len(samples) - 1, int(round(0.9 * (len(samples) - 1))))]
    return statistics.median(samples), p90


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    parser.add_argument("--variant", default="paper", choices=("paper", "projected"))
    parser.add_argument("--loss", default="intent")
    parser.add_argument(
        "--channels-last", action="store_true", help="NHWC images (weights always are)"
    )
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    loaded = load_checkpoint(args.checkpoint or default_checkpoint_path(), map_location=device)
    model = loaded.model
    layout = torch.channels_last if args.channels_last else torch.contiguous_format
    params = sum(p.numel() for p in model.parameters())
    print(
        f"device={device} torch={torch.__version__} threads={torch.get_num_threads()} "
        f"checkpoint={loaded.checkpoint_id} ({loaded.method}) params={params} "
        f"channels_last={args.channels_last}"
    )
    cfg = AttackConfig(eps=0.1, iterations=20, variant=args.variant, loss=args.loss)
    gen = torch.Generator().manual_seed(0)
    for batch in (1, 3):
        images = torch.rand(batch, 3, 80, 160, generator=gen).to(device, memory_format=layout)
        numeric = torch.tensor([[0.5, 6.0, 0.0, 0.2, 0.05]]).repeat(batch, 1).to(device)
        neigh = (torch.rand(batch, 2, 64, generator=gen) * 2 - 1).to(device)
        mask = torch.ones(batch, 2, dtype=torch.bool, device=device)

        def forward() -> object:
            with torch.inference_mode():
                return model(images, numeric, neigh, mask)

        def attack() -> object:
            return bim_attack(model, images, numeric, neigh, mask, cfg)

        fwd = _time(forward, args.repeats * 5, sync)
        att = _time(attack, args.repeats, sync)
        print(f"forward       batch={batch}: median {fwd[0]:7.2f} ms  p90 {fwd[1]:7.2f} ms")
        print(
            f"BIM-20 {cfg.variant:<9} batch={batch}: median {att[0]:7.2f} ms  p90 {att[1]:7.2f} ms"
            f"  ({'OK' if att[1] < 100 else 'OVER'} vs 100 ms)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
