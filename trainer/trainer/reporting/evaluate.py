"""Evaluation of policies under no attack and BIM attacks (paper 4.2: Tables 2-5, Fig. 6-9).

``python -m trainer.evaluate --checkpoints a.pt b.pt --labels MAPPO R-CCMARL --scenario S1
--episodes 50 --eps 0.1 --iterations 20 --variant projected --out results/s1``

For every checkpoint (method) and every condition (``none``, ``agent1``, ``agent2``,
``agent3``, ``all``) it runs the same episodes (episode ``i`` uses env seed ``seed + i``) of the
in-process simulator. The agents act deterministically with the Beta mean. A targeted agent's
camera image is replaced each tick by its BIM-attacked image: the attack uses the agent's own
numeric features and its neighbours' (clean) features of the same tick, batched over the targets;
the agent then acts on its attacked features, and its neighbours fuse those attacked features
too, which is how the attack spreads through the communication. The conditions ``v2v1``,
``v2v2``, ``v2v3``, ``v2v_all`` and ``camera_v2v_all`` (not run by default) attack the V2V
channel instead or as well: what the chosen agents broadcast is changed by PGD within
``--v2v-eps`` units of each feature dimension's clean spread (:mod:`attacker_node.v2v`,
docs/attacks.md), measured once per checkpoint on ``--spread-episodes`` clean episodes. The
message conditions attack the channel's delivery: ``drop_all`` loses each features message of
each sender with probability ``--drop-p`` (a draw per episode seed, tick and sender), and
``silent_all`` loses every one (what a delay or a drop with probability 1 amounts to in
lockstep, where a late features message is refused as stale); a receiver then acts without that
neighbour on that tick, as the agent node does once ``neighbour_timeout_s`` has passed.

Metrics (docs/architecture.md conventions): per agent the success rate (final status GOAL),
the return (sum of rewards) and the risk (``-sum P_tot`` over the agent's live ticks); per team
the reward (sum of the agents' returns) and the risk (``-sum P_tot_system`` over the ticks). In
the ``all``, ``v2v_all`` and ``camera_v2v_all`` conditions the per-tick action deviation
``|a_attacked - a_clean|`` (steer, throttle; the clean action computed on the clean observation
at the same state) is kept for Fig. 8.

Outputs under ``--out``: ``table_normal.{md,csv}`` (Tables 3/4), ``table_attacks.{md,csv}``
(Tables 2/5), ``table_team.{md,csv}`` (team reward / risk per method x condition),
``fig_team_reward.png`` (Fig. 6-7), ``fig_action_deviation_<method>.png`` (Fig. 8),
``fig_team_risk.png`` (Fig. 9) and ``results.json`` (config and every raw number).

Every finished episode is also appended to ``<out>/episodes.jsonl`` (one JSON line: the
checkpoint id, the condition, the attack settings and the episode's metrics; one file per rank
under torchrun). ``--resume`` goes on in an existing ``--out``: an episode already recorded there
for the same checkpoint (by id), condition, episode seed and attack settings is read back
instead of run, so a long evaluation (5 conditions x 50 episodes per checkpoint) can be split
over several runs, stopped at any point and continued, and ``--episodes`` can grow.
``--reuse SOURCE ...`` reads episodes back from other folders, record files or the committed
archives of ``python -m trainer.pack_episodes`` (:mod:`trainer.reporting.records`) as well, and
copies those it uses into ``<out>/episodes.jsonl``: a 50-episode run can start from a 10-episode
folder, or from ``docs/episodes/`` on a fresh machine.

``--bags`` computes the same metrics from recorded bags
(:func:`trainer.bags.dataset.load_episodes`) instead of running episodes: one bag list per method
(``--bags A.bag --bags B.bag``), all taken as the ``none`` condition unless ``--bag-conditions``
names one condition per ``--bags``.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from attacker_node.bim import DEFAULT_VARIANT, AttackConfig
from attacker_node.errors import AttackError
from attacker_node.v2v import DEFAULT_V2V_EPS, FeatureSpread, V2VAttackConfig
from trainer.cli import (
    add_config_arguments,
    config_kwargs,
    existing_file,
    guarded,
    positive_int,
    prepare_output,
    unique_labels,
)
from trainer.errors import TrainerError
from trainer.learning.distributed import SINGLE, Dist, init_from_env
from trainer.reporting.episodes import (
    EpisodeMetrics,
    EpisodeRunner,
    EpisodeTask,
    episode_from_json,
    episode_to_json,
    metrics_from_episode,
)
from trainer.reporting.records import RecordFile, record_files
from trainer.rollout.driver import make_env

__all__ = [
    "CONDITIONS",
    "MESSAGE_DROPS",
    "CheckpointRunner",
    "PAPER_CONDITIONS",
    "V2V_SENDERS",
    "EvalConfig",
    "EpisodeMetrics",
    "EpisodeRecord",
    "evaluate_checkpoints",
    "metrics_from_episode",
    "results_from_bags",
    "write_outputs",
    "attack_caption",
    "main",
]

_LOG = logging.getLogger(__name__)

#: Condition name -> agents (indices in vehicle-id order 1, 2, 3) whose camera is attacked.
CONDITIONS: dict[str, tuple[int, ...]] = {
    "none": (),
    "agent1": (0,),
    "agent2": (1,),
    "agent3": (2,),
    "all": (0, 1, 2),
    "v2v1": (),
    "v2v2": (),
    "v2v3": (),
    "v2v_all": (),
    "camera_v2v_all": (0, 1, 2),
    "drop_all": (),
    "silent_all": (),
}
#: Condition name -> agents whose outgoing features messages are lost (message attacks) and
#: whether the loss is a draw of ``--drop-p`` (else every message)
MESSAGE_DROPS: dict[str, tuple[tuple[int, ...], bool]] = {
    "drop_all": ((0, 1, 2), True),
    "silent_all": ((0, 1, 2), False),
}
#: Condition name -> agents whose outgoing V2V features are attacked (attacker_node.v2v)
V2V_SENDERS: dict[str, tuple[int, ...]] = {
    "v2v1": (0,),
    "v2v2": (1,),
    "v2v3": (2,),
    "v2v_all": (0, 1, 2),
    "camera_v2v_all": (0, 1, 2),
}
#: the paper's five conditions: the default of ``--conditions``
PAPER_CONDITIONS: tuple[str, ...] = ("none", "agent1", "agent2", "agent3", "all")
#: conditions whose per-tick action deviation is kept (Fig. 8)
DEVIATION_CONDITIONS: tuple[str, ...] = ("all", "v2v_all", "camera_v2v_all")
_CONDITION_TITLES = {
    "none": "No attack",
    "agent1": "Attack on Agent 1",
    "agent2": "Attack on Agent 2",
    "agent3": "Attack on Agent 3",
    "all": "Attack on all",
    "v2v1": "V2V attack on Agent 1's features",
    "v2v2": "V2V attack on Agent 2's features",
    "v2v3": "V2V attack on Agent 3's features",
    "v2v_all": "V2V attack on all features",
    "camera_v2v_all": "Camera and V2V attack on all",
    "drop_all": "Features messages dropped",
    "silent_all": "Features messages withheld",
}
#: the EvalConfig fields of the V2V attack: part of an episode's settings only where the
#: condition attacks the channel, so the camera conditions' records stay as they were
_V2V_FIELDS = ("v2v_eps", "v2v_iterations", "v2v_loss", "spread_episodes", "spread_seed")
_N_AGENTS = 3
#: ``--batch``'s default: the knee of the measured batch curve (docs/performance.md)
DEFAULT_BATCH = 8


@dataclass(frozen=True)
class EvalConfig:
    """Settings of one evaluation run (stored in ``results.json``)."""

    scenario: str = "S1"  # the sim's scenario (S1, S2)
    episodes: int = 50  # episodes per method and condition
    seed: int = 0  # episode i of every method and condition uses seed + i
    eps: float = 0.1  # the camera attack's L-inf budget (pixel units in [0, 1])
    iterations: int = 20  # BIM iterations of the camera attack (0: no attack)
    variant: str = DEFAULT_VARIANT  # BIM variant: projected (the protocol's) or paper (eq. 6)
    loss: str = "intent"  # what the camera attack maximises (intent, kl, eq7)
    #: half-width of the attack's uniform random start (pixels); None: the loss's default
    random_start: float | None = None
    #: the conditions run: none, agent1, agent2, agent3, all (the paper's five, the
    #: default), v2v1, v2v2, v2v3, v2v_all, camera_v2v_all, drop_all, silent_all
    conditions: tuple[str, ...] = PAPER_CONDITIONS
    max_ticks: int | None = None  # override SimConfig's episode length (ticks), None = keep
    #: the V2V feature attack's L-inf budget in units of each feature dimension's clean spread
    v2v_eps: float = DEFAULT_V2V_EPS
    v2v_iterations: int = 10  # V2V PGD steps
    v2v_loss: str = "intent"  # what the V2V attack maximises (intent, kl, eq7)
    #: clean episodes measuring each checkpoint's feature spread (the V2V budget's unit)
    spread_episodes: int = 5
    #: env seed of the first of them (40000-40009 are reserved for it, docs/protocol.md)
    spread_seed: int = 40000
    #: the drop_all condition's probability of losing each features message
    drop_p: float = 0.5
    #: episodes stepped together (trainer.reporting.episodes): an episode's bits depend on
    #: its seed and this, so it is part of every record's settings where it is not 1
    batch: int = 1

    def __post_init__(self) -> None:
        unknown = [c for c in self.conditions if c not in CONDITIONS]
        if unknown:
            raise TrainerError(
                f"unknown condition(s) {unknown}; use a comma-separated subset of "
                f"{list(CONDITIONS)}"
            )
        if not self.conditions:
            raise TrainerError("no conditions given; use e.g. --conditions none,all")
        if self.episodes < 1:
            raise TrainerError(f"--episodes must be >= 1, got {self.episodes}")
        if self.max_ticks is not None and self.max_ticks < 1:
            raise TrainerError(f"--max-ticks must be >= 1, got {self.max_ticks}")
        if self.batch < 1:
            raise TrainerError(f"--batch must be >= 1, got {self.batch}")
        if self.spread_episodes < 1:
            raise TrainerError(f"--spread-episodes must be >= 1, got {self.spread_episodes}")
        if not 0 < self.drop_p <= 1:
            raise TrainerError(f"--drop-p must be in (0, 1], got {self.drop_p}")
        try:
            self.v2v_attack()
        except AttackError as exc:
            raise TrainerError(f"bad V2V attack settings: {exc}") from None
        try:  # the camera attack's own checks, random start included
            self.attack_config()
        except AttackError as exc:
            raise TrainerError(f"bad attack settings: {exc}") from None

    def attack_config(self) -> AttackConfig:
        """The camera attack; its random start is drawn from ``seed``."""
        return AttackConfig(eps=self.eps, iterations=self.iterations, variant=self.variant,
                            loss=self.loss, seed=self.seed, random_start=self.random_start)

    def v2v_attack(self) -> V2VAttackConfig:
        """The :class:`attacker_node.v2v.V2VAttackConfig` of the ``v2v*`` conditions."""
        return V2VAttackConfig(eps=self.v2v_eps, iterations=self.v2v_iterations,
                               loss=self.v2v_loss, seed=self.seed)

    def episode_seeds(self) -> list[int]:
        """Env seed of each episode: ``seed + i`` (the same for every method and condition)."""
        return [self.seed + i for i in range(self.episodes)]


class EpisodeRecord:
    """The finished episodes of an evaluation folder (``episodes*.jsonl``, append-only).

    An entry is keyed by the checkpoint id, the condition, the episode seed and everything of
    :class:`EvalConfig` an episode depends on (scenario, attack settings, episode length), so a
    resumed run reuses only episodes that it would otherwise run identically. A run killed while
    writing leaves at most a partial last line, which is dropped (and cut from the file) with a
    warning; any other unreadable line names the file and line as damaged
    (:class:`trainer.reporting.records.RecordFile`).

    ``reuse`` names further sources, read only (other evaluation folders, record files, archives
    of ``python -m trainer.pack_episodes``): an episode found there is copied into this folder's
    record when it is used, so the folder stands alone for a later ``--resume``.
    """

    def __init__(self, folder: str | os.PathLike[str], cfg: EvalConfig, rank: int = 0,
                 world_size: int = 1,
                 reuse: tuple[str | os.PathLike[str], ...] = ()) -> None:
        self.folder = Path(folder)
        self.settings = self._settings(cfg)
        self.v2v_settings = {k: getattr(cfg, k) for k in _V2V_FIELDS}
        self.drop_p = cfg.drop_p
        self.entries: dict[tuple[str, str, int], EpisodeMetrics] = {}
        self.foreign: set[tuple[str, str, int]] = set()
        self.reused = 0
        name = "episodes.jsonl" if world_size == 1 else f"episodes.rank{rank}.jsonl"
        self.path = self.folder / name
        for path in sorted(self.folder.glob("episodes*.jsonl")):
            self._load(path, truncate=path == self.path, foreign=False)
        sources = [f for src in reuse for f in record_files(src)]
        for path in sources:
            self._load(path, truncate=False, foreign=True)

    @staticmethod
    def _settings(cfg: EvalConfig) -> dict[str, Any]:
        d = _config_dict(cfg)
        for k in ("episodes", "seed", "conditions", "drop_p", *_V2V_FIELDS):
            d.pop(k)
        if cfg.attack_config().resolved_random_start() > 0:
            # the random start is one draw from the evaluation's --seed (its first episode's
            # seed, attacker_node.bim.start_noise), so such an episode depends on it too
            d["attack_seed"] = cfg.seed
        if d["random_start"] is None:  # the loss's default: as recorded before it was settable
            d.pop("random_start")
        if d["batch"] == 1:  # one episode at a time: as recorded before batching
            d.pop("batch")
        return d

    def _settings_of(self, condition: str) -> dict[str, Any]:
        """What an episode of ``condition`` depends on: the V2V attack too where it is on."""
        if condition in V2V_SENDERS:
            return {**self.settings, "v2v": self.v2v_settings}
        if condition in MESSAGE_DROPS and MESSAGE_DROPS[condition][1]:
            return {**self.settings, "drop_p": self.drop_p}
        return self.settings

    def _load(self, path: Path, truncate: bool, foreign: bool) -> None:
        record = RecordFile(path)
        for number, entry in enumerate(record.entries, 1):
            if entry["settings"] != self._settings_of(str(entry["condition"])):
                continue
            key = (str(entry["checkpoint_id"]), str(entry["condition"]),
                   int(entry["episode"]["seed"]))
            if foreign and key in self.entries:
                continue  # this folder's own record wins
            try:
                self.entries[key] = episode_from_json(entry["episode"])
            except (ValueError, KeyError, TypeError) as exc:
                raise TrainerError(f"episode record {path} is damaged: entry {number} "
                                   f"({type(exc).__name__}: {exc})") from None
            if foreign:
                self.foreign.add(key)
        if truncate and record.good_bytes < path.stat().st_size:
            with open(path, "r+b") as fh:
                fh.truncate(record.good_bytes)

    def get(self, checkpoint_id: str, condition: str, seed: int,
            label: str = "") -> EpisodeMetrics | None:
        """The recorded episode, or None; counts what is reused. An episode from a ``reuse``
        source is appended to this folder's record (under ``label``) first."""
        key = (checkpoint_id, condition, seed)
        found = self.entries.get(key)
        if found is not None:
            self.reused += 1
            if key in self.foreign:
                self.put(checkpoint_id, label, condition, found)
                self.foreign.discard(key)
        return found

    def put(self, checkpoint_id: str, label: str, condition: str, e: EpisodeMetrics) -> None:
        """Append one finished episode (flushed and synced: a kill loses nothing before it)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        line = json.dumps({"checkpoint_id": checkpoint_id, "label": label,
                           "condition": condition, "settings": self._settings_of(condition),
                           "episode": episode_to_json(e)}, allow_nan=False)
        with open(self.path, "a") as fh:
            fh.write(line + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        self.entries[(checkpoint_id, condition, e.seed)] = e


class CheckpointRunner:
    """The :class:`trainer.reporting.episodes.EpisodeRunner` of one model under ``cfg``, and
    its V2V budget unit (measured on first use): what the evaluation and the benchmarks run
    episodes with (:meth:`run_condition`)."""

    def __init__(self, model: Any, cfg: EvalConfig) -> None:
        self.model = model
        self.cfg = cfg
        attack = cfg.attack_config()
        self.episodes = EpisodeRunner(model, lambda: make_env(cfg.scenario, cfg.max_ticks),
                                      attack, cfg.v2v_attack(), cfg.batch)
        self.spread: FeatureSpread | None = None

    def feature_spread(self, checkpoint_id: str) -> FeatureSpread:
        """The V2V budget's unit for this model: measured on its first use, then kept."""
        if self.spread is None:
            from trainer.reporting.feature_spread import measure_spread

            self.spread = measure_spread(self.episodes.env(0), self.model, checkpoint_id,
                                         self.cfg.spread_episodes, self.cfg.spread_seed)
        return self.spread

    def run_condition(
        self, cond: str, tasks: list[EpisodeTask], checkpoint_id: str,
        finished: Callable[[EpisodeMetrics], None] | None = None,
    ) -> list[EpisodeMetrics]:
        """The episodes of ``tasks`` under condition ``cond`` (a key of :data:`CONDITIONS`)."""
        senders = V2V_SENDERS.get(cond, ())
        lost, drawn = MESSAGE_DROPS.get(cond, ((), False))
        return self.episodes.run(
            tasks, CONDITIONS[cond], senders, cond in DEVIATION_CONDITIONS,
            self.feature_spread(checkpoint_id) if senders else None, finished,
            lost=lost, drop_p=self.cfg.drop_p if drawn else 1.0)

    def close(self) -> None:
        """Release the simulators."""
        self.episodes.close()


def _load_models(paths: list[str]) -> list[Any]:
    """Load every checkpoint; all must share the first one's network shape."""
    from agent_node.checkpoint import CheckpointError, LoadedCheckpoint, load_checkpoint

    if not paths:
        raise TrainerError("no checkpoints given; pass --checkpoints A.pt [B.pt ...]")
    loaded: list[LoadedCheckpoint] = []
    for path in paths:
        if not Path(path).is_file():
            raise TrainerError(f"checkpoint {path} does not exist")
        expect = loaded[0].config if loaded else None
        try:
            loaded.append(load_checkpoint(path, expect_config=expect))
        except CheckpointError as exc:
            if expect is not None and "differs from the expected" in str(exc):
                raise TrainerError(
                    f"checkpoint {path} has another network shape than {paths[0]} "
                    f"(all evaluated checkpoints must share one ModelConfig): {exc}"
                ) from exc
            raise TrainerError(f"cannot load checkpoint {path}: {exc}") from exc
    return loaded


class _Sweep:
    """One condition of one checkpoint at a time, for :func:`evaluate_checkpoints`: this
    rank's share of the seeds, recorded episodes read back, the rest run and recorded, and
    the ranks' episodes gathered back in seed order."""

    def __init__(self, seeds: list[int], world: Dist, record: EpisodeRecord | None, bar: Any,
                 videos: int, video_dir: str | os.PathLike[str] | None) -> None:
        self.seeds, self.world, self.record, self.bar = seeds, world, record, bar
        self.videos, self.video_dir = videos, video_dir

    def _mine(self) -> list[tuple[int, int]]:
        """(index, seed) of this rank's episodes: rank r runs i % world_size == r."""
        w = self.world
        return [(i, seed) for i, seed in enumerate(self.seeds) if i % w.world_size == w.rank]

    def condition(self, runner: CheckpointRunner, label: str, ck: Any, cond: str
                  ) -> tuple[list[EpisodeMetrics], float | None]:
        """The condition's episodes in seed order, and the wall seconds per episode run
        (None when every episode was read back)."""
        start = time.perf_counter()
        record, world = self.record, self.world
        found: dict[int, EpisodeMetrics] = {}
        tasks = []
        self.bar.set_postfix_str(f"{label}/{cond}")
        for i, seed in self._mine():
            done = record.get(ck.checkpoint_id, cond, seed, label) if record is not None else None
            if done is not None:
                found[seed] = done
                self.bar.update(1)
                continue
            video = (Path(self.video_dir) / f"{_safe(label)}_{cond}_seed{seed}.mp4"
                     if i < self.videos and self.video_dir is not None else None)
            tasks.append(EpisodeTask(seed, video, f"{label}: {_CONDITION_TITLES[cond]}"))

        def finished(e: EpisodeMetrics) -> None:
            if record is not None:
                record.put(ck.checkpoint_id, label, cond, e)
            self.bar.update(1)

        fresh = runner.run_condition(cond, tasks, ck.checkpoint_id, finished)
        found.update((e.seed, e) for e in fresh)
        eps_list = [found[seed] for _, seed in self._mine()]
        ran = len(fresh)
        if world.active:
            # rank r holds episodes r, r + W, ...: interleave them back in order
            parts = world.gather(eps_list)
            eps_list = [parts[i % world.world_size][i // world.world_size]
                        for i in range(len(self.seeds))]
            ran = sum(n for (n,) in world.gather([ran]))
        # wall time over the episodes run (not read back), all ranks
        return eps_list, ((time.perf_counter() - start) / ran if ran else None)


def evaluate_checkpoints(
    paths: list[str], labels: list[str], cfg: EvalConfig, progress: bool = True,
    videos: int = 0, video_dir: str | os.PathLike[str] | None = None,
    world: Dist = SINGLE, record_dir: str | os.PathLike[str] | None = None,
    reuse: tuple[str | os.PathLike[str], ...] = (),
) -> dict[str, Any]:
    """Run every checkpoint under every condition; return the raw results (``results.json``).

    With ``record_dir`` every finished episode is appended to its :class:`EpisodeRecord`, and
    episodes already recorded there are read back instead of run (``--resume``; no video is
    made for those). ``reuse`` adds read-only sources of recorded episodes
    (:class:`EpisodeRecord`); it needs ``record_dir``.

    ``videos`` > 0 writes a video of each of the first ``videos`` episodes per method and
    condition into ``video_dir`` (``<label>_<condition>_seed<seed>.mp4``). With several
    ranks (``torchrun``), rank r runs the episodes ``i`` with ``i % world_size == r`` of every
    condition and the metrics are gathered in episode order: an episode depends only on its
    seed, so the results equal a one-process run's (``seconds_per_episode`` is the wall time
    of the condition over the number of its episodes that were run, not read back).
    """
    if videos and video_dir is not None:
        Path(video_dir).mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    if len(labels) != len(paths):
        raise TrainerError(f"{len(labels)} labels for {len(paths)} checkpoints; give one each")
    if len(set(labels)) != len(labels):
        raise TrainerError(f"labels must be unique, got {labels}")
    loaded = _load_models(paths)
    if reuse and record_dir is None:
        raise TrainerError("reusing recorded episodes needs a record folder")
    record = (EpisodeRecord(record_dir, cfg, world.rank, world.world_size, reuse)
              if record_dir is not None else None)
    seeds = cfg.episode_seeds()
    methods: dict[str, Any] = {}
    timing: dict[str, float] = {}
    bar = tqdm(total=len(paths) * len(cfg.conditions) * len(seeds), desc="evaluate",
               unit="ep", disable=not progress)
    sweep = _Sweep(seeds, world, record, bar, videos, video_dir)
    try:
        for label, path, ck in zip(labels, paths, loaded):
            runner = CheckpointRunner(ck.model, cfg)
            per_cond: dict[str, list[EpisodeMetrics]] = {}
            try:
                for cond in cfg.conditions:
                    per_cond[cond], seconds = sweep.condition(runner, label, ck, cond)
                    if seconds is not None:
                        timing[f"{label}/{cond}"] = seconds
            finally:
                runner.close()
            methods[label] = {"checkpoint": str(path), "checkpoint_id": ck.checkpoint_id,
                              "method": ck.method, "conditions": per_cond}
            if runner.spread is not None:
                methods[label]["v2v_spread"] = runner.spread.to_json()
    finally:
        bar.close()
    reused = 0 if record is None else record.reused
    if world.active:
        reused = sum(world.gather(reused))
    if reused:
        _LOG.info("read %d recorded episodes back from %s", reused, record_dir)
    return {"config": _config_dict(cfg), "seeds": seeds, "methods": methods,
            "seconds_per_episode": timing, "source": "in-process",
            "reused_episodes": reused}


def _config_dict(cfg: EvalConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["conditions"] = list(cfg.conditions)
    return d


# ---------------------------------------------------------------------------- aggregation
def _agg(eps: list[EpisodeMetrics]) -> dict[str, Any]:
    succ = np.array([e.success for e in eps], float)
    ret = np.array([e.returns for e in eps], float)
    risk = np.array([e.risks for e in eps], float)
    team_r = np.array([e.team_reward for e in eps], float)
    team_k = np.array([e.team_risk for e in eps], float)
    return {
        "success_rate": succ.mean(0).tolist(),
        "return": ret.mean(0).tolist(),
        "risk": risk.mean(0).tolist(),
        "team_reward_mean": float(team_r.mean()),
        "team_reward_std": float(team_r.std()),
        "team_risk_mean": float(team_k.mean()),
        "team_risk_std": float(team_k.std()),
        "team_rewards": team_r.tolist(),
        "team_risks": team_k.tolist(),
    }


def _serialise(results: dict[str, Any]) -> dict[str, Any]:
    """JSON-ready copy: episodes as dicts, summaries added, deviations as lists (NaN -> null)."""
    out = {k: v for k, v in results.items() if k != "methods"}
    out["methods"] = {}
    for label, m in results["methods"].items():
        conds = {}
        for cond, eps in m["conditions"].items():
            episodes = [episode_to_json(e) for e in eps]
            conds[cond] = {"summary": _agg(eps), "episodes": episodes}
        out["methods"][label] = {**{k: v for k, v in m.items() if k != "conditions"},
                                 "conditions": conds}
    return out


# ---------------------------------------------------------------------------- tables
_METRICS = (("Success rate", "success_rate"), ("Return", "return"), ("Risk", "risk"))
_AGENT_COLS = [f"Agent {i + 1}" for i in range(_N_AGENTS)]


def _write_table(out: Path, name: str, header: list[str], rows: list[list[str]],
                 title: str) -> None:
    with open(out / f"{name}.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    lines = [f"**{title}**", "", "| " + " | ".join(header) + " |",
             "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    (out / f"{name}.md").write_text("\n".join(lines) + "\n")


def _fmt(v: float) -> str:
    return f"{v:.2f}"


def attack_caption(cfg: dict[str, Any]) -> str:
    """The camera attack as a table's caption names it: eps, iterations, variant and loss, and
    the random start where one was set (e.g. ``eps=0.1, BIM-50 projected, kl loss, random
    start 0.1``)."""
    text = f"eps={cfg['eps']}, BIM-{cfg['iterations']} {cfg['variant']}"
    if cfg.get("loss"):
        text += f", {cfg['loss']} loss"
    if cfg.get("random_start"):
        text += f", random start {cfg['random_start']}"
    return text


def write_result_tables(out: Path, labels: list[str], conds: list[str],
                        cells: Callable[[str, str, str], list[str]],
                        team: Callable[[str, str], tuple[str, str]],
                        captions: dict[str, str]) -> list[str]:
    """The paper's three tables under ``out``: ``table_normal`` (if "none" is among
    ``conds``), ``table_attacks`` (if any attack is) and ``table_team``.

    ``cells(label, cond, metric_key)`` gives the per-agent cells of one metric,
    ``team(label, cond)`` the team reward and team risk cells; ``captions`` has a caption
    for "normal", "attacks" and "team". Shared by one evaluation and the seed aggregate.
    """
    written = []
    if "none" in conds:
        rows = []
        for label in labels:
            for i, (title, key) in enumerate(_METRICS):
                rows.append([label if i == 0 else "", title, *cells(label, "none", key)])
        _write_table(out, "table_normal", ["Method", "Metrics", *_AGENT_COLS], rows,
                     captions["normal"])
        written.append("table_normal")
    attacks = [c for c in conds if c != "none"]
    if attacks:
        header = ["Method", "Metrics"] + [f"{_CONDITION_TITLES[c]}: {a}"
                                          for c in attacks for a in _AGENT_COLS]
        rows = []
        for label in labels:
            for i, (title, key) in enumerate(_METRICS):
                vals = [v for c in attacks for v in cells(label, c, key)]
                rows.append([label if i == 0 else "", title, *vals])
        _write_table(out, "table_attacks", header, rows, captions["attacks"])
        written.append("table_attacks")
    rows = [[label, _CONDITION_TITLES[c], *team(label, c)] for label in labels for c in conds]
    _write_table(out, "table_team", ["Method", "Condition", "Team reward", "Team risk"], rows,
                 captions["team"])
    written.append("table_team")
    return written


def _write_tables(out: Path, ser: dict[str, Any]) -> list[str]:
    methods = ser["methods"]
    cfg = ser["config"]

    def summary(label: str, cond: str) -> dict[str, Any]:
        return dict(methods[label]["conditions"][cond]["summary"])

    def team(label: str, cond: str) -> tuple[str, str]:
        s = summary(label, cond)
        return (f"{s['team_reward_mean']:.2f} ± {s['team_reward_std']:.2f}",
                f"{s['team_risk_mean']:.2f} ± {s['team_risk_std']:.2f}")

    return write_result_tables(
        out, list(methods), cfg["conditions"],
        lambda label, cond, key: [_fmt(v) for v in summary(label, cond)[key]], team,
        {"normal": f"Individual performance, normal (no attack) observations "
                   f"({cfg['scenario']})",
         "attacks": f"Individual performance under attacks ({cfg['scenario']}, "
                    f"{attack_caption(cfg)})",
         "team": "Team reward and team risk (mean ± std over episodes)"})


# ---------------------------------------------------------------------------- figures
def plot_team_reward(path: Path, conds: list[str],
                     series: dict[str, dict[str, tuple[Any, Any, Any, float | None]]],
                     ylabel: str) -> None:
    """Figs. 6-7: one subplot per condition, per label a line over the episodes with a
    shaded band and, if given, a dashed level. ``series[label][cond] = (y, lo, hi, level)``.
    Shared by one evaluation (its episodes, their mean ± std) and the seed aggregate (the
    mean over seeds per episode ± the seeds' sd)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(conds), figsize=(4.2 * len(conds), 3.4), squeeze=False)
    for ax, c in zip(axes[0], conds):
        for j, (label, by_cond) in enumerate(series.items()):
            y, lo, hi, level = by_cond[c]
            x = np.arange(1, len(y) + 1)
            color = f"C{j}"
            ax.plot(x, y, color=color, lw=1.2, label=label)
            if level is not None:
                ax.axhline(level, color=color, lw=0.7, ls="--")
            ax.fill_between(x, lo, hi, color=color, alpha=0.15)
        ax.set_title(_CONDITION_TITLES[c])
        ax.set_xlabel("episode")
        ax.set_ylabel(ylabel)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _write_figures(out: Path, results: dict[str, Any], ser: dict[str, Any]) -> list[str]:
    methods = ser["methods"]
    conds = ser["config"]["conditions"]
    written = []
    # Fig. 6-7: team reward per episode, one subplot per condition, one line per method.
    lines: dict[str, dict[str, tuple[Any, Any, Any, float | None]]] = {}
    for label, m in methods.items():
        lines[label] = {}
        for c in conds:
            s = m["conditions"][c]["summary"]
            mean, sd = s["team_reward_mean"], s["team_reward_std"]
            r = np.array(s["team_rewards"], np.float64)
            lines[label][c] = (r, np.full_like(r, mean - sd), np.full_like(r, mean + sd), mean)
    plot_team_reward(out / "fig_team_reward.png", conds, lines, "team reward")
    written.append("fig_team_reward.png")
    # Fig. 8: action deviation over the first all-attacked episode, per agent.
    if "all" in conds:
        for label, m in results["methods"].items():
            dev = m["conditions"]["all"][0].deviation
            if dev is None:  # from bags: no clean counterfactual action
                continue
            name = f"fig_action_deviation_{_safe(label)}.png"
            series = {a + 1: (np.arange(dev.shape[0]), dev[:, a, 0], dev[:, a, 1])
                      for a in range(dev.shape[1])}
            plot_action_deviation(out / name, label, series)
            written.append(name)
    # Fig. 9: team risk per method, no attack vs all attacked.
    plot_team_risk(out / "fig_team_risk.png", list(methods), {
        c: ([m["conditions"][c]["summary"]["team_risk_mean"] for m in methods.values()],
            [m["conditions"][c]["summary"]["team_risk_std"] for m in methods.values()])
        for c in conds}, "team risk")
    written.append("fig_team_risk.png")
    return written


def plot_team_risk(path: Path, labels: list[str],
                   per_condition: dict[str, tuple[list[float], list[float]]],
                   ylabel: str) -> None:
    """Fig. 9: bars of the team risk per method (mean, error bar), no attack vs all attacked.

    ``per_condition`` maps a condition to (means, errors), one per label; conditions other
    than ``none`` and ``all`` are left out.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [c for c in ("none", "all") if c in per_condition]
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(labels), 3.4))
    width = 0.8 / max(len(shown), 1)
    for k, c in enumerate(shown):
        means, errors = per_condition[c]
        ax.bar(np.arange(len(labels)) + k * width, means, width, yerr=errors, capsize=3,
               label=_CONDITION_TITLES[c])
    ax.set_xticks(np.arange(len(labels)) + width * (len(shown) - 1) / 2, labels)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _safe(label: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in label)


def plot_action_deviation(path: Path, title: str,
                          series: dict[int, tuple[Any, Any, Any]]) -> None:
    """Fig. 8: |attacked - clean| steer and throttle per agent over one episode.

    ``series`` maps agent id -> (ticks, steer deviations, throttle deviations).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = ("tab:blue", "tab:red", "tab:green")
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for j, (agent, (ticks, steer, throttle)) in enumerate(sorted(series.items())):
        for a, values in enumerate((steer, throttle)):
            axes[a].plot(ticks, values, color=colours[j % 3], label=f"Agent {agent}")
    for a, name in enumerate(("steering", "throttle")):
        axes[a].set_title(f"{title}: {name} deviation (all attacked)")
        axes[a].set_xlabel("time step")
        axes[a].set_ylabel(f"|{name} attacked - clean|")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_outputs(out: str | os.PathLike[str], results: dict[str, Any]) -> dict[str, Any]:
    """Write tables, figures and ``results.json`` under ``out``; return the JSON dict."""
    target = Path(out)
    target.mkdir(parents=True, exist_ok=True)
    ser = _serialise(results)
    tables = _write_tables(target, ser)
    figures = _write_figures(target, results, ser)
    ser["outputs"] = {"tables": tables, "figures": figures}
    (target / "results.json").write_text(json.dumps(ser, indent=1, allow_nan=False))
    _LOG.info("wrote %d tables, %d figures and results.json to %s", len(tables),
              len(figures), target)
    return ser


def results_from_bags(bag_groups: list[list[str]], labels: list[str],
                      conditions: list[str], cfg: EvalConfig) -> dict[str, Any]:
    """Metrics of recorded episodes; one bag list per method, one condition per list.

    A label may repeat (one group per condition of a method); the raw results go to
    :func:`write_outputs` like :func:`evaluate_checkpoints`'.
    """
    from trainer.bags.dataset import load_episodes

    if len(labels) != len(bag_groups):
        raise TrainerError(f"{len(labels)} labels for {len(bag_groups)} --bags groups")
    methods: dict[str, Any] = {}
    for label, bags, cond in zip(labels, bag_groups, conditions):
        try:
            eps = load_episodes(bags).episodes
        except TrainerError as exc:
            raise TrainerError(f"--bags {bags}: {exc} (record the sim's step info and the "
                               "agents' vehicle state / action topics)") from exc
        if not eps:
            raise TrainerError(f"--bags {bags}: no episodes found")
        entry = methods.setdefault(label, {"checkpoint": "", "checkpoint_id": "",
                                           "method": "", "conditions": {}})
        entry["conditions"][cond] = [metrics_from_episode(e) for e in eps]
    return {"config": _config_dict(cfg), "seeds": [], "methods": methods,
            "seconds_per_episode": {}, "source": "bags"}


def add_eval_arguments(parser: argparse.ArgumentParser, episodes: int,
                       batch: bool = False) -> None:
    """Every :class:`EvalConfig` field as an option (the in-process and the live evaluation
    share them; ``--batch`` only where ``batch``, with :data:`DEFAULT_BATCH` as its default),
    from the fields' comments (:func:`trainer.cli.add_config_arguments`)."""
    from attacker_node.bim import VARIANTS

    add_config_arguments(
        parser, EvalConfig, skip=() if batch else ("batch",),
        choices={"variant": tuple(VARIANTS)},
        defaults={"episodes": episodes, "batch": DEFAULT_BATCH},
        types={name: positive_int for name in ("episodes", "batch", "spread_episodes",
                                               "max_ticks")})


def eval_config_from_args(args: argparse.Namespace) -> EvalConfig:
    """The :class:`EvalConfig` of options added by :func:`add_eval_arguments`."""
    return EvalConfig(**config_kwargs(EvalConfig, args))


@guarded("python -m trainer.evaluate")
def main(argv: list[str] | None = None) -> int:
    """CLI entry point; see the module docstring."""
    parser = argparse.ArgumentParser(
        prog="python -m trainer.evaluate",
        description="Evaluate policies under no attack and BIM attacks (paper Tables 2-5, "
        "Figures 6-9).")
    parser.add_argument("--checkpoints", nargs="+", default=[], type=existing_file,
                        help="policy checkpoints")
    parser.add_argument("--labels", nargs="+", default=None, help="one name per method")
    parser.add_argument("--bags", nargs="+", action="append", default=None,
                        help="recorded bags of one method instead of in-process runs "
                        "(repeat per method)")
    parser.add_argument("--bag-conditions", default=None,
                        help="comma-separated condition of each --bags group (default none)")
    add_eval_arguments(parser, episodes=EvalConfig.episodes, batch=True)
    parser.add_argument("--threads", type=positive_int, default=2)
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--videos", type=int, default=0, metavar="N",
                        help="write a video of each of the first N episodes per method and "
                        "condition into <out>/videos")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    parser.add_argument("--resume", action="store_true",
                        help="go on in an existing --out: episodes recorded in its "
                        "episodes.jsonl (same checkpoint, condition, seed and attack) are read "
                        "back instead of run")
    parser.add_argument("--reuse", nargs="+", default=[], metavar="SOURCE",
                        help="also read recorded episodes back from these evaluation folders, "
                        "record files or archives (python -m trainer.pack_episodes); those "
                        "used are copied into --out's episodes.jsonl")
    args = parser.parse_args(argv)
    if args.resume and (args.overwrite or args.bags):
        parser.error("--resume goes with --checkpoints and without --overwrite")
    if args.reuse and args.bags:
        parser.error("--reuse goes with --checkpoints, not --bags")
    if not args.checkpoints and not args.bags:
        parser.error("give --checkpoints or --bags")
    if args.labels is not None and len(set(args.labels)) != len(args.labels):
        parser.error(f"--labels must be unique, got {args.labels}")
    if os.environ.get("RANK", "0") == "0" and not args.resume:  # one rank decides (torchrun)
        prepare_output(args.out, overwrite=args.overwrite)
    if args.videos < 0:
        parser.error(f"--videos must be >= 0, got {args.videos}")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    conditions = eval_config_from_args(args).conditions
    if args.bags:
        bag_conds = ([c.strip() for c in args.bag_conditions.split(",")]
                     if args.bag_conditions else ["none"] * len(args.bags))
        if len(bag_conds) != len(args.bags):
            raise TrainerError("--bag-conditions needs one condition per --bags group")
        conditions = tuple(dict.fromkeys(bag_conds))
    cfg = replace(eval_config_from_args(args), conditions=conditions)
    if args.bags:
        labels = args.labels or [f"bags{i + 1}" for i in range(len(args.bags))]
        results = results_from_bags(args.bags, labels, bag_conds, cfg)
        missing = [(lb, c) for lb, m in results["methods"].items() for c in conditions
                   if c not in m["conditions"]]
        if missing:
            raise TrainerError(f"--bags: method/condition pairs without bags: {missing}; "
                               "give every label a bag for every condition")
        for label, bags, cond in zip(labels, args.bags, bag_conds):
            for bag in bags if args.videos > 0 else []:
                from trainer.reporting.render_episode import render_bag

                render_bag(bag, Path(args.out) / "videos", max_episodes=args.videos,
                           prefix=f"{_safe(label)}_{cond}_{Path(bag).name}_")
    else:
        labels = args.labels or unique_labels(args.checkpoints)
        world = init_from_env()
        try:
            results = evaluate_checkpoints(
                args.checkpoints, labels, cfg, progress=not args.no_progress and world.is_main,
                videos=args.videos, video_dir=Path(args.out) / "videos", world=world,
                record_dir=args.out, reuse=tuple(args.reuse))
        finally:
            world.close()
        if not world.is_main:
            return 0
    write_outputs(args.out, results)
    for key, sec in results["seconds_per_episode"].items():
        _LOG.info("%s: %.2f s per episode", key, sec)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
