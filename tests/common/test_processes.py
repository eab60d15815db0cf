"""rccmarl_common.processes: the domain claims, the process group's stop and cleanup, and
readiness through the ROS graph."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from rccmarl_common.processes import (
    PRIVATE_POOL,
    DomainError,
    ProcessError,
    ProcessGroup,
    claim_domain,
    publisher,
    subscription,
)


@pytest.fixture
def lock_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A lock folder of the test's own (for claims that start no ROS process)."""
    folder = tmp_path / "locks"
    monkeypatch.setenv("RCCMARL_DOMAIN_LOCK_DIR", str(folder))
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    return folder


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _wait_for(cond, timeout_s: float = 10.0) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


# --- domains -------------------------------------------------------------------------------
def test_claims_in_one_process_differ_and_are_released(lock_folder: Path) -> None:
    a, b = claim_domain(), claim_domain()
    assert a.domain_id != b.domain_id
    assert {a.domain_id, b.domain_id} <= set(PRIVATE_POOL)
    assert (lock_folder / f"{a.domain_id}.lock").read_text().startswith(f"pid {os.getpid()} ")
    held = a.domain_id
    a.release()
    assert not a.held
    with claim_domain(held) as again:  # free once released
        assert again.domain_id == held
    b.release()


CLAIMER = textwrap.dedent("""
    import sys
    from rccmarl_common.processes import DomainError, claim_domain
    try:
        claim_domain(int(sys.argv[1]))
        print("got it")
    except DomainError as exc:
        print("error:", exc)
    claims = [claim_domain() for _ in range(5)]
    print(" ".join(str(c.domain_id) for c in claims), flush=True)
""")


def test_claims_across_processes_never_share_a_domain(lock_folder: Path) -> None:
    mine = [claim_domain() for _ in range(3)]
    import rccmarl_common.processes as under_test

    src = str(Path(under_test.__file__).resolve().parents[1])  # the module as edited
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([src, os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run([sys.executable, "-c", CLAIMER, str(mine[0].domain_id)],
                         capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 0, out.stderr
    first, ids = out.stdout.splitlines()
    # our held domain is refused to the other process, with our pid as the holder
    assert first.startswith(f"error: ROS domain {mine[0].domain_id} is in use by pid "
                            f"{os.getpid()} ")
    theirs = {int(x) for x in ids.split()}
    assert len(theirs) == 5 and not theirs & {c.domain_id for c in mine}
    for c in mine:
        c.release()


def test_a_held_requested_domain_is_a_one_line_error(lock_folder: Path) -> None:
    with claim_domain(42):
        with pytest.raises(DomainError) as err:
            claim_domain(42)
    text = str(err.value)
    assert "\n" not in text
    assert text.startswith(f"ROS domain 42 is in use by pid {os.getpid()} (")
    assert str(lock_folder / "42.lock") in text
    with pytest.raises(DomainError, match=r"^ROS domain 300 is not valid \(ROS 2 takes 0..232"):
        claim_domain(300)


def test_the_private_pool_skips_the_shells_domain(lock_folder: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ROS_DOMAIN_ID", "7")
    claims = [claim_domain() for _ in range(len(PRIVATE_POOL) - 1)]
    ids = sorted(c.domain_id for c in claims)
    assert ids == [d for d in PRIVATE_POOL if d != 7]
    with pytest.raises(DomainError, match="except the shell's 7"):
        claim_domain()
    # the shell's own domain is still there for one who asks for it (the demo)
    with claim_domain(7) as shared:
        assert shared.domain_id == 7
    for c in claims:
        c.release()


# --- process groups ------------------------------------------------------------------------
STUBBORN = textwrap.dedent("""
    import signal, sys, time
    for name in sys.argv[1:]:
        signal.signal(getattr(signal, name), signal.SIG_IGN)
    print("up", flush=True)
    time.sleep(120)
""")


def _up(proc) -> bool:  # type: ignore[no-untyped-def]
    return _wait_for(lambda: "up" in proc.log())


def test_stop_escalates_and_reports_who_was_killed(lock_folder: Path, tmp_path: Path) -> None:
    with ProcessGroup(tmp_path / "logs", require_ros2=False, stop_timeout_s=0.5,
                      escalate_timeout_s=0.5) as group:
        polite = group.start_command([sys.executable, "-c", STUBBORN], name="polite")
        term = group.start_command([sys.executable, "-c", STUBBORN, "SIGINT"], name="term")
        deaf = group.start_command([sys.executable, "-c", STUBBORN, "SIGINT", "SIGTERM"],
                                   name="deaf")
        assert all(_up(p) for p in (polite, term, deaf))
        killed = group.stop_all()
    assert killed == ["deaf"]
    assert polite.stopped_cleanly and polite.stopped_by == "SIGINT" and not polite.killed
    assert not term.stopped_cleanly and term.stopped_by == "SIGTERM" and not term.killed
    assert deaf.killed and deaf.returncode == -9
    assert deaf.exit_text() == "killed by SIGKILL (did not stop on SIGTERM)"
    assert group.problems() == ["term did not stop on SIGINT within the timeout",
                                "deaf did not stop on SIGINT within the timeout and was killed"]


SPAWNER = textwrap.dedent("""
    import subprocess, sys, time
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    print("child", child.pid, flush=True)
    print("up", flush=True)
    time.sleep(120)
""")


def test_group_cleans_up_when_the_body_raises(lock_folder: Path, tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="boom"):
        with ProcessGroup(tmp_path / "logs", require_ros2=False) as group:
            proc = group.start_command([sys.executable, "-c", SPAWNER], name="spawner")
            assert _up(proc)
            child = int(proc.log().split()[1])
            raise RuntimeError("boom")
    assert not proc.running() and proc.stopped_by == "SIGINT"
    assert _wait_for(lambda: not _alive(child), 5.0)  # its whole process group went
    with claim_domain(group.domain_id):  # the group's own claim was given back
        pass


def test_processes_get_the_groups_domain_and_key(lock_folder: Path, tmp_path: Path) -> None:
    show = ("import os; print(os.environ['ROS_DOMAIN_ID'], "
            "os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'], os.environ['RCCMARL_AUTH_KEY_FILE'])")
    with claim_domain(33) as claim, ProcessGroup(tmp_path / "logs", claim,
                                                 require_ros2=False) as group:
        proc = group.start_command([sys.executable, "-c", show], name="show")
        assert group.wait_exit(proc, 30.0) == 0
        key = group.key_file
        assert key is not None and key.stat().st_mode & 0o077 == 0
        assert key.parent.stat().st_mode & 0o077 == 0, "a private folder of its own"
    assert proc.log().split() == ["33", "LOCALHOST", str(key)]
    assert tmp_path / "logs" not in key.parents, "the key never lies beside the shared logs"
    assert not key.exists(), "the key is removed with the group"
    assert sorted(p.name for p in (tmp_path / "logs").iterdir()) == ["show.log"]
    assert claim.held is False  # the caller's claim ended with its own `with`


def test_a_missing_command_is_a_one_line_error(lock_folder: Path, tmp_path: Path) -> None:
    with ProcessGroup(tmp_path / "logs", require_ros2=False) as group:
        with pytest.raises(ProcessError, match=r"^cannot start x \(/no/such/binary\): No such"):
            group.start_command(["/no/such/binary"], name="x")


# --- readiness -----------------------------------------------------------------------------
TALKER = textwrap.dedent("""
    import time
    import rclpy
    from std_msgs.msg import String
    time.sleep(1.0)  # "loading a checkpoint": no endpoint yet
    rclpy.init()
    node = rclpy.create_node("talker", namespace="/demo")
    node.create_publisher(String, "/chatter", 1)
    print("up", flush=True)
    time.sleep(120)
""")


@pytest.mark.system
def test_wait_ready_waits_for_a_real_graph_endpoint(tmp_path: Path) -> None:
    pytest.importorskip("rclpy")
    # the machine's real lock folder: a domain no other run uses
    with ProcessGroup(tmp_path / "logs", require_ros2=False) as group:
        talker = group.start_command([sys.executable, "-c", TALKER], name="talker")
        assert "up" not in talker.log()
        group.wait_ready([publisher("/chatter", node="/demo/talker")], 60.0, watch=[talker])
        assert talker.running()
        assert "up" in talker.log()
        # what is not there is named after the timeout
        with pytest.raises(ProcessError, match=r"missing a subscription of /demo/talker on "
                                               r"/chatter \(0 seen\)"):
            group.wait_ready([subscription("/chatter", node="/demo/talker")], 1.0)
        # a watched process that exits ends the wait at once
        quitter = group.start_command([sys.executable, "-c", "raise SystemExit(3)"],
                                      name="quitter")
        with pytest.raises(ProcessError, match=r"quitter exited early \(exited with status 3"):
            group.wait_ready([publisher("/never")], 60.0, watch=[quitter])


def test_a_process_that_ignores_sigint_stops_its_nodes_with_sigterm(lock_folder: Path) -> None:
    """A background job of a script ignores SIGINT, and so would its children: its groups
    stop them with SIGTERM first."""
    import rccmarl_common.processes as under_test

    src = str(Path(under_test.__file__).resolve().parents[1])
    code = ("import signal; signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
            "from rccmarl_common.processes import default_stop_signals as d\n"
            "print([signal.Signals(s).name for s in d()])")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([src, os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, env=env)
    assert out.stdout.split() == ["['SIGTERM']"], out.stderr
    from rccmarl_common.processes import default_stop_signals

    assert default_stop_signals() == (under_test.signal.SIGINT, under_test.signal.SIGTERM)
