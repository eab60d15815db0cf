"""Benchmark: policy model latency (agent inference) and a training-sized forward+backward.

Run from the repository root::

    PYTHONPATH=agent_node python benchmarks/bench_model.py [--threads 2] [--device cpu|cuda]

Prints per-call median / p90 for ``encode`` and the full forward at agent batch sizes (1, 3)
under inference mode, and forward+backward of a PPO-style minibatch (default 64).
"""

from __future__ import annotations

import argparse

import torch
from timing import time_ms

from agent_node.model import ModelConfig, UniversalPolicy


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--minibatch", type=int, default=64)
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    cfg = ModelConfig()
    model = UniversalPolicy(cfg).to(device)
    params = sum(p.numel() for p in model.parameters())
    print(f"device={device} threads={torch.get_num_threads()} F={cfg.feature_dim} params={params}")

    def inputs(batch: int) -> tuple[torch.Tensor, ...]:
        return (
            torch.rand(batch, 3, 80, 160, device=device),
            torch.rand(batch, 5, device=device),
            torch.rand(batch, cfg.max_neighbours, cfg.feature_dim, device=device),
            torch.ones(batch, cfg.max_neighbours, dtype=torch.bool, device=device),
        )

    model.eval()
    for batch in (1, 3):
        images, numeric, neigh, mask = inputs(batch)

        def encode() -> object:
            with torch.inference_mode():
                return model.encode(images, numeric)

        def forward() -> object:
            with torch.inference_mode():
                return model(images, numeric, neigh, mask)

        for name, fn in (("encode", encode), ("forward", forward)):
            med, p90 = time_ms(fn, args.repeats, sync)
            print(f"{name:<8} batch={batch:<3}: median {med:6.2f} ms  p90 {p90:6.2f} ms")

    model.train()
    images, numeric, neigh, mask = inputs(args.minibatch)
    actions = torch.rand(args.minibatch, 2, device=device).clamp(0.01, 0.99)

    def train_step() -> object:
        out = model(images, numeric, neigh, mask)
        loss = -out.distribution().log_prob(actions).mean() + out.value.pow(2).mean()
        model.zero_grad(set_to_none=True)
        loss.backward()
        return loss

    med, p90 = time_ms(train_step, max(5, args.repeats // 5), sync)
    print(f"fwd+bwd  batch={args.minibatch:<3}: median {med:6.2f} ms  p90 {p90:6.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
