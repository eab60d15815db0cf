"""Training entry point: collect -> learn -> checkpoint, for every method; and behaviour cloning.

Usage (also ``ros2 run trainer train``)::

    python -m trainer.train --method rccmarl --iterations 100 --episodes-per-iter 4 \\
        --scenario S1 --seed 0 --out runs/rcc0 [--resume runs/rcc0/ckpt_last.pt] \\
        [--init-checkpoint PATH] [--data BAG [BAG ...]]
    python -m trainer.train --method bc --out runs/bc0   # autopilot clone (DAgger), ~3 min

Every iteration writes ``<out>/ckpt_last.pt``: a policy checkpoint the agent nodes load
(``agent_node.checkpoint``, method recorded) that also carries the full trainer state in
its ``extra["trainer_state"]`` (optimiser, multipliers, RNG states, iteration counter, env seed
sequence), so ``--resume`` continues bit for bit: N iterations in one go equal k iterations
then a resume up to N. ``--iterations`` is the run's total, not the number still to do.
To split a run, pass the same ``--iterations N`` and ``--stop-after k`` (the learning-rate decay
depends on N). Logs: one line per iteration (logging) and TensorBoard events under ``<out>/tb``.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from tqdm import tqdm

from agent_node.checkpoint import LoadedCheckpoint, load_checkpoint, save_checkpoint
from agent_node.errors import CheckpointError
from agent_node.model import ModelConfig, PolicyOutput, UniversalPolicy, images_to_tensor
from attacker_node.bim import VARIANTS
from rccmarl_common.contract import Status, command_to_raw, raw_to_command
from trainer.bags.schema import EpisodeData
from trainer.cli import add_config_arguments, config_kwargs, guarded, prepare_output
from trainer.errors import ConfigError, TrainerError
from trainer.learning import losses
from trainer.learning.config import (
    CREDIT_SIGNS,
    METHODS,
    PRESETS,
    REG_FORMS,
    TRAIN_ATTACK_LOSSES,
    TRAIN_ATTACK_SOURCES,
    BCConfig,
    TrainConfig,
)
from trainer.learning.distributed import SINGLE, Dist, init_from_env
from trainer.learning.lineage import lineage_of, ppo_attack
from trainer.learning.lineage import step as lineage_step
from trainer.learning.methods import get_method, pgd_images
from trainer.learning.ppo import (
    Multipliers,
    build_batch,
    fit_critic,
    forward_frames,
    ppo_update,
)
from trainer.rollout.driver import Episode, EpisodeHooks, drive, make_env
from trainer.rollout.step import attacked_features, neighbour_slots, policy_step

__all__ = ["Trainer", "behaviour_clone", "main"]

_LOG = logging.getLogger(__name__)
STATE_FORMAT = 1


def _seeded_model(config: ModelConfig, seed: int) -> UniversalPolicy:
    """Build the model from ``seed`` without touching the global torch RNG's state."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return UniversalPolicy(config)


def _optimizer_state_to_extra(state: dict[str, Any]) -> dict[str, Any]:
    """Adam's state dict with str keys (checkpoint extras are weights_only dicts of str keys)."""
    return {
        "state": {str(k): v for k, v in state["state"].items()},
        "param_groups": state["param_groups"],
    }


def _optimizer_state_from_extra(saved: dict[str, Any]) -> dict[str, Any]:
    return {
        "state": {int(k): v for k, v in saved["state"].items()},
        "param_groups": saved["param_groups"],
    }


class Trainer:
    """One training run: model, optimiser, multipliers, experience source, logs, checkpoints.

    Args:
        cfg: the run's configuration (its ``model`` is the network shape).
        out_dir: run folder (checkpoints, TensorBoard events).
        init_checkpoint: start from these weights (must match ``cfg.model``).
        data: bag paths to learn from offline instead of collecting in-process.
        episodes: already-loaded episodes to learn from offline (tests, notebooks).
        sim_overrides: extra SimConfig fields for the in-process collector.
        world: this process's rank and world size (:mod:`trainer.learning.distributed`); several
        ranks
            each collect ``episodes_per_iter`` episodes with their own seeds, step together,
            and rank 0 alone logs and writes checkpoints (with every rank's RNG states).
    """

    def __init__(
        self,
        cfg: TrainConfig,
        out_dir: str | Path,
        init_checkpoint: str | Path | None = None,
        data: Sequence[str | Path] | None = None,
        episodes: list[EpisodeData] | None = None,
        sim_overrides: dict[str, Any] | None = None,
        progress: bool = True,
        world: Dist = SINGLE,
    ) -> None:
        self.cfg = cfg
        self.world = world
        self.spec = get_method(cfg.method)
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.progress = progress and world.is_main
        torch.set_num_threads(cfg.num_threads)
        seeds = np.random.SeedSequence(cfg.seed).spawn(3)
        # Rank 0 keeps the single-process streams; every other rank gets its own.
        rank_seeds = seeds if world.rank == 0 else np.random.SeedSequence(
            [cfg.seed, world.rank]).spawn(3)
        #: provenance (trainer.learning.lineage): the start's id and its lineage
        self.init_id: str | None = None
        self.parent_lineage: list[dict[str, Any]] = []
        if init_checkpoint is not None:
            start = self._load(init_checkpoint)
            self.model = start.model
            self.init_id = start.checkpoint_id
            self.parent_lineage = lineage_of(start.checkpoint_id, start.method, start.meta)
        else:
            self.model = _seeded_model(cfg.model, int(seeds[0].generate_state(1)[0]))
        world.broadcast_module_(self.model)
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=cfg.lr_start, eps=cfg.adam_eps
        )
        self.multipliers = Multipliers(cfg.alpha_init, cfg.beta_init)
        self.learn_generator = torch.Generator().manual_seed(
            int(rank_seeds[1].generate_state(1)[0]))
        self.iteration = 0
        self.offline_cursor = 0
        self.offline: list[EpisodeData] | None = episodes
        if data:
            from trainer.bags.dataset import load_episodes

            result = load_episodes([str(p) for p in data])
            if result.report.missing or result.report.episodes_cut:
                _LOG.warning("dataset report:\n%s", result.report.summary())
            self.offline = result.episodes
            if self.offline and world.active:
                self.offline = self.offline[world.rank :: world.world_size]
            if not self.offline:
                raise TrainerError(f"no complete episode in {list(map(str, data))}")
        self.collector: Any = None
        if self.offline is None:
            from trainer.rollout.collector import Collector

            stored = self.spec.constraints and cfg.train_attack_source == "stored"
            self.collector = Collector(self.model, cfg, sim_overrides=sim_overrides,
                                       rank=world.rank, generate_adv=stored,
                                       attack_loss=cfg.train_attack_loss if stored else None)
        self.writer: Any = None
        self.history: list[dict[str, float]] = []
        # The curve's rows so far: they travel in every checkpoint, so a run resumed into
        # another --out folder still writes the whole curve from iteration 1.
        self.curve_rows: list[str] = []

    # ------------------------------------------------------------------ checkpoints
    def _load(self, path: str | Path) -> LoadedCheckpoint:
        try:
            return load_checkpoint(path, expect_config=self.cfg.model)
        except CheckpointError as exc:
            raise TrainerError(
                f"cannot start from {path}: {exc}. The network shape of the run (TrainConfig."
                "model) must equal the checkpoint's; start a fresh run or pass a matching one"
            ) from exc

    def _rank_state(self) -> dict[str, Any]:
        return {
            "learn_generator": self.learn_generator.get_state(),
            "collector": self.collector.state_dict() if self.collector is not None else None,
            "offline_cursor": self.offline_cursor,
        }

    def state_extra(self) -> dict[str, Any]:
        """Everything besides the weights needed to resume exactly (every rank calls it)."""
        state = {
            "format": STATE_FORMAT,
            "iteration": self.iteration,
            "train_config": self.cfg.to_dict(),
            "optimizer": _optimizer_state_to_extra(self.optimizer.state_dict()),
            "alpha": self.multipliers.alpha,
            "beta": self.multipliers.beta,
            "curve": {"header": self._curve_header(), "rows": list(self.curve_rows)},
            "init_checkpoint_id": self.init_id,
            "parent_lineage": list(self.parent_lineage),
            **self._rank_state(),
        }
        if self.world.active:
            state["world_size"] = self.world.world_size
            state["ranks"] = self.world.gather(self._rank_state())
        return state

    def save(self, path: str | Path) -> str:
        """Write a policy checkpoint carrying the trainer state; return its checkpoint_id.

        Every rank must call it (the ranks' states are gathered); rank 0 writes the file.
        """
        extra = {"iteration": self.iteration, "trainer_state": self.state_extra(),
                 **self.provenance()}
        ckpt_id = ""
        if self.world.is_main:
            ckpt_id = save_checkpoint(path, self.model, method=self.cfg.method, extra=extra)
        self.world.barrier()
        return ckpt_id

    def provenance(self) -> dict[str, Any]:
        """``init_checkpoint_id`` and ``lineage`` (trainer.learning.lineage) of this run now."""
        cfg = self.cfg
        init = self.init_id if self.init_id is not None else f"random (seed {cfg.seed})"
        data = "recorded episodes" if self.collector is None else "in-process episodes"
        own = lineage_step(cfg.method, self.iteration, init, ppo_attack(cfg),
                           scenario=cfg.scenario, seed=cfg.seed, data=data,
                           episodes_per_iter=cfg.episodes_per_iter)
        return {"init_checkpoint_id": self.init_id, "lineage": [*self.parent_lineage, own]}

    def resume(self, path: str | Path) -> None:
        """Restore weights and trainer state from a checkpoint written by :meth:`save`."""
        loaded = self._load(path)
        model, meta = loaded.model, loaded.meta
        state = meta.get("trainer_state")
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise TrainerError(
                f"{path} has no trainer state (a policy-only checkpoint?); use "
                "--init-checkpoint to start a new run from its weights"
            )
        saved_cfg = TrainConfig.from_dict(state["train_config"])
        diff = [
            k for k, v in saved_cfg.to_dict().items()
            if k != "iterations" and self.cfg.to_dict()[k] != v
        ]
        if diff:
            raise TrainerError(
                f"cannot resume {path}: its configuration differs in {diff}; resume with the "
                "same options (only --iterations may grow)"
            )
        saved_world = int(state.get("world_size", 1))
        if saved_world != self.world.world_size:
            raise TrainerError(
                f"cannot resume {path}: it was trained with {saved_world} rank(s), this run has "
                f"{self.world.world_size}; resume with the same --nproc-per-node x --nnodes"
            )
        own = state["ranks"][self.world.rank] if self.world.active else state
        self.model.load_state_dict(model.state_dict())
        self.model.train()
        self.optimizer.load_state_dict(_optimizer_state_from_extra(state["optimizer"]))
        self.multipliers = Multipliers(float(state["alpha"]), float(state["beta"]))
        self.learn_generator.set_state(own["learn_generator"])
        if self.collector is not None and own["collector"] is not None:
            self.collector.load_state_dict(own["collector"])
        self.offline_cursor = int(own["offline_cursor"])
        self.iteration = int(state["iteration"])
        self.curve_rows = self._resumed_curve(path, state.get("curve"))
        if "parent_lineage" in state:  # written since lineage exists (2026-12-23)
            self.init_id = state["init_checkpoint_id"]
            self.parent_lineage = list(state["parent_lineage"])
        _LOG.info("resumed %s at iteration %d", path, self.iteration)

    def _resumed_curve(self, path: str | Path, saved: Any) -> list[str]:
        """The curve rows up to the resume point: the checkpoint's, else ``curves.csv``'s.

        Checkpoints written before the curve travelled in them have none; then the rows come
        from ``<out>/curves.csv`` when the run resumes in its own folder, and a warning names
        the iterations the new file will lack when it does not.
        """
        header = self._curve_header()
        rows: list[str] = []
        if isinstance(saved, dict) and saved.get("header") == header:
            rows = [str(r) for r in saved.get("rows", [])]
        else:
            csv = self.out_dir / "curves.csv"
            lines = csv.read_text().splitlines() if csv.is_file() else []
            if lines and lines[0] == header:
                rows = lines[1:]
        rows = [r for r in rows if r and int(r.split(",")[0]) <= self.iteration]
        if self.iteration and len(rows) < self.iteration and self.world.is_main:
            _LOG.warning(
                "%s carries no curve of this format and %s has %d of its %d iterations: the "
                "new curves.csv lacks the others (copy the old run's curves.csv into --out "
                "before resuming to keep them)",
                path, self.out_dir / "curves.csv", len(rows), self.iteration)
        return rows

    # ------------------------------------------------------------------ experience
    def _next_episodes(self) -> tuple[list[EpisodeData], dict[str, float]]:
        cfg = self.cfg
        if self.collector is not None:
            episodes, cstats = self.collector.collect(cfg.episodes_per_iter, cfg.memory_size)
            return episodes, {
                "collect_samples_per_s": cstats.samples_per_s,
                "collect_time_s": cstats.wall_s,
                "attack_time_s": cstats.attack_s,
            }
        assert self.offline is not None
        # Offline: walk the loaded episodes in order, cycling, up to the memory size.
        chosen: list[EpisodeData] = []
        samples = 0
        while len(chosen) < min(cfg.episodes_per_iter, len(self.offline)):
            ep = self.offline[self.offline_cursor % len(self.offline)]
            self.offline_cursor += 1
            chosen.append(ep)
            samples += int(np.asarray(ep.alive).sum())
            if samples >= cfg.memory_size:
                break
        return chosen, {}

    # ------------------------------------------------------------------ loop
    def train(self, stop_after: int | None = None) -> list[dict[str, float]]:
        """Run iterations until ``cfg.iterations``; return the per-iteration statistics.

        ``stop_after`` ends the call once that many iterations are done in total, keeping the
        schedule (learning-rate decay) of the full ``cfg.iterations``; a later resume then
        continues exactly as if the run had never stopped.
        """
        from torch.utils.tensorboard import SummaryWriter

        cfg = self.cfg
        # purge_step drops events a crashed run wrote after the checkpoint it resumes from.
        if self.world.is_main:
            self.writer = SummaryWriter(str(self.out_dir / "tb"), purge_step=self.iteration)
        bar = tqdm(
            total=cfg.iterations, initial=self.iteration, desc=f"{cfg.method}",
            disable=not self.progress, unit="it",
        )
        try:
            last = cfg.iterations if stop_after is None else min(stop_after, cfg.iterations)
            while self.iteration < last:
                stats = self.step()
                bar.update(1)
                bar.set_postfix(ret=f"{stats['mean_return']:.1f}",
                                kl=f"{stats.get('approx_kl', 0.0):.4f}")
        finally:
            bar.close()
            if self.writer is not None:
                self.writer.close()
            if self.collector is not None:
                self.collector.close()
        return self.history

    def step(self) -> dict[str, float]:
        """One iteration: experience -> batch -> PPO update -> log -> checkpoint."""
        cfg = self.cfg
        started = time.perf_counter()
        lr = cfg.learning_rate(self.iteration)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        episodes, extra_stats = self._next_episodes()
        batch = build_batch(episodes, cfg)
        # Warm-up: a clone's critic and safety heads are untrained; fit them before the actor
        # moves, or the first advantages are noise and the policy walks away from the clone.
        if self.iteration < cfg.critic_warmup_iters:
            stats = fit_critic(self.model, batch, cfg, self.learn_generator, self.world)
        else:
            stats = ppo_update(
                self.model, self.optimizer, batch, cfg, self.multipliers, self.learn_generator,
                self.world, attack_eps=cfg.train_attack_eps(self.iteration),
            )
        stats.update(extra_stats)
        stats["learning_rate"] = lr
        # Episode figures over every rank's episodes (one rank: this batch's).
        per_rank = self.world.gather(
            (batch.episode_returns, batch.episode_success, batch.episode_risk,
             batch.num_samples))
        stats["mean_return"] = float(np.mean([x for r in per_rank for x in r[0]]))
        stats["success_rate"] = float(np.mean([x for r in per_rank for x in r[1]]))
        stats["mean_risk"] = float(np.mean([x for r in per_rank for x in r[2]]))
        stats["episodes"] = float(sum(len(r[0]) for r in per_rank))
        stats["samples"] = float(sum(r[3] for r in per_rank))
        stats["iteration_time_s"] = time.perf_counter() - started
        self.iteration += 1
        self.history.append(stats)
        self._add_curve_row(stats)  # before the save, so the checkpoint carries this row
        self.save(self.out_dir / "ckpt_last.pt")
        if self.world.is_main:
            self._log(stats)
            self._write_curve()
        return stats

    #: Columns of ``<out>/curves.csv``, one row per iteration (small enough to commit).
    CURVE_COLUMNS = (
        "mean_return", "success_rate", "mean_risk", "episodes", "samples", "policy_loss",
        "value_loss", "safety_loss", "entropy", "approx_kl", "clip_fraction", "kl_stop",
        "explained_variance", "warmup_explained_variance", "reg", "c1", "c_pi", "c2",
        "alpha", "beta", "attack_linf", "ernie_reg", "critic_only", "learning_rate",
        "collect_time_s", "update_time_s", "iteration_time_s", "train_eps",
    )

    @classmethod
    def _curve_header(cls) -> str:
        return "iteration," + ",".join(cls.CURVE_COLUMNS)

    def _add_curve_row(self, stats: dict[str, float]) -> None:
        """Add this iteration's row, dropping any a resumed run redoes."""
        values = [f"{stats[c]:.6g}" if c in stats else "" for c in self.CURVE_COLUMNS]
        rows = [r for r in self.curve_rows if int(r.split(",")[0]) < self.iteration]
        self.curve_rows = [*rows, ",".join([str(self.iteration), *values])]

    def _write_curve(self) -> None:
        """Write ``curves.csv``: every row so far, a resumed run's earlier ones included."""
        text = "\n".join([self._curve_header(), *self.curve_rows]) + "\n"
        (self.out_dir / "curves.csv").write_text(text)

    def _log(self, stats: dict[str, float]) -> None:
        names = [
            ("mean_return", "return"), ("success_rate", "success"), ("policy_loss", "pi"),
            ("value_loss", "v"), ("safety_loss", "s"), ("entropy", "ent"), ("approx_kl", "kl"),
            ("clip_fraction", "clip"), ("explained_variance", "ev"), ("mean_risk", "risk"),
            ("reg", "D"), ("c_pi", "Cpi"), ("c1", "C1"), ("c2", "C2"), ("alpha", "alpha"),
            ("beta", "beta"), ("ernie_reg", "ernie"), ("train_eps", "eps"),
        ]
        parts = [f"{short} {stats[key]:.4g}" for key, short in names if key in stats]
        _LOG.info("iter %d/%d | %s", self.iteration, self.cfg.iterations, " | ".join(parts))
        if self.writer is not None:
            for key, value in stats.items():
                if math.isfinite(value):
                    self.writer.add_scalar(f"train/{key}", value, self.iteration)
            self.writer.flush()


# ---------------------------------------------------------------------- behaviour cloning


@dataclass
class _CloneData:
    """Frames of (image, numeric, position, alive) with the autopilot's raw action labels."""

    images: list[np.ndarray] = field(default_factory=list)  # (N, H, W, 3) per frame
    numeric: list[np.ndarray] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    alive: list[np.ndarray] = field(default_factory=list)
    labels: list[np.ndarray] = field(default_factory=list)  # (N, 2) raw in [0, 1]
    samples: int = 0


def _clone_rollouts(
    env: Any, data: _CloneData, samples: int, seed_rng: np.random.Generator,
    noise_rng: np.random.Generator, steer_noise: float, model: UniversalPolicy | None,
    teacher: UniversalPolicy | None = None, drive_attack: Any = None,
) -> dict[str, float]:
    """Drive ``samples`` agent-ticks, labelling every live agent with the expert's command.

    The expert is the autopilot, or with ``teacher`` that policy's clean Beta mean
    (distillation). ``model`` None: the expert drives (plus steering noise); otherwise the
    policy's Beta mean drives (DAgger: states the learner visits, labels from the expert), and
    with ``drive_attack`` (an ``AttackConfig``) every second episode it drives with every
    agent's camera attacked, as the evaluation attacks it, so that the states an attack leads
    to are labelled too (the labels always come from the clean images).
    """
    hooks = _CloneHooks(data, data.samples + samples, noise_rng, steer_noise, model, teacher,
                        drive_attack)

    def seeds() -> Any:
        while data.samples < hooks.target:
            yield int(seed_rng.integers(0, 2**31 - 1))

    drive(lambda _slot: env, seeds(), hooks)
    return hooks.counts


class _CloneHooks(EpisodeHooks):
    """Behaviour cloning's side of :func:`trainer.rollout.driver.drive`: label each state
    with the expert's command, act (the expert with steering noise, or the policy, attacked
    in every second episode with ``drive_attack``), stop at the sample target, count goals."""

    def __init__(self, data: _CloneData, target: int, noise_rng: np.random.Generator,
                 steer_noise: float, model: UniversalPolicy | None,
                 teacher: UniversalPolicy | None, drive_attack: Any) -> None:
        self.data, self.target = data, target
        self.noise_rng, self.steer_noise = noise_rng, steer_noise
        self.model, self.teacher, self.drive_attack = model, teacher, drive_attack
        self.counts = {"episodes": 0.0, "agents_ended": 0.0, "goals": 0.0,
                       "attacked_agents_ended": 0.0, "attacked_goals": 0.0}

    def start(self, ep: Episode) -> None:
        # ep.data: this episode is driven under the attack
        ep.data = (self.model is not None and self.drive_attack is not None
                   and int(self.counts["episodes"]) % 2 == 1)
        self.counts["episodes"] += 1

    def _labels(self, ep: Episode) -> npt.NDArray[np.float32]:
        """The expert's raw action of every live agent (0.5 for the done ones)."""
        from sim_node.core.autopilot import drive as autopilot

        tick, vids = ep.view, ep.vids
        if self.teacher is None:
            labels = autopilot(ep.env, [v for v, a in zip(vids, tick.alive) if a])
            raw = np.full((len(vids), 2), 0.5, np.float32)
            for i, v in enumerate(vids):
                if tick.alive[i]:
                    cmd = labels[v]
                    raw[i] = command_to_raw(cmd.steer, cmd.throttle)
            return raw
        raw = policy_step(self.teacher, tick).out.mean().numpy().astype(np.float32)
        raw[~tick.alive] = 0.5
        return raw

    def act(self, slots: list[Episode | None]) -> list[tuple[Any, Any] | None]:
        (ep,) = slots
        assert ep is not None
        tick, model = ep.view, self.model
        raw = self._labels(ep)
        if model is None:
            act = raw.copy()
            act[:, 0] += self.noise_rng.uniform(-1.0, 1.0, len(ep.vids)) * self.steer_noise * 0.5
        elif ep.data and tick.alive.any():
            sel = np.flatnonzero(tick.alive).tolist()

            def hook(x: Any, num: Any, clean: Any, idx: Any, mask: Any,
                     sel: list[int] = sel, model: UniversalPolicy = model) -> Any:
                return attacked_features(model, self.drive_attack, sel, x, num, clean, idx,
                                         mask)[0]

            act = policy_step(model, tick, hook).out.mean().numpy()
        else:
            act = policy_step(model, tick).out.mean().numpy()
        data = self.data
        data.images.append(tick.images)
        data.numeric.append(tick.numeric)
        data.positions.append(tick.positions)
        data.alive.append(tick.alive)
        data.labels.append(raw)
        data.samples += int(tick.alive.sum())
        return [raw_to_command(act[:, 0], act[:, 1])]

    def cut(self, ep: Episode) -> bool:
        return self.data.samples >= self.target

    def end(self, ep: Episode, cut: bool) -> None:
        # Count every agent that ended, also in an episode cut short by the sample target: a
        # round rarely finishes its last episode.
        statuses = np.asarray(ep.info.statuses)
        goals, ended = int(np.sum(statuses == Status.GOAL)), int(np.sum(statuses != Status.ACTIVE))
        self.counts["goals"] += goals
        self.counts["agents_ended"] += ended
        if ep.data:
            self.counts["attacked_goals"] += goals
            self.counts["attacked_agents_ended"] += ended


def _clone_fit(
    model: UniversalPolicy, optimizer: torch.optim.Optimizer, data: _CloneData, epochs: int,
    minibatch: int, shuffle: torch.Generator, adv_eps: float = 0.0, adv_steps: int = 2,
) -> tuple[float, float]:
    """Maximise the Beta log-likelihood of the labels; return the last epoch's (nll, mae).

    With ``adv_eps > 0`` it is adversarial training (Madry et al. 2018) on the images: each
    minibatch also gets a PGD attack (``adv_steps`` steps, random start, L-inf ``adv_eps``,
    every agent of a tick attacked) that maximises the labels' NLL, and the loss is the mean
    of the clean and the attacked NLL; the reported nll and mae stay the clean ones.
    """
    images = np.stack(data.images)
    numeric = torch.from_numpy(np.stack(data.numeric))
    alive = np.stack(data.alive)
    idx, mask = neighbour_slots(np.stack(data.positions), alive, model.config.max_neighbours)
    idx_t, mask_t = torch.from_numpy(idx), torch.from_numpy(mask)
    # Clip into (0.01, 0.99): the Beta density (and its log) is unbounded at the edges.
    targets = torch.from_numpy(np.clip(np.stack(data.labels), 0.01, 0.99))
    valid = torch.from_numpy(alive)
    num_frames = images.shape[0]
    frames_per_mb = max(1, minibatch // images.shape[1])
    model.train()
    nll = mae = float("nan")
    for _ in range(epochs):
        order = torch.randperm(num_frames, generator=shuffle)
        sum_nll = sum_mae = 0.0
        count = 0
        for start in range(0, num_frames, frames_per_mb):
            mb = order[start : start + frames_per_mb]
            x = images_to_tensor(images[mb.numpy()].reshape(-1, *images.shape[2:]))
            out, _ = forward_frames(
                model, x, numeric[mb].reshape(-1, numeric.shape[-1]), idx_t[mb], mask_t[mb]
            )
            mb_valid = valid[mb].reshape(-1)
            target = targets[mb].reshape(-1, 2)
            loss = -losses.masked_mean(out.distribution().log_prob(target), mb_valid)
            if adv_eps > 0.0:
                mb_numeric = numeric[mb].reshape(-1, numeric.shape[-1])

                def policy_fn(z: torch.Tensor, mb: torch.Tensor = mb,
                              mb_numeric: torch.Tensor = mb_numeric) -> PolicyOutput:
                    return forward_frames(model, z, mb_numeric, idx_t[mb], mask_t[mb])[0]

                def label_nll(o: PolicyOutput, _ref: PolicyOutput,
                              target: torch.Tensor = target) -> torch.Tensor:
                    return -o.distribution().log_prob(target)

                adv_x = pgd_images(policy_fn, x, out, label_nll, adv_eps, adv_steps, None,
                                   shuffle)
                adv_nll = -losses.masked_mean(
                    policy_fn(adv_x).distribution().log_prob(target), mb_valid)
                loss_fit = 0.5 * (loss + adv_nll)
            else:
                loss_fit = loss
            optimizer.zero_grad()
            loss_fit.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            with torch.no_grad():
                err = (out.mean() - target).abs().mean(dim=1)
            n_valid = int(mb_valid.sum())
            sum_nll += float(loss.detach()) * n_valid
            sum_mae += float((err * mb_valid).sum())
            count += n_valid
        nll, mae = sum_nll / max(count, 1), sum_mae / max(count, 1)
    model.eval()
    return nll, mae


def _clone_provenance(rounds: int, seed: int, scenario: str, adv_eps: float, adv_steps: int,
                      drive_attack_steps: int, teacher_id: str, init_id: str | None,
                      init_lineage: list[dict[str, Any]] | None) -> dict[str, Any]:
    """``init_checkpoint_id`` and ``lineage`` of a behaviour clone (trainer.learning.lineage)."""
    attack = "none (clean frames only)"
    if adv_eps > 0:
        attack = f"adversarial frames: PGD-{adv_steps} eps {adv_eps:g}"
        if drive_attack_steps:
            attack += f"; the student drives under BIM-{drive_attack_steps} at eps {adv_eps:g}"
    own = lineage_step("bc", rounds, init_id or f"random (seed {seed})", attack,
                       teacher=teacher_id or "sim_node.core.autopilot", scenario=scenario,
                       seed=seed)
    return {"init_checkpoint_id": init_id, "lineage": [*(init_lineage or []), own]}


def _report_round(round_: int, rounds: int, autopilot: bool, roll: dict[str, float],
                  nll: float, mae: float, samples: int, result: dict[str, float],
                  writer: Any) -> None:
    """Log one cloning round, add its figures to ``result`` and TensorBoard (``bc/...``)."""
    expert = "autopilot" if autopilot else "teacher"
    driver = expert if round_ == 0 else "policy"
    ended = int(roll["agents_ended"])
    # A round can end before any agent does (few samples, long episodes): say so rather than
    # log a rate of nothing.
    goals = (f"goal rate {roll['goals'] / ended:.2f} of {ended} agents that ended"
             if ended else "no agent ended")
    attacked_ended = int(roll["attacked_agents_ended"])
    if attacked_ended:
        goals += (f", {roll['attacked_goals'] / attacked_ended:.2f} of the "
                  f"{attacked_ended} that ended under attack")
    _LOG.info("bc round %d/%d (%s drove, %s) | %d samples | nll %.4f | "
              "mean-action abs error %.4f", round_, rounds, driver, goals, samples, nll, mae)
    round_stats = {"nll": nll, "mean_abs_error": mae, "samples": float(samples),
                   "agents_ended": float(ended)}
    if ended:
        round_stats["goal_rate"] = roll["goals"] / ended
        result[f"goal_rate_round{round_}"] = round_stats["goal_rate"]
    if attacked_ended:
        round_stats["attacked_goal_rate"] = roll["attacked_goals"] / attacked_ended
        result[f"attacked_goal_rate_round{round_}"] = round_stats["attacked_goal_rate"]
    result.update({k: v for k, v in round_stats.items()
                   if k not in ("goal_rate", "attacked_goal_rate")})
    if writer is not None:
        for key, value in round_stats.items():
            writer.add_scalar(f"bc/{key}", value, round_)
        writer.flush()


def _clone_extra(cfg: BCConfig, samples: int, result: dict[str, float], autopilot: bool,
                 teacher_id: str, init_id: str | None,
                 init_lineage: list[dict[str, Any]] | None) -> dict[str, Any]:
    """The clone checkpoint's ``extra``: its settings, final fit and provenance."""
    return {"samples": samples, "epochs": cfg.epochs, "dagger_rounds": cfg.dagger_rounds,
            "seed": cfg.seed, "scenario": cfg.scenario, "final_nll": result["nll"],
            "final_mean_abs_error": result["mean_abs_error"],
            "adv_eps": cfg.adv_eps, "adv_steps": cfg.adv_steps,
            "drive_attack_steps": cfg.drive_attack_steps, "teacher": teacher_id,
            "note": "behaviour clone (DAgger) of "
                    + ("sim_node.core.autopilot" if autopilot
                       else f"the policy {teacher_id}")
                    + (f", adversarially trained at eps {cfg.adv_eps}"
                       if cfg.adv_eps > 0 else ""),
            **_clone_provenance(cfg.dagger_rounds, cfg.seed, cfg.scenario, cfg.adv_eps,
                                cfg.adv_steps, cfg.drive_attack_steps, teacher_id, init_id,
                                init_lineage)}


def behaviour_clone(
    out_path: str | Path,
    cfg: BCConfig | None = None,
    *,
    model_config: ModelConfig | None = None,
    sim_overrides: dict[str, Any] | None = None,
    tb_dir: str | Path | None = None,
    init_model: UniversalPolicy | None = None,
    init_id: str | None = None,
    init_lineage: list[dict[str, Any]] | None = None,
    teacher: UniversalPolicy | None = None,
    teacher_id: str = "",
) -> dict[str, float]:
    """Clone an expert into the Beta policy with DAgger; save with method "bc".

    ``cfg`` (:class:`trainer.learning.config.BCConfig`, its defaults if None) holds the run's
    settings; the keywords are what the run starts from. The expert is the sim's rule-based
    autopilot, or ``teacher`` (a trained policy: its clean Beta mean is the label, and it
    drives round 0); with ``adv_eps`` > 0 a teacher is distilled
    into a policy that acts on attacked images as it does on clean ones. ``init_model``
    continues from given weights (e.g. the shipped clone) instead of a seeded initialisation;
    ``adv_eps`` > 0 fits adversarially (:func:`_clone_fit`). ``drive_attack_steps`` > 0: in
    the DAgger rounds every second episode is driven under the evaluation's attack (projected
    BIM of that many steps at ``adv_eps``, intent loss, on every agent), so the states an
    attack leads to get labels.

    Round 0 lets ``sim_node.core.autopilot`` drive (its command plus uniform steering noise of
    +-``steer_noise`` executed, the clean command as the label). Plain cloning drifts off the
    road (compounding errors), so ``dagger_rounds`` DAgger rounds (Ross et al. 2011) follow:
    the policy's Beta mean drives, the autopilot labels the states the policy reaches, and the
    policy is refit on everything collected. Each round adds ``samples`` agent-ticks and runs
    ``epochs`` epochs of Beta log-likelihood maximisation (neighbour slots as at run time).
    With ``tb_dir`` it writes TensorBoard scalars per round (``bc/nll``,
    ``bc/mean_abs_error``, ``bc/goal_rate`` over the agents that ended, ``bc/agents_ended``,
    ``bc/samples``) as the PPO runs do under ``<out>/tb``.
    """
    cfg = cfg if cfg is not None else BCConfig()
    torch.set_num_threads(cfg.num_threads)
    mcfg = model_config if model_config is not None else ModelConfig()
    seeds = np.random.SeedSequence(cfg.seed).spawn(4)
    model = (init_model if init_model is not None
             else _seeded_model(mcfg, int(seeds[0].generate_state(1)[0])))
    seed_rng = np.random.Generator(np.random.PCG64(seeds[1]))
    noise_rng = np.random.Generator(np.random.PCG64(seeds[2]))
    shuffle = torch.Generator().manual_seed(int(seeds[3].generate_state(1)[0]))
    env = make_env(cfg.scenario, cfg.max_ticks, sim_overrides)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    drive_attack = None
    if cfg.drive_attack_steps > 0:
        from attacker_node.bim import AttackConfig

        drive_attack = AttackConfig(eps=cfg.adv_eps, iterations=cfg.drive_attack_steps,
                                    variant="projected", loss="intent", seed=cfg.seed)
    if teacher is not None:
        teacher.eval()
    data = _CloneData()
    result: dict[str, float] = {}
    writer = None
    if tb_dir is not None:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(tb_dir))
    try:
        for round_ in range(cfg.dagger_rounds + 1):
            roll = _clone_rollouts(env, data, cfg.samples, seed_rng, noise_rng, cfg.steer_noise,
                                   None if round_ == 0 else model, teacher, drive_attack)
            nll, mae = _clone_fit(model, optimizer, data, cfg.epochs, cfg.minibatch, shuffle,
                                  cfg.adv_eps, cfg.adv_steps)
            _report_round(round_, cfg.dagger_rounds, teacher is None, roll, nll, mae,
                          data.samples, result, writer)
    finally:
        env.close()
        if writer is not None:
            writer.close()
    ckpt_id = save_checkpoint(out_path, model, method="bc", extra=_clone_extra(
        cfg, data.samples, result, teacher is None, teacher_id, init_id, init_lineage))
    _LOG.info("behaviour clone saved to %s (id %s)", out_path, ckpt_id)
    return result


# ---------------------------------------------------------------------- CLI


#: TrainConfig field -> the option names it had before the options were generated
_ALIASES: dict[str, tuple[str, ...]] = {
    "update_epochs": ("--epochs",), "num_minibatches": ("--minibatches",),
    "critic_warmup_iters": ("--critic-warmup",), "attack_eps_ramp_iters": ("--attack-eps-ramp",),
    "adv_every_k_ticks": ("--adv-every",), "num_threads": ("--threads",),
}
#: TrainConfig field -> its allowed values (TrainConfig.validate checks the rest)
_CHOICES: dict[str, tuple[str, ...]] = {
    "scenario": ("S1", "S2"), "credit_sign": CREDIT_SIGNS, "reg_form": REG_FORMS,
    "train_attack_loss": TRAIN_ATTACK_LOSSES, "train_attack_source": TRAIN_ATTACK_SOURCES,
    "attack_variant": tuple(VARIANTS),
}


#: BCConfig fields set by TrainConfig's options of the same name (--seed, --scenario, ...)
_BC_SHARED = ("seed", "scenario", "max_ticks", "num_threads")


def _add_preset(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="table1", choices=sorted(PRESETS),
                   help="defaults for the options below: table1 (the paper's Table 1) or dual "
                        "(the shipped R-CCMARL runs: --reg-form action --reg-coef 0 --mu-pi "
                        "0.03 --lagrange-lr 2.0); options given explicitly win")


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface (see the module docstring)."""
    p = argparse.ArgumentParser(prog="python -m trainer.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", required=True, choices=[*METHODS, "bc"])
    _add_preset(p)
    p.add_argument("--out", required=True, help="run folder (checkpoints, tb events)")
    p.add_argument("--resume", default=None, help="ckpt_last.pt of the run to continue")
    p.add_argument("--stop-after", type=int, default=None,
                   help="stop once this many iterations are done (resume later, same schedule)")
    p.add_argument("--init-checkpoint", default=None, help="start from these weights")
    p.add_argument("--data", nargs="+", default=None,
                   help="learn offline from these bags (recorded live or by the collector)")
    # every TrainConfig field but the method and the network shape (the start's, or the
    # default), under its own name and the shorter names of the commands written before
    add_config_arguments(p.add_argument_group("TrainConfig (trainer.learning.config)"),
                         TrainConfig, skip=("method", "model"), aliases=_ALIASES,
                         choices=_CHOICES)
    p.add_argument("--no-progress", action="store_true")
    # every BCConfig field but those TrainConfig's options already set, as --bc-<field>
    add_config_arguments(p.add_argument_group("BCConfig, --method bc (trainer.learning.config)"),
                         BCConfig, skip=_BC_SHARED, prefix="bc")
    p.add_argument("--bc-teacher", default=None,
                   help="bc: a checkpoint whose clean Beta mean is the label instead of the "
                        "autopilot's command (it also drives round 0): with --bc-adv-eps, "
                        "robust distillation of that policy")
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The CLI's options: ``--preset``'s values as the defaults, explicit options over them."""
    parser = build_parser()
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out run (else refused unless --resume)")
    first = argparse.ArgumentParser(prog=parser.prog, add_help=False)
    _add_preset(first)
    known, _ = first.parse_known_args(argv)  # only the preset: other errors are parse_args's
    parser.set_defaults(**PRESETS[known.preset])
    return parser.parse_args(argv)


@guarded("python -m trainer.train")
def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the process exit code (2 with a message on a TrainerError)."""
    args = parse_args(argv)
    if args.resume is None and os.environ.get("RANK", "0") == "0":
        # One rank decides (under torchrun the others would find rank 0's fresh folder).
        prepare_output(args.out, overwrite=args.overwrite, what="run folder",
                       resume_hint=True)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    world = SINGLE
    try:
        world = init_from_env()
        if world.active and args.method == "bc":
            raise TrainerError("behaviour cloning runs in one process; start it without torchrun")
        if args.method == "bc":
            bc = BCConfig(**{name: getattr(args, name) for name in _BC_SHARED},
                          **config_kwargs(BCConfig, args, skip=_BC_SHARED, prefix="bc"))
            start = (load_checkpoint(args.init_checkpoint)
                     if args.init_checkpoint is not None else None)
            teacher = load_checkpoint(args.bc_teacher) if args.bc_teacher is not None else None
            behaviour_clone(
                Path(args.out) / "ckpt_last.pt", bc, tb_dir=Path(args.out) / "tb",
                init_model=None if start is None else start.model,
                init_id=None if start is None else start.checkpoint_id,
                init_lineage=(None if start is None else
                              lineage_of(start.checkpoint_id, start.method, start.meta)),
                teacher=None if teacher is None else teacher.model,
                teacher_id=("" if teacher is None
                            else f"{args.bc_teacher} (id {teacher.checkpoint_id})"),
            )
            return 0
        model_config = ModelConfig()
        if args.init_checkpoint is not None:
            # Fine-tuning adopts the initial checkpoint's network shape.
            model_config = load_checkpoint(args.init_checkpoint).config
        elif args.resume is not None:
            model_config = load_checkpoint(args.resume).config
        cfg = TrainConfig(method=args.method, model=model_config,
                          **config_kwargs(TrainConfig, args, skip=("method", "model")))
        trainer = Trainer(cfg, args.out, init_checkpoint=args.init_checkpoint, data=args.data,
                          progress=not args.no_progress, world=world)
        if args.resume is not None:
            trainer.resume(args.resume)
        trainer.train(stop_after=args.stop_after)
    except (TrainerError, CheckpointError, ConfigError) as exc:
        _LOG.error("%s", " ".join(str(exc).split()))  # one line, however long the cause
        return 2
    finally:
        world.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
