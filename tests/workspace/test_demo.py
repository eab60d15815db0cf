"""``make demo`` / ``scripts/demo.sh``: where the bag goes (DEMO_BAGS), without a full run.

``--dry-run`` prints the commands the script would start (the same arrays it runs), so the
bag path and every node's command line are checked here; the commands themselves are checked
against the code by the docs test's ``ros2 run`` check.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
from pathlib import Path

import pytest
from test_readme_commands import check_ros2_run

REPO = Path(__file__).resolve().parents[2]


def dry_run(env: dict[str, str], cwd: Path = REPO) -> list[str]:
    out = subprocess.run(["bash", str(REPO / "scripts/demo.sh"), "--dry-run"], cwd=cwd,
                         env={**os.environ, **env}, capture_output=True, text=True,
                         timeout=30, check=True)
    return out.stdout.splitlines()


def test_demo_bag_goes_into_demo_bags(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    lines = dry_run({"DEMO_BAGS": str(tmp_path / "x"), "CHECKPOINT": "runs/bc/ckpt_last.pt"})
    bags = [line.split(": ", 1)[1] for line in lines if line.startswith("bag (")]
    assert [line.split(")")[0] for line in lines if line.startswith("bag (")] == [
        "bag (clean", "bag (attack on all"]
    base = re.escape(str(tmp_path / "x")) + r"/demo_S1_\d{8}_\d{6}"
    assert re.fullmatch(base + "_clean", bags[0]) and re.fullmatch(base + "_attack_all", bags[1])
    commands = [shlex.split(line) for line in lines if line.startswith("ros2 run")]
    for tokens in commands:
        check_ros2_run(tokens, monkeypatch)
    clean, attacked = commands[:5], commands[5:]
    assert [c[2:4] for c in clean] == [["trainer", "record"], ["sim_node", "sim"]] + [
        ["agent_node", "agent"]] * 3
    assert [c[2:4] for c in attacked] == [["trainer", "record"], ["attacker_node", "attacker"],
                                          ["sim_node", "sim"]] + [["agent_node", "agent"]] * 3
    assert f"output:={bags[0]}" in clean[0] and f"output:={bags[1]}" in attacked[0]
    assert "targets:=[1,2,3]" in attacked[1]
    # the agents of the attacked episode read the attacker's output, the clean ones the sim's
    remap = "camera/image_raw:=camera/image_attacked"
    assert all(remap in c for c in attacked[3:]) and not any(remap in c for c in clean)
    assert all("checkpoint:=runs/bc/ckpt_last.pt" in t for t in clean[2:] + attacked[1:2]
               + attacked[3:])
    assert not (tmp_path / "x").exists()  # a dry run makes nothing


def test_demo_attack_0_runs_the_clean_episode_only() -> None:
    lines = dry_run({"ATTACK": "0"})
    assert [line for line in lines if line.startswith("# episode")] == ["# episode: clean"]
    assert not any("attacker_node" in line for line in lines)
    out = subprocess.run(["bash", str(REPO / "scripts/demo.sh"), "--dry-run"], cwd=REPO,
                         env={**os.environ, "ATTACK": "yes"}, capture_output=True, text=True,
                         timeout=30)
    assert out.returncode == 1 and out.stderr.strip() == (
        "demo: ATTACK='yes' must be 1 (also the attacked episode) or 0")


def test_demo_default_and_relative_bags(tmp_path: Path) -> None:
    assert dry_run({"DEMO_BAGS": ""})[-1].startswith(
        f"bag (attack on all): {REPO}/bags/demo_S1_")
    # relative to the caller's directory (make runs in the checkout: bags/ = the default)
    assert dry_run({"DEMO_BAGS": "out"}, cwd=tmp_path)[-1].startswith(
        "bag (attack on all): out/demo_S1_")


def test_make_demo_passes_demo_bags() -> None:
    def recipe(*args: str) -> str:
        # Under `make test` the outer make's flags (-w: "Entering directory" lines) leak in.
        env = {k: v for k, v in os.environ.items()
               if k not in ("MAKEFLAGS", "MAKELEVEL", "MFLAGS", "MAKEOVERRIDES")}
        out = subprocess.run(["make", "-n", "demo", *args], cwd=REPO, capture_output=True,
                             text=True, timeout=30, check=True, env=env)
        return "\n".join(line for line in out.stdout.splitlines()
                         if "scripts/demo.sh" in line)

    assert "DEMO_BAGS='/tmp/elsewhere' bash scripts/demo.sh" in recipe("DEMO_BAGS=/tmp/elsewhere")
    assert "DEMO_BAGS='bags' bash scripts/demo.sh" in recipe()


def test_demo_refuses_an_unknown_argument() -> None:
    out = subprocess.run(["bash", str(REPO / "scripts/demo.sh"), "--nope"], cwd=REPO,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "--dry-run" in out.stderr


def test_demo_agents_take_their_namespaces_from_the_wire_contract(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # not written by hand in the demo: a namespace the contract changed is the one it starts
    from rccmarl_common import contract as wire
    from trainer.live import demo

    monkeypatch.setattr(wire, "vehicle_namespace", lambda k: f"/car_{k}")
    cfg = {"checkpoint": "", "scenario": "S1", "seed": 0, "max_ticks": 300}
    for attacked in (False, True):
        cmds = demo.commands(cfg, "bags/x", attacked=attacked)
        assert [cmds[f"agent{k}"][-2:] for k in demo.AGENT_IDS] == [
            ["-r", f"__ns:=/car_{k}"] for k in demo.AGENT_IDS]
