"""In-process experience collector: IntersectionEnv + the policy model, no ROS, many episodes.

Algorithm 1 lines 4-9: every agent acts on its *clean* observation (and its neighbours' clean
features), the action is a seeded Beta sample (or the Beta mean), and the risk and credit of
the state the actions led to (line 8: s_{t+1}, r_t, P_tot,t come from executing a_t) are
stored with the row. Training regenerates adversarial states against the current policy during
the update (:mod:`trainer.learning.ppo`), so none are made here by default; ``generate_adv`` (the
CLI's ``--adversarial``) stores BIM adversarial frames of every agent beside the clean ones
(``EpisodeData.adv_images``) for bags, every ``adv_every_k_ticks``-th tick
(``extra["adv_mask"]`` says which ticks have one).

The live path (the ROS graph: sim node, agent nodes, recorder) produces the same
:class:`~trainer.bags.schema.EpisodeData` through a recorded bag and :mod:`trainer.bags.dataset`;
the trainer takes either (``python -m trainer.train --data BAG ...``). Episodes collected here can
be written to a bag with the live system's topics (:func:`write_bag`, ``python -m
trainer.collect --out BAG``).

Randomness: one numpy Generator samples the actions, another draws the episode seeds of the
env (the env seed sequence); both are in :meth:`Collector.state_dict` so a resumed training
run continues the same sequence.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from agent_node.model import UniversalPolicy, raw_to_command
from trainer.bags.schema import EpisodeData, initial_risk_extra
from trainer.cli import existing_file, guarded, nonnegative_int, positive_int, prepare_output
from trainer.learning.config import TrainConfig
from trainer.rollout.driver import Episode, EpisodeHooks, drive, sim_config
from trainer.rollout.step import in_vehicle_order, policy_step, vehicle_order

__all__ = ["CollectStats", "Collector", "write_bag", "main"]

_LOG = logging.getLogger(__name__)

#: Raw actions are kept strictly inside (0, 1): the Beta log-density is -inf on the boundary.
_RAW_EPS = 1e-6


@dataclass
class CollectStats:
    """Counts and timing of one :meth:`Collector.collect` call."""

    episodes: int = 0
    ticks: int = 0
    samples: int = 0  # alive agent-ticks
    adv_frames: int = 0  # agent images attacked
    wall_s: float = 0.0
    attack_s: float = 0.0

    @property
    def samples_per_s(self) -> float:
        """Collected samples per wall-clock second."""
        return self.samples / self.wall_s if self.wall_s > 0 else 0.0


class Collector:
    """Run episodes of the in-process simulator with a policy model; return EpisodeData.

    Args:
        model: the policy (used under ``torch.no_grad``; its mode is restored afterwards).
        cfg: training configuration (scenario, max_ticks, seed, attack and action settings).
        generate_adv: store BIM adversarial frames beside the clean ones (for bags, and for
            R-CCMARL's ``train_attack_source = "stored"``).
        attack_loss: what those adversaries maximise (``attacker_node.bim.LOSSES``); None:
            the attacker's default (``intent``, the evaluation's).
        sim_overrides: extra ``SimConfig`` fields (e.g. ``{"traffic_count": 0}``).
        rank: the data-parallel rank (:mod:`trainer.learning.distributed`): rank 0 uses the
            single-process seed streams, every other rank streams of its own.
    """

    def __init__(
        self,
        model: UniversalPolicy,
        cfg: TrainConfig,
        generate_adv: bool = False,
        sim_overrides: dict[str, Any] | None = None,
        rank: int = 0,
        attack_loss: str | None = None,
    ) -> None:
        # Imported here so the rest of the trainer (offline learning from bags) does not
        # need pybullet.
        from sim_node.core.env import IntersectionEnv

        self.model = model
        self.cfg = cfg
        self.generate_adv = generate_adv
        self.sim_config = sim_config(cfg.scenario, cfg.max_ticks, sim_overrides)
        self.env = IntersectionEnv(self.sim_config)
        # Two streams so that changing the attack or the number of ticks never shifts the
        # episode seeds (and vice versa).
        seeds = (np.random.SeedSequence(cfg.seed) if rank == 0
                 else np.random.SeedSequence([cfg.seed, rank])).spawn(2)
        self.seed_rng = np.random.Generator(np.random.PCG64(seeds[0]))
        self.action_rng = np.random.Generator(np.random.PCG64(seeds[1]))
        self.episodes_done = 0
        self.attack_config = self._attack_config(attack_loss)

    # ----------------------------------------------------------------- state (resume)
    def state_dict(self) -> dict[str, Any]:
        """RNG states and the episode counter, for exact resume."""
        return {
            "seed_rng": _rng_state(self.seed_rng),
            "action_rng": _rng_state(self.action_rng),
            "episodes_done": self.episodes_done,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`state_dict`."""
        _set_rng_state(self.seed_rng, state["seed_rng"])
        _set_rng_state(self.action_rng, state["action_rng"])
        self.episodes_done = int(state["episodes_done"])

    def close(self) -> None:
        """Release the simulator."""
        self.env.close()

    # ----------------------------------------------------------------- collection
    def collect(
        self, episodes: int, max_samples: int | None = None
    ) -> tuple[list[EpisodeData], CollectStats]:
        """Run up to ``episodes`` episodes, stopping once ``max_samples`` samples are in.

        The episode that reaches ``max_samples`` is cut there (``truncated = True``, with
        bootstrap values of the state after its last row in ``extra``), as PPO's fixed-size
        rollouts do; the memory size of Table 1 is this cap.
        """
        stats = CollectStats()
        start = time.perf_counter()
        recorder = _Recorder(self, stats, max_samples)
        was_training = self.model.training
        self.model.eval()
        try:
            with torch.no_grad():
                drive(lambda _slot: self.env, recorder.seeds(episodes), recorder)
        finally:
            self.model.train(was_training)
        stats.wall_s = time.perf_counter() - start
        return recorder.episodes, stats

    def _attack_config(self, loss: str | None) -> Any:
        from attacker_node.bim import AttackConfig

        return AttackConfig(
            eps=self.cfg.attack_eps,
            iterations=self.cfg.attack_iterations,
            variant=self.cfg.attack_variant,
            loss=AttackConfig.loss if loss is None else loss,
            seed=self.cfg.seed,
        )

    def adversarial(self, step: Any, alive: npt.NDArray[np.bool_],
                    images: npt.NDArray[np.uint8], stats: CollectStats
                    ) -> npt.NDArray[np.uint8]:
        """BIM frames (N, H, W, 3) uint8 of the alive agents of a tick's ``step`` (a
        :class:`~trainer.rollout.step.PolicyStep`), the clean images elsewhere."""
        from attacker_node.bim import bim_attack, quantize_to_uint8

        adv = images.copy()
        start = time.perf_counter()
        sel = torch.from_numpy(np.flatnonzero(alive))
        res = bim_attack(self.model, step.x[sel], step.numeric[sel], step.neighbours[sel],
                         step.mask[sel], self.attack_config)
        eps = self.attack_config.eps if self.attack_config.variant == "projected" else None
        adv[sel.numpy()] = quantize_to_uint8(res.adv_images, step.x[sel], eps).numpy()
        stats.attack_s += time.perf_counter() - start
        stats.adv_frames += int(sel.numel())
        return adv


@dataclass
class _Rows:
    """One collected episode as it runs: its rows so far and what its last tick acted with."""

    initial_risk: dict[str, npt.NDArray[Any]]
    geometry: int
    rows: dict[str, list[npt.NDArray[Any]]] = field(default_factory=dict)
    adv_rows: list[npt.NDArray[np.uint8]] = field(default_factory=list)
    adv_mask: list[bool] = field(default_factory=list)
    #: what the episode videos show (trainer.reporting.render_episode) and the bag carries
    view: dict[str, list[npt.NDArray[Any]]] = field(default_factory=lambda: {
        "yaw_rad": [], "pairwise_risk": [], "traffic_ids": [], "traffic_pose": []})
    samples: int = 0
    #: the tick being stepped: its policy output, raw actions and log-probabilities
    acted: tuple[Any, torch.Tensor, torch.Tensor] | None = None

    def add(self, **row: npt.NDArray[Any]) -> None:
        for key, value in row.items():
            self.rows.setdefault(key, []).append(value)


class _Recorder(EpisodeHooks):
    """The collector's side of :func:`trainer.rollout.driver.drive`: it acts (a seeded Beta
    sample, or the mean), stores the BIM frames, records every row, cuts the episode at the
    sample budget and assembles the :class:`EpisodeData`."""

    def __init__(self, collector: Collector, stats: CollectStats,
                 max_samples: int | None) -> None:
        self.col = collector
        self.stats = stats
        self.max_samples = max_samples
        self.budget: int | None = None  # the samples the running episode may still take
        self.episodes: list[EpisodeData] = []

    def seeds(self, episodes: int) -> Iterator[int]:
        """Each episode's env seed, drawn as it starts, while the sample budget lasts."""
        for _ in range(episodes):
            self.budget = (None if self.max_samples is None
                           else self.max_samples - self.stats.samples)
            if self.budget is not None and self.budget <= 0:
                return
            yield int(self.col.seed_rng.integers(0, 2**31 - 1))

    def start(self, ep: Episode) -> None:
        ep.data = _Rows(initial_risk_extra(*_risk_of(ep.info, ep.vids)),
                        int(getattr(ep.info, "geometry", 0)))

    def act(self, slots: list[Episode | None]) -> list[tuple[Any, Any] | None]:
        (ep,) = slots
        assert ep is not None
        col, d, view_now = self.col, ep.data, ep.view
        alive = view_now.alive
        step = policy_step(col.model, view_now)
        out = step.out
        alpha, beta = out.alpha.double().numpy(), out.beta.double().numpy()
        if col.cfg.deterministic_actions:
            raw = alpha / (alpha + beta)
        else:
            raw = col.action_rng.beta(alpha, beta)
        raw_t = torch.from_numpy(np.clip(raw, _RAW_EPS, 1.0 - _RAW_EPS).astype(np.float32))
        logprob = out.distribution().log_prob(raw_t)
        raw_t = torch.where(torch.from_numpy(alive)[:, None], raw_t, 0.0)
        logprob = torch.where(torch.from_numpy(alive), logprob, 0.0)
        if col.generate_adv:
            adv_now = ep.ticks % col.cfg.adv_every_k_ticks == 0 and bool(alive.any())
            d.adv_rows.append(col.adversarial(step, alive, view_now.images, self.stats)
                              if adv_now else view_now.images.copy())
            d.adv_mask.append(adv_now)
        d.view["yaw_rad"].append(view_now.yaw_rad)
        d.view["pairwise_risk"].append(_pairwise_of(ep.info, ep.vids))  # of s_t, as the sim's
        ids, pose = _traffic_of(getattr(ep.env, "traffic", None))
        d.view["traffic_ids"].append(ids)
        d.view["traffic_pose"].append(pose)
        d.acted = (out, raw_t, logprob)
        return [raw_to_command(raw_t)]

    def after_step(self, ep: Episode, result: Any) -> None:
        d, vids = ep.data, ep.vids
        assert d.acted is not None and ep.acted_view is not None
        view_now = ep.acted_view
        out, raw_t, logprob = d.acted
        alive = view_now.alive
        alive_t = torch.from_numpy(alive)
        p_tot, credit, p_sys = _risk_of(result.info, vids)  # of s_{t+1}: depends on a_t
        d.add(images=view_now.images, numeric=view_now.numeric, positions=view_now.positions,
              raw_actions=raw_t.numpy(), log_probs=logprob.numpy().astype(np.float32),
              values=torch.where(alive_t, out.value, 0.0).numpy(),
              safety=torch.where(alive_t, out.safety, 0.0).numpy(),
              rewards=np.array([result.rewards.get(v, 0.0) if alive[i] else 0.0
                                for i, v in enumerate(vids)], np.float32),
              dones=np.array([bool(result.dones.get(v, False)) and alive[i]
                              for i, v in enumerate(vids)]),
              truncations=np.array([bool(result.truncations.get(v, False)) and alive[i]
                                    for i, v in enumerate(vids)]),
              alive=alive, p_tot=p_tot, credit=credit,
              p_tot_system=np.asarray(p_sys, np.float32),
              status=np.array([int(result.observations[v].status) for v in vids], np.uint8))
        d.samples += int(alive.sum())

    def cut(self, ep: Episode) -> bool:
        return self.budget is not None and ep.data.samples >= self.budget

    def end(self, ep: Episode, cut: bool) -> None:
        # A time-limit end is a truncation (bootstrapped), not a terminal state; so is a cut.
        truncated = cut or any(ep.last.truncations.get(v, False) for v in ep.vids)
        self.stats.ticks += ep.ticks
        self.stats.samples += ep.data.samples
        self.episodes.append(self._assemble(ep, truncated))
        self.stats.episodes += 1
        self.col.episodes_done += 1

    def _assemble(self, ep: Episode, truncated: bool) -> EpisodeData:
        col, d, vids = self.col, ep.data, ep.vids
        arrays = {k: np.stack(v) for k, v in d.rows.items()}
        # Value and safety of the state after the last row: bootstrap of a truncated end.
        # (a vehicle at its time limit is bootstrapped as alive)
        f_view = ep.view
        f_alive = f_view.alive | arrays["truncations"][-1]
        f_out = policy_step(col.model, dataclasses.replace(f_view, alive=f_alive)).out
        extra: dict[str, npt.NDArray[Any]] = {
            "bootstrap_values": f_out.value.numpy().astype(np.float32),
            "bootstrap_safety": f_out.safety.numpy().astype(np.float32),
            **d.initial_risk,
        }
        if col.generate_adv:
            extra["adv_mask"] = np.array(d.adv_mask, dtype=bool)
        extra["geometry"] = np.asarray(d.geometry)
        extra["yaw_rad"] = np.stack(d.view["yaw_rad"])
        extra["pairwise_risk"] = np.stack(d.view["pairwise_risk"])
        if getattr(ep.env, "traffic", None) is not None:
            width = max(len(r) for r in d.view["traffic_ids"])
            extra["traffic_ids"] = np.stack([np.pad(r, (0, width - len(r)))
                                             for r in d.view["traffic_ids"]])
            extra["traffic_pose"] = np.stack([np.pad(r, ((0, width - len(r)), (0, 0)))
                                              for r in d.view["traffic_pose"]])
        episode = EpisodeData(
            episode=col.episodes_done, seed=ep.seed, scenario=col.cfg.scenario,
            vehicle_ids=np.array(vids, dtype=np.int64),
            adv_images=np.stack(d.adv_rows) if col.generate_adv else None,
            truncated=truncated, source="collector", extra=extra, **arrays,
        )
        episode.validate()
        return episode


def _risk_of(
    info: Any, vids: list[int]
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], float]:
    """P_tot, credit (N,) and system P_tot of the state a StepInfoData describes."""
    return (in_vehicle_order(info, "p_tot", vids, np.float32),
            in_vehicle_order(info, "credit", vids, np.float32), float(info.p_tot_system))


def _pairwise_of(info: Any, vids: list[int]) -> npt.NDArray[np.float32]:
    """The (N, N) P_risk matrix of the current tick in ``vids`` order (zeros without info)."""
    n = len(vids)
    if info is None or getattr(info, "pairwise_risk", None) is None:
        return np.zeros((n, n), np.float32)
    order = vehicle_order(info, vids)
    return np.asarray(info.pairwise_risk, np.float32)[np.ix_(order, order)]


def _traffic_of(traffic_fn: Any) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """Traffic ids (M,) and poses (M, 4: x, y, yaw, speed) now; empty without traffic()."""
    if traffic_fn is None:
        return np.zeros(0, np.int64), np.zeros((0, 4), np.float64)
    tr = traffic_fn()
    pose = np.column_stack([tr.xy_m.reshape(-1, 2), tr.yaw_rad, tr.speed_mps])
    return np.asarray(tr.vehicle_ids, np.int64), pose.astype(np.float64)


def _rng_state(rng: np.random.Generator) -> dict[str, Any]:
    state = rng.bit_generator.state
    # PCG64 state ints exceed 64 bits; store them as strings for weights_only checkpoints.
    return {
        "bit_generator": state["bit_generator"],
        "state": str(state["state"]["state"]),
        "inc": str(state["state"]["inc"]),
        "has_uint32": int(state["has_uint32"]),
        "uinteger": int(state["uinteger"]),
    }


def _set_rng_state(rng: np.random.Generator, saved: dict[str, Any]) -> None:
    rng.bit_generator.state = {
        "bit_generator": saved["bit_generator"],
        "state": {"state": int(saved["state"]), "inc": int(saved["inc"])},
        "has_uint32": int(saved["has_uint32"]),
        "uinteger": int(saved["uinteger"]),
    }


def write_bag(path: str | os.PathLike[str], episodes: list[EpisodeData],
              checkpoint_id: str = "") -> Any:
    """Write collected episodes as a rosbag2 with the live system's topics (trainer.bags.bagio)."""
    from trainer.bags.bagio import write_episodes

    return write_episodes(path, episodes, checkpoint_id=checkpoint_id, writer_name="collector")


@guarded("python -m trainer.collect")
def main(argv: list[str] | None = None) -> int:
    """CLI: ``python -m trainer.collect --episodes 4 --out bags/run1 [--checkpoint P]``."""
    from agent_node.checkpoint import default_checkpoint_path, load_checkpoint

    parser = argparse.ArgumentParser(
        prog="python -m trainer.collect",
        description="Collect episodes and write them as a rosbag2: in-process (no ROS) by "
        "default, or with --live through the ROS nodes (sim, agents, recorder); "
        "`python -m trainer.train --data BAG` learns from either.",
    )
    parser.add_argument("--checkpoint", default=None, type=existing_file,
                        help="policy (default: shipped one)")
    parser.add_argument("--episodes", type=positive_int, default=1)
    parser.add_argument("--scenario", default="S1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-ticks", type=positive_int, default=None)
    parser.add_argument("--adversarial", action="store_true",
                        help="store BIM adversarial images beside the clean ones")
    parser.add_argument("--adv-every-k", type=positive_int, default=1)
    parser.add_argument("--attack-iterations", type=nonnegative_int, default=20)
    parser.add_argument("--deterministic", action="store_true", help="act with the Beta mean")
    parser.add_argument("--out", required=True, help="output bag directory")
    parser.add_argument("--threads", type=positive_int, default=2)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    parser.add_argument("--live", action="store_true",
                        help="collect from the live ROS system instead (ros2 run sim, 3 agents "
                        "acting stochastically, the recorder; --adversarial adds the attacker "
                        "in shadow mode); needs `source ros_ws/env.sh`")
    args = parser.parse_args(argv)
    prepare_output(args.out, overwrite=args.overwrite, what="output bag")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.live:
        from trainer.live.live_collect import collect_live

        checkpoint = str(args.checkpoint or default_checkpoint_path())
        collect_live(args.out, checkpoint=checkpoint, episodes=args.episodes,
                     scenario=args.scenario, seed=args.seed, max_ticks=args.max_ticks,
                     adversarial=args.adversarial, attack_iterations=args.attack_iterations)
        return 0
    torch.set_num_threads(args.threads)
    loaded = load_checkpoint(args.checkpoint or default_checkpoint_path())
    cfg = TrainConfig(
        method="mappo", seed=args.seed, scenario=args.scenario, max_ticks=args.max_ticks,
        adv_every_k_ticks=args.adv_every_k, attack_iterations=args.attack_iterations,
        deterministic_actions=args.deterministic, num_threads=args.threads,
        model=loaded.config,
    )
    collector = Collector(loaded.model, cfg, generate_adv=args.adversarial)
    try:
        episodes, stats = collector.collect(args.episodes)
    finally:
        collector.close()
    write_bag(args.out, episodes, checkpoint_id=loaded.checkpoint_id)
    _LOG.info("collected %d episodes, %d samples in %.1f s (%.1f samples/s) -> %s",
              stats.episodes, stats.samples, stats.wall_s, stats.samples_per_s, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

