"""The harness stops what it started, also after a failing test, and reports bad nodes."""

from __future__ import annotations

import os
import textwrap
import time

pytest_plugins = ["pytester"]

INNER_CONFTEST = "from harness import pytest_runtest_makereport, ros_system  # noqa\n"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead for our purposes
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _run_inner(pytester, monkeypatch, body: str, pidfile):
    tests_dir = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    monkeypatch.setenv(
        "PYTHONPATH", tests_dir + os.pathsep + os.environ.get("PYTHONPATH", "")
    )
    pytester.makeconftest(INNER_CONFTEST)
    pytester.makepyfile(test_inner=textwrap.dedent(body).replace("PIDFILE", str(pidfile)))
    return pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider")


SLEEPER = (
    "import sys, time, os, signal\n"
    "open(sys.argv[1], 'a').write(str(os.getpid()) + '\\n')\n"
    "print('up', flush=True)\n"
    "time.sleep(60)\n"
)


def test_failing_test_still_stops_its_nodes(pytester, tmp_path, monkeypatch):
    pidfile = tmp_path / "pids"
    result = _run_inner(pytester, monkeypatch, f'''
        import sys
        def test_fails(ros_system):
            for i in range(2):
                p = ros_system.start_command([sys.executable, "-c", {SLEEPER!r}, "PIDFILE"],
                                             name=f"sleeper{{i}}")
                p.wait_for_log("up")
            assert False, "deliberate failure"
    ''', pidfile)
    result.assert_outcomes(failed=1)
    pids = [int(x) for x in pidfile.read_text().split()]
    assert len(pids) == 2
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(p) for p in pids)
    # the node logs are attached to the failure report
    result.stdout.fnmatch_lines(["*log of sleeper0*"])


def test_crashed_node_fails_the_test(pytester, tmp_path, monkeypatch):
    result = _run_inner(pytester, monkeypatch, '''
        import sys, time
        def test_crash(ros_system):
            p = ros_system.start_command([sys.executable, "-c", "import sys; sys.exit(3)"],
                                         name="crasher")
            time.sleep(1.0)
    ''', tmp_path / "unused")
    result.assert_outcomes(passed=1, errors=1)
    result.stdout.fnmatch_lines(["*crasher crashed (exit status 3)*"])


def test_node_ignoring_sigint_is_reported_and_killed(pytester, tmp_path, monkeypatch):
    pidfile = tmp_path / "pids"
    stubborn = (
        "import signal, sys, os, time\n"
        "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
        "open(sys.argv[1], 'a').write(str(os.getpid()) + '\\n')\n"
        "print('up', flush=True)\n"
        "time.sleep(120)\n"
    )
    result = _run_inner(pytester, monkeypatch, f'''
        import sys
        import harness
        def test_stubborn(ros_system):
            p = ros_system.start_command([sys.executable, "-c", {stubborn!r}, "PIDFILE"],
                                         name="stubborn")
            p.wait_for_log("up")
            ros_system.group.stop_timeout_s = 1.0  # the teardown's SIGINT waits 1 s, not 10
    ''', pidfile)
    result.assert_outcomes(passed=1, errors=1)
    result.stdout.fnmatch_lines(["*stubborn did not stop on SIGINT*"])
    pid = int(pidfile.read_text().split()[0])
    deadline = time.monotonic() + 10
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pid)


def test_each_test_gets_its_own_domain_and_localhost(ros_system):
    assert ros_system.env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert 1 <= ros_system.domain_id <= 100
    assert ros_system.env["ROS_DOMAIN_ID"] == str(ros_system.domain_id)


def test_format_param():
    from harness import format_param
    assert format_param(True) == "true"
    assert format_param([2, 3]) == "[2,3]"
    assert format_param("S1") == "S1"
    assert format_param("") == "''"
    assert format_param("12") == "'12'"
    assert format_param(0.1) == "0.1"
