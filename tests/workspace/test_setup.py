"""ros_ws/setup.sh: it names missing build tools, and it builds a clean clone."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

BASICS = ["bash", "dirname", "cat", "sha256sum", "cut", "grep", "sed", "touch", "printf",
          "env", "sh", "python3", "make", "cmake", "cc", "gcc", "c++", "g++"]


def _path_without(tmp_path: Path, drop: set[str]) -> str:
    """A PATH folder holding the basic tools except ``drop``."""
    bindir = tmp_path / "bin"
    bindir.mkdir()
    for tool in BASICS:
        found = shutil.which(tool)
        if found and tool not in drop:
            (bindir / tool).symlink_to(found)
    return str(bindir)


@pytest.mark.parametrize("drop, expect", [
    ({"cmake"}, ["cmake", "apt-get install cmake"]),
    ({"cc", "gcc", "c++", "g++"}, ["C compiler", "C++ compiler", "build-essential"]),
])
def test_missing_tool_is_named_with_a_fix(tmp_path, drop, expect):
    env = {"PATH": _path_without(tmp_path, drop), "HOME": str(tmp_path),
           "RCCMARL_VENV": str(tmp_path / "venv")}
    out = subprocess.run(["bash", str(REPO / "ros_ws" / "setup.sh")], env=env, text=True,
                         capture_output=True, timeout=60)
    assert out.returncode != 0
    for word in expect:
        assert word in out.stderr
    assert not (tmp_path / "venv").exists(), "nothing is installed when a tool is missing"


@pytest.mark.slow
def test_clean_clone_builds_and_runs(tmp_path):
    """A fresh clone builds with setup.sh (reusing this venv) and its executables resolve."""
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(REPO), str(clone)], check=True, timeout=120)
    venv = os.environ.get("VIRTUAL_ENV")
    assert venv, "run the tests inside `source ros_ws/env.sh`"
    env = dict(os.environ, RCCMARL_VENV=venv)
    env.pop("AMENT_PREFIX_PATH", None)
    env.pop("PYTHONPATH", None)
    env.pop("CMAKE_PREFIX_PATH", None)
    build = subprocess.run(["bash", str(clone / "ros_ws" / "setup.sh")], env=env, text=True,
                           capture_output=True, timeout=600)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    for pkg in ["rccmarl_msgs", "rccmarl_common", "sim_node", "agent_node", "attacker_node",
                "trainer"]:
        assert (clone / "ros_ws" / "install" / pkg).is_dir(), pkg
    check = subprocess.run(
        ["bash", "-c", f'source "{clone}/ros_ws/env.sh" && ros2 pkg prefix sim_node && '
         'python -c "import rccmarl_msgs.msg as m; print(m.VehicleState.STATUS_GOAL)"'],
        env=env, text=True, capture_output=True, timeout=60)
    assert check.returncode == 0, check.stderr
    prefix, goal = check.stdout.split()
    assert prefix == str(clone / "ros_ws" / "install" / "sim_node")
    assert goal == "1"


def test_prune_drops_copies_of_modules_the_source_no_longer_has(tmp_path):
    import importlib.util

    script = REPO / "ros_ws" / "prune_stale.py"
    spec = importlib.util.spec_from_file_location("prune_stale", script)
    assert spec is not None and spec.loader is not None
    prune_stale = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(prune_stale)
    repo, ws = tmp_path / "repo", tmp_path / "ws"
    (repo / "pkg" / "pkg" / "sub").mkdir(parents=True)
    (repo / "pkg" / "setup.py").write_text("")
    for rel in ("__init__.py", "sub/kept.py"):
        (repo / "pkg" / "pkg" / rel).write_text("")
    site = ws / "install" / "pkg" / "lib" / "python3.11" / "site-packages" / "pkg"
    build = ws / "build" / "pkg" / "build" / "lib" / "pkg"
    for root in (site, build):
        (root / "sub").mkdir(parents=True)
        for rel in ("__init__.py", "sub/kept.py", "moved.py", "sub/gone.py"):
            (root / rel).write_text("")
        (root / "data.json").write_text("{}")  # not a module: left alone
    removed = prune_stale.prune(repo, ws)
    assert sorted(p.relative_to(ws).as_posix() for p in removed) == sorted(
        f"{r.relative_to(ws).as_posix()}/{m}" for r in (site, build)
        for m in ("moved.py", "sub/gone.py"))
    for root in (site, build):
        assert sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()) \
            == ["__init__.py", "data.json", "sub/kept.py"]
    assert prune_stale.prune(repo, ws) == []  # a second build finds nothing to drop
