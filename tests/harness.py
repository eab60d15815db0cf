"""System-test harness: start rccmarl nodes as a user would and always clean up after them.

The ``ros_system`` fixture gives each test

* its own ``ROS_DOMAIN_ID``, a private domain claimed with a lock
  (:func:`rccmarl_common.processes.claim_domain`, never the shell's own ``ROS_DOMAIN_ID``), and
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (nothing leaves loopback, and concurrent tests
  never see each other's nodes);
* :meth:`RosSystem.start`, which runs ``ros2 run PKG EXE --ros-args ...`` through the project's
  one process runner (:class:`rccmarl_common.processes.ProcessGroup`): a process group of its
  own, its stdout and stderr captured in a log file per node;
* a probe node living in the test process (own rclpy context on the test's domain) to wait for
  topics, collect messages and publish;
* at teardown, every process it started is stopped (SIGINT, then SIGTERM, then SIGKILL for the
  whole process group), also when the test failed. A node that crashed (exited by itself with a
  non-zero status) or would not stop on SIGINT fails the test, and every node's log is attached
  to the test report.

Tests run inside an environment made by ``source ros_ws/env.sh`` (``make test`` does that).
"""

from __future__ import annotations

import itertools
import os
import re
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from rccmarl_common import processes
from rccmarl_common.node_util import format_param, ros2_run_command  # noqa: F401 (re-exported)

# The network rule: this process (the probe) and every child stays on loopback.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


class HarnessError(AssertionError):
    """A harness expectation (topic, message, log line, process state) was not met."""


class NodeProcess(processes.ManagedProcess):
    """One process started by the harness (a :class:`ManagedProcess` with waits that fail the
    test with the process's log)."""

    def wait_for_log(self, pattern: str, timeout_s: float = 20.0) -> re.Match[str]:
        """Wait until the log matches ``pattern`` (regex); fail with the log if it does not."""
        deadline = time.monotonic() + timeout_s
        regex = re.compile(pattern, re.MULTILINE)
        while True:
            match = regex.search(self.log())
            if match:
                return match
            if not self.is_running():
                raise HarnessError(
                    f"{self.name} exited with {self.returncode} before logging {pattern!r}:\n"
                    + self.log()[-4000:]
                )
            if time.monotonic() > deadline:
                raise HarnessError(
                    f"{self.name} did not log {pattern!r} within {timeout_s:.0f} s:\n"
                    + self.log()[-4000:]
                )
            time.sleep(0.05)

    def wait_exit(self, timeout_s: float = 30.0) -> int:
        """Wait for the process to exit by itself; return its status."""
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired as exc:
            raise HarnessError(
                f"{self.name} still running after {timeout_s:.0f} s:\n" + self.log()[-4000:]
            ) from exc


@dataclass
class TopicMessages:
    """Messages received by the probe on one topic."""

    topic: str
    messages: list[Any] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def _cb(self, msg: Any) -> None:
        with self.lock:
            self.messages.append(msg)

    def snapshot(self) -> list[Any]:
        """A copy of the messages received so far."""
        with self.lock:
            return list(self.messages)

    def wait_for(
        self, count: int = 1, timeout_s: float = 20.0, where: Callable[[Any], bool] | None = None
    ) -> list[Any]:
        """Wait until ``count`` messages (matching ``where``) arrived; return them."""
        deadline = time.monotonic() + timeout_s
        while True:
            msgs = [m for m in self.snapshot() if where is None or where(m)]
            if len(msgs) >= count:
                return msgs
            if time.monotonic() > deadline:
                raise HarnessError(
                    f"got {len(msgs)} of {count} messages on {self.topic} in {timeout_s:.0f} s"
                )
            time.sleep(0.02)


class Probe:
    """An rclpy node in the test process, on the test's domain, spun in a thread."""

    def __init__(self, domain_id: int) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        from rccmarl_common import fastdds

        self._rclpy = rclpy
        self.context = Context()
        with fastdds.loaded():  # as the nodes (read at a process's first participant)
            rclpy.init(context=self.context, domain_id=domain_id)
            self.node = rclpy.create_node("harness_probe", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # context shut down under us at teardown
                if self.context.ok():
                    raise
                return

    def close(self) -> None:
        """Destroy the node and shut the context down."""
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            if self.context.ok():
                self._rclpy.shutdown(context=self.context)
        self._thread.join(timeout=2.0)


class RosSystem:
    """The per-test system: processes started with ``ros2 run`` plus a probe node.

    ``domain``: a claim the caller holds (and releases); None claims a private domain that
    :meth:`shutdown` releases.
    """

    def __init__(self, workdir: Path, domain: processes.DomainClaim | None = None) -> None:
        try:
            self.group = processes.ProcessGroup(
                workdir, domain, cwd=workdir,
                env={"RCUTILS_CONSOLE_OUTPUT_FORMAT": "[{severity}] [{name}]: {message}"})
        except processes.ProcessError as exc:
            raise HarnessError(f"{exc} (`make test` does)") from None
        self.group.process_class = NodeProcess
        self.workdir = workdir
        self.domain_id = self.group.domain_id
        self.env = self.group.env
        self.key_file = self.group.key_file
        self.processes: list[NodeProcess] = self.group.processes  # type: ignore[assignment]
        self._probe: Probe | None = None
        self._subscriptions: dict[str, list[Any]] = {}
        self._names = itertools.count()
        #: collect(hold_start=True): subscriptions that hold the sim's start until matched
        self._held: list[Any] = []
        self._pending_marker: Any = None
        self._hold_timer: Any = None
        self._hold_lock = threading.Lock()

    def auth(self) -> Any:
        """An :class:`rccmarl_common.auth.Authenticator` with the test's key (to sign as the
        system's own nodes do)."""
        from rccmarl_common.auth import Authenticator, load_key

        assert self.key_file is not None
        return Authenticator(load_key(self.key_file))

    # --- processes -----------------------------------------------------------------------
    def start(
        self,
        package: str,
        executable: str,
        *,
        name: str | None = None,
        params: Mapping[str, Any] | None = None,
        remaps: Mapping[str, str] | None = None,
        namespace: str | None = None,
        args: Sequence[str] = (),
        env: Mapping[str, str] | None = None,
    ) -> NodeProcess:
        """Start ``ros2 run package executable [args] --ros-args -p ... -r ...``."""
        cmd = ros2_run_command(package, executable, params=params, remaps=remaps,
                               namespace=namespace, args=args)
        return self.start_command(cmd, name=name or f"{package}_{executable}", env=env)

    def start_command(
        self, cmd: Sequence[str], *, name: str, env: Mapping[str, str] | None = None
    ) -> NodeProcess:
        """Start any command under the harness (same environment, log capture, cleanup)."""
        node = self.group.start_command(cmd, name=name, env=env,
                                        log_name=f"{next(self._names):02d}_{name}")
        assert isinstance(node, NodeProcess)
        return node

    def stop(self, node: NodeProcess, timeout_s: float = 10.0) -> int:
        """Stop a process as a user would (Ctrl-C: SIGINT), escalating to SIGTERM and then
        SIGKILL (for its whole process group) if it does not exit."""
        return self.group.stop(node, timeout_s)

    def kill(self, node: NodeProcess) -> None:
        """SIGKILL a process group now (a crash as far as its peers can tell)."""
        self.group.kill(node)

    def pause(self, node: NodeProcess) -> None:
        """SIGSTOP a process group: a hung node (alive, matched, reading nothing)."""
        self.group.pause(node)

    def problems(self) -> list[str]:
        """Crashed processes and processes that would not stop."""
        return self.group.problems()

    def shutdown(self) -> list[str]:
        """Stop everything still running, release an own domain; return the problems found."""
        try:
            self.group.close()  # every process at once: they wind down in parallel
        finally:
            if self._probe is not None:
                self._probe.close()
                self._probe = None
        return self.problems()

    def wait_ready(self, needs: Sequence[processes.Endpoint], timeout_s: float = 30.0,
                   watch: Sequence[NodeProcess] = ()) -> None:
        """Wait until the graph shows every endpoint of ``needs`` (see
        :mod:`rccmarl_common.processes`); fail with what is missing."""
        try:
            self.group.wait_ready(needs, timeout_s, watch=watch)
        except processes.ProcessError as exc:
            raise HarnessError(str(exc)) from None

    # --- the probe -----------------------------------------------------------------------
    @property
    def probe(self) -> Probe:
        """The in-process probe node (created on first use)."""
        if self._probe is None:
            self._probe = Probe(self.domain_id)
        return self._probe

    def wait_for_topic(
        self, topic: str, timeout_s: float = 30.0, publishers: int = 1
    ) -> None:
        """Wait until ``topic`` has ``publishers`` publishers in the graph, and every probe
        subscription on it (see :meth:`collect`) is matched with them, so nothing they
        publish from now on is missed."""
        node = self.probe.node
        deadline = time.monotonic() + timeout_s

        def short() -> bool:
            if node.count_publishers(topic) < publishers:
                return True
            return any(sub.get_publisher_count() < publishers
                       for sub in self._subscriptions.get(topic, []))

        while short():
            if time.monotonic() > deadline:
                running = ", ".join(f"{p.name}(rc={p.returncode})" for p in self.processes)
                raise HarnessError(
                    f"{topic} has {node.count_publishers(topic)} of {publishers} publishers "
                    f"after {timeout_s:.0f} s; processes: {running}"
                )
            time.sleep(0.05)

    def wait_for_subscribers(
        self, topic: str, timeout_s: float = 30.0, subscribers: int = 1
    ) -> None:
        """Wait until ``topic`` has at least ``subscribers`` subscriptions in the graph."""
        node = self.probe.node
        deadline = time.monotonic() + timeout_s
        while node.count_subscribers(topic) < subscribers:
            if time.monotonic() > deadline:
                raise HarnessError(
                    f"{topic} has {node.count_subscribers(topic)} of {subscribers} "
                    f"subscribers after {timeout_s:.0f} s"
                )
            time.sleep(0.05)

    def wait_future(self, future: Any, timeout_s: float = 30.0) -> Any:
        """Wait for an rclpy future (service call, parameter client) spun by the probe."""
        deadline = time.monotonic() + timeout_s
        while not future.done():
            if time.monotonic() > deadline:
                raise HarnessError(f"no answer within {timeout_s:.0f} s")
            time.sleep(0.02)
        return future.result()

    def call(self, srv_type: Any, name: str, request: Any, timeout_s: float = 30.0) -> Any:
        """Call service ``name`` from the probe once it is available; return the response."""
        client = self.probe.node.create_client(srv_type, name)
        if not client.wait_for_service(timeout_sec=timeout_s):
            raise HarnessError(f"service {name} not available within {timeout_s:.0f} s")
        return self.wait_future(client.call_async(request), timeout_s)

    def collect(self, topic: str, msg_type: Any, depth: int = 1000,
                hold_start: bool = False) -> TopicMessages:
        """Subscribe the probe to ``topic`` (reliable, deep history) and collect messages.

        ``hold_start``: the probe counts as a recorder that is still matching (the sim's
        ``recorder/pending`` graph marker, as ``ros2 run trainer record`` holds it) until
        this subscription has matched a publisher, so a lockstep sim holds tick 0 until then.
        Without it, a publisher that appears late (a node started after the call) may send
        its first messages before the probe's reader has matched it, and those are lost:
        under load a whole 30-tick episode of an agent's features was (CI, 2026-12-24).
        """
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        collector = TopicMessages(topic)
        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        sub = self.probe.node.create_subscription(msg_type, topic, collector._cb, qos)
        self._subscriptions.setdefault(topic, []).append(sub)
        if hold_start:
            self._hold(sub)
        return collector

    def _hold(self, sub: Any) -> None:
        """Hold the ``recorder/pending`` marker until ``sub`` (and every earlier held one)
        has matched a publisher; a probe timer lets it go."""
        from std_msgs.msg import Empty

        from rccmarl_common import contract as wire

        with self._hold_lock:
            self._held.append(sub)
            if self._pending_marker is None:
                self._pending_marker = self.probe.node.create_subscription(
                    Empty, wire.RECORDER_PENDING, lambda _m: None, 1)
            if self._hold_timer is None:
                self._hold_timer = self.probe.node.create_timer(0.02, self._release_hold)
            else:
                self._hold_timer.reset()

    def _release_hold(self) -> None:
        with self._hold_lock:
            if self._pending_marker is None or any(
                    s.get_publisher_count() == 0 for s in self._held):
                return
            self.probe.node.destroy_subscription(self._pending_marker)
            self._pending_marker = None
            self._hold_timer.cancel()  # until the next hold

    def publisher(self, topic: str, msg_type: Any, depth: int = 100, wait_for: int = 0,
                  timeout_s: float = 30.0) -> Any:
        """A reliable probe publisher; optionally wait until ``wait_for`` subscribers match."""
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        pub = self.probe.node.create_publisher(msg_type, topic, qos)
        deadline = time.monotonic() + timeout_s
        while pub.get_subscription_count() < wait_for:
            if time.monotonic() > deadline:
                raise HarnessError(f"no subscriber matched {topic} within {timeout_s:.0f} s")
            time.sleep(0.05)
        return pub


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    """Remember each phase's report on the item, so the fixture knows if the test failed."""
    report = yield
    setattr(item, f"rep_{report.when}", report)
    return report


@pytest.fixture
def ros_system(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[RosSystem]:
    """A fresh :class:`RosSystem` for one test; everything it started is stopped after it."""
    with processes.claim_domain() as claim:
        system = RosSystem(tmp_path, claim)
        try:
            yield system
        finally:
            problems = system.shutdown()
            for node in system.processes:
                request.node.add_report_section(
                    "teardown", f"log of {node.name}", f"$ {' '.join(node.cmd)}\n{node.log()}"
                )
            failed = getattr(request.node, "rep_call", None)
            if problems and not (failed is not None and failed.failed):
                pytest.fail("; ".join(problems), pytrace=False)
