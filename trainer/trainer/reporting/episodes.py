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
from trainer.learning.ppo import neighbour_slots
from trainer.rollout.step import (
    TickView,
    attacked_features,
    commands,
    in_vehicle_order,
    observe,
)

__all__ = ["EpisodeMetrics", "EpisodeRunner", "EpisodeTask", "deviation_from_json",
           "episode_from_json", "episode_to_json", "metrics_from_episode"]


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


class _Slot:
    """One episode in flight: its simulator and its running sums."""

    def __init__(self) -> None:
        self.env: Any = None
        self.task: EpisodeTask | None = None
        self.obs: dict[int, Any] = {}
        self.vids: list[int] = []
        self.returns = np.zeros(0)
        self.risks = np.zeros(0)
        self.team_risk = 0.0
        self.devs: list[npt.NDArray[np.float64]] = []
        self.info: Any = None
        self.ticks = 0
        self.rec: Any = None

    def start(self, task: EpisodeTask, env: Any) -> None:
        self.env = env
        self.task = task
        self.obs = self.env.reset(seed=task.seed)
        self.vids = sorted(self.obs)
        n = len(self.vids)
        self.returns, self.risks = np.zeros(n), np.zeros(n)
        self.team_risk, self.devs, self.ticks = 0.0, [], 0
        self.info = self.env.last_info
        self.rec = None
        if task.video is not None:
            from trainer.reporting.video import EpisodeRecorder

            self.rec = EpisodeRecorder(self.env)

    def finished(self) -> bool:
        return (bool(getattr(self.info, "episode_done", False))
                or all(self.obs[v].done for v in self.vids))

    def metrics(self, deviation: bool) -> EpisodeMetrics:
        assert self.task is not None
        statuses = [int(self.obs[v].status) for v in self.vids]
        if self.rec is not None and self.task.video is not None:
            from trainer.reporting.video import write_video

            write_video(self.rec.episode(), self.task.video, label=self.task.video_label)
        return EpisodeMetrics(
            seed=self.task.seed,
            success=[s == Status.GOAL for s in statuses],
            returns=[float(r) for r in self.returns],
            risks=[float(r) for r in self.risks],
            team_reward=float(self.returns.sum()),
            team_risk=self.team_risk,
            ticks=self.ticks,
            statuses=statuses,
            deviation=np.stack(self.devs) if deviation else None,
        )


def _blank(like: TickView) -> TickView:
    """The rows of an empty slot: black images, no live agent (a fixed-shape filler)."""
    n = len(like.vids)
    return TickView(vids=list(like.vids), images=np.zeros_like(like.images),
                    numeric=np.zeros_like(like.numeric), positions=np.zeros_like(like.positions),
                    yaw_rad=np.zeros_like(like.yaw_rad), alive=np.zeros(n, bool))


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
            on_done: Callable[[EpisodeMetrics], None] | None = None) -> list[EpisodeMetrics]:
        """Run every task with ``targets`` (agent indices) camera-attacked and ``senders``'
        outgoing features V2V-attacked (within ``spread`` units) every tick; ``deviation``
        keeps the per-tick action deviation. ``on_done`` is called with each episode as it
        ends (in the order they end); the episodes are returned in the order of ``tasks``."""
        if senders and spread is None:
            raise TrainerError("a V2V attack needs the checkpoint's feature spread")
        pending = list(tasks)
        order = {id(t): i for i, t in enumerate(pending)}
        done: dict[int, EpisodeMetrics] = {}
        pending.reverse()  # pop() takes them in order
        # always ``batch`` slots: the tensors' shapes never depend on how many tasks there are
        slots = [_Slot() for _ in range(self.batch)]
        for i, slot in enumerate(slots):
            if pending:
                slot.start(pending.pop(), self.env(i))
        while any(s.task is not None for s in slots):
            self._tick(slots, targets, senders, deviation, spread)
            for i, slot in enumerate(slots):
                if slot.task is None or not slot.finished():
                    continue
                result = slot.metrics(deviation)
                done[order[id(slot.task)]] = result
                if on_done is not None:
                    on_done(result)
                slot.task = None
                if pending:
                    slot.start(pending.pop(), self.env(i))
        return [done[i] for i in range(len(done))]

    def _tick(self, slots: list[_Slot], targets: tuple[int, ...], senders: tuple[int, ...],
              deviation: bool, spread: FeatureSpread | None) -> None:
        """One tick of every episode in flight: observe, encode, attack, act, step."""
        from agent_node.model import images_to_tensor, raw_to_command

        model = self.model
        fixed = self.batch > 1  # fixed-shape batches: every slot's rows, live or not
        live = [s for s in slots if s.task is not None]
        views = {id(s): observe(s.obs, s.vids) for s in live}
        template = views[id(live[0])]
        rows = slots if fixed else live
        tick_views = [views.get(id(s)) or _blank(template) for s in rows]
        offsets = np.cumsum([0] + [len(v.vids) for v in tick_views])
        k = model.config.max_neighbours
        idx_parts, mask_parts = [], []
        for off, v in zip(offsets, tick_views):
            i, m = neighbour_slots(v.positions[None], v.alive[None], k)
            idx_parts.append(i[0] + off)
            mask_parts.append(m[0])
        idx = torch.from_numpy(np.concatenate(idx_parts))
        mask = torch.from_numpy(np.concatenate(mask_parts))
        images = (tick_views[0].images if len(tick_views) == 1
                  else np.concatenate([v.images for v in tick_views]))
        x = images_to_tensor(images)
        num = torch.from_numpy(np.concatenate([v.numeric for v in tick_views]))
        clean = model.encode(x, num)

        # the camera attack: each slot's live targets, all slots' in one BIM batch
        sel = [[int(off) + i for i in targets if i < len(v.vids) and v.alive[i]]
               if v is views.get(id(s)) else []
               for s, off, v in zip(rows, offsets, tick_views)]
        attacked: dict[int, npt.NDArray[np.uint8]] = {}
        used = clean
        flat = [r for part in sel for r in part]
        if flat and self.attack.iterations > 0 and self.attack.eps > 0:
            used, adv_u8 = self._camera(x, num, clean, idx, mask, sel, len(targets) * len(rows)
                                        if fixed else len(flat))
            start = 0
            for s, part, v, off in zip(rows, sel, tick_views, offsets):
                if part:
                    img = v.images.copy()
                    img[[r - int(off) for r in part]] = adv_u8[start:start + len(part)]
                    attacked[id(s)] = img
                    start += len(part)

        # the V2V attack: per episode (its PGD's shape is that episode's own)
        heard = used
        if senders and self.v2v.active:
            assert spread is not None  # checked in run()
            heard = used.clone()
            for s, off, v in zip(rows, offsets, tick_views):
                if v is not views.get(id(s)):
                    continue
                sending = [i for i in senders if i < len(v.vids) and v.alive[i]]
                if not sending:
                    continue
                lo, hi = int(off), int(off) + len(v.vids)
                t0 = time.perf_counter()
                res = v2v_attack(model, used[lo:hi], used[lo:hi], idx[lo:hi] - lo,
                                 mask[lo:hi], sending, spread, self.v2v)
                self.attack_s += time.perf_counter() - t0
                heard[lo:hi] = res.shared

        out = model.heads(used, heard[idx], mask)
        steer, throttle = raw_to_command(out.mean())
        if deviation:
            c_steer, c_throttle = raw_to_command(model.heads(clean, clean[idx], mask).mean())
            dev = torch.stack(((steer - c_steer).abs(), (throttle - c_throttle).abs()),
                              1).double().numpy()
        means = out.mean().double().numpy()
        for s, off, v in zip(rows, offsets, tick_views):
            if v is not views.get(id(s)):
                continue
            lo, hi = int(off), int(off) + len(v.vids)
            alive = v.alive
            if deviation:
                d_np = dev[lo:hi].copy()
                d_np[~alive] = np.nan
                s.devs.append(d_np)
            if s.info is not None:
                s.risks -= np.where(alive, in_vehicle_order(s.info, "p_tot", s.vids), 0.0)
                s.team_risk -= float(s.info.p_tot_system)
            if s.rec is not None:
                s.rec.before_step(s.obs, means[lo:hi], attacked.get(id(s)))
            res_step = s.env.step(commands(v, steer[lo:hi], throttle[lo:hi]))
            if s.rec is not None:
                s.rec.after_step(res_step)
            s.returns += np.array([res_step.rewards.get(vid, 0.0) if alive[i] else 0.0
                                   for i, vid in enumerate(s.vids)])
            s.ticks += 1
            s.info = res_step.info
            s.obs = res_step.observations

    def _camera(self, x: torch.Tensor, num: torch.Tensor, clean: torch.Tensor,
                idx: torch.Tensor, mask: torch.Tensor, sel: list[list[int]],
                width: int) -> tuple[torch.Tensor, npt.NDArray[np.uint8]]:
        """BIM on the rows ``sel`` (one list per slot), padded to ``width`` rows; each attack
        against its neighbours' clean features, quantised to uint8 as the attacker node
        publishes it. Returns every row's features as then shared (the targets' from their
        attacked images) and the targets' attacked images, in the order of ``sel``."""
        flat = [r for part in sel for r in part]
        noise = None
        if self.attack.resolved_random_start() > 0:
            # each slot's targets start from the draw the attack makes for them alone
            h, w = x.shape[2], x.shape[3]
            noise = torch.cat([start_noise(len(p), h, w, self.attack.seed) for p in sel if p])
        t0 = time.perf_counter()
        feats, adv_u8 = attacked_features(self.model, self.attack, flat, x, num, clean, idx,
                                          mask, width, noise)
        self.attack_s += time.perf_counter() - t0
        return feats, adv_u8.numpy()
