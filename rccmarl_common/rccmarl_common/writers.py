"""Who writes a topic: tell the system's own writers from strangers, from the ROS graph.

rclpy's MessageInfo carries no publisher GID, so a message cannot be traced to its writer;
the graph can: ``node.get_publishers_info_by_topic(topic)`` names every writer's node, namespace
and GID. :class:`WriterWatch` keeps, per guarded topic, the writers whose node is not one of the
trusted names, says which are new (to log them once) and how many are there now (for
StepInfo). It detects a stranger that does not disguise its node name; a stranger that does is
stopped by the message tags (:mod:`rccmarl_common.auth`). Pure: fed plain tuples, no rclpy.
"""

from __future__ import annotations

import fnmatch
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["DEFAULT_TRUSTED", "Writer", "WriterWatch", "is_trusted", "new_strangers",
           "writers_from_infos"]

#: node names (globs; ``{k}`` = the vehicle of the topic) allowed to write the guarded topics
DEFAULT_TRUSTED = ("/sim", "/attacker", "/driver", "/vehicle_{k}/agent")


@dataclass(frozen=True)
class Writer:
    """One publisher endpoint as the graph shows it."""

    node: str  # fully qualified node name, e.g. /vehicle_2/agent
    gid: str  # hex of the endpoint GID


def writers_from_infos(infos: Iterable[object]) -> list[Writer]:
    """rclpy ``TopicEndpointInfo`` objects -> :class:`Writer` (duck-typed, for tests too)."""
    out = []
    for info in infos:
        ns = str(getattr(info, "node_namespace", "/")) or "/"
        name = str(getattr(info, "node_name", ""))
        node = (ns.rstrip("/") + "/" + name) if name else ns
        gid = bytes(getattr(info, "endpoint_gid", b"") or b"").hex()
        out.append(Writer(node, gid))
    return out


def is_trusted(node: str, vehicle_id: int | None, trusted: Sequence[str]) -> bool:
    """True when ``node`` matches one of the trusted globs (``{k}`` -> ``vehicle_id``)."""
    for pattern in trusted:
        if "{k}" in pattern:
            if vehicle_id is None:
                continue
            pattern = pattern.replace("{k}", str(vehicle_id))
        if fnmatch.fnmatchcase(node, pattern):
            return True
    return False


#: how graph introspection names an endpoint whose node it has not been told about yet
UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"


@dataclass
class WriterWatch:
    """Strangers per guarded topic: ``update`` with the graph's writers of each tick.

    DDS may list a writer before the ROS graph has its node's name (``_NODE_NAME_UNKNOWN_``):
    such a writer is a stranger only if it is still nameless ``unknown_grace_s`` after it was
    first seen (the system's own sim was reported as a foreign writer otherwise); a writer
    that never gets a name (a bare DDS participant) is still reported, after the grace.
    """

    trusted: tuple[str, ...] = DEFAULT_TRUSTED
    unknown_grace_s: float = 2.0
    #: :func:`new_strangers` reads a topic's writers again at least this often even if their
    #: number stayed the same (a stranger that replaced a trusted writer between two ticks)
    full_every_s: float = 1.0
    _seen: set[tuple[str, str, str]] = field(default_factory=set)
    _counts: dict[str, int] = field(default_factory=dict)
    _read_at: dict[str, float] = field(default_factory=dict)
    _nameless_since: dict[tuple[str, str], float] = field(default_factory=dict)
    current: dict[str, list[Writer]] = field(default_factory=dict)

    def update(self, topic: str, vehicle_id: int | None, writers: Iterable[Writer],
               now_s: float | None = None) -> list[Writer]:
        """Record the writers of ``topic`` now; return the strangers not reported before."""
        now = time.monotonic() if now_s is None else now_s
        writers = list(writers)
        nameless = {w.gid for w in writers if UNKNOWN_NODE in w.node}
        for key in [k for k in self._nameless_since if k[0] == topic and k[1] not in nameless]:
            del self._nameless_since[key]  # named (or gone) since
        strangers = []
        for w in writers:
            if is_trusted(w.node, vehicle_id, self.trusted):
                continue
            if UNKNOWN_NODE in w.node:
                since = self._nameless_since.setdefault((topic, w.gid), now)
                if now - since < self.unknown_grace_s:
                    continue  # not judged until its name had time to arrive
            strangers.append(w)
        self.current[topic] = strangers
        # Keyed by the name too: a nameless writer reported after the grace is reported
        # again once its name is known.
        new = [w for w in strangers if (topic, w.gid, w.node) not in self._seen]
        self._seen.update((topic, w.gid, w.node) for w in new)
        return new

    def needs_reading(self, topic: str, writers: int, now_s: float) -> bool:
        """Whether ``topic``'s writers must be read again, given how many the graph counts now:
        the number changed, a nameless writer is still in its grace, or the last reading is
        ``full_every_s`` old. (Counting is several times cheaper than reading the writers.)"""
        if self._counts.get(topic) != writers:
            return True
        if any(t == topic for t, _ in self._nameless_since):
            return True
        return now_s - self._read_at.get(topic, -float("inf")) >= self.full_every_s

    def read(self, topic: str, writers: int, now_s: float) -> None:
        """The writers of ``topic`` were read now (``writers`` of them)."""
        self._counts[topic] = writers
        self._read_at[topic] = now_s

    def count(self, topics: Iterable[str]) -> int:
        """Strangers writing any of ``topics`` at the last update."""
        return sum(len(self.current.get(t, [])) for t in topics)

    @property
    def total_seen(self) -> int:
        """Distinct strangers (topic, writer) seen since start."""
        return len(self._seen)


def new_strangers(node: Any, watch: WriterWatch, topic: str, vehicle_id: int | None
                  ) -> list[Writer]:
    """Query ``node``'s graph for ``topic``'s writers; return the strangers not reported yet.

    Each call counts the writers; they are read (the costly query) only when
    :meth:`WriterWatch.needs_reading` says so. ``node`` is an rclpy Node (duck-typed:
    ``count_publishers``, ``get_publishers_info_by_topic``, ``get_logger``). A failing graph
    query is logged (throttled) and yields none: it must not stop a tick. Shared by the sim
    (controls) and the agents (camera, neighbours' features).
    """
    now = time.monotonic()
    try:
        count = int(node.count_publishers(topic))
        if not watch.needs_reading(topic, count, now):
            return []  # the same writers as at the last reading: nothing new, counts kept
        infos = node.get_publishers_info_by_topic(topic)
    except Exception as exc:  # noqa: BLE001 - the graph query must not stop a tick
        node.get_logger().warning(f"graph query of {topic} failed: {exc!r}",
                                  throttle_duration_sec=5.0)
        return []
    watch.read(topic, len(infos), now)
    return watch.update(topic, vehicle_id, writers_from_infos(infos), now)
