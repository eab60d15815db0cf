"""Training throughput on this machine (2 CPU cores by default); prints figures.

1. In-process collection samples/s (sim + rendering + policy, no ROS) with the shipped policy.
2. Samples/s of one whole training iteration per method: the collection above plus the PPO
   update (``TrainConfig`` epochs and minibatches) on the same data, each method on a fresh
   copy of the same weights. R-CCMARL's update includes its fresh PGD adversarial states;
   ERNIE's its inner maximisation. Ends with ``rccmarl/mappo iteration throughput ratio``.
3. Our MAPPO update against stable-baselines3's PPO update (``PPO.train()``) on the same
   CNN (our encoder's convolutions and FC width as an SB3 features extractor), the same
   80x160x3 images, the same number of samples, epochs and minibatch size, both timed on a
   filled rollout buffer only. Ends with ``ppo update vs stable-baselines3`` (ours / theirs,
   samples/s). stable-baselines3 is a pinned reference dependency (ros_ws/requirements.txt).
4. Data-parallel training (``torchrun``, gloo on loopback): samples/s of a MAPPO run with 1
   and with 2 ranks side by side (each rank collects ``--episodes`` episodes per iteration
   with one thread), from the runs' ``iteration_time_s`` after the first iteration. On 2
   cores the gain is bounded: two ranks with one thread each use the same two cores one
   rank with two threads would, and the all-reduce and the wait for the slower rank's
   collection come on top. Ends with ``2-rank/1-rank samples/s ratio``.

Run: ``python benchmarks/bench_train.py [--episodes 4] [--ticks 120] [--threads 2]`` after
``source ros_ws/env.sh`` (the source folders on PYTHONPATH, as pytest.ini lists them). Never
beside a training run: both share the two cores.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import time
from typing import Any

import numpy as np
import torch
from torch import nn

from agent_node.checkpoint import default_checkpoint_path, load_checkpoint
from agent_node.model import ModelConfig
from trainer.learning.config import TrainConfig
from trainer.learning.ppo import Multipliers, build_batch, ppo_update
from trainer.rollout.collector import Collector


def iteration_throughput(args: argparse.Namespace) -> None:
    """Sections 1 and 2: collection, then collection + update per method."""
    loaded = load_checkpoint(default_checkpoint_path())
    base = TrainConfig(method="mappo", max_ticks=args.ticks, num_threads=args.threads,
                       episodes_per_iter=args.episodes, target_kl=None, model=loaded.config)
    collector = Collector(loaded.model, base)
    try:
        collector.collect(1)  # warm-up (first render and pybullet set-up)
        episodes, st = collector.collect(args.episodes)
    finally:
        collector.close()
    print(f"collect:  {st.samples:5d} samples in {st.wall_s:6.2f} s "
          f"= {st.samples_per_s:7.1f} samples/s")
    rates: dict[str, float] = {}
    for method in ("mappo", "risk_only", "rccmarl", "ernie"):
        cfg = dataclasses.replace(base, method=method)
        model = copy.deepcopy(loaded.model)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr_start, eps=cfg.adam_eps)
        batch = build_batch(episodes, cfg)
        start = time.perf_counter()
        ppo_update(model, opt, batch, cfg, Multipliers(0.01, 0.01),
                   torch.Generator().manual_seed(0))
        update_s = time.perf_counter() - start
        rates[method] = batch.num_samples / (st.wall_s + update_s)
        print(f"iteration {method:9s}: {batch.num_samples:5d} samples, collect "
              f"{st.wall_s:6.2f} s + update ({cfg.update_epochs} epochs) {update_s:6.2f} s "
              f"= {rates[method]:7.1f} samples/s")
    print(f"rccmarl/mappo iteration throughput ratio: {rates['rccmarl'] / rates['mappo']:.2f}")


def _sb3_extractor(config: ModelConfig) -> Any:
    """An SB3 features extractor with our encoder's convolutions and FC layer."""
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class Encoder(BaseFeaturesExtractor):  # type: ignore[misc]
        def __init__(self, observation_space: Any) -> None:
            super().__init__(observation_space, features_dim=config.cnn_hidden)
            layers: list[nn.Module] = []
            in_ch = 3
            for i, out_ch in enumerate(config.conv_channels):
                kernel = 5 if i == 0 else 3
                layers += [nn.Conv2d(in_ch, out_ch, kernel, 2, kernel // 2), nn.ReLU()]
                in_ch = out_ch
            self.conv = nn.Sequential(*layers, nn.Flatten())
            with torch.no_grad():
                flat = self.conv(torch.zeros(1, *observation_space.shape)).shape[1]
            self.fc = nn.Sequential(nn.Linear(flat, config.cnn_hidden), nn.ReLU())

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            return self.fc(self.conv(obs))

    return Encoder


def sb3_comparison(args: argparse.Namespace) -> None:
    """Section 3: our MAPPO update vs SB3's PPO update, same CNN, images, batch."""
    try:
        import gymnasium as gym
        from stable_baselines3 import PPO
        from stable_baselines3.common.logger import configure
    except ImportError as exc:
        raise SystemExit(f"bench_train: stable-baselines3 is missing ({exc}); run "
                         "`bash ros_ws/setup.sh` (it installs the pinned reference)") from None
    from trainer.bags.schema import EpisodeData

    config = ModelConfig()
    frames, agents = args.sb3_frames, 3
    samples = frames * agents
    cfg = TrainConfig(method="mappo", num_threads=args.threads, target_kl=None, model=config)
    minibatch = samples // cfg.num_minibatches
    rng = np.random.default_rng(0)

    # ours: one synthetic episode of `frames` ticks x 3 agents (the update does not care
    # where the numbers came from; the shapes and the work are those of a real batch)
    images = rng.integers(0, 256, (frames, agents, 80, 160, 3), dtype=np.uint8)
    ep = EpisodeData(
        episode=0, seed=0, scenario="S1", vehicle_ids=np.arange(1, agents + 1), images=images,
        numeric=rng.normal(size=(frames, agents, 5)).astype(np.float32),
        positions=rng.normal(scale=5, size=(frames, agents, 2)).astype(np.float32),
        raw_actions=rng.uniform(0.1, 0.9, (frames, agents, 2)).astype(np.float32),
        log_probs=np.zeros((frames, agents), np.float32),
        values=np.zeros((frames, agents), np.float32),
        safety=np.zeros((frames, agents), np.float32),
        rewards=rng.normal(size=(frames, agents)).astype(np.float32),
        dones=np.zeros((frames, agents), bool), alive=np.ones((frames, agents), bool),
        p_tot=np.zeros((frames, agents), np.float32), credit=np.zeros((frames, agents),
                                                                       np.float32),
        p_tot_system=np.zeros(frames, np.float32), status=np.zeros((frames, agents), np.uint8),
        truncated=True, extra={"bootstrap_values": np.zeros(agents, np.float32),
                               "bootstrap_safety": np.zeros(agents, np.float32)},
    )
    batch = build_batch([ep], cfg)
    model = load_checkpoint(default_checkpoint_path()).model
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr_start, eps=cfg.adam_eps)
    gen = torch.Generator().manual_seed(0)
    ppo_update(model, opt, batch, dataclasses.replace(cfg, update_epochs=1), Multipliers(0, 0),
               gen)  # warm-up
    start = time.perf_counter()
    ppo_update(model, opt, batch, cfg, Multipliers(0, 0), gen)
    ours_s = time.perf_counter() - start
    ours = samples * cfg.update_epochs / ours_s

    # stable-baselines3: the same images through an identical CNN, a filled rollout buffer
    space = gym.spaces.Box(0, 255, (3, 80, 160), np.uint8)

    class _Env(gym.Env):  # type: ignore[misc]
        observation_space = space
        action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

        def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
            return np.zeros(space.shape, np.uint8), {}

        def step(self, action: Any) -> Any:
            return np.zeros(space.shape, np.uint8), 0.0, False, False, {}

    sb3 = PPO("CnnPolicy", _Env(), n_steps=samples, batch_size=minibatch,
              n_epochs=cfg.update_epochs, learning_rate=cfg.lr_start, device="cpu",
              policy_kwargs={"features_extractor_class": _sb3_extractor(config),
                             "net_arch": [config.head_hidden]}, verbose=0)
    sb3.set_logger(configure(None, []))
    obs = images.reshape(samples, 80, 160, 3).transpose(0, 3, 1, 2)
    buf = sb3.rollout_buffer
    buf.reset()
    with torch.no_grad():
        for i in range(samples):
            o = obs[i : i + 1]
            act, val, logp = sb3.policy(torch.as_tensor(o))
            buf.add(o, act.numpy(), np.zeros(1, np.float32), np.zeros(1, bool), val, logp)
    buf.compute_returns_and_advantage(last_values=torch.zeros(1), dones=np.zeros(1, bool))
    sb3._current_progress_remaining = 1.0
    start = time.perf_counter()
    sb3.train()
    theirs_s = time.perf_counter() - start
    theirs = samples * cfg.update_epochs / theirs_s
    print(f"update on {samples} samples x {cfg.update_epochs} epochs, minibatch {minibatch}: "
          f"ours {ours_s:6.2f} s = {ours:7.1f} samples/s, stable-baselines3 {theirs_s:6.2f} s "
          f"= {theirs:7.1f} samples/s")
    print(f"ppo update vs stable-baselines3: {ours / theirs:.2f}")


def ranks_comparison(args: argparse.Namespace) -> None:
    """Section 4: the same short MAPPO run with 1 and 2 data-parallel ranks."""
    import csv
    import os
    import socket
    import subprocess
    import sys
    import tempfile

    rates: dict[int, float] = {}
    for ranks in (1, 2):
        out = tempfile.mkdtemp(prefix=f"bench_train_{ranks}rank_")
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        env = dict(os.environ, MASTER_ADDR="127.0.0.1", GLOO_SOCKET_IFNAME="lo",
                   OMP_NUM_THREADS="1")
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(ranks),
               "--master-addr", "127.0.0.1", "--master-port", str(port), "-m",
               "trainer.train", "--method", "mappo", "--iterations", str(args.rank_iterations),
               "--episodes-per-iter", str(args.episodes), "--max-ticks", str(args.ticks),
               "--critic-warmup", "0", "--threads", "1", "--no-progress", "--overwrite",
               "--out", out]
        res = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if res.returncode != 0:
            raise SystemExit(f"bench_train: the {ranks}-rank run failed: "
                             f"{res.stderr.strip().splitlines()[-1:]}")
        with open(os.path.join(out, "curves.csv"), newline="") as fh:
            rows = list(csv.DictReader(fh))[1:]  # the first iteration includes start-up
        samples = sum(float(r["samples"]) for r in rows)
        wall = sum(float(r["iteration_time_s"]) for r in rows)
        rates[ranks] = samples / wall
        print(f"data-parallel MAPPO, {ranks} rank(s) x 1 thread: {samples:.0f} samples in "
              f"{wall:6.2f} s = {rates[ranks]:7.1f} samples/s")
    print(f"2-rank/1-rank samples/s ratio: {rates[2] / rates[1]:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=120, help="max ticks per episode")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--sb3-frames", type=int, default=400, help="ticks in the SB3 batch")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rank-iterations", type=int, default=3,
                        help="iterations of each data-parallel run (the first is not timed)")
    parser.add_argument("--sections", default="iteration,sb3,ranks",
                        help="comma-separated subset of iteration, sb3, ranks")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"threads {args.threads}, {args.episodes} episodes x <= {args.ticks} ticks, S1, "
          f"shipped policy")
    sections = set(args.sections.split(","))
    if "iteration" in sections:
        iteration_throughput(args)
    if "sb3" in sections:
        sb3_comparison(args)
    if "ranks" in sections:
        ranks_comparison(args)


if __name__ == "__main__":
    main()
