"""The bag recorder node: ``ros2 run trainer record --ros-args -p output:=bags/<name>``.

It polls the ROS graph for topics (all rccmarl topics and ``/clock`` by default, or the names
/ glob patterns in ``topics``), subscribes to each with a *raw* subscription (CDR bytes, never
deserialised) and writes them through :class:`trainer.bags.bagio.BagWriter` into a rosbag2 MCAP
bag.

QoS: the wire contract's (:data:`rccmarl_common.contract.QOS`: keep-last, reliable, volatile) with
depth ``qos_depth`` (100: the design card measured no loss at the lockstep rate), best effort
only where a publisher of the topic offers no more (a reliable reader would not match it);
volatile durability matches transient-local publishers too. With ``qos_depth`` 0 (keep all) a
reader has no depth, but Fast DDS still caps it at 5000 samples; the recorder raises that cap for
its own process (:func:`reader_limits_profile`, which also sets the nodes' writer heartbeat).

Log time of a message = the DDS *received* timestamp from the message info (system clock, ns),
falling back to the recorder's system clock when the middleware gives none; sim time is in the
messages' header stamps, which is what the dataset joins on.

Completeness (docs/bags.md): until every subscription has matched every publisher the graph
shows on its topic, every core topic of ``expect_vehicles`` has a matched publisher, and each of
those vehicles has a controller (a node publishing its control that reads its state), the
recorder holds a subscription on ``/rccmarl/recorder/pending``; then it moves it to
``/rccmarl/recorder/ready``. The sim does not step tick 0 while any recorder is pending, so an
episode is recorded from its first message, however the nodes were started. The summary warns
for every per-vehicle topic with fewer messages than the recorded step infos say it must have
(one per tick; controls one per tick the vehicle was live). Core topics are ``/clock``,
``/sim/step_info`` and each vehicle's camera, state and control (features when published).

Crash safety: chunks are closed and flushed every ``flush_period_s`` and whenever they exceed
``chunk_size_bytes``, so a SIGKILL loses at most that much; the dataset reads such a bag
without its metadata.yaml (see :mod:`trainer.bags.bagio`). SIGINT / SIGTERM, ``duration_s`` and
``stop_when_idle_s`` stop it cleanly (summary, metadata.yaml) and print a summary.
"""

from __future__ import annotations

import fnmatch
import re
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rccmarl_common import contract as wire
from rccmarl_common import fastdds
from rccmarl_common.graph import controller_nodes
from rccmarl_common.node_util import declare_config, drain, message_class, run, spin_once
from trainer.bags.bagio import BagWriter, deserialize, typestore
from trainer.errors import ConfigError, TrainerError

__all__ = ["RecorderConfig", "Recorder", "main"]

#: Characters a topic filter may hold: ROS name characters plus the glob wildcards * and ?.
_FILTER_SYNTAX = re.compile(r"^/[A-Za-z0-9_/*?]*$")


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder settings (ROS parameters of the same names)."""

    output: str = ""  # bag directory to create; must not exist
    topics: tuple[str, ...] = ()  # names or globs (/vehicle_*/state); () = rccmarl + /clock
    duration_s: float = 0.0  # stop after this wall time; 0 = until SIGINT/SIGTERM
    stop_when_idle_s: float = 0.0  # stop when nothing arrived for this long (after the first)
    #: after a stop signal, go on writing what the readers already hold until nothing came for
    #: 0.3 s, at most this long (a recorder behind a flood keeps its backlog); 0 = stop at once
    drain_s: float = 5.0
    discovery_period_s: float = 0.5  # graph polling period for new topics
    qos_depth: int = wire.RECORDER_DEPTH  # keep-last depth of every subscription; 0 = keep all
    flush_period_s: float = 0.25  # close and flush the open chunk this often
    chunk_size_bytes: int = 512 * 1024  # close a chunk once it is this big
    fsync: bool = False  # fsync every flushed chunk (survives power loss, costs I/O)
    # vehicles whose core topics (camera/image_raw, state, features, control) and the sim's
    # /clock and /sim/step_info are subscribed at start, before any publisher exists, so the
    # first tick of a system started after the recorder is never missed; () = graph only
    expect_vehicles: tuple[int, ...] = (1, 2, 3)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError naming the bad field and what is allowed."""
        if not self.output:
            raise ConfigError("output is required: -p output:=bags/<name> (a new directory)")
        if Path(self.output).exists():
            raise ConfigError(f"output {self.output} exists already; choose a new bag name "
                              "(the recorder never overwrites or appends)")
        for pattern in self.topics:
            if not _FILTER_SYNTAX.match(pattern):
                raise ConfigError(
                    f"topics entry {pattern!r} is not a valid filter: use absolute topic names "
                    "or globs with * and ? only, e.g. /clock or /vehicle_*/camera/*")
        for name in ("duration_s", "stop_when_idle_s", "drain_s"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}={getattr(self, name)} must be >= 0 (0 = off)")
        for name in ("discovery_period_s", "flush_period_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name}={getattr(self, name)} must be > 0")
        if not 0 <= self.qos_depth <= 10000:
            raise ConfigError(f"qos_depth={self.qos_depth} must be in [0, 10000] (0: keep all)")
        if any(v < 1 for v in self.expect_vehicles):
            raise ConfigError(f"expect_vehicles={list(self.expect_vehicles)} must be ids >= 1")
        if self.chunk_size_bytes < 1024:
            raise ConfigError(f"chunk_size_bytes={self.chunk_size_bytes} must be >= 1024")

    def wants(self, topic: str) -> bool:
        """True when ``topic`` is to be recorded."""
        if not self.topics:
            return topic == wire.TOPIC_CLOCK or wire.is_rccmarl_topic(topic)
        return any(fnmatch.fnmatchcase(topic, p) for p in self.topics)


def _core_topics(vehicles: tuple[int, ...]) -> list[str]:
    """The topics every lockstep system publishes (see docs/architecture.md)."""
    leaves = (wire.LEAF_IMAGE, wire.LEAF_STATE, wire.LEAF_FEATURES, wire.LEAF_CONTROL)
    return [wire.TOPIC_CLOCK, wire.TOPIC_STEP_INFO, wire.TOPIC_TRAFFIC] + [
        wire.vehicle_topic(v, leaf) for v in vehicles for leaf in leaves]


class Recorder:
    """Graph discovery + raw subscriptions + the bag writer, on one rclpy node."""

    def __init__(self, node: Any, cfg: RecorderConfig) -> None:
        self.node = node
        self.cfg = cfg
        self.log = node.get_logger()
        self.writer = BagWriter(cfg.output, chunk_size_bytes=cfg.chunk_size_bytes,
                                fsync=cfg.fsync, custom_data={"rccmarl.writer": "record"})
        self.writer.open()
        self._subs: dict[str, Any] = {}
        self._skipped: set[str] = set()
        self.started_wall = time.monotonic()
        self.last_msg_wall: float | None = None
        self.errors = 0
        self._discovery = node.create_timer(cfg.discovery_period_s, self.poll_graph)
        # ready marker (see the module docstring); checked often until the system runs
        from std_msgs.msg import Empty

        self._marker_type = Empty
        self._marker = node.create_subscription(Empty, wire.RECORDER_PENDING, lambda _m: None,
                                                1)
        self.ready = False
        self._waiting: str | None = None  # what the last readiness check still waited for
        self._ready_timer = node.create_timer(0.05, self.check_ready)
        # completeness: ticks and live ticks per vehicle, from the recorded step infos
        self.ticks = 0
        self.live_ticks: dict[int, int] = {}
        self._flusher = node.create_timer(cfg.flush_period_s, self._flush)
        self._core = set(_core_topics(cfg.expect_vehicles))
        for topic in sorted(self._core):
            if cfg.wants(topic):
                self._subscribe(topic, [str(wire.expected_type(topic))])
        self.poll_graph()

    def check_ready(self) -> None:
        """Move the graph marker to READY once every publisher is matched (or back)."""
        try:
            waiting = self.waiting_for()
        except Exception as exc:  # noqa: BLE001 - a timer callback must log and go on
            self.log.error(f"readiness check failed: {exc!r}")
            return
        ready = waiting is None
        if not ready and waiting != self._waiting:
            self.log.info(f"pending: {waiting}", throttle_duration_sec=2.0)
        self._waiting = waiting
        if ready == self.ready:
            return
        self.ready = ready
        self.node.destroy_subscription(self._marker)
        topic = wire.RECORDER_READY if ready else wire.RECORDER_PENDING
        self._marker = self.node.create_subscription(self._marker_type, topic,
                                                     lambda _m: None, 1)
        if ready:  # (a move back to pending was logged above, with its reason)
            self.log.info("matched every publisher to record: ready")

    def waiting_for(self) -> str | None:
        """None once every subscription matched every publisher in the graph and every core
        topic has one; else what is still missing, in words."""
        self.poll_graph()
        for topic in _core_topics(self.cfg.expect_vehicles):
            # features are optional (a rule-based driver publishes none); matched if present
            if (self.cfg.wants(topic) and not topic.endswith("/" + wire.LEAF_FEATURES)
                    and self.node.count_publishers(topic) < 1):
                return f"no publisher of {topic} yet"
        # a publisher of a vehicle's control is not enough: a stranger's junk writer on it
        # made the recorder ready before it had discovered the agent, whose tick-0 features
        # were then lost. Wait for the vehicle's controller (graph.controller_nodes): the agent
        # creates its features writer before its control writer, and a node's writers are
        # discovered in that order, so its features writer is then known and matched below.
        for vid in self.cfg.expect_vehicles:
            if (self.cfg.wants(wire.vehicle_topic(vid, wire.LEAF_CONTROL))
                    and not controller_nodes(self.node, vid)):
                return f"no controller of vehicle {vid} yet"
        # a topic without any publisher (the optional features of a rule-based driver, or a
        # topic whose publisher left) has nothing to match; the required ones have one (above)
        for topic, sub in self._subs.items():
            matched, known = sub.get_publisher_count(), self.node.count_publishers(topic)
            if matched < known:
                return f"{matched} of {known} publisher(s) of {topic} matched"
        return None

    def poll_graph(self) -> None:
        """Subscribe to every wanted topic that appeared since the last poll."""
        try:
            for topic, types in self.node.get_topic_names_and_types():
                if topic in self._subs or topic in self._skipped or not self.cfg.wants(topic):
                    continue
                if topic.startswith(wire.GRAPH_MARKER_PREFIX):
                    continue  # graph markers (ours and other recorders'), never data
                if self.node.count_publishers(topic) < 1 and topic not in self._core:
                    continue  # only subscribers so far: subscribe once it has a publisher
                self._subscribe(topic, types)
        except Exception as exc:  # noqa: BLE001 - a timer callback must log and go on
            self.log.error(f"graph poll failed: {exc!r}")

    def _subscribe(self, topic: str, types: list[str]) -> None:
        if len(types) != 1:
            self.log.warning(f"not recording {topic}: it has several types {types}")
            self._skipped.add(topic)
            return
        type_name = types[0]
        store = typestore()
        if type_name not in store.types:
            self.log.warning(f"not recording {topic}: type {type_name} is not in the bag "
                             "typestore (ROS 2 Jazzy standard types + rccmarl_msgs)")
            self._skipped.add(topic)
            return
        infos = self.node.get_publishers_info_by_topic(topic)
        ours = store.hash_rihs01(type_name)
        theirs = {str(i.topic_type_hash) for i in infos} - {"", "None"}
        if theirs and any(h.startswith("RIHS01_") and h != ours for h in theirs):
            self.log.error(f"not recording {topic}: publishers' type hash {sorted(theirs)} "
                           f"differs from the bag's {ours} ({type_name} changed; rebuild "
                           "rccmarl_msgs and restart)")
            self._skipped.add(topic)
            return
        try:
            msg_cls = message_class(type_name)
        except (ImportError, AttributeError, ValueError) as exc:
            self.log.warning(f"not recording {topic}: cannot import {type_name}: {exc}")
            self._skipped.add(topic)
            return
        from rclpy.qos import ReliabilityPolicy

        best_effort = any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
                          for i in infos)
        qos = wire.rclpy_qos(depth=self.cfg.qos_depth or wire.QOS.depth,
                             keep_all=self.cfg.qos_depth == 0, best_effort=best_effort)
        self.writer.add_topic(topic, type_name)
        self._subs[topic] = self.node.create_subscription(
            msg_cls, topic, lambda data, info, t=topic: self._on_message(t, data, info), qos,
            raw=True)
        self.log.info(f"recording {topic} [{type_name}]"
                      + (" (best effort: its publisher offers no more)" if best_effort else ""))

    def _on_message(self, topic: str, data: bytes, info: Any) -> None:
        try:
            stamp = 0
            if isinstance(info, dict):
                stamp = int(info.get("received_timestamp", 0) or 0)
            self.writer.write_raw(topic, stamp or time.time_ns(), data)
            self.last_msg_wall = time.monotonic()
            if topic == wire.TOPIC_STEP_INFO:
                self._count_tick(data)
        except Exception as exc:  # noqa: BLE001 - log and go on; never lose the whole bag
            self.errors += 1
            self.log.error(f"cannot write a message of {topic}: {exc!r}")

    def _count_tick(self, data: bytes) -> None:
        try:
            info = deserialize(bytes(data), wire.T_STEP_INFO)
        except Exception as exc:  # noqa: BLE001 - counting must never lose the bag
            self.log.warning(f"cannot read a step info for the completeness check: {exc!r}",
                             throttle_duration_sec=5.0)
            return
        self.ticks += 1
        for vid, done in zip(info.vehicle_ids, info.done):
            self.live_ticks[int(vid)] = self.live_ticks.get(int(vid), 0) + (not bool(done))

    def incomplete(self) -> list[str]:
        """Warnings for per-vehicle topics with fewer messages than the ticks recorded."""
        out = []
        counts = self.writer.counts
        for topic in sorted(self._subs):
            parsed = wire.parse_vehicle_topic(topic)
            if parsed is None or not self.ticks:
                continue
            vid, leaf = parsed
            if leaf == wire.LEAF_CONTROL:
                want = self.live_ticks.get(vid, 0)
            elif leaf in (wire.LEAF_IMAGE, wire.LEAF_STATE, wire.LEAF_FEATURES,
                          wire.LEAF_ATTACKED_IMAGE):
                want = self.ticks if vid in self.live_ticks else 0
            else:
                continue
            got = counts.get(topic, 0)
            if leaf == wire.LEAF_FEATURES and not got:
                continue  # optional: a rule-based driver shares none
            if got < want:
                out.append(f"  WARNING: {topic} has {got} messages, the recorded episodes "
                           f"need {want} (ticks"
                           f"{' the vehicle was live' * (leaf == wire.LEAF_CONTROL)})"
                           "; the bag is incomplete")
        return out

    def _flush(self) -> None:
        try:
            self.writer.flush()
        except Exception as exc:  # noqa: BLE001
            self.log.error(f"flush failed: {exc!r}")

    def drain(self, spin_once: Any, quiet_s: float = 0.3) -> int:
        """Write what already arrived: spin until nothing came for ``quiet_s`` or ``drain_s``
        has passed; return how many messages that added."""
        added = drain(spin_once, lambda: sum(self.writer.counts.values()), self.cfg.drain_s,
                      quiet_s)
        if added:
            self.log.info(f"wrote {added} messages that had arrived before the stop")
        return added

    def should_stop(self) -> str | None:
        """Reason to stop from duration / idleness, or None to go on."""
        now = time.monotonic()
        if self.cfg.duration_s and now - self.started_wall >= self.cfg.duration_s:
            return f"duration_s={self.cfg.duration_s} reached"
        if (self.cfg.stop_when_idle_s and self.last_msg_wall is not None
                and now - self.last_msg_wall >= self.cfg.stop_when_idle_s):
            return f"no message for stop_when_idle_s={self.cfg.stop_when_idle_s}"
        return None

    def close(self) -> str:
        """Close the bag (summary + metadata.yaml) and return the end-of-run summary text."""
        for sub in self._subs.values():
            self.node.destroy_subscription(sub)
        self.writer.close()
        wall = time.monotonic() - self.started_wall
        counts = self.writer.counts
        size = self.writer.size_bytes()
        span_s = ((self.writer.last_time_ns - (self.writer.first_time_ns or 0)) / 1e9
                  if self.writer.first_time_ns is not None else 0.0)
        lines = [f"recorded {sum(counts.values())} messages on {len(counts)} topics in "
                 f"{wall:.1f} s (messages span {span_s:.1f} s), {size / 2**20:.2f} MiB "
                 f"on disk: {Path(self.cfg.output).resolve()}"]
        width = max((len(t) for t in counts), default=0)
        lines += [f"  {t:<{width}}  {n}" for t, n in sorted(counts.items())]
        if self.errors:
            lines.append(f"  write errors: {self.errors} (see the log)")
        lines += self.incomplete()
        return "\n".join(lines)


def _make_node() -> Any:
    """The recorder's node: parameters -> RecorderConfig -> Recorder (bag created)."""
    from rclpy.node import Node

    class RecorderNode(Node):
        """One rclpy node owning the :class:`Recorder`; ``close`` prints the summary."""

        def __init__(self) -> None:
            super().__init__("recorder")
            self.recorder = Recorder(self, declare_config(self, RecorderConfig,
                                                          errors=(ConfigError,)))
            self.reason = "signal"
            self.get_logger().info(f"recording into {self.recorder.cfg.output}")

        def close(self) -> None:
            self.get_logger().info(f"stopping: {self.reason}")
            print(self.recorder.close(), flush=True)

    return RecorderNode()


def _record(node: Any, stop: threading.Event) -> int:
    """Spin until a signal (soft stop: never inside a write), ``duration_s`` or idleness."""
    import rclpy

    while not stop.is_set() and rclpy.ok():
        spin_once(node, 0.05)
        why = node.recorder.should_stop()
        if why:
            node.reason = why
            break
    if stop.is_set() and rclpy.ok():
        node.recorder.drain(lambda: spin_once(node, 0.05))
    return 0


#: samples a keep-all subscription of the recorder may hold (its backlog behind a flood). Fast
#: DDS's default is 5000: a keep-all reader that far behind turns new samples away and they
#: never come again, not even from a writer that still holds them (measured on Jazzy's Fast DDS
#: 2.14: of 8000 samples sent to a reader not taking, 5000 arrived, none of the rest within
#: 20 s); under the fuzz flood the recorder lost genuine controls that way.
KEEP_ALL_MAX_SAMPLES = 1_000_000

def reader_limits_profile(directory: str | None = None) -> str | None:
    """Write the recorder's Fast DDS profile (:mod:`rccmarl_common.fastdds`: the nodes' one,
    plus the data readers' resource limits, see :data:`KEEP_ALL_MAX_SAMPLES`) and point this
    process's profile variable at it; returns its path, or None (nothing changed) when the
    user's environment names a profile file already."""
    return fastdds.use_profile(reader_max_samples=KEEP_ALL_MAX_SAMPLES, directory=directory)


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run trainer record`` (also ``python -m trainer.record``)."""
    profile = reader_limits_profile()  # read once, when rclpy makes this process's participant
    try:
        # SIGINT and SIGTERM both mean "close the bag properly and stop"
        return run(_make_node, spin=_record, args=args, soft_stop=True,
                   user_errors=(TrainerError, OSError))
    finally:
        fastdds.release(profile)


if __name__ == "__main__":
    sys.exit(main())
