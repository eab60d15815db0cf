"""Who writes a topic: tell the system's own writers from strangers, from the ROS graph.

rclpy's MessageInfo carries no publisher GID, so a message cannot be traced to its writer;
the graph can: ``node.get_publishers_info_by_topic(topic)`` names every writer's node, namespace
and GID. :class:`WriterWatch` keeps, per guarded topic, the writers whose node is not one of the
trusted names, says which are new (to log them once) and how many are there now (for
StepInfo). It detects a stranger that does not disguise its node name; a stranger that does is
stopped by the message tags (:mod:`rccmarl_ros.auth`). Pure: fed plain tuples, no rclpy.
"""

from __future__ import annotations

from typing import Any

import fnmatch
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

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


@dataclass
class WriterWatch:
    """Strangers per guarded topic: ``update`` with the graph's writers of each tick."""

    trusted: tuple[str, ...] = DEFAULT_TRUSTED
    _seen: set[tuple[str, str, str]] = field(default_factory=set)
    current: dict[str, list[Writer]] = field(default_factory=dict)

    def update(self, topic: str, vehicle_id: int | None, writers: Iterable[Writer]
               ) -> list[Writer]:
        """Record the writers of ``topic`` now; return the strangers not reported before."""
        strangers = [w for w in writers if not is_trusted(w.node, vehicle_id, self.trusted)]
        self.current[topic] = strangers
        # Keyed by the name too: DDS may announce a writer before its node's name
        # (``_NODE_NAME_UNKNOWN_``); it is reported then, and again once the name is known.
        new = [w for w in strangers if (topic, w.gid, w.node) not in self._seen]
        self._seen.update((topic, w.gid, w.node) for w in new)
        return new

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

    ``node`` is an rclpy Node (duck-typed: ``get_publishers_info_by_topic``,
    ``get_logger``). A failing graph query is logged (throttled) and yields none: it must not
    stop a tick. Shared by the sim (controls) and the agents (camera, neighbours' features).
    """
    try:
        infos = node.get_publishers_info_by_topic(topic)
    except Exception as exc:  # noqa: BLE001 - the graph query must not stop a tick
        node.get_logger().warning(f"graph query of {topic} failed: {exc!r}",
                                  throttle_duration_sec=5.0)
        return []
    return watch.update(topic, vehicle_id, writers_from_infos(infos))
