"""Evaluation through the live ROS system, with bags recorded (paper 4.2, live path).

``python -m trainer.live_eval --checkpoint a.pt --label A --conditions none,agent2,all
--episodes 3 --scenario S1 --seed 0 --eps 0.1 --iterations 20 --variant projected --out results/x``

For every checkpoint (method) and every condition it starts, with ``ros2 run`` and on a
``ROS_DOMAIN_ID`` of its own (a private one claimed with
:func:`rccmarl_common.processes.claim_domain`, or ``--domain-id D`` + k for condition k,
claimed exactly; ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``), the recorder
(``<out>/bags/<label>_<condition>``), the attacker with the condition's targets (``[]`` for
``none``: frames pass through byte for byte), the three agents (camera remapped to
``camera/image_attacked``, the evaluated checkpoint) and last the simulator (``episodes:=N
seed:=S``; episode ``i`` uses seed ``S + i`` in every condition, as the in-process evaluation).
A V2V condition (``v2v1``, ``v2v2``, ``v2v3``, ``v2v_all``, ``camera_v2v_all``) adds a second
attacker node, ``feature_attacker`` (``channel:=features``, the condition's senders as
targets), in the middle of every ``/vehicle_k/features``, and the agents read their
neighbours from ``features_attacked`` (``peer_features``); its budget unit is the checkpoint's
clean feature spread, measured in-process once per checkpoint as the in-process evaluation
measures it (``--spread-episodes`` from ``--spread-seed``) and written to
``<out>/spread/<label>.json``. The message condition ``silent_all`` puts a tamper node
(``ros2 run attacker_node tamper``, ``mode:=drop probability:=1.0``) in the middle of every
``/vehicle_k/features`` instead: no features message reaches a neighbour, and each agent acts
alone once ``--neighbour-timeout-s`` has passed, every tick (so an episode takes that long per
tick). ``drop_all`` runs in-process only: the tamper node draws its drops in arrival order,
the in-process evaluation per episode seed, tick and sender.

When the simulator exits it stops the other nodes with SIGTERM, then computes the metrics from
the recorded bags with :func:`trainer.reporting.evaluate.results_from_bags` and writes the same
tables, figures and ``results.json`` as ``trainer.reporting.evaluate``
(:func:`trainer.reporting.evaluate.write_outputs`). Node logs go to
``<out>/logs/<label>_<condition>/``.

The processes run in a :class:`rccmarl_common.processes.ProcessGroup` (the project's one
runner, shared with :mod:`trainer.live.action_deviation` and :mod:`trainer.live.live_collect`);
a node is ready when the ROS graph shows the endpoint it creates once its checkpoint or bag is
loaded (:func:`recorder_ready`, :func:`attacker_ready`, :func:`agent_ready`), not when its log
says so.
"""

from __future__ import annotations

import argparse
import logging
import re
import signal
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rccmarl_common import contract as wire
from rccmarl_common.processes import (
    DomainClaim,
    Endpoint,
    ManagedProcess,
    ProcessError,
    ProcessGroup,
    claim_domain,
    publisher,
    subscription,
)
from trainer.cli import existing_file, guarded, load_policy, prepare_output, unique_labels
from trainer.errors import TrainerError
from trainer.reporting.evaluate import (
    CONDITIONS,
    MESSAGE_DROPS,
    V2V_SENDERS,
    CheckpointRunner,
    EvalConfig,
    add_eval_arguments,
    eval_config_from_args,
    results_from_bags,
    write_outputs,
)

__all__ = ["LiveEvalConfig", "NodeStartError", "agent_ready", "attacker_ready",
           "feature_attacker_params", "feature_attacker_ready", "measure_spread_file",
           "node_group", "recorder_ready", "run_live_eval", "main"]

_LOG = logging.getLogger(__name__)

AGENT_IDS = (1, 2, 3)
#: Fully qualified names of the nodes whose endpoints mean "ready".
RECORDER_NODE = "/recorder"
ATTACKER_NODE = "/attacker"
#: the node name of the V2V conditions' features man in the middle
FEATURE_ATTACKER = "feature_attacker"


class NodeStartError(TrainerError):
    """A node did not start, or stopped while it was needed (names it, with its log tail)."""


def node_group(log_dir: Path, domain: DomainClaim | None = None) -> ProcessGroup:
    """The process group of one live run: SIGTERM stops its nodes (every rccmarl node shuts
    down cleanly on it), SIGKILL after 10 s; a private domain unless ``domain`` is given."""
    return ProcessGroup(log_dir, domain, stop_signals=(signal.SIGTERM,), stop_timeout_s=10.0)


def recorder_ready(topics: Sequence[str] = ()) -> list[Endpoint]:
    """The recorder is ready when its graph marker subscription exists (made once its bag is
    open) and its subscriptions to ``topics`` (it makes those of the core topics at start)."""
    return ([subscription((wire.RECORDER_PENDING, wire.RECORDER_READY), node=RECORDER_NODE)]
            + [subscription(t, node=RECORDER_NODE) for t in topics])


def attacker_ready(vehicles: Sequence[int] = AGENT_IDS, shadow: bool = False) -> list[Endpoint]:
    """The attacker is ready when its output camera publishers exist (made once its checkpoint
    is loaded and the attack warmed up)."""
    leaf = wire.LEAF_ADV_IMAGE if shadow else wire.LEAF_ATTACKED_IMAGE
    return [publisher(wire.vehicle_topic(k, leaf), node=ATTACKER_NODE) for k in vehicles]


def feature_attacker_ready(vehicles: Sequence[int] = AGENT_IDS) -> list[Endpoint]:
    """The features man in the middle is ready when its ``features_attacked`` publishers exist
    (made once its checkpoint and spread are loaded)."""
    return [publisher(wire.vehicle_topic(k, wire.LEAF_ATTACKED_FEATURES),
                      node=f"/{FEATURE_ATTACKER}") for k in vehicles]


def agent_ready(vehicle_id: int) -> Endpoint:
    """Agent ``vehicle_id`` is ready when its control publisher exists (made once its
    checkpoint is loaded)."""
    return publisher(wire.vehicle_topic(vehicle_id, wire.LEAF_CONTROL),
                     node=f"{wire.vehicle_namespace(vehicle_id)}/agent")


def agent_nodes(group: ProcessGroup, checkpoint: str, prefix: str = "agent",
                neighbour_timeout_s: float = 5.0, verify_states: bool = True,
                peer_features: str = wire.LEAF_FEATURES) -> list[ManagedProcess]:
    """Start the three agents with their camera remapped to ``camera/image_attacked``
    (``verify_states`` false: they act on replayed, not freshly signed, states), reading
    their neighbours' features from ``/vehicle_j/<peer_features>``."""
    return [group.start(f"{prefix}{k}", "agent_node", "agent",
                        namespace=wire.vehicle_namespace(k),
                        params={"vehicle_id": k, "checkpoint": checkpoint,
                                "neighbour_timeout_s": neighbour_timeout_s,
                                "verify_states": verify_states,
                                "peer_features": peer_features},
                        remaps={wire.LEAF_IMAGE: wire.LEAF_ATTACKED_IMAGE})
            for k in AGENT_IDS]


def feature_attacker_params(senders: Sequence[int], checkpoint: str, spread_file: str,
                            ev: EvalConfig, gather_s: float) -> dict[str, Any]:
    """Parameters of the features man in the middle for one V2V condition: the in-process
    evaluation's V2V attack (:meth:`EvalConfig.v2v_attack`) on ``senders``, holding a tick
    until every vehicle's message is in for at most ``gather_s``."""
    attack = ev.v2v_attack()
    return {"channel": "features", "targets": list(senders), "checkpoint": checkpoint,
            "spread_file": spread_file, "gather_s": float(gather_s),
            "v2v_eps": float(attack.eps),
            "v2v_iterations": int(attack.iterations), "loss": attack.loss,
            "seed": int(attack.seed),
            "random_start": _random_start_param(attack.random_start)}


def attacker_params(targets: Sequence[int], checkpoint: str, eps: float, iterations: int,
                    variant: str, loss: str, seed: int,
                    random_start: float | None = None) -> dict[str, Any]:
    """Parameters of the attacker node for one condition (``random_start`` None: the
    loss's default)."""
    return {"targets": list(targets), "eps": float(eps), "iterations": int(iterations),
            "variant": variant, "loss": loss, "checkpoint": checkpoint, "seed": int(seed),
            "random_start": _random_start_param(random_start)}


def _random_start_param(width: float | None) -> float:
    """The attacker node's ``random_start`` parameter: < 0 for the loss's default (None)."""
    return -1.0 if width is None else float(width)


@dataclass(frozen=True)
class LiveEvalConfig:
    """Settings of one live evaluation run (also stored in ``results.json``)."""

    checkpoints: tuple[str, ...]
    labels: tuple[str, ...]
    out: str
    #: scenario, episodes and their seeds, the attack, the conditions (the paper's five by
    #: default), max_ticks: the in-process evaluation's own settings, so both read the same
    evaluation: EvalConfig = field(default_factory=lambda: EvalConfig(episodes=3))
    domain_id: int | None = None  # first domain; condition k claims domain_id + k exactly
    start_timeout_s: float = 120.0  # for every node to show its ready endpoints
    episode_timeout_s: float = 600.0  # wall time per episode before giving up on the sim
    neighbour_timeout_s: float = 5.0  # agents wait this long for (attacked) neighbours
    control_timeout_s: float = 10.0  # the sim waits this long for a tick's controls
    #: the sim's wait between seeing every agent and tick 0, in which the recorder subscribes
    #: to the agents' topics (1.0 s lost whole topics on a loaded 2-core machine)
    settle_s: float = 3.0
    videos: int = 0  # videos of the first N episodes per method and condition, <out>/videos

    def __post_init__(self) -> None:
        if self.videos < 0:
            raise TrainerError(f"--videos must be >= 0, got {self.videos}")
        if not self.checkpoints:
            raise TrainerError("no checkpoint given; pass --checkpoint A.pt")
        if len(self.labels) != len(self.checkpoints):
            raise TrainerError(f"{len(self.labels)} labels for {len(self.checkpoints)} "
                               "checkpoints; give one --label each")
        if len(set(self.labels)) != len(self.labels):
            raise TrainerError(f"labels must be unique, got {list(self.labels)}")
        for path in self.checkpoints:
            if not Path(path).is_file():
                raise TrainerError(f"checkpoint {path} does not exist")
        drawn = [c for c in self.evaluation.conditions if MESSAGE_DROPS.get(c, ((), False))[1]]
        if drawn:
            raise TrainerError(f"condition(s) {drawn} run in-process only (trainer.evaluate): "
                               "the tamper node draws its drops in arrival order")

    def bag_path(self, label: str, condition: str) -> Path:
        """Where the bag of one method and condition is recorded."""
        return Path(self.out) / "bags" / f"{_safe(label)}_{condition}"

    def spread_path(self, label: str) -> Path:
        """Where the V2V conditions' feature spread of one method is written."""
        return Path(self.out) / "spread" / f"{_safe(label)}.json"


def _safe(label: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in label)


def measure_spread_file(cfg: LiveEvalConfig, checkpoint: str, label: str) -> Any:
    """The checkpoint's clean feature spread (the V2V budget's unit), measured in-process by
    :class:`trainer.reporting.evaluate.CheckpointRunner` (as the in-process evaluation
    measures it) and written to :meth:`LiveEvalConfig.spread_path`; returns the
    :class:`attacker_node.v2v.FeatureSpread`."""
    ck = load_policy(checkpoint)
    runner = CheckpointRunner(ck.model, cfg.evaluation)
    try:
        spread = runner.feature_spread(ck.checkpoint_id)
    finally:
        runner.close()
    path = cfg.spread_path(label)
    path.parent.mkdir(parents=True, exist_ok=True)
    spread.save(path)
    return spread


def run_condition(cfg: LiveEvalConfig, checkpoint: str, label: str, condition: str,
                  domain: DomainClaim) -> dict[str, Any]:
    """Run one method under one condition through ROS on ``domain``; return its timings
    (seconds) and the ticks of each episode as the sim logged them. A V2V condition needs
    the method's spread file (:func:`measure_spread_file`) written first."""
    bag = cfg.bag_path(label, condition)
    logs = Path(cfg.out) / "logs" / f"{_safe(label)}_{condition}"
    targets = [i + 1 for i in CONDITIONS[condition]]
    senders = [i + 1 for i in V2V_SENDERS.get(condition, ())]
    silenced = [i + 1 for i in MESSAGE_DROPS.get(condition, ((), False))[0]]
    t0 = time.perf_counter()
    with node_group(logs, domain) as group:
        rec = group.start("record", "trainer", "record",
                          params={"output": str(bag), "discovery_period_s": 0.1})
        ev = cfg.evaluation
        att = group.start("attacker", "attacker_node", "attacker",
                          params=attacker_params(targets, checkpoint, ev.eps, ev.iterations,
                                                 ev.variant, ev.loss, ev.seed,
                                                 ev.random_start))
        attackers = [att]
        ready = attacker_ready()
        if senders:
            attackers.append(group.start(
                FEATURE_ATTACKER, "attacker_node", "attacker",
                # half the agents' wait: a tick missing a message is passed on clean
                # before its receivers give up on it
                params=feature_attacker_params(senders, checkpoint,
                                               str(cfg.spread_path(label)), ev,
                                               0.5 * cfg.neighbour_timeout_s),
                remaps={"__node": FEATURE_ATTACKER}))
            ready += feature_attacker_ready()
        for k in silenced:  # every features message of sender k withheld
            attackers.append(group.start(
                f"tamper{k}", "attacker_node", "tamper",
                params={"topic": wire.vehicle_topic(k, wire.LEAF_FEATURES),
                        "output": wire.vehicle_topic(k, wire.LEAF_ATTACKED_FEATURES),
                        "mode": "drop", "probability": 1.0},
                remaps={"__node": f"tamper_{k}"}))
            ready.append(publisher(wire.vehicle_topic(k, wire.LEAF_ATTACKED_FEATURES),
                                   node=f"/tamper_{k}"))
        sim_params: dict[str, Any] = {"scenario": ev.scenario, "seed": ev.seed,
                                      "episodes": ev.episodes, "settle_s": cfg.settle_s,
                                      "mode": "lockstep", "start_timeout_s": cfg.start_timeout_s,
                                      "control_timeout_s": cfg.control_timeout_s,
                                      # the recorder must see the whole episode
                                      "recorders": 1}
        if cfg.evaluation.max_ticks is not None:
            sim_params["max_ticks"] = cfg.evaluation.max_ticks
        # the sim waits for the agents' control publishers before tick 0: start it first, so
        # the recorder holds its topics, and the agents only once the attacker is in the path
        sim = group.start("sim", "sim_node", "sim", params=sim_params)
        group.wait_ready(recorder_ready([wire.TOPIC_STEP_INFO,
                                         wire.vehicle_topic(3, wire.LEAF_STATE)])
                         + ready, cfg.start_timeout_s, watch=[rec, *attackers, sim])
        agents = agent_nodes(group, checkpoint, neighbour_timeout_s=cfg.neighbour_timeout_s,
                             peer_features=(wire.LEAF_ATTACKED_FEATURES
                                            if senders or silenced else wire.LEAF_FEATURES))
        group.wait_ready([agent_ready(k) for k in AGENT_IDS], cfg.start_timeout_s,
                         watch=[rec, *attackers, sim, *agents])
        t_sim = time.perf_counter()
        rc = group.wait_exit(sim, cfg.episode_timeout_s * cfg.evaluation.episodes,
                             watch=[rec, *attackers, *agents])
        sim_s = time.perf_counter() - t_sim
        if rc != 0:
            raise NodeStartError(f"sim failed (exit status {rc}); log tail "
                                 f"({sim.log_path}):\n{sim.tail()}")
        time.sleep(0.5)  # let the recorder take the last tick's messages
        group.stop_all()
        late = [t for t in [wire.TOPIC_STEP_INFO]
                + [wire.vehicle_topic(k, leaf) for k in AGENT_IDS
                   for leaf in (wire.LEAF_STATE, wire.LEAF_CONTROL)]
                if f"recording {t} " not in rec.log()]
        if late:
            raise NodeStartError(f"{label}/{condition}: the recorder never subscribed to "
                                 f"{late} (discovery too slow for the sim's settle time); "
                                 f"rerun with a larger --settle-s (now {cfg.settle_s:g}); "
                                 f"recorder log: {rec.log_path}")
        timeouts = sum(int(n) for n in re.findall(r"(\d+) control timeouts", sim.log()))
        if timeouts:
            _LOG.warning("%s/%s: the sim waited out %d controls (see %s)", label, condition,
                         timeouts, sim.log_path)
        if rec.proc.returncode != 0 or "recorded" not in rec.log():
            raise NodeStartError(f"the recorder did not close {bag} cleanly (status "
                                 f"{rec.proc.returncode}); log tail:\n{rec.tail()}")
    wall = time.perf_counter() - t0
    ticks = [int(n) for n in re.findall(r"episode \d+ finished after (\d+) ticks", sim.log())]
    # the episodes' own wall time, from the sim's "ran N ticks at R ticks/s wall time"
    ran = re.findall(r"ran (\d+) ticks at ([0-9.]+) ticks/s wall time", sim.log())
    episodes_s = sum((int(n) - 1) / float(r) for n, r in ran if float(r) > 0) if ran else sim_s
    # one line, each duration named: the per-episode figure is the one the summary repeats
    _LOG.info("%s/%s: %d episode(s), %.2f s per episode stepping (%.1f s in all with the "
              "nodes' start and stop), bag %s", label, condition, cfg.evaluation.episodes,
              episodes_s / cfg.evaluation.episodes, wall, bag)
    return {"wall_s": wall, "sim_s": sim_s, "episodes_s": episodes_s, "sim_ticks": ticks}


def run_live_eval(cfg: LiveEvalConfig) -> dict[str, Any]:
    """Run every method x condition through ROS; write and return the serialised results."""
    for label in cfg.labels:
        for cond in cfg.evaluation.conditions:
            if cfg.bag_path(label, cond).exists():
                raise TrainerError(f"{cfg.bag_path(label, cond)} exists already (the recorder "
                                   "never overwrites); choose another --out or remove it")
    infos = []
    for path in cfg.checkpoints:
        ck = load_policy(path)
        infos.append({"checkpoint": str(path), "checkpoint_id": ck.checkpoint_id,
                      "method": ck.method})
    timing: dict[str, dict[str, float]] = {}
    groups, labels, conds = [], [], []
    spreads: dict[str, Any] = {}
    k = 0
    for label, path in zip(cfg.labels, cfg.checkpoints):
        if any(c in V2V_SENDERS for c in cfg.evaluation.conditions):
            spreads[label] = measure_spread_file(cfg, path, label)
            _LOG.info("%s: feature spread of %d clean episodes from seed %d -> %s", label,
                      cfg.evaluation.spread_episodes, cfg.evaluation.spread_seed,
                      cfg.spread_path(label))
        for cond in cfg.evaluation.conditions:
            # a domain per condition: consecutive runs never meet each other's late messages
            with claim_domain(None if cfg.domain_id is None else cfg.domain_id + k) as domain:
                _LOG.info("%s / %s: ROS_DOMAIN_ID=%d", label, cond, domain.domain_id)
                timing[f"{label}/{cond}"] = run_condition(cfg, path, label, cond, domain)
            groups.append([str(cfg.bag_path(label, cond))])
            labels.append(label)
            conds.append(cond)
            k += 1
    results = results_from_bags(groups, labels, conds, cfg.evaluation)
    for label, info in zip(cfg.labels, infos):
        results["methods"][label].update(info)
        if label in spreads:
            results["methods"][label]["v2v_spread"] = spreads[label].to_json()
    results["seeds"] = cfg.evaluation.episode_seeds()
    results["source"] = "live ROS (bags)"
    results["seconds_per_episode"] = {key: t["episodes_s"] / cfg.evaluation.episodes
                                      for key, t in timing.items()}
    results["wall_s"] = timing
    if cfg.videos:
        from trainer.reporting.render_episode import render_bag

        for label in cfg.labels:
            for cond in cfg.evaluation.conditions:
                render_bag(cfg.bag_path(label, cond), Path(cfg.out) / "videos",
                           max_episodes=cfg.videos, prefix=f"{_safe(label)}_{cond}_")
    for label in cfg.labels:
        for cond in cfg.evaluation.conditions:
            got = [e.ticks for e in results["methods"][label]["conditions"][cond]]
            ran = timing[f"{label}/{cond}"]["sim_ticks"]
            if got != ran:
                _LOG.warning("%s/%s: the bag holds episodes of %s ticks, the sim ran %s (a "
                             "recorder that subscribed late misses the first ticks: raise "
                             "--settle-s)", label, cond, got, ran)
    return write_outputs(cfg.out, results)


@guarded("python -m trainer.live_eval")
def main(argv: list[str] | None = None) -> int:
    """CLI entry point; see the module docstring."""
    parser = argparse.ArgumentParser(
        prog="python -m trainer.live_eval",
        description="Evaluate policies through the live ROS system (sim, attacker, agents, "
        "recorder) and compute the paper's tables and figures from the recorded bags.")
    parser.add_argument("--checkpoint", nargs="+", required=True, type=existing_file,
                        help="policy checkpoint(s)")
    parser.add_argument("--label", nargs="+", default=None, help="one name per checkpoint")
    add_eval_arguments(parser, episodes=3)
    parser.add_argument("--domain-id", type=int, default=None,
                        help="first ROS_DOMAIN_ID, claimed exactly (condition k claims it + k; "
                        "default: private domains, never the shell's ROS_DOMAIN_ID)")
    parser.add_argument("--start-timeout-s", type=float, default=120.0)
    parser.add_argument("--neighbour-timeout-s", type=float, default=5.0)
    parser.add_argument("--control-timeout-s", type=float, default=10.0)
    parser.add_argument("--settle-s", type=float, default=3.0,
                        help="the sim's wait between seeing the agents and tick 0")
    parser.add_argument("--videos", type=int, default=0, metavar="N",
                        help="write a video of each of the first N episodes per method and "
                        "condition into <out>/videos (from the recorded bags)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = parser.parse_args(argv)
    prepare_output(args.out, overwrite=args.overwrite)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = LiveEvalConfig(
            checkpoints=tuple(args.checkpoint),
            labels=tuple(args.label or unique_labels(args.checkpoint)),
            out=args.out, evaluation=eval_config_from_args(args), domain_id=args.domain_id,
            start_timeout_s=args.start_timeout_s, neighbour_timeout_s=args.neighbour_timeout_s,
            control_timeout_s=args.control_timeout_s, settle_s=args.settle_s,
            videos=args.videos)
        ser = run_live_eval(cfg)
    except (TrainerError, ProcessError) as exc:
        _LOG.error("%s", exc)
        return 2
    for key, sec in ser["seconds_per_episode"].items():
        _LOG.info("%s: %.2f s per episode stepping through ROS", key, sec)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
