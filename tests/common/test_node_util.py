"""rccmarl_common.node_util.run() maps errors once for every ``ros2 run`` executable: a bad
parameter or a user error is one line and exit status 2, anything else is a bug (its traceback,
a line saying so, status 1), never "bad parameter"."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from rccmarl_common.node_util import ParameterError, bad_parameter, drain

REPO = Path(__file__).resolve().parents[2]

PROGRAM = textwrap.dedent("""
    import sys
    from dataclasses import dataclass

    from rccmarl_common.node_util import ParameterError, declare_config, run


    class UserError(Exception):
        pass


    @dataclass(frozen=True)
    class Config:
        speed_mps: float = 1.0
        names: tuple[str, ...] = ()

        def __post_init__(self):
            if self.speed_mps < 0:
                raise ValueError(f"speed_mps={self.speed_mps} must be >= 0")
            if self.speed_mps == 7:
                raise KeyError("a bug in the config's own check")


    def make_node():
        case = sys.argv[1]
        if case == "parameter":
            raise ParameterError("speed is wrong")
        if case == "user":
            raise UserError("the bag is damaged")
        if case == "bug":
            raise RuntimeError("unexpected")
        from rclpy.node import Node

        node = Node("node_util_probe")
        print("names", declare_config(node, Config).names)
        return node


    def spin(node, stop):
        return 0


    sys.exit(run(make_node, spin=spin, args=sys.argv[:1] + sys.argv[2:],
                 user_errors=(UserError,)))
""")


@pytest.mark.parametrize("argv, status, line", [
    (["parameter"], 2, "[FATAL] bad parameter: speed is wrong"),
    (["user"], 2, "[FATAL] the bag is damaged"),
    (["config", "--ros-args", "-p", "speed_mps:=-1.0"], 2,
     "[FATAL] bad parameter: speed_mps=-1.0 must be >= 0"),
    (["config", "--ros-args", "-p", "speed_mps:=x"], 2,
     "[FATAL] bad parameter: parameter 'speed_mps' must be a number, got 'x'"),
    (["config"], 0, None),
])
def test_user_errors_are_one_line_and_status_2(tmp_path, argv, status, line):
    res = _run(tmp_path, argv)
    assert res.returncode == status, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    if line is not None:
        assert [ln for ln in res.stderr.splitlines() if ln.strip()] == [line], res.stderr


@pytest.mark.parametrize("argv, error", [
    (["bug"], "RuntimeError: unexpected"),
    (["config", "--ros-args", "-p", "speed_mps:=7.0"], "KeyError"),
])
def test_bugs_keep_their_traceback_and_say_so(tmp_path, argv, error):
    res = _run(tmp_path, argv)
    assert res.returncode == 1, res.stderr
    assert "Traceback" in res.stderr and error in res.stderr, res.stderr
    assert "this is a bug" in res.stderr and "bad parameter" not in res.stderr, res.stderr


@pytest.mark.parametrize("value, names", [
    ("/a:=/b", "('/a:=/b',)"),  # one string is a list of one
    ("['/a:=/b', '/c=/d']", "('/a:=/b', '/c=/d')"),
    ("[]", "()"),
])
def test_a_string_list_parameter_takes_one_string_or_a_list(tmp_path, value, names):
    res = _run(tmp_path, ["config", "--ros-args", "-p", f"names:={value}"])
    assert res.returncode == 0, res.stderr
    assert f"names {names}" in res.stdout


def test_a_string_list_parameter_refuses_numbers(tmp_path):
    res = _run(tmp_path, ["config", "--ros-args", "-p", "names:=[1, 2]"])
    assert res.returncode == 2 and "parameter 'names' must be a string, got 1" in res.stderr


def _run(tmp_path: Path, argv: list[str]) -> subprocess.CompletedProcess[str]:
    script = tmp_path / "probe.py"
    script.write_text(PROGRAM)
    return subprocess.run([sys.executable, str(script), *argv], cwd=REPO, capture_output=True,
                          text=True, timeout=60)


class _FakeNode:
    """A node whose readers hold ``backlog`` messages; each spin handles one, 1/8 s apiece
    (binary fractions: exact sums)."""

    def __init__(self, backlog: int) -> None:
        self.backlog, self.handled, self.now, self.spins = backlog, 0, 0.0, 0

    def spin_once(self) -> None:
        self.spins += 1
        self.now += 0.125
        if self.backlog:
            self.backlog -= 1
            self.handled += 1


def test_bad_parameter_names_the_value_and_lets_other_errors_through():
    class CheckpointError(Exception):
        pass

    with pytest.raises(ParameterError, match="^checkpoint: no file x.pt$") as err:
        with bad_parameter(CheckpointError, prefix="checkpoint: "):
            raise CheckpointError("no file x.pt")
    assert isinstance(err.value.__cause__, CheckpointError)
    with pytest.raises(ParameterError, match="^bad key$"):
        with bad_parameter(KeyError, ValueError):
            raise ValueError("bad key")
    with pytest.raises(KeyError):  # not named: a bug, not a bad parameter
        with bad_parameter(ValueError):
            raise KeyError("x")
    with bad_parameter(ValueError):
        pass


def test_drain_handles_the_backlog_then_stops_once_quiet():
    node = _FakeNode(backlog=7)
    added = drain(node.spin_once, lambda: node.handled, limit_s=60.0, quiet_s=0.375,
                  clock=lambda: node.now)
    assert added == 7 and node.backlog == 0
    assert node.spins == 7 + 3  # then three empty spins: quiet for 0.375 s


def test_drain_stops_at_its_limit_and_zero_means_not_at_all():
    node = _FakeNode(backlog=1000)  # a source that never goes quiet
    assert drain(node.spin_once, lambda: node.handled, limit_s=2.0,
                 clock=lambda: node.now) == 16
    node = _FakeNode(backlog=5)
    assert drain(node.spin_once, lambda: node.handled, limit_s=0.0,
                 clock=lambda: node.now) == 0
    assert node.spins == 0


class _FakePublisher:
    """``wait_for_all_acked`` that is acknowledged after ``ack_after_s`` (None: never) on a
    fake clock that the wait advances."""

    def __init__(self, topic: str, ack_after_s: float | None, clock: list[float]) -> None:
        self.topic_name, self.ack_after_s, self.clock, self.waits = topic, ack_after_s, clock, []

    def wait_for_all_acked(self, timeout) -> bool:
        wait_s = timeout.nanoseconds / 1e9
        self.waits.append(wait_s)
        if self.ack_after_s is not None and self.ack_after_s <= wait_s:
            self.clock[0] += self.ack_after_s
            return True
        self.clock[0] += wait_s
        return False


def test_flush_shares_one_deadline_and_names_what_was_not_acknowledged():
    from rccmarl_common.node_util import flush_publishers

    clock = [0.0]
    pubs = [_FakePublisher("/a", 0.25, clock), _FakePublisher("/dead", None, clock),
            _FakePublisher("/b", 0.0, clock), _FakePublisher("/c", 0.5, clock)]
    late = flush_publishers(pubs, budget_s=1.0, clock=lambda: clock[0])
    # /a takes 0.25 s, the dead reader's topic the remaining 0.75 s; then /b (acknowledged
    # already) and /c are only checked, without waiting
    assert late == ["/dead", "/c"]
    assert [p.waits for p in pubs] == [[1.0], [0.75], [0.0], [0.0]]
    assert clock[0] == 1.0


FLUSH_PROGRAM = textwrap.dedent("""
    import sys

    from rclpy.node import Node
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    from rccmarl_common.node_util import run


    class LastWords(Node):
        def __init__(self):
            super().__init__("last_words")
            qos = QoSProfile(depth=1, history=HistoryPolicy.KEEP_ALL,
                             reliability=ReliabilityPolicy.RELIABLE)
            self.pub = self.create_publisher(String, "/last_words", qos)
            self.timer = self.create_timer(0.05, self.check)

        def check(self):
            if self.pub.get_subscription_count() >= 1:
                self.get_logger().info("matched")
                self.timer.cancel()

        def close(self):
            # a burst at stop, as the attacker's pending frames: large, all sent at once
            for k in range(int(sys.argv[1])):
                self.pub.publish(String(data=f"{k}:" + "x" * 200_000))
            self.get_logger().info("sent the last words")


    sys.exit(run(LastWords))
""")


@pytest.mark.system
def test_messages_sent_while_stopping_reach_every_reader(ros_system, tmp_path):
    from std_msgs.msg import String

    count = 60
    script = tmp_path / "last_words.py"
    script.write_text(FLUSH_PROGRAM)
    got = ros_system.collect("/last_words", String)
    proc = ros_system.start_command([sys.executable, str(script), str(count)],
                                    name="last_words")
    ros_system.wait_for_topic("/last_words")
    proc.wait_for_log("matched", timeout_s=30)
    ros_system.stop(proc)
    assert "sent the last words" in proc.log()
    msgs = got.wait_for(count, timeout_s=20)
    assert [int(m.data.split(":")[0]) for m in msgs] == list(range(count))
    assert "not acknowledged" not in proc.log(), proc.log()


@pytest.mark.system
def test_a_deadline_fires_once_when_armed_and_never_when_disarmed(ros_system):
    """The one-shot timer the sim and the agents wait with, spun by the node's own executor."""
    import time

    import rclpy
    from rclpy.context import Context

    from rccmarl_common.node_util import Deadline, release_executor, spin_once

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_system.domain_id)
    node = rclpy.create_node("deadline_probe", context=ctx)
    fired: list[float] = []
    try:
        deadline = Deadline(node, lambda: fired.append(time.monotonic()))

        def spin_for(seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                spin_once(node, 0.05)

        spin_for(0.3)
        assert fired == []  # made disarmed
        armed = time.monotonic() + 0.2
        deadline.arm(armed)
        deadline.arm(armed + 0.1)  # armed again: only the later time counts
        spin_for(0.8)
        assert len(fired) == 1 and fired[0] >= armed + 0.1 - 0.005
        assert deadline.at_s is None
        deadline.arm(time.monotonic() + 0.2)
        deadline.disarm()
        spin_for(0.5)
        assert len(fired) == 1
        deadline.arm(time.monotonic() - 1.0)  # already past: at once
        spin_for(0.1)
        assert len(fired) == 2
    finally:
        release_executor(node)
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_a_deadline_counts_wall_time_on_a_node_that_follows_sim_time(ros_system):
    """With use_sim_time and no /clock the node's clock stands still; a limit still fires."""
    import time

    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from rccmarl_common.node_util import Deadline, release_executor, spin_once

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_system.domain_id)
    node = rclpy.create_node("deadline_sim_time_probe", context=ctx, parameter_overrides=[
        Parameter("use_sim_time", Parameter.Type.BOOL, True)])
    fired: list[float] = []
    try:
        assert node.get_clock().now().nanoseconds == 0  # no /clock: sim time stands at 0
        deadline = Deadline(node, lambda: fired.append(time.monotonic()))
        armed = time.monotonic() + 0.2
        deadline.arm(armed)
        end = time.monotonic() + 1.0
        while time.monotonic() < end and not fired:
            spin_once(node, 0.05)
        assert len(fired) == 1 and fired[0] >= armed - 0.005
    finally:
        release_executor(node)
        node.destroy_node()
        rclpy.shutdown(context=ctx)
