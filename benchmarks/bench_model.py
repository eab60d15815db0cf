"""Benchmark: policy model latency (agent inference) and a training-sized forward+backward.

Run from the repository root::

    PYTHONPATH=agent_node python benchmarks/bench_model.py [--threads 2] [--device cpu|cuda]
        [--compile]

Prints per-call median / p90 for ``encode`` and the full forward at agent batch sizes (1, 3)
under inference mode, and forward+backward of a PPO-style minibatch (default 64).
``--compile`` also times the same calls through ``torch.compile`` (inductor) in the same run,
after a warm-up that compiles each shape (its seconds printed), and ends with one
``compiled/eager`` ratio per call (below 1: compiling pays).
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
    parser.add_argument("--compile", action="store_true",
                        help="also time torch.compile (inductor) of each call")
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

    variants = [("eager", model)]
    if args.compile:
        import time

        variants.append(("compiled", torch.compile(model)))
    times: dict[tuple[str, str], float] = {}

    def timed(label: str, name: str, fn) -> None:
        if label == "compiled":
            t0 = time.perf_counter()
            fn()  # compiles this shape
            print(f"  (compiling {name}: {time.perf_counter() - t0:.1f} s)")
        med, p90 = time_ms(fn, args.repeats if "bwd" not in name else max(5, args.repeats // 5),
                           sync)
        times[(label, name)] = med
        print(f"{label:<8} {name:<16}: median {med:7.2f} ms  p90 {p90:7.2f} ms")

    for label, net in variants:
        model.eval()
        for batch in (1, 3, 24):
            images, numeric, neigh, mask = inputs(batch)

            def encode(images=images, numeric=numeric) -> object:
                with torch.inference_mode():
                    return model.encode(images, numeric)

            def forward(net=net, images=images, numeric=numeric, neigh=neigh,
                        mask=mask) -> object:
                with torch.no_grad():
                    return net(images, numeric, neigh, mask)

            if net is model:
                timed(label, f"encode b={batch}", encode)
            timed(label, f"forward b={batch}", forward)

        model.train()
        images, numeric, neigh, mask = inputs(args.minibatch)
        actions = torch.rand(args.minibatch, 2, device=device).clamp(0.01, 0.99)

        def train_step(net=net, images=images, numeric=numeric, neigh=neigh, mask=mask,
                       actions=actions) -> object:
            out = net(images, numeric, neigh, mask)
            loss = -out.distribution().log_prob(actions).mean() + out.value.pow(2).mean()
            model.zero_grad(set_to_none=True)
            loss.backward()
            return loss

        timed(label, f"fwd+bwd b={args.minibatch}", train_step)

    if args.compile:
        for (label, name), med in times.items():
            if label == "compiled":
                print(f"compiled/eager, {name}: {med / times[('eager', name)]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
