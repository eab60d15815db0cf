"""The workspace's `ros2` stand-in: ros2run's resolution, messages, exit codes and signals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
ROS2 = REPO / "ros_ws" / "bin" / "ros2"
INDEX = Path("share/ament_index/resource_index/packages")


def make_prefix(root: Path, package: str, executables: dict[str, str]) -> Path:
    """An ament prefix registering ``package`` with executable scripts under lib/<package>."""
    (root / INDEX).mkdir(parents=True, exist_ok=True)
    (root / INDEX / package).write_text("")
    for rel, body in executables.items():
        path = root / "lib" / package / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("#!/bin/sh\n" + body + "\n")
        path.chmod(0o755)
    return root


def ros2(args: list[str], prefixes: list[Path], **kw) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, AMENT_PREFIX_PATH=os.pathsep.join(map(str, prefixes)))
    return subprocess.run([sys.executable, str(ROS2), *args], env=env, text=True,
                          capture_output=True, timeout=30, **kw)


def test_run_resolves_first_prefix_and_passes_arguments(tmp_path):
    first = make_prefix(tmp_path / "a", "demo", {"talk": 'echo "first $@"'})
    second = make_prefix(tmp_path / "b", "demo", {"talk": 'echo second'})
    out = ros2(["run", "demo", "talk", "x", "--ros-args", "-p", "a:=1"], [first, second])
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "first x --ros-args -p a:=1"


def test_unknown_package_and_executable_messages(tmp_path):
    prefix = make_prefix(tmp_path / "p", "demo", {"talk": "true"})
    out = ros2(["run", "nosuch", "talk"], [prefix])
    assert out.returncode == 1
    assert out.stderr.strip() == "Package 'nosuch' not found"
    out = ros2(["run", "demo", "nosuch"], [prefix])
    assert out.returncode == 1
    assert out.stderr.strip() == "No executable found"


def test_only_executable_files_outside_hidden_folders(tmp_path):
    prefix = make_prefix(tmp_path / "p", "demo", {"sub/tool": "echo sub", ".hidden/x": "true"})
    (prefix / "lib" / "demo" / "data").write_text("not executable")
    assert ros2(["run", "demo", "tool"], [prefix]).stdout.strip() == "sub"
    assert ros2(["run", "demo", "data"], [prefix]).stderr.strip() == "No executable found"
    assert ros2(["run", "demo", "x"], [prefix]).stderr.strip() == "No executable found"
    out = ros2(["pkg", "executables", "demo"], [prefix])
    assert out.stdout.splitlines() == ["demo tool"]


def test_multiple_executables_is_an_error(tmp_path):
    prefix = make_prefix(tmp_path / "p", "demo", {"a/tool": "true", "b/tool": "true"})
    out = ros2(["run", "demo", "tool"], [prefix])
    assert out.returncode == 1
    assert out.stderr.startswith("Multiple executables found:\n- ")


def test_exit_code_and_prefix(tmp_path):
    prefix = make_prefix(tmp_path / "p", "demo", {"fail": "exit 7", "env": 'echo "$MARK"'})
    assert ros2(["run", "demo", "fail"], [prefix]).returncode == 7
    out = ros2(["run", "--prefix", "env MARK=prefixed", "demo", "env"], [prefix])
    assert out.stdout.strip() == "prefixed"


def test_signals_reach_the_executable(tmp_path):
    flag = tmp_path / "got_term"
    prefix = make_prefix(tmp_path / "p", "demo", {
        "wait": f"trap 'echo term > {flag}; exit 3' TERM; echo ready; "
                "while true; do sleep 0.05; done",
    })
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix))
    proc = subprocess.Popen([sys.executable, str(ROS2), "run", "demo", "wait"], env=env,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 3
    assert flag.read_text().strip() == "term"


def test_killed_by_signal_status_is_passed_through(tmp_path):
    prefix = make_prefix(tmp_path / "p", "demo", {"hang": "echo ready; exec sleep 30"})
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix))
    proc = subprocess.Popen([sys.executable, str(ROS2), "run", "demo", "hang"], env=env,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=10) == -signal.SIGKILL


def test_env_sh_prefers_a_real_ros2(tmp_path):
    """With a `ros2` already on PATH, env.sh must not put the stand-in in front of it."""
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "ros2").write_text("#!/bin/sh\necho real\n")
    (fake / "ros2").chmod(0o755)
    script = f'export PATH="{fake}:$PATH"; source "{REPO}/ros_ws/env.sh"; ros2; ' \
             'echo "$ROS_AUTOMATIC_DISCOVERY_RANGE"'
    out = subprocess.run(["bash", "-c", script], text=True, capture_output=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["real", "LOCALHOST"]


@pytest.mark.parametrize("flag", ["-u", "+u"])
def test_env_sh_sets_localhost_and_works_under_set_u(flag):
    # the caller's ROS_DOMAIN_ID (if any) is unset: env.sh derives the checkout's
    script = f'set {flag}; unset ROS_AUTOMATIC_DISCOVERY_RANGE ROS_DOMAIN_ID; ' \
             f'source "{REPO}/ros_ws/env.sh"; ' \
             'echo "$ROS_AUTOMATIC_DISCOVERY_RANGE $ROS_DOMAIN_ID"; ' \
             'python -c "import rccmarl_msgs.msg, rclpy; print(\'ok\')"; ' \
             'ros2 pkg executables sim_node'
    out = subprocess.run(["bash", "-c", script], text=True, capture_output=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    rng, domain = lines[0].split()
    assert rng == "LOCALHOST" and 1 <= int(domain) <= 100
    assert lines[1] == "ok"
    assert "sim_node sim" in lines[2:]


@pytest.mark.parametrize("preset", ["150", "7"])
def test_env_sh_keeps_the_callers_domain(preset):
    """A domain the caller chose is kept (every terminal that sets it shares it)."""
    script = f'export ROS_DOMAIN_ID={preset}; source "{REPO}/ros_ws/env.sh"; ' \
             'echo "$ROS_DOMAIN_ID"'
    out = subprocess.run(["bash", "-c", script], text=True, capture_output=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [preset]


def test_env_sh_derives_one_domain_per_checkout():
    script = f'unset ROS_DOMAIN_ID; source "{REPO}/ros_ws/env.sh"; echo "$ROS_DOMAIN_ID"'
    runs = [subprocess.run(["bash", "-c", script], text=True, capture_output=True, timeout=60)
            for _ in range(2)]
    assert runs[0].stdout == runs[1].stdout and 1 <= int(runs[0].stdout) <= 100


def test_discovery_range_override_is_explicit():
    script = f'RCCMARL_DISCOVERY_RANGE=SUBNET source "{REPO}/ros_ws/env.sh"; ' \
             'echo "$ROS_AUTOMATIC_DISCOVERY_RANGE"'
    out = subprocess.run(["bash", "-c", script], text=True, capture_output=True, timeout=60)
    assert out.stdout.strip() == "SUBNET"
