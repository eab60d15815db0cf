"""The recorder node: live record -> dataset round trip, SIGKILL recovery, bad parameters.

The recorder runs as a user would start it (a process of its own: ``python -m trainer.record
--ros-args ...``, the same ``main`` as ``ros2 run trainer record``) in the project's process
runner (:class:`rccmarl_common.processes.ProcessGroup`, on a private domain claimed for the
test); messages are published by rclpy publishers of a probe node in the test process, on that
domain.
"""

from __future__ import annotations

import importlib
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

import trainer
from rccmarl_common.node_util import ros2_run_command
from rccmarl_common.processes import ManagedProcess, ProcessGroup
from trainer.bags.bagio import open_bag, write_episodes
from trainer.bags.dataset import load_episodes

rclpy = pytest.importorskip("rclpy")

# Every test here starts the recorder as a process of its own.
pytestmark = pytest.mark.system

from test_bagio import assert_same, make_episode  # noqa: E402  (tests/trainer is on sys.path)

TRAINER_SRC = Path(trainer.__file__).resolve().parents[1]


@pytest.fixture
def group(tmp_path: Path) -> Iterator[ProcessGroup]:
    """The test's processes, on a private domain; trainer imported from source."""
    path = os.pathsep.join([str(TRAINER_SRC), os.environ.get("PYTHONPATH", "")])
    with ProcessGroup(tmp_path / "logs", cwd=tmp_path, require_ros2=False,
                      env={"PYTHONPATH": path}) as g:
        yield g


def start_node(group: ProcessGroup, module: str, params: dict[str, Any],
               name: str) -> ManagedProcess:
    """Start ``python -m module --ros-args -p k:=v ...`` in the group (cwd: the test's)."""
    ros_args = ros2_run_command("-", "-", params=params)[4:]  # ["--ros-args", "-p", ...]
    return group.start_command([sys.executable, "-m", module, *ros_args], name=name)


class Probe:
    """An rclpy node in its own context on the test's domain, spun in a thread."""

    def __init__(self, domain_id: int) -> None:
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("bag_probe", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self.executor.spin_once(timeout_sec=0.02)
            except Exception:  # noqa: BLE001 - context going down
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture
def probe(group: ProcessGroup) -> Iterator[Probe]:
    p = Probe(group.domain_id)
    try:
        yield p
    finally:
        p.close()


def reliable_qos(depth: int = 100) -> Any:
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)


def msg_class(type_name: str) -> Any:
    pkg, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def wait_until(cond: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


def publish_bag_live(probe: Probe, bag: Path, recorder: ManagedProcess) -> dict[str, int]:
    """Publish every message of ``bag`` as rclpy message objects, tick by tick."""
    from rclpy.duration import Duration
    from rclpy.serialization import deserialize_message

    msgs = list(open_bag(bag).messages())
    pubs: dict[str, Any] = {}
    for raw in msgs:
        if raw.topic not in pubs:
            pubs[raw.topic] = probe.node.create_publisher(msg_class(raw.msgtype), raw.topic,
                                                         reliable_qos())
    wait_until(lambda: all(p.get_subscription_count() > 0 for p in pubs.values())
               or not recorder.running(), 20.0, "the recorder to subscribe")
    assert recorder.running(), recorder.log()
    counts: dict[str, int] = {}
    last_stamp = None
    for raw in msgs:
        if last_stamp is not None and raw.log_time_ns != last_stamp:
            time.sleep(0.01)  # one tick at a time, as the lockstep sim does
        last_stamp = raw.log_time_ns
        pubs[raw.topic].publish(deserialize_message(bytes(raw.data), msg_class(raw.msgtype)))
        counts[raw.topic] = counts.get(raw.topic, 0) + 1
    for pub in pubs.values():
        pub.wait_for_all_acked(Duration(seconds=5))
    return counts


def test_live_record_round_trip(group: ProcessGroup, probe: Probe, tmp_path: Path) -> None:
    eps = [make_episode(0, ticks=4, done_at={1: 2}, features_dim=8),
           make_episode(1, ticks=3, adversarial=False, features_dim=8)]
    write_episodes(tmp_path / "src", eps)
    rec = start_node(group, "trainer.record", {"output": "rec", "discovery_period_s": 0.1},
                     "record")
    try:
        sent = publish_bag_live(probe, tmp_path / "src", rec)
        time.sleep(0.5)
    finally:
        rc = group.stop(rec, timeout_s=15.0)  # SIGINT, as Ctrl-C
    log = rec.log()
    assert rc == 0 and rec.stopped_cleanly, log
    assert "recorded" in log and str(sum(sent.values())) in log, log
    res = load_episodes(tmp_path / "rec")
    assert res.report.message_counts == sent, res.report.summary()
    assert res.report.clean, res.report.summary()
    assert len(res.episodes) == 2
    for a, b in zip(eps, res.episodes):
        assert_same(a, b, extras=("yaw_rad", "pairwise_risk", "features"))
    # log time is receive time (wall clock), not the sim stamps of the source bag
    first = next(open_bag(tmp_path / "rec").messages())
    assert abs(first.log_time_ns - time.time_ns()) < 120e9


def test_sigkilled_recorder_bag_is_recovered(group: ProcessGroup, probe: Probe,
                                             tmp_path: Path) -> None:
    ep0, ep1 = make_episode(0, ticks=5), make_episode(1, ticks=5)
    write_episodes(tmp_path / "first", [ep0])
    write_episodes(tmp_path / "second", [ep1], start_time_ns=10**9)
    rec = start_node(group, "trainer.record", {"output": "rec", "discovery_period_s": 0.1,
                                               "flush_period_s": 0.1}, "record")
    try:
        sent = publish_bag_live(probe, tmp_path / "first", rec)
        time.sleep(0.6)  # several flush periods: everything so far is in closed chunks
        # a second batch of messages right before the crash may or may not make it
        from rclpy.serialization import deserialize_message

        pub = probe.node.create_publisher(msg_class("rosgraph_msgs/msg/Clock"), "/clock",
                                          reliable_qos())
        for raw in open_bag(tmp_path / "second").messages():
            if raw.topic == "/clock":
                pub.publish(deserialize_message(bytes(raw.data), msg_class(raw.msgtype)))
    finally:
        group.kill(rec)
    assert rec.returncode == -signal.SIGKILL
    assert not (tmp_path / "rec" / "metadata.yaml").exists()
    res = load_episodes(tmp_path / "rec")
    assert res.report.recovered == [str(tmp_path / "rec")]
    for topic, n in sent.items():
        assert res.report.message_counts[topic] >= n, (topic, res.report.summary())
    assert len(res.episodes) == 1
    assert_same(ep0, res.episodes[0])


@pytest.mark.parametrize("params, expect", [
    ({}, "output is required"),
    ({"output": "exists"}, "exists already"),
    ({"output": "new", "topics": ["/vehicle_1/state", "vehicle 2!"]}, "not a valid filter"),
    ({"output": "new", "qos_depth": -1}, "qos_depth=-1"),
])
def test_bad_parameters_stop_at_start(group: ProcessGroup, tmp_path: Path,
                                      params: dict[str, Any], expect: str) -> None:
    (tmp_path / "exists").mkdir()
    proc = start_node(group, "trainer.record", params, "record")
    assert group.wait_exit(proc, 20.0) == 2
    assert expect in proc.log()
    assert not (tmp_path / "new").exists()
