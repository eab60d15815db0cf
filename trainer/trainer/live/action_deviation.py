"""Paper Fig. 8 from replayed bags: action deviation attacked vs clean over an episode.

``python -m trainer.action_deviation --bag bags/clean --checkpoint a.pt --eps 0.1
--iterations 20 --out results/fig8``

The clean bag is a recorded run without attack (``trainer.live.live_eval --conditions none``, or
the demo) of the same checkpoint. On a ``ROS_DOMAIN_ID`` of its own (private, or ``--domain-id``
claimed exactly) it starts with ``ros2 run`` the recorder (the agents' ``control`` and
``/attacker/report`` into ``<out>/bags/attacked``), the attacker on all agents
(``targets:=[1,2,3]``), the three agents (camera remapped to ``camera/image_attacked``) and
``trainer replay`` in timed mode on the bag's ``/vehicle_*/camera/image_raw`` and
``/vehicle_*/state`` only: the bag's ``features`` are not replayed, so the agents fuse each
other's live (attacked) features, and its ``/clock`` is not needed (the agents key ticks by
header stamp). The replay is open loop: the states come from the clean run, so both controls of
a tick answer the same state.

Pacing: the attack of a tick must finish before the agents' tick bookkeeping (8 ticks) has
moved on, so by default the bag is replayed at ``--seconds-per-tick`` wall seconds per tick
(``rate`` = the bag's recorded tick period / that); ``--rate`` sets the player's rate directly.

The attacked controls are joined with the clean controls of the bag by (vehicle, header stamp);
every agent-tick with a control in both is one row of ``action_deviation.csv`` (``steer_dev =
|steer_attacked - steer_clean|``, same for throttle, in command units as
``trainer.reporting.evaluate``). ``fig_action_deviation.png`` plots both deviations per agent over
one episode (``--episode``, default the bag's first); ``action_deviation.json`` has the summary.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from attacker_node.bim import DEFAULT_VARIANT
from rccmarl_common import contract as wire
from rccmarl_common.processes import ProcessError
from trainer.bags.bagio import BagError, deserialize, open_bag, stamp_to_ns
from trainer.cli import add_attack_arguments, existing_file, guarded, load_policy, prepare_output
from trainer.errors import TrainerError
from trainer.live.live_eval import (
    AGENT_IDS,
    NodeStartError,
    agent_nodes,
    agent_ready,
    attacker_params,
    attacker_ready,
    node_group,
    recorder_ready,
)

__all__ = ["DeviationConfig", "Control", "read_controls", "join_controls", "run_replay",
           "main"]

_LOG = logging.getLogger(__name__)

_CSV_HEADER = ["episode", "tick", "vehicle_id", "stamp_ns", "steer_clean", "steer_attacked",
               "steer_dev", "throttle_clean", "throttle_attacked", "throttle_dev",
               "neighbours_timed_out"]


@dataclass(frozen=True)
class DeviationConfig:
    """Settings of one Fig. 8 run."""

    bag: str
    checkpoint: str
    out: str
    eps: float = 0.1
    iterations: int = 20
    variant: str = DEFAULT_VARIANT
    loss: str = "intent"
    seed: int = 0
    random_start: float | None = None  # the attack's random start; None: the loss's default
    seconds_per_tick: float = 1.0  # replay pace (wall seconds per recorded tick)
    rate: float | None = None  # the player's rate factor; overrides seconds_per_tick
    episode: int | None = None  # episode plotted; None = the bag's first
    domain_id: int | None = None  # claimed exactly; None: a private domain
    start_timeout_s: float = 120.0
    neighbour_timeout_s: float = 5.0
    idle_s: float | None = None  # recorder stops this long after the last control

    def __post_init__(self) -> None:
        if not Path(self.checkpoint).is_file():
            raise TrainerError(f"checkpoint {self.checkpoint} does not exist")
        if not self.seconds_per_tick > 0:
            raise TrainerError(f"--seconds-per-tick must be > 0, got {self.seconds_per_tick}")
        if self.rate is not None and not self.rate > 0:
            raise TrainerError(f"--rate must be > 0, got {self.rate}")
        if self.iterations < 1:
            raise TrainerError(f"--iterations must be >= 1, got {self.iterations}")


@dataclass(frozen=True)
class Control:
    """One control message (the fields Fig. 8 needs)."""

    vehicle_id: int
    episode: int
    tick: int
    stamp_ns: int
    steer: float
    throttle: float
    neighbours_timed_out: bool
    checkpoint_id: str


@dataclass(frozen=True)
class _CleanBag:
    topics: dict[str, str]
    controls: dict[tuple[int, int], Control]
    tick_period_s: float


def _controls(messages: Iterable[Any], store: Any, topics: dict[str, str],
              state_times: list[int] | None = None) -> dict[tuple[int, int], Control]:
    out: dict[tuple[int, int], Control] = {}
    for raw in messages:
        topics.setdefault(raw.topic, raw.msgtype)
        if state_times is not None and raw.topic == wire.vehicle_topic(1, wire.LEAF_STATE):
            state_times.append(raw.log_time_ns)
        parsed = wire.parse_vehicle_topic(raw.topic)
        if parsed is None or parsed[1] != wire.LEAF_CONTROL:
            continue
        try:
            m = deserialize(raw.data, raw.msgtype)
        except Exception as exc:  # noqa: BLE001 - one bad message does not end the run
            _LOG.warning("undecodable control on %s: %r", raw.topic, exc)
            continue
        c = Control(int(m.vehicle_id), int(m.episode), int(m.tick),
                    stamp_to_ns(m.header.stamp), float(m.steer), float(m.throttle),
                    bool(m.neighbours_timed_out), str(m.checkpoint_id))
        out[(c.vehicle_id, c.stamp_ns)] = c
    return out


def read_controls(bag: str | Path) -> dict[tuple[int, int], Control]:
    """Every control of a bag, keyed by (vehicle id, header stamp in ns)."""
    from trainer.bags.bagio import typestore

    opened = open_bag(bag)
    return _controls(opened.messages(), typestore(), dict(opened.topics))


def _read_clean(bag: str) -> _CleanBag:
    """Controls, topics and tick period of the clean bag; clear errors for unusable ones."""
    from trainer.bags.bagio import typestore

    opened = open_bag(bag)
    topics = dict(opened.topics)
    times: list[int] = []
    controls = _controls(opened.messages(), typestore(), topics, times)
    cams = [wire.vehicle_topic(k, wire.LEAF_IMAGE) for k in AGENT_IDS]
    states = [wire.vehicle_topic(k, wire.LEAF_STATE) for k in AGENT_IDS]
    missing = [t for t in cams + states if t not in topics]
    if missing:
        raise BagError(f"{bag}: cannot replay it: no {', '.join(missing)} (found "
                       f"{sorted(topics)}); record a clean run with every camera and state, "
                       "e.g. `python -m trainer.live_eval --conditions none`")
    if not controls:
        raise BagError(f"{bag}: no /vehicle_k/control messages, so there are no clean actions "
                       "to compare with; record the agents' controls too")
    period = float(np.median(np.diff(times))) / 1e9 if len(times) > 1 else 0.1
    return _CleanBag(topics, controls, period if period > 0 else 0.1)


def join_controls(clean: dict[tuple[int, int], Control],
                  attacked: dict[tuple[int, int], Control]) -> list[list[Any]]:
    """CSV rows (episode, tick, vehicle order) of the agent-ticks with a control in both."""
    rows = []
    for key in sorted(set(clean) & set(attacked), key=lambda k: (clean[k].episode,
                                                                 clean[k].tick, k[0])):
        c, a = clean[key], attacked[key]
        rows.append([c.episode, c.tick, c.vehicle_id, c.stamp_ns, c.steer, a.steer,
                     abs(a.steer - c.steer), c.throttle, a.throttle, abs(a.throttle - c.throttle),
                     int(a.neighbours_timed_out)])
    return rows


def run_replay(cfg: DeviationConfig, clean: _CleanBag) -> Path:
    """Replay the clean bag into the attacked system; return the bag of attacked controls."""
    out = Path(cfg.out)
    bag = out / "bags" / "attacked"
    if bag.exists():
        raise TrainerError(f"{bag} exists already (the recorder never overwrites); choose "
                           "another --out or remove it")
    rate = cfg.rate if cfg.rate is not None else clean.tick_period_s / cfg.seconds_per_tick
    tick_wall = clean.tick_period_s / rate
    idle = cfg.idle_s if cfg.idle_s is not None else max(5.0, 4.0 * tick_wall)
    from rccmarl_common.processes import claim_domain, publisher, subscription

    with claim_domain(cfg.domain_id) as domain, node_group(out / "logs", domain) as group:
        _LOG.info("replaying %s at rate %.3g (%.2f s per tick) on ROS_DOMAIN_ID=%d", cfg.bag,
                  rate, tick_wall, domain.domain_id)
        rec = group.start("record", "trainer", "record",
                          params={"output": str(bag), "discovery_period_s": 0.1,
                                  "topics": [wire.vehicle_topic_glob(wire.LEAF_CONTROL),
                                             wire.TOPIC_ATTACK_REPORT],
                                  "stop_when_idle_s": float(idle)})
        att = group.start("attacker", "attacker_node", "attacker",
                          params=attacker_params(AGENT_IDS, cfg.checkpoint, cfg.eps,
                                                 cfg.iterations, cfg.variant, cfg.loss,
                                                 cfg.seed, cfg.random_start))
        # the bag's states were signed with the recording run's key (or not at all): the
        # agents of this replay act on them unverified (docs/security.md)
        agents = agent_nodes(group, cfg.checkpoint, neighbour_timeout_s=cfg.neighbour_timeout_s,
                             verify_states=False)
        # ready (every node's own endpoints), then every endpoint the replayed ticks go
        # through, matched before the first one (1 s to settle)
        needs = (recorder_ready([wire.vehicle_topic(k, wire.LEAF_CONTROL) for k in AGENT_IDS])
                 + attacker_ready() + [agent_ready(k) for k in AGENT_IDS])
        for k in AGENT_IDS:
            needs += [publisher(wire.vehicle_topic(k, wire.LEAF_ATTACKED_IMAGE)),
                      subscription(wire.vehicle_topic(k, wire.LEAF_ATTACKED_IMAGE)),
                      subscription(wire.vehicle_topic(k, wire.LEAF_IMAGE)),
                      subscription(wire.vehicle_topic(k, wire.LEAF_STATE), count=2),
                      publisher(wire.vehicle_topic(k, wire.LEAF_FEATURES)),
                      subscription(wire.vehicle_topic(k, wire.LEAF_FEATURES),
                                   count=len(AGENT_IDS) - 1),
                      publisher(wire.vehicle_topic(k, wire.LEAF_CONTROL)),
                      subscription(wire.vehicle_topic(k, wire.LEAF_CONTROL))]
        group.wait_ready(needs, cfg.start_timeout_s, watch=[rec, att, *agents], settle_s=1.0)
        n_ticks = len({c.stamp_ns for c in clean.controls.values()})
        play = group.start("replay", "trainer", "replay",
                           params={"bag": str(Path(cfg.bag).resolve()), "mode": "timed",
                                   "rate": float(rate), "clock": False,
                                   "topics": [wire.vehicle_topic_glob(wire.LEAF_IMAGE),
                                              wire.vehicle_topic_glob(wire.LEAF_STATE)],
                                   "wait_for_subscribers_s": 10.0})
        rc = group.wait_exit(play, 60.0 + 3.0 * n_ticks * tick_wall, watch=[rec, att, *agents])
        if rc != 0:
            raise NodeStartError(f"replay failed (exit status {rc}); log tail "
                                 f"({play.log_path}):\n{play.tail()}")
        # the last ticks' attacks may still be running: the recorder stops once idle
        deadline = time.monotonic() + idle + 60.0
        while rec.running() and time.monotonic() < deadline:
            group.check_alive([att, *agents])
            time.sleep(0.2)
        group.stop_all()
        if "recorded" not in rec.log():
            raise NodeStartError(f"the recorder did not close {bag} cleanly (status "
                                 f"{rec.proc.returncode}); log tail:\n{rec.tail()}")
    return bag


def write_figure(path: Path, rows: list[list[Any]], episode: int, title: str) -> None:
    """Fig. 8: steer and throttle deviation per agent over one episode."""
    from trainer.reporting.evaluate import plot_action_deviation

    series = {}
    for k in AGENT_IDS:
        mine = [r for r in rows if r[0] == episode and r[2] == k]
        series[k] = ([r[1] for r in mine], [r[6] for r in mine], [r[9] for r in mine])
    plot_action_deviation(path, title, series)


def compute(cfg: DeviationConfig) -> dict[str, Any]:
    """Run the whole Fig. 8 pipeline; write the CSV, the figure and the JSON summary."""

    clean = _read_clean(cfg.bag)
    ck_id = load_policy(cfg.checkpoint).checkpoint_id
    theirs = sorted({c.checkpoint_id for c in clean.controls.values()})
    if theirs != [ck_id]:
        raise TrainerError(f"{cfg.bag} was recorded with checkpoint(s) {theirs}, not "
                           f"{cfg.checkpoint} ({ck_id}): the clean actions must come from the "
                           "same policy")
    attacked_bag = run_replay(cfg, clean)
    attacked = read_controls(attacked_bag)
    rows = join_controls(clean.controls, attacked)
    if not rows:
        raise TrainerError(f"no agent-tick has a control in both {cfg.bag} and {attacked_bag}; "
                           f"see the logs in {Path(cfg.out) / 'logs'}")
    out = Path(cfg.out)
    with open(out / "action_deviation.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(_CSV_HEADER)
        w.writerows(rows)
    episodes = sorted({r[0] for r in rows})
    episode = cfg.episode if cfg.episode is not None else episodes[0]
    if episode not in episodes:
        raise TrainerError(f"--episode {episode} not in the bag's episodes {episodes}")
    write_figure(out / "fig_action_deviation.png", rows, episode,
                 f"{Path(cfg.checkpoint).stem}")
    per_agent = {}
    for k in AGENT_IDS:
        mine = [r for r in rows if r[2] == k]
        per_agent[str(k)] = {
            "ticks": len(mine),
            "steer_dev_mean": float(np.mean([r[6] for r in mine])) if mine else math.nan,
            "throttle_dev_mean": float(np.mean([r[9] for r in mine])) if mine else math.nan,
            "clean_controls": sum(1 for c in clean.controls.values() if c.vehicle_id == k),
            "attacked_controls": sum(1 for c in attacked.values() if c.vehicle_id == k),
        }
    unmatched = len(clean.controls) - len(rows)
    if unmatched:
        logs = Path(cfg.out) / "logs"
        said = [ln.split("]: ", 1)[-1] for k in AGENT_IDS
                for ln in (logs / f"agent{k}.log").read_text(errors="replace").splitlines()
                if "stopping:" in ln]
        _LOG.warning("%d clean controls have no attacked counterpart (the agent did not act "
                     "on that tick; a slower pace, --seconds-per-tick, helps if it fell "
                     "behind); agents: %s; logs in %s", unmatched, said, logs)
    summary = {"config": asdict(cfg), "checkpoint_id": ck_id, "episode_plotted": episode,
               "episodes": episodes, "rows": len(rows), "unmatched_clean": unmatched,
               "neighbours_timed_out": sum(r[10] for r in rows), "agents": per_agent,
               "attacked_bag": str(attacked_bag),
               "outputs": ["action_deviation.csv", "fig_action_deviation.png"]}
    text = json.dumps(summary, indent=1).replace("NaN", "null")
    (out / "action_deviation.json").write_text(text)
    _LOG.info("%d agent-ticks compared; mean |steer dev| %s, mean |throttle dev| %s; wrote %s",
              len(rows), [round(a["steer_dev_mean"], 4) for a in per_agent.values()],
              [round(a["throttle_dev_mean"], 4) for a in per_agent.values()], out)
    return summary


@guarded("python -m trainer.action_deviation")
def main(argv: list[str] | None = None) -> int:
    """CLI entry point; see the module docstring."""
    parser = argparse.ArgumentParser(
        prog="python -m trainer.action_deviation",
        description="Paper Fig. 8: replay a clean bag into the attacked system (all agents "
        "attacked) and compare the controls with the clean ones, tick by tick.")
    parser.add_argument("--bag", required=True, help="clean bag (recorded without attack)")
    parser.add_argument("--checkpoint", required=True, type=existing_file,
                        help="the policy the bag was run with")
    add_attack_arguments(parser)
    parser.add_argument("--seed", type=int, default=0, help="the attacker node's seed")
    parser.add_argument("--seconds-per-tick", type=float, default=1.0,
                        help="replay pace in wall seconds per recorded tick")
    parser.add_argument("--rate", type=float, default=None,
                        help="the player's rate factor (overrides --seconds-per-tick)")
    parser.add_argument("--episode", type=int, default=None, help="episode to plot")
    parser.add_argument("--domain-id", type=int, default=None,
                        help="the ROS_DOMAIN_ID to claim exactly (default: a private one, "
                        "never the shell's ROS_DOMAIN_ID)")
    parser.add_argument("--start-timeout-s", type=float, default=120.0)
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = parser.parse_args(argv)
    if not Path(args.bag).exists():
        parser.error(f"--bag {args.bag}: no such bag")
    prepare_output(args.out, overwrite=args.overwrite)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = DeviationConfig(bag=args.bag, checkpoint=args.checkpoint, out=args.out,
                              eps=args.eps, iterations=args.iterations, variant=args.variant,
                              loss=args.loss, seed=args.seed, random_start=args.random_start,
                              seconds_per_tick=args.seconds_per_tick, rate=args.rate,
                              episode=args.episode, domain_id=args.domain_id,
                              start_timeout_s=args.start_timeout_s)
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
        compute(cfg)
    except (TrainerError, ProcessError) as exc:
        _LOG.error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
