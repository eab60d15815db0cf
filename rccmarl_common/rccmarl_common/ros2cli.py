"""The graph verbs of the ``ros2`` stand-in (ros_ws/bin/ros2): node, topic, service, param, bag.

Each verb is a short-lived rclpy program: a hidden node (``_ros2cli_<pid>``, no parameter
services, so it shows in no listing) on the caller's ``ROS_DOMAIN_ID``, which waits for DDS
discovery to settle and then asks the graph API, subscribes, calls a service or a node's
parameter services. Argument shapes and output follow ros2cli where practical
(``ros2 topic info`` prints ``Type:``, ``Publisher count:``, ``Subscription count:``; ``ros2
param get`` prints ``String value is: ...``). ``ros2 bag record|play`` run the project's
recorder and player (``ros2 run trainer record|replay``) with the options mapped to their
parameters; ``ros2 bag info`` reads the bag's metadata with rosbags.

The message/YAML conversion, rate statistics and parameter typing live in
:mod:`rccmarl_common.cli_core` (pure); this module only talks to ROS. It imports rclpy inside the
verbs, so ``ros2 run`` stays as fast as before. Bad input gives one line on stderr and exit 1.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from rccmarl_common.cli_core import (
    CliError,
    RateWindow,
    bag_info_from_metadata,
    describe_parameter,
    fill_message,
    get_field,
    parse_parameter_value,
    parse_yaml_mapping,
    qos_for_publishers,
    split_type_name,
    to_plain,
    to_yaml,
)
from rccmarl_common.node_util import format_param
from rccmarl_common.writers import UNKNOWN_NODE

__all__ = ["RunRequest", "add_verbs", "Graph"]

#: discovery is taken as complete once the graph has not changed for this long (and every
#: node seen is whole, see :meth:`Graph.whole`): a node whose process is busy (a sim
#: stepping, an agent acting) answers discovery late, in bursts that can be half a second apart
QUIET_S = 1.0
#: longest wait for a named node, topic or service to appear in the graph
FIND_TIMEOUT_S = 5.0
#: listings wait at least this long for discovery (``--spin-time``). With Fast DDS's defaults
#: a fresh participant lost part of a busy graph's discovery burst and saw the last node only
#: at the sender's next announcement (up to 3.4 s, 2 of 10 joins over 3 s); with the project's
#: profile (fastdds.py) within 1.4 s (benchmarks/bench_discovery.py): the spin time keeps a
#: margin of two over that, for a user's ros2 with Fast DDS's defaults it is one period
SPIN_TIME_S = 3.0
#: a listing waits at most this long for the graph to settle: then it reports what it has
EMPTY_WAIT_S = 8.0



@dataclass(frozen=True)
class RunRequest:
    """Ask the ``ros2`` script to ``ros2 run package executable *argv`` (replacing itself)."""

    package: str
    executable: str
    argv: tuple[str, ...]


#: what a verb returns: exit status, error message (exit 1) or a ``ros2 run`` to do
Result = int | str | RunRequest | None


def _absolute(name: str) -> str:
    return name if name.startswith("/") else "/" + name


def _hidden(name: str) -> bool:
    return any(token.startswith("_") for token in name.split("/"))


def import_interface(name: str, kind: str) -> Any:
    """The Python class of ``pkg/msg/Type`` (kind ``msg``) or ``pkg/srv/Type`` (``srv``)."""
    module, cls = split_type_name(name, kind)
    try:
        return getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError):
        what = "message" if kind == "msg" else "service"
        raise CliError(f"The passed {what} type '{name}' is invalid: no {cls} in {module} "
                       "(is its package built and sourced?)") from None


def _new_message(name: str) -> Any:
    return import_interface(name, "msg")()


class Graph:
    """A hidden rclpy node for one command, with discovery helpers."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        from rccmarl_common import fastdds

        self._rclpy = rclpy
        self.name = f"_ros2cli_{os.getpid()}"
        # the project's profile: a listing joins a running graph, and with Fast DDS's defaults
        # it lost part of the graph's discovery burst and missed nodes (fastdds.py)
        with fastdds.loaded():
            # Ctrl-C raises KeyboardInterrupt in the main thread, so every verb ends cleanly
            rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
            self.node = rclpy.create_node(self.name, start_parameter_services=False)

    def close(self) -> None:
        """Destroy the node and shut rclpy down."""
        self.node.destroy_node()
        self._rclpy.try_shutdown()

    def spin(self, timeout_s: float = 0.05) -> None:
        """Run ready callbacks (subscriptions, service responses) for up to ``timeout_s``."""
        self._rclpy.spin_once(self.node, timeout_sec=timeout_s)

    def nodes(self, include_hidden: bool = False) -> list[str]:
        """Fully qualified names of the nodes in the graph, this one left out."""
        names = set()
        for name, ns in self.node.get_node_names_and_namespaces():
            full = ns.rstrip("/") + "/" + name
            if name == self.name or (_hidden(full) and not include_hidden):
                continue
            names.add(full)
        return sorted(names)

    def topics(self) -> dict[str, list[str]]:
        """Topic name -> type names."""
        return {n: list(t) for n, t in self.node.get_topic_names_and_types()}

    def services(self) -> dict[str, list[str]]:
        """Service name -> type names."""
        return {n: list(t) for n, t in self.node.get_service_names_and_types()}

    def _snapshot(self) -> tuple[Any, ...]:
        topics = sorted(self.topics())
        return (tuple(self.nodes(True)), tuple(sorted(self.services())),
                tuple((t, self.node.count_publishers(t), self.node.count_subscribers(t))
                      for t in topics))

    def whole(self) -> bool:
        """Every node seen has its parameter services listed, and every endpoint its node's
        name: a participant's nodes, endpoints and services arrive in separate discovery
        messages, so a graph with half a node in it is still being discovered."""
        for full in self.nodes():
            ns, _, name = full.rpartition("/")
            services = self.node.get_service_names_and_types_by_node(name, ns or "/")
            if not any(s.endswith("/get_parameters") for s, _ in services):
                return False
        for topic in self.topics():
            infos = [*self.node.get_publishers_info_by_topic(topic),
                     *self.node.get_subscriptions_info_by_topic(topic)]
            if any(UNKNOWN_NODE in i.node_name for i in infos):
                return False
        return True

    def settle(self, ready: Callable[[], bool] | None = None,
               timeout_s: float = FIND_TIMEOUT_S, min_s: float = 0.0,
               quiet_s: float = QUIET_S, whole: bool = True) -> bool:
        """Wait at least ``min_s``, then until ``ready()`` holds, every node seen is whole
        (:meth:`whole`; unless ``whole`` is false: a lookup of one name) and the graph
        (nodes, services, each topic's endpoint counts) stayed unchanged for ``quiet_s``: no
        new participant, node or endpoint for that long.

        Without ``ready``: until any other node is seen. Returns whether ``ready`` held by
        ``timeout_s`` (or ``min_s`` if longer; discovery may still go on in a busy system).
        """
        check = ready or (lambda: bool(self.nodes(include_hidden=True)))
        start = time.monotonic()
        deadline = start + max(timeout_s, min_s)
        last, since = None, start
        while True:
            self.spin(0.05)
            now = time.monotonic()
            snap = self._snapshot()
            if snap != last:
                last, since = snap, now
            ok = check()
            if ok and now - since >= quiet_s and now - start >= min_s and (
                    not whole or self.whole()):
                return True
            if now >= deadline:
                return ok

    def topic_type(self, topic: str) -> str:
        """The one type of ``topic`` in the graph, waiting for it to appear."""
        self.settle(lambda: topic in self.topics(), quiet_s=0.0, whole=False)
        types = self.topics().get(topic)
        if not types:
            raise CliError(f"Could not determine the type for the passed topic '{topic}': "
                           "it has no publisher or subscription (give the type after the name)")
        if len(types) > 1:
            raise CliError(f"topic '{topic}' has several types ({', '.join(types)}); give one")
        return types[0]

    def subscriber_qos(self, topic: str, depth: int, reliability: str | None,
                       durability: str | None) -> Any:
        """A QoS profile that matches every publisher of ``topic`` (unless one is forced)."""
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        infos = self.node.get_publishers_info_by_topic(topic)
        rel, dur = qos_for_publishers(
            [i.qos_profile.reliability.name.lower() for i in infos],
            [i.qos_profile.durability.name.lower() for i in infos])
        return QoSProfile(depth=depth,
                          reliability=ReliabilityPolicy[(reliability or rel).upper()],
                          durability=DurabilityPolicy[(durability or dur).upper()])

    def wait_future(self, future: Any) -> Any:
        """Spin until ``future`` is done; return its result."""
        while not future.done():
            self.spin(0.05)
        return future.result()


@contextmanager
def _graph() -> Iterator[Graph]:
    # Ctrl-C and SIGTERM end a verb through KeyboardInterrupt; SIGINT explicitly too, since a
    # process started from a background job of a non-interactive shell inherits it ignored
    # (and `ros2 topic hz` then never stopped on Ctrl-C)
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    graph = Graph()
    try:
        yield graph
    finally:
        graph.close()


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _print(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


# --- ros2 node -------------------------------------------------------------------------------

def _node_list(args: argparse.Namespace) -> Result:
    with _graph() as g:
        g.settle(timeout_s=EMPTY_WAIT_S, min_s=args.spin_time)
        names = g.nodes(include_hidden=args.all)
    if args.count_nodes:
        _print(str(len(names)))
    elif names:
        _print("\n".join(names))
    return 0


# --- ros2 topic ------------------------------------------------------------------------------

def _list_names(args: argparse.Namespace, kind: str) -> Result:
    """``ros2 topic list`` / ``ros2 service list`` (``kind`` "topics" or "services"): the
    names of the graph, hidden ones only when asked, with their types or just a count."""
    with _graph() as g:
        g.settle(timeout_s=EMPTY_WAIT_S, min_s=args.spin_time)
        found = {n: t for n, t in getattr(g, kind)().items()
                 if getattr(args, f"include_hidden_{kind}") or not _hidden(n)}
    if getattr(args, f"count_{kind}"):
        _print(str(len(found)))
        return 0
    for name in sorted(found):
        _print(f"{name} [{', '.join(found[name])}]" if args.show_types else name)
    return 0


def _endpoint_text(info: Any) -> str:
    qos = info.qos_profile
    return "\n".join([
        f"Node name: {info.node_name}",
        f"Node namespace: {info.node_namespace}",
        f"Topic type: {info.topic_type}",
        f"Endpoint type: {info.endpoint_type.name}",
        "QoS profile:",
        f"  Reliability: {qos.reliability.name}",
        f"  History (Depth): {qos.history.name}"
        + (f" ({qos.depth})" if qos.history.name == "KEEP_LAST" else "")
        + (" (DDS discovery does not carry a remote endpoint's history and depth; "
           "rccmarl_common.contract has the project's)" if qos.history.name == "UNKNOWN"
           else ""),
        f"  Durability: {qos.durability.name}",
        "",
    ])


def _topic_info(args: argparse.Namespace) -> Result:
    topic = _absolute(args.topic_name)
    with _graph() as g:
        # the whole spin time, as ros2cli without a daemon: the topic is known from its first
        # endpoint, and the other nodes' endpoints arrive later
        g.settle(lambda: topic in g.topics(), timeout_s=2 * args.spin_time,
                 min_s=args.spin_time)
        types = g.topics().get(topic)
        if types is None:
            return f"Unknown topic '{topic}'"
        pubs = g.node.get_publishers_info_by_topic(topic)
        subs = g.node.get_subscriptions_info_by_topic(topic)
    lines = [f"Type: {'; '.join(types)}", f"Publisher count: {len(pubs)}"]
    if args.verbose:
        lines += [""] + [_endpoint_text(i) for i in pubs]
    lines.append(f"Subscription count: {len(subs)}")
    if args.verbose:
        lines += [""] + [_endpoint_text(i) for i in subs]
    _print("\n".join(lines).rstrip("\n"))
    return 0


def _topic_echo(args: argparse.Namespace) -> Result:
    topic = _absolute(args.topic_name)
    truncate = None if args.full_length else args.truncate_length
    with _graph() as g:
        type_name = args.message_type or g.topic_type(topic)
        msg_type = import_interface(type_name, "msg")
        if args.field:
            get_field(msg_type(), args.field)  # a bad --field fails before waiting
        done = threading.Event()

        def on_message(msg: Any) -> None:
            value, ftype = (get_field(msg, args.field) if args.field else (msg, type_name))
            plain = to_plain(value, truncate_length=truncate, no_arr=args.no_arr,
                             no_str=args.no_str, field_type=ftype)
            sys.stdout.write(to_yaml(plain, flow_style=args.flow_style) + "---\n")
            sys.stdout.flush()
            if args.once:
                done.set()

        qos = g.subscriber_qos(topic, args.qos_depth, args.qos_reliability,
                               args.qos_durability)
        g.node.create_subscription(msg_type, topic, on_message, qos)
        while not done.is_set():
            g.spin(0.1)
    return 0


def _topic_hz(args: argparse.Namespace) -> Result:
    topic = _absolute(args.topic_name)
    window = RateWindow(args.window)
    with _graph() as g:
        msg_type = import_interface(g.topic_type(topic), "msg")
        qos = g.subscriber_qos(topic, 100, None, None)
        # raw: the bytes are never deserialised, so even camera topics are counted cheaply
        g.node.create_subscription(msg_type, topic, lambda _m: window.add(time.monotonic()),
                                   qos, raw=True)
        next_report, seen = time.monotonic() + 1.0, 0
        while True:
            g.spin(0.05)
            if time.monotonic() < next_report:
                continue
            next_report += 1.0
            stats = window.stats()
            if stats is None:
                continue  # silent until the first two messages, as ros2cli
            _print(stats.text() if window.received != seen else "no new messages")
            seen = window.received


# --- ros2 service ----------------------------------------------------------------------------

def _service_call(args: argparse.Namespace) -> Result:
    service = _absolute(args.service_name)
    srv_type = import_interface(args.service_type, "srv")
    values = parse_yaml_mapping(args.values, "request")
    request = srv_type.Request()
    fill_message(request, values, _new_message)
    if args.rate is not None and not args.rate > 0:
        return f"rate {args.rate} must be > 0 (calls per second)"
    with _graph() as g:
        client = g.node.create_client(srv_type, service)
        if not client.wait_for_service(timeout_sec=2.0):  # discovery takes a moment
            _print("waiting for service to become available...")
            while not client.wait_for_service(timeout_sec=1.0):
                pass
        while True:
            started = time.monotonic()
            _print(f"requester: making request: {request!r}\n")
            response = g.wait_future(client.call_async(request))
            _print(f"response:\n{response!r}\n")
            if args.rate is None:
                return 0
            time.sleep(max(0.0, 1.0 / args.rate - (time.monotonic() - started)))


# --- ros2 param ------------------------------------------------------------------------------

def _parameter_client(g: Graph, node_name: str) -> Any:
    from rclpy.parameter_client import AsyncParameterClient

    name = _absolute(node_name)
    if not g.settle(lambda: name in g.nodes(include_hidden=True), quiet_s=0.0,
                    whole=False):
        raise CliError(f"Node not found: {name}")
    client = AsyncParameterClient(g.node, name)
    if not client.wait_for_services(timeout_sec=FIND_TIMEOUT_S):
        raise CliError(f"node {name} offers no parameter services")
    return client


def _param_list(args: argparse.Namespace) -> Result:
    with _graph() as g:
        if args.node_name:
            targets = [_absolute(args.node_name)]
        else:
            g.settle(timeout_s=EMPTY_WAIT_S, min_s=args.spin_time)
            services = g.services()
            targets = [n for n in g.nodes() if f"{n}/list_parameters" in services]
        for name in targets:
            client = _parameter_client(g, name)
            result = g.wait_future(client.list_parameters([], 0))
            if not args.node_name:
                _print(f"{name}:")
            for param in sorted(result.result.names):
                _print(f"  {param}")
    return 0


def _param_get(args: argparse.Namespace) -> Result:
    with _graph() as g:
        client = _parameter_client(g, args.node_name)
        result = g.wait_future(client.get_parameters([args.parameter_name]))
    if not result.values:
        return "Parameter not set."
    text = describe_parameter(result.values[0], hide_type=args.hide_type)
    if text == "Parameter not set.":
        return text
    _print(text)
    return 0


def _param_set(args: argparse.Namespace) -> Result:
    from rclpy.parameter import Parameter

    value = parse_parameter_value(args.value)
    with _graph() as g:
        client = _parameter_client(g, args.node_name)
        result = g.wait_future(client.set_parameters([Parameter(args.parameter_name,
                                                                value=value)]))
    outcome = result.results[0]
    if not outcome.successful:
        return "Set parameter failed" + (f": {outcome.reason}" if outcome.reason else "")
    _print("Set parameter successful")
    return 0


# --- ros2 bag --------------------------------------------------------------------------------

def _bag_record(args: argparse.Namespace) -> Result:
    if args.all and args.topics:
        return "give topics or --all, not both"
    if args.storage != "mcap":
        return f"storage '{args.storage}' is not supported: the recorder writes mcap"
    output = args.output or time.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")
    topics = ["/*"] if args.all else [_absolute(t) for t in args.topics]
    params = {"output": output}
    if topics:
        params["topics"] = topics  # type: ignore[assignment]
    return RunRequest("trainer", "record", _ros_args(params))


def _bag_play(args: argparse.Namespace) -> Result:
    params: dict[str, Any] = {"bag": args.bag_path}
    # Options left out keep the player's own defaults (trainer.nodes.replay.ReplayConfig).
    if args.rate is not None:
        params["rate"] = float(args.rate)
    if args.delay is not None:
        params["delay_s"] = float(args.delay)
    if args.wait_for_subscribers is not None:
        params["wait_for_subscribers_s"] = float(args.wait_for_subscribers)
    if args.topics:
        params["topics"] = [_absolute(t) for t in args.topics]
    if args.remap:
        pairs = []
        for pair in args.remap:
            old, sep, new = pair.partition(":=")
            if not sep or not old or not new:
                return f"remap '{pair}' must be old_topic:=new_topic"
            pairs.append(f"{_absolute(old)}={_absolute(new)}")
        params["remap"] = pairs
    return RunRequest("trainer", "replay", _ros_args(params))


def _ros_args(params: dict[str, Any]) -> tuple[str, ...]:
    out = ["--ros-args"]
    for key, value in params.items():
        out += ["-p", f"{key}:={format_param(value)}"]
    return tuple(out)


def _bag_info(args: argparse.Namespace) -> Result:
    import yaml

    path = Path(args.bag_path)
    if not path.exists():
        return f"{path}: no such bag"
    meta_path = path / "metadata.yaml"
    if not path.is_dir() or not meta_path.exists():
        return (f"{path}: no metadata.yaml (not a bag directory, or the recorder did not close "
                f"the bag); repair it with: ros2 run trainer bag_repair {path} "
                f"{path.with_name(path.name + '_repaired')}")
    try:
        metadata = yaml.safe_load(meta_path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        return f"{meta_path}: cannot read it: {str(exc).splitlines()[0]}"
    if not isinstance(metadata, dict):
        return f"{meta_path}: not rosbag2 bag information"
    sizes = {f.name: f.stat().st_size for f in path.iterdir() if f.is_file()}
    _print(bag_info_from_metadata(metadata, sizes))
    return 0


# --- the parsers -----------------------------------------------------------------------------

def _spin_time(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--spin-time", type=float, default=SPIN_TIME_S,
                        help="Spin time in seconds to wait for discovery (it goes on while "
                        f"the graph still changes; default {SPIN_TIME_S})")


def _qos(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--qos-reliability", choices=["reliable", "best_effort"],
                        help="Reliability (default: what every publisher offers)")
    parser.add_argument("--qos-durability", choices=["volatile", "transient_local"],
                        help="Durability (default: what every publisher offers)")
    parser.add_argument("--qos-depth", type=int, default=10, help="Queue depth (default 10)")


def _sub(verbs: Any, name: str, help_: str) -> argparse.ArgumentParser:
    parser: argparse.ArgumentParser = verbs.add_parser(name, help=help_, description=help_)
    return parser


def _list_parser(verbs: Any, kind: str, call: Callable[..., Result]) -> None:
    """``ros2 topic list`` / ``ros2 service list`` (``kind`` "topic" or "service")."""
    p = _sub(verbs, "list", f"Output a list of available {kind}s")
    p.add_argument("-t", "--show-types", action="store_true",
                   help=f"Additionally show the {kind} type")
    p.add_argument("-c", f"--count-{kind}s", action="store_true",
                   help=f"Only display the number of {kind}s discovered")
    p.add_argument(f"--include-hidden-{kind}s", action="store_true",
                   help=f"Consider hidden {kind}s as well")
    _spin_time(p)
    p.set_defaults(handler=partial(call, partial(_list_names, kind=f"{kind}s")))


def _verbs(parser: argparse.ArgumentParser, name: str) -> Any:
    sub = parser.add_subparsers(dest=f"{name}_verb", metavar=f"Call `ros2 {name} <command> -h`")
    sub.required = True
    return sub


def add_verbs(verbs: Any) -> None:
    """Add ``node``, ``topic``, ``service``, ``param`` and ``bag`` to the ``ros2`` parser's
    sub-commands; each leaf sets ``handler`` to a function returning an exit status, an error
    message or a :class:`RunRequest`."""
    node = _verbs(_sub(verbs, "node", "Various node related sub-commands"), "node")
    p = _sub(node, "list", "Output a list of available nodes")
    p.add_argument("-a", "--all", action="store_true", help="Display all nodes even hidden ones")
    p.add_argument("-c", "--count-nodes", action="store_true",
                   help="Only display the number of nodes discovered")
    _spin_time(p)
    p.set_defaults(handler=partial(call, _node_list))

    topic = _verbs(_sub(verbs, "topic", "Various topic related sub-commands"), "topic")
    _list_parser(topic, "topic", call)
    p = _sub(topic, "info", "Print information about a topic")
    p.add_argument("topic_name", help="Name of the ROS topic to get info (e.g. '/chatter')")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="Prints detailed information like the node name, node namespace, "
                   "topic type and QoS profile of the publishers and subscribers")
    _spin_time(p)
    p.set_defaults(handler=partial(call, _topic_info))
    p = _sub(topic, "echo", "Output messages from a topic")
    p.add_argument("topic_name", help="Name of the ROS topic to listen to (e.g. '/chatter')")
    p.add_argument("message_type", nargs="?",
                   help="Type of the ROS message (e.g. 'std_msgs/msg/String'); default: the "
                   "topic's type in the graph")
    p.add_argument("--once", action="store_true", help="Print the first message received and "
                   "then exit")
    p.add_argument("--field", help="Echo a selected field of a message, e.g. 'header.stamp'")
    p.add_argument("-f", "--full-length", action="store_true",
                   help="Output all elements for arrays, bytes, and string")
    p.add_argument("-l", "--truncate-length", type=int, default=128,
                   help="The length to truncate arrays, bytes, and string to (default: 128)")
    p.add_argument("--no-arr", action="store_true", help="Don't print array fields of messages")
    p.add_argument("--no-str", action="store_true",
                   help="Don't print string fields of messages")
    p.add_argument("--flow-style", action="store_true", help="Print collections in the flow "
                   "style (one line per message)")
    _qos(p)
    p.set_defaults(handler=partial(call, _topic_echo))
    p = _sub(topic, "hz", "Print the average publishing rate to screen")
    p.add_argument("topic_name", help="Name of the ROS topic to listen to (e.g. '/chatter')")
    p.add_argument("-w", "--window", type=int, default=10000,
                   help="window size, in # of messages, for calculating rate (default: 10000)")
    p.set_defaults(handler=partial(call, _topic_hz))

    service = _verbs(_sub(verbs, "service", "Various service related sub-commands"),
                     "service")
    _list_parser(service, "service", call)
    p = _sub(service, "call", "Call a service")
    p.add_argument("service_name", help="Name of the ROS service to call to (e.g. "
                   "'/add_two_ints')")
    p.add_argument("service_type", help="Type of the ROS service (e.g. "
                   "'std_srvs/srv/Empty')")
    p.add_argument("values", nargs="?", default="{}",
                   help="Values to fill the service request with in YAML format (e.g. "
                   "'{a: 1, b: 2}'), otherwise the service request will be published with "
                   "default values")
    p.add_argument("-r", "--rate", type=float,
                   help="Repeat the call at a specific rate in Hz")
    p.set_defaults(handler=partial(call, _service_call))

    param = _verbs(_sub(verbs, "param", "Various param related sub-commands"), "param")
    p = _sub(param, "list", "Output a list of available parameters")
    p.add_argument("node_name", nargs="?", help="Name of the ROS node")
    _spin_time(p)
    p.set_defaults(handler=partial(call, _param_list))
    p = _sub(param, "get", "Get parameter")
    p.add_argument("node_name", help="Name of the ROS node")
    p.add_argument("parameter_name", help="Name of the parameter")
    p.add_argument("--hide-type", action="store_true",
                   help="Hide the type information")
    p.set_defaults(handler=partial(call, _param_get))
    p = _sub(param, "set", "Set parameter")
    p.add_argument("node_name", help="Name of the ROS node")
    p.add_argument("parameter_name", help="Name of the parameter")
    p.add_argument("value", help="Value of the parameter (YAML: true, 3, 0.5, [1, 2], text)")
    p.set_defaults(handler=partial(call, _param_set))

    bag = _verbs(_sub(verbs, "bag", "Various rosbag related sub-commands (over the project's "
                      "recorder and player)"), "bag")
    p = _sub(bag, "info", "Print information about a bag to the screen")
    p.add_argument("bag_path", help="Bag to open (a rosbag2 directory)")
    p.set_defaults(handler=partial(call, _bag_info))
    p = _sub(bag, "record", "Record ROS data to a bag (ros2 run trainer record)")
    p.add_argument("topics", nargs="*", help="List of topics to record (globs allowed); "
                   "none: every rccmarl topic and /clock")
    p.add_argument("-a", "--all", action="store_true", help="Record all topics")
    p.add_argument("-o", "--output", help="Destination of the bagfile to create, defaults to "
                   "a timestamped folder in the current directory")
    p.add_argument("-s", "--storage", default="mcap", help="Storage identifier (mcap only)")
    p.set_defaults(handler=partial(call, _bag_record))
    p = _sub(bag, "play", "Play back ROS data from a bag (ros2 run trainer replay)")
    p.add_argument("bag_path", help="Bag to open")
    p.add_argument("-r", "--rate", type=float, default=None,
                   help="rate at which to play back messages (default: the player's rate, "
                   "1.0). Valid range > 0.0.")
    p.add_argument("-d", "--delay", type=float, default=None,
                   help="Sleep duration before play, in seconds (after the player has matched "
                   "a subscriber on every topic; default: the player's delay_s, 0). Negative "
                   "durations invalid.")
    p.add_argument("--wait-for-subscribers", type=float, default=None, metavar="SECONDS",
                   help="Wait at most this long for a matched subscriber on every topic "
                   "before play (default: the player's wait_for_subscribers_s; 0: do not "
                   "wait). Not in rosbag2's play: what is published before a volatile reader "
                   "matches is lost.")
    p.add_argument("--topics", nargs="+", help="topics to replay (globs allowed); default: all")
    p.add_argument("-m", "--remap", nargs="+", help="list of topics to be remapped: in the "
                   "form \"old_topic1:=new_topic1 old_topic2:=new_topic2 etc.\"")
    p.set_defaults(handler=partial(call, _bag_play))


def call(handler: Callable[[argparse.Namespace], Result], args: argparse.Namespace) -> Result:
    """Run a verb: bad input and Ctrl-C end it with a message / status, never a traceback."""
    try:
        return handler(args)
    except CliError as exc:
        return str(exc)
    except KeyboardInterrupt:
        return 0
