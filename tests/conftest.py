"""Shared pytest setup: the system-test harness fixture (see tests/harness.py).

System tests start real ROS processes on a 2-core machine; DDS discovery and scheduling then
vary from run to run (a reader discovered a second late, a tick that waits out a timeout
under load). A test must pass whatever that timing is: none is retried. A test that fails
only sometimes is a bug to fix at its cause (readiness from the graph and acknowledgements,
never a sleep). ``RCCMARL_SYSTEM_RERUNS=N`` reruns each system test up to N times
(pytest-rerunfailures, pinned in ros_ws/requirements.txt) to study such a test locally; the
report then lists every rerun ("R") with the first line of its failure.

A suite started as a background job of a non-interactive shell (``make test &`` in a script)
inherits SIGINT ignored, and so would every node it starts: the nodes would then be stopped
with SIGTERM (``rccmarl_common.processes.default_stop_signals``), and the tests of the SIGINT
path would fail for the shell's reason. The suite restores SIGINT's default first.
"""

import os
import signal

import pytest

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

from harness import pytest_runtest_makereport, ros_system  # noqa: F401  (fixtures/hooks)

#: reruns of a failed system test: none unless ``RCCMARL_SYSTEM_RERUNS`` asks (a diagnosis)
SYSTEM_RERUNS = int(os.environ.get("RCCMARL_SYSTEM_RERUNS", "0"))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Give every system test the reruns asked for (explicit ``flaky`` markers win)."""
    del config
    if SYSTEM_RERUNS <= 0:
        return
    for item in items:
        if item.get_closest_marker("system") and not item.get_closest_marker("flaky"):
            item.add_marker(pytest.mark.flaky(reruns=SYSTEM_RERUNS, reruns_delay=2))


#: (test id, the first line of its failure) of every attempt that pytest-rerunfailures reran
_RERUN_REASONS: list[tuple[str, str]] = []


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Keep why each rerun attempt failed (the plugin's own summary names the test only)."""
    if report.outcome != "rerun":
        return
    crash = getattr(report.longrepr, "reprcrash", None)
    text = crash.message if crash is not None else str(report.longrepr)
    first = next((line.strip() for line in text.splitlines() if line.strip()), "(no message)")
    _RERUN_REASONS.append((report.nodeid, f"{report.when}: {first[:300]}"))


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """List every rerun with the first line of its failure, so a CI log says why it flaked."""
    if _RERUN_REASONS:
        terminalreporter.section("why each rerun was needed")
        for nodeid, why in _RERUN_REASONS:
            terminalreporter.write_line(f"RERUN {nodeid} - {why}")
