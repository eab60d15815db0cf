"""Evaluation through the live ROS system, with bags recorded (paper 4.2, live path).

``python -m trainer.live_eval --checkpoint a.pt --label A --conditions none,agent2,all
--episodes 3 --scenario S1 --seed 0 --eps 0.1 --iterations 20 --variant projected --out results/x``

For every checkpoint (method) and every condition it starts, with ``ros2 run`` and on a
``ROS_DOMAIN_ID`` of its own (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``), the recorder
(``<out>/bags/<label>_<condition>``), the attacker with the condition's targets (``[]`` for
``none``: frames pass through byte for byte), the three agents (camera remapped to
``camera/image_attacked``, the evaluated checkpoint) and last the simulator (``episodes:=N
seed:=S``; episode ``i`` uses seed ``S + i`` in every condition, as the in-process evaluation).
When the simulator exits it stops the other nodes with SIGTERM, then computes the metrics from
the recorded bags with :func:`trainer.reporting.evaluate.results_from_bags` and writes the same
tables, figures and ``results.json`` as ``trainer.reporting.evaluate``
(:func:`trainer.reporting.evaluate.write_outputs`). Node logs go to
``<out>/logs/<label>_<condition>/``.

:class:`NodeGroup` (start ``ros2 run`` processes, wait for their readiness line, stop them) is
shared with :mod:`trainer.live.action_deviation`.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

from attacker_node.bim import DEFAULT_VARIANT, VARIANTS
from rccmarl_common import contract as wire

from trainer.cli import existing_file, guarded, positive_int, prepare_output, unique_labels
from trainer.errors import TrainerError
from trainer.reporting.evaluate import CONDITIONS, EvalConfig, results_from_bags, write_outputs

__all__ = ["LiveEvalConfig", "NodeGroup", "NodeStartError", "run_live_eval", "wait_for_graph",
           "main"]

_LOG = logging.getLogger(__name__)

#: Readiness lines of the nodes (regexes on their logs).
READY_RECORDER = r"recording into"
READY_ATTACKER = r"targets .* of vehicles"
READY_AGENT = r"vehicle \d+: checkpoint"
AGENT_IDS = (1, 2, 3)


class NodeStartError(TrainerError):
    """A node did not start, or stopped while it was needed (names it, with its log tail)."""


def default_domain_id(offset: int = 0) -> int:
    """A domain per run and offset, spread by pid (10..99, as the demo's)."""
    return 10 + (os.getpid() * 11 + offset) % 90


@dataclass
class Node:
    """One process started by a :class:`NodeGroup`."""

    name: str
    cmd: list[str]
    proc: subprocess.Popen[bytes]
    log_path: Path

    def log(self) -> str:
        """Everything the process wrote so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def tail(self, lines: int = 25) -> str:
        """The last ``lines`` lines of the log, indented."""
        text = self.log().rstrip().splitlines()[-lines:]
        return "\n".join("    " + ln for ln in text) or "    (empty log)"

    def running(self) -> bool:
        """True while the process has not exited."""
        return self.proc.poll() is None


@dataclass
class NodeGroup:
    """``ros2 run`` processes on one private domain, each in a process group of its own.

    Use as a context manager: on exit every process still running gets SIGTERM (which every
    rccmarl node handles; a script's background jobs ignore SIGINT, so SIGTERM is the stop
    signal here too), then SIGKILL after ``stop_timeout_s``.
    """

    log_dir: Path
    domain_id: int
    stop_timeout_s: float = 10.0
    nodes: list[Node] = field(default_factory=list)

    def __post_init__(self) -> None:
        if shutil.which("ros2") is None:
            raise TrainerError("no `ros2` command on PATH: run inside `source ros_ws/env.sh`")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ)
        self.env.update(ROS_DOMAIN_ID=str(self.domain_id),
                        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                        PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0",
                        RCUTILS_LOGGING_BUFFERED_STREAM="0")
        # a fresh message-auth key per group: its nodes trust each other and nobody else
        from rccmarl_common.auth import ENV_KEY_FILE, create_key_file

        key = self.log_dir / "run.key"
        create_key_file(key, overwrite=True)
        self.env[ENV_KEY_FILE] = str(key)

    def __enter__(self) -> NodeGroup:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop_all()

    def start(self, name: str, package: str, executable: str, *,
              params: Mapping[str, Any] | None = None, remaps: Mapping[str, str] | None = None,
              namespace: str | None = None) -> Node:
        """Start ``ros2 run package executable --ros-args -p ... -r ...``; log to a file."""
        from rccmarl_common.node_util import ros2_run_command

        cmd = ros2_run_command(package, executable, params=params, remaps=remaps,
                               namespace=namespace)
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "wb") as fh:
            proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=self.env,
                                    start_new_session=True)
        node = Node(name, cmd, proc, log_path)
        self.nodes.append(node)
        _LOG.debug("started %s (pid %d): %s", name, proc.pid, " ".join(cmd))
        return node

    def wait_ready(self, nodes: Sequence[tuple[Node, str]], timeout_s: float) -> None:
        """Wait until every node's log matches its regex; NodeStartError names the first
        that exited or did not get there in time, with its log tail."""
        deadline = time.monotonic() + timeout_s
        pending = [(n, re.compile(p, re.MULTILINE)) for n, p in nodes]
        while pending:
            still = []
            for node, regex in pending:
                if regex.search(node.log()):
                    continue
                if not node.running():
                    raise NodeStartError(
                        f"{node.name} failed to start (exit status {node.proc.returncode}) "
                        f"[{' '.join(node.cmd)}]; log tail ({node.log_path}):\n{node.tail()}")
                still.append((node, regex))
            pending = still
            if pending and time.monotonic() > deadline:
                node = pending[0][0]
                raise NodeStartError(
                    f"{node.name} did not get ready within {timeout_s:.0f} s (no "
                    f"{pending[0][1].pattern!r} in its log) [{' '.join(node.cmd)}]; log tail "
                    f"({node.log_path}):\n{node.tail()}")
            if pending:
                time.sleep(0.1)

    def check_alive(self, nodes: Sequence[Node]) -> None:
        """NodeStartError if one of ``nodes`` has exited."""
        for node in nodes:
            if not node.running():
                raise NodeStartError(
                    f"{node.name} exited early (status {node.proc.returncode}); log tail "
                    f"({node.log_path}):\n{node.tail()}")

    def wait_exit(self, node: Node, timeout_s: float, watch: Sequence[Node] = ()) -> int:
        """Wait for ``node`` to exit by itself while every ``watch`` node keeps running."""
        deadline = time.monotonic() + timeout_s
        while node.running():
            self.check_alive(watch)
            if time.monotonic() > deadline:
                raise NodeStartError(
                    f"{node.name} still running after {timeout_s:.0f} s; log tail "
                    f"({node.log_path}):\n{node.tail()}")
            time.sleep(0.1)
        return int(node.proc.returncode)

    def stop(self, node: Node) -> int | None:
        """SIGTERM the node's process group, SIGKILL after the timeout; return its status."""
        if node.running():
            _signal(node, signal.SIGTERM)
            try:
                node.proc.wait(timeout=self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                _LOG.warning("%s did not stop on SIGTERM within %.0f s; killing it", node.name,
                             self.stop_timeout_s)
                _signal(node, signal.SIGKILL)
                node.proc.wait(timeout=5.0)
        _signal(node, signal.SIGKILL)  # children of the node, if any
        return node.proc.returncode

    def stop_all(self) -> None:
        """Stop every node (SIGTERM to all first, so they wind down in parallel)."""
        for node in self.nodes:
            if node.running():
                _signal(node, signal.SIGTERM)
        for node in self.nodes:
            self.stop(node)


def _signal(node: Node, sig: int) -> None:
    try:
        os.killpg(node.proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def wait_for_graph(domain_id: int, needs: Sequence[tuple[str, int, int]], timeout_s: float,
                   settle_s: float = 1.0, watch: Sequence[Node] = ()) -> None:
    """Wait until every ``(topic, publishers, subscribers)`` of ``needs`` has at least that
    many endpoints in the graph of ``domain_id`` (seen by a probe node in this process), then
    ``settle_s`` more so the endpoints have matched each other; NodeStartError on timeout."""
    import rclpy
    from rclpy.context import Context

    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    node = rclpy.create_node("rccmarl_graph_probe", context=ctx)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            short = [(t, node.count_publishers(t), p, node.count_subscribers(t), s)
                     for t, p, s in needs
                     if node.count_publishers(t) < p or node.count_subscribers(t) < s]
            if not short:
                break
            for n in watch:
                if not n.running():
                    raise NodeStartError(
                        f"{n.name} exited early (status {n.proc.returncode}); log tail "
                        f"({n.log_path}):\n{n.tail()}")
            if time.monotonic() > deadline:
                text = "; ".join(f"{t}: {hp}/{p} publishers, {hs}/{s} subscribers"
                                 for t, hp, p, hs, s in short)
                raise NodeStartError(f"the graph did not come up within {timeout_s:.0f} s: "
                                     f"{text}")
            time.sleep(0.1)
        time.sleep(settle_s)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def agent_nodes(group: NodeGroup, checkpoint: str, prefix: str = "agent",
                neighbour_timeout_s: float = 5.0, verify_states: bool = True) -> list[Node]:
    """Start the three agents with their camera remapped to ``camera/image_attacked``
    (``verify_states`` false: they act on replayed, not freshly signed, states)."""
    return [group.start(f"{prefix}{k}", "agent_node", "agent",
                        namespace=wire.vehicle_namespace(k),
                        params={"vehicle_id": k, "checkpoint": checkpoint,
                                "neighbour_timeout_s": neighbour_timeout_s,
                                "verify_states": verify_states},
                        remaps={wire.LEAF_IMAGE: wire.LEAF_ATTACKED_IMAGE})
            for k in AGENT_IDS]


def attacker_params(targets: Sequence[int], checkpoint: str, eps: float, iterations: int,
                    variant: str, loss: str, seed: int) -> dict[str, Any]:
    """Parameters of the attacker node for one condition."""
    return {"targets": list(targets), "eps": float(eps), "iterations": int(iterations),
            "variant": variant, "loss": loss, "checkpoint": checkpoint, "seed": int(seed)}


@dataclass(frozen=True)
class LiveEvalConfig:
    """Settings of one live evaluation run (also stored in ``results.json``)."""

    checkpoints: tuple[str, ...]
    labels: tuple[str, ...]
    out: str
    scenario: str = "S1"
    episodes: int = 3
    seed: int = 0
    eps: float = 0.1
    iterations: int = 20
    variant: str = DEFAULT_VARIANT
    loss: str = "intent"
    conditions: tuple[str, ...] = tuple(CONDITIONS)  # all five, as trainer.reporting.evaluate
    max_ticks: int | None = None
    domain_id: int | None = None  # first domain; condition k uses domain_id + k
    start_timeout_s: float = 120.0  # for every node to log its readiness line
    episode_timeout_s: float = 600.0  # wall time per episode before giving up on the sim
    neighbour_timeout_s: float = 5.0  # agents wait this long for (attacked) neighbours
    control_timeout_s: float = 10.0  # the sim waits this long for a tick's controls
    #: the sim's wait between seeing every agent and tick 0, in which the recorder subscribes
    #: to the agents' topics (1.0 s lost whole topics on a loaded 2-core machine)
    settle_s: float = 3.0
    videos: int = 0  # videos of the first N episodes per method and condition, <out>/videos

    def __post_init__(self) -> None:
        self.eval_config()  # validates conditions, episodes, max_ticks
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

    def eval_config(self) -> EvalConfig:
        """The matching :class:`trainer.reporting.evaluate.EvalConfig` (tables, results.json)."""
        return EvalConfig(scenario=self.scenario, episodes=self.episodes, seed=self.seed,
                          eps=self.eps, iterations=self.iterations, variant=self.variant,
                          loss=self.loss, conditions=self.conditions, max_ticks=self.max_ticks)

    def bag_path(self, label: str, condition: str) -> Path:
        """Where the bag of one method and condition is recorded."""
        return Path(self.out) / "bags" / f"{_safe(label)}_{condition}"


def _safe(label: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in label)


def run_condition(cfg: LiveEvalConfig, checkpoint: str, label: str, condition: str,
                  domain_id: int) -> dict[str, Any]:
    """Run one method under one condition through ROS; return its timings (seconds) and the
    ticks of each episode as the sim logged them."""
    bag = cfg.bag_path(label, condition)
    logs = Path(cfg.out) / "logs" / f"{_safe(label)}_{condition}"
    targets = [i + 1 for i in CONDITIONS[condition]]
    t0 = time.perf_counter()
    with NodeGroup(logs, domain_id) as group:
        rec = group.start("record", "trainer", "record",
                          params={"output": str(bag), "discovery_period_s": 0.1})
        att = group.start("attacker", "attacker_node", "attacker",
                          params=attacker_params(targets, checkpoint, cfg.eps, cfg.iterations,
                                                 cfg.variant, cfg.loss, cfg.seed))
        sim_params: dict[str, Any] = {"scenario": cfg.scenario, "seed": cfg.seed,
                                      "episodes": cfg.episodes, "settle_s": cfg.settle_s,
                                      "mode": "lockstep", "start_timeout_s": cfg.start_timeout_s,
                                      "control_timeout_s": cfg.control_timeout_s,
                                      # the recorder must see the whole episode
                                      "step_info_subscribers": 1}
        if cfg.max_ticks is not None:
            sim_params["max_ticks"] = cfg.max_ticks
        # the sim waits for the agents' control publishers before tick 0: start it first, so
        # the recorder holds its topics, and the agents only once the attacker is in the path
        sim = group.start("sim", "sim_node", "sim", params=sim_params)
        group.wait_ready([(rec, READY_RECORDER), (att, READY_ATTACKER),
                          (rec, f"recording {wire.TOPIC_STEP_INFO}"),
                          (rec, f"recording {wire.vehicle_topic(3, wire.LEAF_STATE)}")],
                         cfg.start_timeout_s)
        group.check_alive([sim])
        agents = agent_nodes(group, checkpoint, neighbour_timeout_s=cfg.neighbour_timeout_s)
        group.wait_ready([(a, READY_AGENT) for a in agents], cfg.start_timeout_s)
        t_sim = time.perf_counter()
        rc = group.wait_exit(sim, cfg.episode_timeout_s * cfg.episodes,
                             watch=[rec, att, *agents])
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
    _LOG.info("%s/%s: %d episode(s) in %.1f s (sim running %.1f s), bag %s", label, condition,
              cfg.episodes, wall, sim_s, bag)
    ticks = [int(n) for n in re.findall(r"episode \d+ finished after (\d+) ticks", sim.log())]
    # the episodes' own wall time, from the sim's "ran N ticks at R ticks/s wall time"
    ran = re.findall(r"ran (\d+) ticks at ([0-9.]+) ticks/s wall time", sim.log())
    episodes_s = sum((int(n) - 1) / float(r) for n, r in ran if float(r) > 0) if ran else sim_s
    return {"wall_s": wall, "sim_s": sim_s, "episodes_s": episodes_s, "sim_ticks": ticks}


def run_live_eval(cfg: LiveEvalConfig) -> dict[str, Any]:
    """Run every method x condition through ROS; write and return the serialised results."""
    from agent_node.checkpoint import CheckpointError, load_checkpoint

    for label in cfg.labels:
        for cond in cfg.conditions:
            if cfg.bag_path(label, cond).exists():
                raise TrainerError(f"{cfg.bag_path(label, cond)} exists already (the recorder "
                                   "never overwrites); choose another --out or remove it")
    infos = []
    for path in cfg.checkpoints:
        try:
            ck = load_checkpoint(path)
        except CheckpointError as exc:
            raise TrainerError(f"cannot load checkpoint {path}: {exc}") from exc
        infos.append({"checkpoint": str(path), "checkpoint_id": ck.checkpoint_id,
                      "method": ck.method})
    base = cfg.domain_id if cfg.domain_id is not None else default_domain_id()
    timing: dict[str, dict[str, float]] = {}
    groups, labels, conds = [], [], []
    k = 0
    for label, path in zip(cfg.labels, cfg.checkpoints):
        for cond in cfg.conditions:
            domain = base + k if cfg.domain_id is not None else default_domain_id(k)
            _LOG.info("%s / %s: ROS_DOMAIN_ID=%d", label, cond, domain)
            timing[f"{label}/{cond}"] = run_condition(cfg, path, label, cond, domain)
            groups.append([str(cfg.bag_path(label, cond))])
            labels.append(label)
            conds.append(cond)
            k += 1
    results = results_from_bags(groups, labels, conds, cfg.eval_config())
    for label, info in zip(cfg.labels, infos):
        results["methods"][label].update(info)
    results["seeds"] = cfg.eval_config().episode_seeds()
    results["source"] = "live ROS (bags)"
    results["seconds_per_episode"] = {key: t["episodes_s"] / cfg.episodes
                                      for key, t in timing.items()}
    results["wall_s"] = timing
    if cfg.videos:
        from trainer.reporting.render_episode import render_bag

        for label in cfg.labels:
            for cond in cfg.conditions:
                render_bag(cfg.bag_path(label, cond), Path(cfg.out) / "videos",
                           max_episodes=cfg.videos, prefix=f"{_safe(label)}_{cond}_")
    for label in cfg.labels:
        for cond in cfg.conditions:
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
    parser.add_argument("--conditions", default=",".join(CONDITIONS),
                        help=f"comma-separated subset of {','.join(CONDITIONS)} (default: all)")
    parser.add_argument("--episodes", type=positive_int, default=3)
    parser.add_argument("--scenario", default="S1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eps", type=float, default=0.1)
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--variant", default=DEFAULT_VARIANT, choices=list(VARIANTS))
    parser.add_argument("--loss", default="intent")
    parser.add_argument("--max-ticks", type=int, default=None)
    parser.add_argument("--domain-id", type=int, default=None,
                        help="first ROS_DOMAIN_ID (condition k uses it + k; default from pid)")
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
            out=args.out, scenario=args.scenario, episodes=args.episodes, seed=args.seed,
            eps=args.eps, iterations=args.iterations, variant=args.variant, loss=args.loss,
            conditions=tuple(c.strip() for c in args.conditions.split(",") if c.strip()),
            max_ticks=args.max_ticks, domain_id=args.domain_id,
            start_timeout_s=args.start_timeout_s, neighbour_timeout_s=args.neighbour_timeout_s,
            control_timeout_s=args.control_timeout_s, settle_s=args.settle_s,
            videos=args.videos)
        ser = run_live_eval(cfg)
    except TrainerError as exc:
        _LOG.error("%s", exc)
        return 2
    for key, sec in ser["seconds_per_episode"].items():
        _LOG.info("%s: %.2f s per episode through ROS", key, sec)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
