"""The evaluation's episodes: their metrics and the driver that runs them, several at a time.

:class:`EpisodeRunner` runs the in-process episodes of one model (``sim_node.core.env``, no
ROS) under one condition: camera BIM on some agents' images (:mod:`attacker_node.bim`), PGD on
some agents' outgoing V2V features (:mod:`attacker_node.v2v`), or neither. It keeps ``batch``
episodes in flight, one simulator each, and steps them together: one tick's encoder pass runs
over every agent of every episode, one BIM call over every episode's targeted frames, and the
heads over every agent again, so the work of a tick is a few large batches instead of many
small ones (docs/performance.md has the batch-size curve this rests on).

What an episode is does not change with the batch: the same seed, the same attack (eps,
iterations, step, projection, random start, uint8 quantisation), the same deterministic Beta-mean
actions. With ``batch`` 1 the tensors are exactly those of one episode run alone. With a larger
batch every tensor has a fixed shape whatever the episodes in flight (a finished episode's
slot is filled by the next pending seed, or by blank rows at the end; the attack's rows are
padded to the targets of every slot), and a row of a fixed-shape batch does not depend on the
other rows, so an episode's bits depend only on its seed and the batch size: the same command
gives the same episodes, and a resumed run the same as an unbroken one. Between batch sizes the
kernels' summation order differs in the last bits, which a sign step of BIM can turn into a
different pixel; the evaluation keys its records by the batch size for that reason
(:class:`trainer.reporting.evaluate.EpisodeRecord`).

Metrics (docs/architecture.md conventions): per agent the success (final status GOAL), the
return (sum of rewards) and the risk (``-sum P_tot`` over its live ticks); per team the reward
and the risk (``-sum P_tot_system``); optionally the per-tick action deviation
``|a_attacked - a_clean|`` (Fig. 8).

Pure (numpy, torch, the in-process simulator; no ROS).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from attacker_node.bim import AttackConfig, start_noise
from attacker_node.v2v import FeatureSpread, V2VAttackConfig, v2v_attack
from rccmarl_common.contract import Status
from trainer.bags.schema import pre_action_risk
from trainer.errors import TrainerError
from trainer.rollout.driver import Episode, EpisodeHooks, drive
from trainer.rollout.step import TickView, attacked_features, in_vehicle_order, neighbour_slots

__all__ = ["EpisodeMetrics", "EpisodeRunner", "EpisodeTask", "deviation_from_json",
           "episode_from_json", "episode_to_json", "lost_messages", "metrics_from_episode"]


@dataclass
class EpisodeMetrics:
    """Metrics of one episode (agents in vehicle-id order)."""

    seed: int
    success: list[bool]
    returns: list[float]
    risks: list[float]
    team_reward: float
    team_risk: float
    ticks: int
    statuses: list[int]
    #: (T, N, 2) |steer|, |throttle| deviation (NaN where the agent is done); ``all`` only.
    deviation: npt.NDArray[np.float64] | None = field(default=None, repr=False)


def metrics_from_episode(ep: Any) -> EpisodeMetrics:
    """Metrics of a :class:`trainer.bags.schema.EpisodeData` (e.g. read from a bag)."""
    alive = np.asarray(ep.alive, bool)
    rewards = np.where(alive, np.asarray(ep.rewards, np.float64), 0.0)
    # The risk of each state a vehicle acted in, as the in-process runner sums it.
    pre_p, _, pre_sys = pre_action_risk(ep)
    p_tot = np.where(alive, pre_p.astype(np.float64), 0.0)
    final = np.asarray(ep.status)[-1]
    returns = rewards.sum(axis=0)
    return EpisodeMetrics(
        seed=int(ep.seed),
        success=[bool(int(s) == Status.GOAL) for s in final],
        returns=[float(r) for r in returns],
        risks=[float(-r) for r in p_tot.sum(axis=0)],
        team_reward=float(returns.sum()),
        team_risk=float(-pre_sys.astype(np.float64).sum()),
        ticks=int(alive.shape[0]),
        statuses=[int(s) for s in final],
    )


def episode_to_json(e: EpisodeMetrics) -> dict[str, Any]:
    """JSON-ready dict of one episode (its deviation as nested lists, NaN -> null)."""
    d = {k: v for k, v in asdict(e).items() if k != "deviation"}
    if e.deviation is not None:
        d["deviation"] = [[[None if math.isnan(x) else x for x in a] for a in t]
                          for t in e.deviation.tolist()]
    return d


def deviation_from_json(dev: list[Any]) -> npt.NDArray[np.float64]:
    """A deviation stored as nested lists (null for NaN) back as a (T, N, 2) array."""
    return np.array([[[np.nan if x is None else x for x in a] for a in t] for t in dev],
                    np.float64)


def episode_from_json(d: dict[str, Any]) -> EpisodeMetrics:
    """Inverse of :func:`episode_to_json`."""
    dev = d.get("deviation")
    return EpisodeMetrics(
        seed=int(d["seed"]), success=[bool(x) for x in d["success"]],
        returns=[float(x) for x in d["returns"]], risks=[float(x) for x in d["risks"]],
        team_reward=float(d["team_reward"]), team_risk=float(d["team_risk"]),
        ticks=int(d["ticks"]), statuses=[int(x) for x in d["statuses"]],
        deviation=(None if dev is None else
                   deviation_from_json(dev).reshape(-1, len(d["success"]), 2)),
    )


@dataclass(frozen=True)
class EpisodeTask:
    """One episode to run: its env seed and, optionally, where to write its video."""

    seed: int
    video: Path | None = None
    video_label: str = ""


class _Sums:
    """One evaluation episode's running sums (the metrics so far) and its video recorder."""

    def __init__(self, ep: Episode) -> None:
        n = len(ep.vids)
        self.returns, self.risks = np.zeros(n), np.zeros(n)
        self.team_risk = 0.0
        self.devs: list[npt.NDArray[np.float64]] = []
        self.rec: Any = None
        if ep.task.video is not None:
            from trainer.reporting.video import EpisodeRecorder

            self.rec = EpisodeRecorder(ep.env)
        #: the tick being stepped: the Beta means, the deviation rows, the attacked images
        self.acted: tuple[Any, Any, Any] = (None, None, None)


def _metrics(ep: Episode, deviation: bool) -> EpisodeMetrics:
    """The metrics of a finished evaluation episode (and its video written, if asked for)."""
    task, sums = ep.task, ep.data
    statuses = [int(ep.obs[v].status) for v in ep.vids]
    if sums.rec is not None and task.video is not None:
        from trainer.reporting.video import write_video

        write_video(sums.rec.episode(), task.video, label=task.video_label)
    return EpisodeMetrics(
        seed=task.seed,
        success=[s == Status.GOAL for s in statuses],
        returns=[float(r) for r in sums.returns],
        risks=[float(r) for r in sums.risks],
        team_reward=float(sums.returns.sum()),
        team_risk=sums.team_risk,
        ticks=ep.ticks,
        statuses=statuses,
        deviation=np.stack(sums.devs) if deviation else None,
    )


def _blank(like: TickView) -> TickView:
    """The rows of an empty slot: black images, no live agent (a fixed-shape filler)."""
    n = len(like.vids)
    return TickView(vids=list(like.vids), images=np.zeros_like(like.images),
                    numeric=np.zeros_like(like.numeric), positions=np.zeros_like(like.positions),
                    yaw_rad=np.zeros_like(like.yaw_rad), alive=np.zeros(n, bool))


#: the stream of the message conditions' draws (numpy SeedSequence entropy, with the episode's
#: seed and tick), apart from every other draw of an episode
_LOSS_STREAM = 0x6D7367


def lost_messages(seed: int, tick: int, n: int, senders: tuple[int, ...],
                  p: float) -> npt.NDArray[np.bool_]:
    """Which of an episode's ``n`` agents' features messages of ``tick`` are lost: each of
    ``senders``' with probability ``p`` (all of them at ``p >= 1``), drawn from the episode's
    seed and the tick only, so the losses do not depend on the batch or on other episodes."""
    out = np.zeros(n, dtype=bool)
    chosen = [i for i in senders if i < n]
    if p >= 1:
        out[chosen] = True
    elif chosen:
        draws = np.random.default_rng([_LOSS_STREAM, seed, tick]).random(n)
        out[chosen] = draws[chosen] < p
    return out


class EpisodeRunner:
    """Runs evaluation episodes of one model, ``batch`` at a time (see the module docstring).

    ``make_env()`` builds one in-process simulator (one per slot, built on first use and kept
    for the runner's life; :meth:`close` releases them).
    """

    def __init__(self, model: Any, make_env: Callable[[], Any], attack: AttackConfig,
                 v2v: V2VAttackConfig, batch: int = 1) -> None:
        if batch < 1:
            raise TrainerError(f"the evaluation batch must be >= 1, got {batch}")
        self.model = model
        self.attack = attack
        self.v2v = v2v
        self.batch = batch
        self._make_env = make_env
        self._envs: list[Any] = []
        #: wall seconds spent in the attacks (camera and V2V)
        self.attack_s = 0.0

    def env(self, i: int = 0) -> Any:
        """Slot ``i``'s simulator (built on first use)."""
        while len(self._envs) <= i:
            self._envs.append(self._make_env())
        return self._envs[i]

    def close(self) -> None:
        """Release the simulators."""
        for env in self._envs:
            env.close()
        self._envs = []

    @torch.no_grad()
    def run(self, tasks: Iterable[EpisodeTask], targets: tuple[int, ...] = (),
            senders: tuple[int, ...] = (), deviation: bool = False,
            spread: FeatureSpread | None = None,
            on_done: Callable[[EpisodeMetrics], None] | None = None,
            lost: tuple[int, ...] = (), drop_p: float = 1.0) -> list[EpisodeMetrics]:
        """Run every task with ``targets`` (agent indices) camera-attacked and ``senders``'
        outgoing features V2V-attacked (within ``spread`` units) every tick, and the features
        messages of ``lost`` lost with probability ``drop_p`` (:func:`lost_messages`);
        ``deviation`` keeps the per-tick action deviation. ``on_done`` is called with each
        episode as it ends (in the order they end); the episodes are returned in the order of
        ``tasks``."""
        if senders and spread is None:
            raise TrainerError("a V2V attack needs the checkpoint's feature spread")
        tasks = list(tasks)
        hooks = _Scorer(self, targets, senders, deviation, spread, on_done,
                        {id(t): i for i, t in enumerate(tasks)}, lost, drop_p)
        # always ``batch`` slots: the tensors' shapes never depend on how many tasks there are
        drive(self.env, tasks, hooks, self.batch)
        return [hooks.done[i] for i in range(len(hooks.done))]


class _Scorer(EpisodeHooks):
    """The evaluation's side of :func:`trainer.rollout.driver.drive`: one tick of every
    episode in flight in a few large batches (encode, attack, act), and each episode's
    metrics summed as it steps."""

    def __init__(self, runner: EpisodeRunner, targets: tuple[int, ...],
                 senders: tuple[int, ...], deviation: bool, spread: FeatureSpread | None,
                 on_done: Callable[[EpisodeMetrics], None] | None,
                 order: dict[int, int], lost: tuple[int, ...] = (),
                 drop_p: float = 1.0) -> None:
        self.runner = runner
        self.targets, self.senders = targets, senders
        self.deviation, self.spread, self.on_done = deviation, spread, on_done
        self.order = order
        self.done: dict[int, EpisodeMetrics] = {}
        #: senders whose features messages are lost, and the chance of each loss
        self.lost, self.drop_p = lost, drop_p

    def start(self, ep: Episode) -> None:
        ep.data = _Sums(ep)

    def end(self, ep: Episode, cut: bool) -> None:
        result = _metrics(ep, self.deviation)
        self.done[self.order[id(ep.task)]] = result
        if self.on_done is not None:
            self.on_done(result)

    def before_step(self, ep: Episode) -> None:
        sums, alive = ep.data, ep.view.alive
        means, dev, attacked = sums.acted
        if self.deviation:
            d_np = dev.copy()
            d_np[~alive] = np.nan
            sums.devs.append(d_np)
        if ep.info is not None:
            sums.risks -= np.where(alive, in_vehicle_order(ep.info, "p_tot", ep.vids), 0.0)
            sums.team_risk -= float(ep.info.p_tot_system)
        if sums.rec is not None:
            sums.rec.before_step(ep.obs, means, attacked)

    def after_step(self, ep: Episode, result: Any) -> None:
        assert ep.acted_view is not None
        sums, alive = ep.data, ep.acted_view.alive  # of the state acted in
        if sums.rec is not None:
            sums.rec.after_step(result)
        sums.returns += np.array([result.rewards.get(vid, 0.0) if alive[i] else 0.0
                                  for i, vid in enumerate(ep.vids)])

    def act(self, slots: list[Episode | None]) -> list[tuple[Any, Any] | None]:
        """One tick of every episode in flight: observe, encode, attack, act."""
        from agent_node.model import images_to_tensor, raw_to_command

        runner, model = self.runner, self.runner.model
        fixed = runner.batch > 1  # fixed-shape batches: every slot's rows, live or not
        live = [ep for ep in slots if ep is not None]
        rows: list[Episode | None] = slots if fixed else list(live)
        tick_views = [ep.view if ep is not None else _blank(live[0].view) for ep in rows]
        offsets = np.cumsum([0] + [len(v.vids) for v in tick_views])
        k = model.config.max_neighbours
        idx_parts, mask_parts = [], []
        for off, v in zip(offsets, tick_views):
            i, m = neighbour_slots(v.positions[None], v.alive[None], k)
            idx_parts.append(i[0] + off)
            mask_parts.append(m[0])
        idx = torch.from_numpy(np.concatenate(idx_parts))
        mask = torch.from_numpy(np.concatenate(mask_parts))
        if self.lost:  # a receiver acts without the neighbours whose message was lost
            gone = np.zeros(int(offsets[-1]), dtype=bool)
            for ep, off, v in zip(rows, offsets, tick_views):
                if ep is not None:
                    gone[int(off):int(off) + len(v.vids)] = lost_messages(
                        ep.seed, ep.ticks, len(v.vids), self.lost, self.drop_p)
            mask = mask & ~torch.from_numpy(gone)[idx]
        images = (tick_views[0].images if len(tick_views) == 1
                  else np.concatenate([v.images for v in tick_views]))
        x = images_to_tensor(images)
        num = torch.from_numpy(np.concatenate([v.numeric for v in tick_views]))
        clean = model.encode(x, num)
        used, attacked = self._camera(rows, tick_views, offsets, x, num, clean, idx, mask)
        heard = self._v2v(rows, tick_views, offsets, used, idx, mask)
        out = model.heads(used, heard[idx], mask)
        steer, throttle = raw_to_command(out.mean())
        dev = None
        if self.deviation:
            c_steer, c_throttle = raw_to_command(model.heads(clean, clean[idx], mask).mean())
            dev = torch.stack(((steer - c_steer).abs(), (throttle - c_throttle).abs()),
                              1).double().numpy()
        means = out.mean().double().numpy()
        commands: dict[int, tuple[Any, Any]] = {}
        for ep, off, v in zip(rows, offsets, tick_views):
            if ep is None:
                continue
            lo, hi = int(off), int(off) + len(v.vids)
            ep.data.acted = (means[lo:hi], None if dev is None else dev[lo:hi],
                             attacked.get(id(ep)))
            commands[id(ep)] = (steer[lo:hi], throttle[lo:hi])
        return [None if ep is None else commands[id(ep)] for ep in slots]

    def _camera(self, rows: list[Episode | None], tick_views: list[TickView],
                offsets: npt.NDArray[Any], x: torch.Tensor, num: torch.Tensor,
                clean: torch.Tensor, idx: torch.Tensor, mask: torch.Tensor
                ) -> tuple[torch.Tensor, dict[int, npt.NDArray[np.uint8]]]:
        """The camera attack: each episode's live targets, all episodes' in one BIM batch.
        Returns the features as then shared and each attacked episode's images."""
        runner = self.runner
        sel = [[int(off) + i for i in self.targets if i < len(v.vids) and v.alive[i]]
               if ep is not None else []
               for ep, off, v in zip(rows, offsets, tick_views)]
        attacked: dict[int, npt.NDArray[np.uint8]] = {}
        flat = [r for part in sel for r in part]
        if not (flat and runner.attack.iterations > 0 and runner.attack.eps > 0):
            return clean, attacked
        width = len(self.targets) * len(rows) if runner.batch > 1 else len(flat)
        used, adv_u8 = self._bim(x, num, clean, idx, mask, sel, width)
        start = 0
        for ep, part, v, off in zip(rows, sel, tick_views, offsets):
            if part:
                img = v.images.copy()
                img[[r - int(off) for r in part]] = adv_u8[start:start + len(part)]
                attacked[id(ep)] = img
                start += len(part)
        return used, attacked

    def _v2v(self, rows: list[Episode | None], tick_views: list[TickView],
             offsets: npt.NDArray[Any], used: torch.Tensor, idx: torch.Tensor,
             mask: torch.Tensor) -> torch.Tensor:
        """The V2V attack, per episode (its PGD's shape is that episode's own): what the
        neighbours hear of ``used``."""
        runner = self.runner
        if not (self.senders and runner.v2v.active):
            return used
        assert self.spread is not None  # checked in run()
        heard = used.clone()
        for ep, off, v in zip(rows, offsets, tick_views):
            if ep is None:
                continue
            sending = [i for i in self.senders if i < len(v.vids) and v.alive[i]]
            if not sending:
                continue
            lo, hi = int(off), int(off) + len(v.vids)
            t0 = time.perf_counter()
            res = v2v_attack(runner.model, used[lo:hi], used[lo:hi], idx[lo:hi] - lo,
                             mask[lo:hi], sending, self.spread, runner.v2v)
            runner.attack_s += time.perf_counter() - t0
            heard[lo:hi] = res.shared
        return heard

    def _bim(self, x: torch.Tensor, num: torch.Tensor, clean: torch.Tensor,
             idx: torch.Tensor, mask: torch.Tensor, sel: list[list[int]],
             width: int) -> tuple[torch.Tensor, npt.NDArray[np.uint8]]:
        """BIM on the rows ``sel`` (one list per slot), padded to ``width`` rows; each attack
        against its neighbours' clean features, quantised to uint8 as the attacker node
        publishes it. Returns every row's features as then shared (the targets' from their
        attacked images) and the targets' attacked images, in the order of ``sel``."""
        runner, attack = self.runner, self.runner.attack
        flat = [r for part in sel for r in part]
        noise = None
        if attack.resolved_random_start() > 0:
            # each slot's targets start from the draw the attack makes for them alone
            h, w = x.shape[2], x.shape[3]
            noise = torch.cat([start_noise(len(p), h, w, attack.seed) for p in sel if p])
        t0 = time.perf_counter()
        feats, adv_u8 = attacked_features(runner.model, attack, flat, x, num, clean, idx, mask,
                                          width, noise)
        runner.attack_s += time.perf_counter() - t0
        return feats, adv_u8.numpy()
