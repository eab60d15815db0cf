"""The bag player node: ``ros2 run trainer replay --ros-args -p bag:=bags/<name> -p rate:=1.0``.

Publishes a bag's topics so agents and the attacker can run open-loop on recorded inputs.
Messages go out as the CDR bytes stored in the bag (``Publisher.publish(bytes)``), never
deserialised, on publishers with the wire contract's QoS (:data:`rccmarl_common.contract.QOS`:
reliable, volatile) and keep-last depth ``qos_depth``.

Pacing:

- ``mode:=timed`` (default): message ``i`` is published at ``start + (log_time_i - log_time_0) /
  rate`` on the monotonic wall clock (absolute deadlines, so sleep jitter does not accumulate).
- ``mode:=as_fast``: messages go out back to back on *keep-all* reliable publishers, so the
  writer keeps every sample until each matched reader has acknowledged it (DDS retransmits
  whatever a reader missed; nothing is overwritten on the player's side), and at the end the
  player waits (``Publisher.wait_for_all_acked``, at most ``ack_timeout_s``) until every
  subscriber has acknowledged everything before it exits. It does not wait for
  acknowledgements per message: Fast DDS acknowledges on its heartbeats, measured here at up
  to 3 s per wait, which would make "as fast" crawl. Acknowledged means the subscriber's DDS
  reader holds the sample; a subscriber whose callbacks fall more than its own queue depth
  behind can still drop, so use depth >= 1000 for bulk consumers or ``timed`` for nodes that
  must see every message at their own pace (agents, attacker).

Before the first message it waits up to ``wait_for_subscribers_s`` until every selected topic
has a matched subscriber (DDS discovery takes a moment; messages published before a match are
lost for volatile readers), then ``match_settle_s`` more: the writer's side of a match can come
before the reader's, and what a reader gets before it knows the writer is dropped (seen under
load: a subscriber matched on the player's side missed the first 4 of 11 messages), then
``delay_s`` (``ros2 bag play --delay``, default 0) before the first message: a wider margin for
a reader on a loaded machine (in CI, the settle alone lost the first 16 of 35 messages).
``/clock`` in the bag is republished like any topic (so nodes with
``use_sim_time`` follow the bag's sim time) unless ``clock:=false``. ``topics:=[...]`` selects
(names or globs); ``remap`` renames topics on the way out: one rule as a plain string
(``-p remap:=/from:=/to``) or several as a list (``-p remap:=[/a=/b,/c=/d]``, or with ``:=``
inside YAML quotes: ``-p "remap:=['/a:=/b', '/c:=/d']"``; an unquoted ``:=`` inside ``[...]``
is refused by rcl's YAML parser). ``topics`` likewise takes one name or glob as a string.
"""

from __future__ import annotations

import fnmatch
import re
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

from rccmarl_common import contract as wire
from rccmarl_common.node_util import declare_config, message_class, run
from trainer.bags.bagio import REPAIR, BagError, OpenedBag, RawMessage, open_bag
from trainer.errors import ConfigError, TrainerError

__all__ = ["ReplayConfig", "Replayer", "main"]

_NAME = re.compile(r"^/[A-Za-z0-9_/]+$")
_FILTER = re.compile(r"^/[A-Za-z0-9_/*?]*$")


@dataclass(frozen=True)
class ReplayConfig:
    """Player settings (ROS parameters of the same names)."""

    bag: str = ""  # bag directory or .mcap/.db3 file
    rate: float = 1.0  # timed mode: playback speed factor (2.0 = twice as fast)
    mode: str = "timed"  # "timed" | "as_fast"
    topics: tuple[str, ...] = ()  # names or globs to publish; () = all
    remap: tuple[str, ...] = ()  # "/from:=/to" (or "/from=/to") renames
    clock: bool = True  # republish the bag's /clock
    wait_for_subscribers_s: float = 2.0  # wait for a matched subscriber per topic before start
    match_settle_s: float = 0.3  # after every topic matched, for the readers' side of the match
    delay_s: float = 0.0  # then this long before the first message (ros2 bag play --delay)
    ack_timeout_s: float = 5.0  # longest wait at the end for subscribers to acknowledge all
    qos_depth: int = wire.RECORDER_DEPTH  # keep-last depth of the publishers

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError naming the bad field and what is allowed."""
        if not self.bag:
            raise ConfigError("bag is required: -p bag:=bags/<name>")
        if not self.rate > 0:
            raise ConfigError(f"rate={self.rate} must be > 0 (1.0 = recorded speed)")
        if self.mode not in ("timed", "as_fast"):
            raise ConfigError(f"mode={self.mode!r} must be 'timed' or 'as_fast'")
        for p in self.topics:
            if not _FILTER.match(p):
                raise ConfigError(f"topics entry {p!r} is not a valid filter: absolute names "
                                  "or globs with * and ?")
        self.remap_table()
        if self.wait_for_subscribers_s < 0 or not self.ack_timeout_s > 0:
            raise ConfigError("wait_for_subscribers_s must be >= 0 and ack_timeout_s > 0")
        if not (0 <= self.match_settle_s <= 10):
            raise ConfigError(f"match_settle_s={self.match_settle_s} must be in [0, 10]")
        if not (0 <= self.delay_s <= 3600):
            raise ConfigError(f"delay_s={self.delay_s} must be in [0, 3600] seconds")
        if not 1 <= self.qos_depth <= 10000:
            raise ConfigError(f"qos_depth={self.qos_depth} must be in [1, 10000]")

    def remap_table(self) -> dict[str, str]:
        """``remap`` as a dict, validated."""
        table: dict[str, str] = {}
        for rule in self.remap:
            # ":=" as in ROS remapping (needs YAML quotes on the command line:
            # -p "remap:=['/a:=/b']"), or a plain "=" that needs none: -p remap:=[/a=/b].
            src, sep, dst = rule.partition(":=") if ":=" in rule else rule.partition("=")
            if not sep or not _NAME.match(src) or not _NAME.match(dst):
                raise ConfigError(f"remap entry {rule!r} must be '/from:=/to' (or /from=/to) "
                                  "with absolute topic names")
            table[src] = dst
        return table

    def wants(self, topic: str) -> bool:
        """True when ``topic`` (bag name) is to be published."""
        if topic == wire.TOPIC_CLOCK and not self.clock:
            return False
        return not self.topics or any(fnmatch.fnmatchcase(topic, p) for p in self.topics)


class Replayer:
    """Publishes one bag on one rclpy node (see the module docstring for the pacing)."""

    def __init__(self, node: Any, cfg: ReplayConfig) -> None:
        self.node = node
        self.cfg = cfg
        self.log = node.get_logger()
        self.remap = cfg.remap_table()
        self.bag: OpenedBag = open_bag(cfg.bag)
        topics = dict(self.bag.topics)
        if self.bag.recovered:  # no index: one pass to learn the topics of a truncated bag
            for raw in self.bag.messages():
                topics.setdefault(raw.topic, raw.msgtype)
            scanned, self.bag = self.bag, open_bag(cfg.bag)
            if not topics:
                notes = "; ".join(scanned.notes) or "no readable record"
                raise BagError(f"{cfg.bag}: bag is damaged: not one message can be read "
                               f"({notes}); {REPAIR}")
        self.types = {t: ty for t, ty in topics.items() if cfg.wants(t)}
        if not self.types:
            raise BagError(f"{cfg.bag}: none of its topics {sorted(topics)} is selected by "
                           f"topics={list(cfg.topics)}")
        self.pubs: dict[str, Any] = {}
        self.counts: Counter[str] = Counter()
        self.late = 0  # timed mode: messages published more than 10 ms after their deadline
        self.unacked = 0
        for topic, type_name in self.types.items():
            self._make_publisher(topic, type_name)

    def _make_publisher(self, topic: str, type_name: str) -> None:
        qos = wire.rclpy_qos(depth=self.cfg.qos_depth, keep_all=self.cfg.mode == "as_fast")
        try:
            cls = message_class(type_name)
        except (ImportError, AttributeError, ValueError) as exc:
            self.log.warning(f"not replaying {topic}: cannot import {type_name}: {exc}")
            return
        out = self.remap.get(topic, topic)
        self.pubs[topic] = self.node.create_publisher(cls, out, qos)
        self.log.info(f"replaying {topic}" + (f" as {out}" if out != topic else "")
                      + f" [{type_name}]")

    def wait_for_subscribers(self, stop: threading.Event) -> bool:
        """Wait until every publisher has a matched subscriber, or the timeout; True if all."""
        deadline = time.monotonic() + self.cfg.wait_for_subscribers_s
        while not stop.is_set():
            if all(p.get_subscription_count() > 0 for p in self.pubs.values()):
                stop.wait(self.cfg.match_settle_s)
                return True
            if time.monotonic() >= deadline:
                idle = [t for t, p in self.pubs.items() if p.get_subscription_count() == 0]
                if self.cfg.wait_for_subscribers_s > 0:
                    self.log.warning(f"starting without subscribers on {idle}")
                return False
            stop.wait(0.02)
        return False

    def run(self, stop: threading.Event) -> None:
        """Publish every selected message, paced by the mode; returns at the end or on stop."""
        t0_ns: int | None = None
        wall0 = 0.0
        for raw in self.bag.messages():
            if stop.is_set():
                break
            pub = self.pubs.get(raw.topic)
            if pub is None:
                continue
            if self.cfg.mode == "timed":
                if t0_ns is None:
                    t0_ns, wall0 = raw.log_time_ns, time.monotonic()
                due = wall0 + (raw.log_time_ns - t0_ns) / 1e9 / self.cfg.rate
                delay = due - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
                if time.monotonic() - due > 0.010:
                    self.late += 1
            self._publish(pub, raw)

    def _publish(self, pub: Any, raw: RawMessage) -> None:
        try:
            pub.publish(bytes(raw.data))
            self.counts[raw.topic] += 1
        except Exception as exc:  # noqa: BLE001 - log and go on with the next message
            self.log.error(f"cannot publish on {raw.topic}: {exc!r}")

    def summary(self, wall_s: float) -> str:
        """End-of-run summary text."""
        lines = [f"replayed {sum(self.counts.values())} messages on {len(self.counts)} topics "
                 f"in {wall_s:.2f} s from {self.cfg.bag} (mode {self.cfg.mode}"
                 + (f", rate {self.cfg.rate}" if self.cfg.mode == "timed" else "") + ")"]
        if self.late:
            lines.append(f"  late by more than 10 ms: {self.late}")
        if self.unacked:
            lines.append(f"  not acknowledged in time: {self.unacked}")
        width = max((len(t) for t in self.counts), default=0)
        lines += [f"  {self.remap.get(t, t):<{width}}  {n}"
                  for t, n in sorted(self.counts.items())]
        return "\n".join(lines)


def _make_node() -> Any:
    """The player's node: parameters -> ReplayConfig -> Replayer (bag opened and checked)."""
    from rclpy.node import Node

    node = Node("replay")
    node.player = Replayer(node, declare_config(node, ReplayConfig, errors=(ConfigError,)))
    return node


def _play(node: Any, stop: threading.Event) -> int:
    """Spin the node's services on a thread; publish the bag; wait for acknowledgements."""
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor

    player: Replayer = node.player
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    # publishing needs no spinning, but the node's services (parameters) and graph do
    done = threading.Event()
    spinner = threading.Thread(target=_spin, args=(executor, done), daemon=True)
    spinner.start()
    try:
        player.wait_for_subscribers(stop)
        if player.cfg.delay_s > 0:
            stop.wait(player.cfg.delay_s)
        start = time.monotonic()
        try:
            player.run(stop)
        except BagError:
            print(player.summary(time.monotonic() - start), flush=True)
            raise  # one line by run(): the bag is damaged, and how to repair it
        wall = time.monotonic() - start
        # Reliable readers fetch the tail (as_fast: possibly most of the bag) before we go.
        for topic, pub in player.pubs.items():
            if not pub.wait_for_all_acked(Duration(seconds=player.cfg.ack_timeout_s)):
                player.unacked += 1
                node.get_logger().warning(f"{topic}: not all acknowledged within "
                                          f"{player.cfg.ack_timeout_s} s")
        print(player.summary(wall), flush=True)
        return 0
    finally:
        done.set()
        spinner.join(timeout=1.0)
        executor.remove_node(node)


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run trainer replay`` (also ``python -m trainer.replay``)."""
    # SIGINT / SIGTERM stop the playback between two messages (soft stop)
    return run(_make_node, spin=_play, args=args, soft_stop=True,
               user_errors=(TrainerError, OSError))


def _spin(executor: Any, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            executor.spin_once(timeout_sec=0.05)
        except Exception:  # noqa: BLE001 - context shut down while stopping
            return


if __name__ == "__main__":
    raise SystemExit(main())
