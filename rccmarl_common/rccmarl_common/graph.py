"""Who is who in the ROS graph, from discovery alone (no message is read).

A vehicle's *controller* is a node that publishes the vehicle's ``control`` and subscribes to
its ``state``: its agent, or a driver. The sim starts tick 0 only once every vehicle has one,
and a recorder counts itself ready only once it has discovered every expected vehicle's
controller (a stranger publishing junk on ``control`` reads no state, so it does not count).
"""

from __future__ import annotations

from typing import Any

from rccmarl_common import contract as wire


def node_keys(infos: Any) -> set[tuple[str, str]]:
    """(namespace, name) of the nodes behind graph endpoint infos."""
    return {(i.node_namespace, i.node_name) for i in infos}


def controller_nodes(node: Any, vid: int) -> set[tuple[str, str]]:
    """The nodes ``node`` sees publishing vehicle ``vid``'s control and reading its state."""
    publishers = node_keys(node.get_publishers_info_by_topic(
        wire.vehicle_topic(vid, wire.LEAF_CONTROL)))
    readers = node_keys(node.get_subscriptions_info_by_topic(
        wire.vehicle_topic(vid, wire.LEAF_STATE)))
    return publishers & readers
