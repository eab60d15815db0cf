"""Every ``ros2 run`` executable and ros_ws/setup.sh answers bad input with one line naming what
was wrong and a non-zero exit status, never a traceback (issue 13, item 6).

Each case is run as a user types it (``ros2 run PKG EXE ...`` in the test's own ROS domain,
loopback only), stderr is read on its own.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

pytestmark = [pytest.mark.system]

REPO = Path(__file__).resolve().parents[2]


def _damaged_bag(tmp: Path) -> Path:
    """A bag directory whose MCAP file was cut after its first bytes, metadata lost."""
    src = REPO / "tests" / "fixtures" / "bags" / "tiny_s1" / "tiny_s1.mcap"
    bag = tmp / "damaged"
    bag.mkdir()
    (bag / "damaged.mcap").write_bytes(src.read_bytes()[:3000])
    return bag


CASES = [
    # (id, argv after `ros2 run`, text the one line must hold)
    ("sim-type", ["sim_node", "sim", "--ros-args", "-p", "seed:=abc"],
     "parameter 'seed' must be an integer, got 'abc'"),
    ("sim-value", ["sim_node", "sim", "--ros-args", "-p", "mode:=fast"],
     "mode='fast' is unknown"),
    ("sim-nan", ["sim_node", "sim", "--ros-args", "-p", "control_timeout_s:=.nan"],
     "control_timeout_s=nan must be a finite number > 0"),
    ("sim-key", ["sim_node", "sim", "--ros-args", "-p", "auth_key_file:={tmp}/none.key"],
     "none.key does not exist; create it with `ros2 run sim_node keygen"),
    ("sim-rosargs", ["sim_node", "sim", "--ros-args", "-p"],
     "bad ROS arguments: Couldn't parse trailing -p flag"),
    ("driver", ["sim_node", "driver", "--ros-args", "-p", "vehicle_ids:=[0]"],
     "vehicle_ids=[0] must be ids >= 1"),
    ("keygen-exists", ["sim_node", "keygen", "{key}"], "exists already; pass --overwrite"),
    ("keygen-args", ["sim_node", "keygen", "a", "b"], "unrecognized arguments: b"),
    ("agent-ckpt", ["agent_node", "agent", "--ros-args", "-p", "checkpoint:={tmp}/no.pt"],
     "no.pt: no such file"),
    ("agent-id", ["agent_node", "agent", "--ros-args", "-p", "vehicle_id:=7"],
     "vehicle_id must be in 1..num_agents=3"),
    ("agent-remap", ["agent_node", "agent", "--ros-args", "-r", "bad"],
     "bad ROS arguments: Couldn't parse remap rule"),
    ("attacker-eps", ["attacker_node", "attacker", "--ros-args", "-p", "eps:=-1.0"],
     "eps must be a finite number in [0, 1]"),
    ("attacker-targets", ["attacker_node", "attacker", "--ros-args", "-p", "targets:=abc"],
     "parameter 'targets' must be a list of integers, got 'abc'"),
    ("record-output", ["trainer", "record"], "output is required"),
    ("record-type", ["trainer", "record", "--ros-args", "-p", "output:={tmp}/b",
                     "-p", "qos_depth:=x"], "parameter 'qos_depth' must be an integer"),
    ("replay-missing", ["trainer", "replay", "--ros-args", "-p", "bag:={tmp}/nope"],
     "no such bag"),
    ("replay-damaged", ["trainer", "replay", "--ros-args", "-p", "bag:={damaged}"],
     "bag is damaged"),
    ("bag_repair", ["trainer", "bag_repair", "{tmp}/nope", "{tmp}/out"], "no such bag"),
    ("train", ["trainer", "train", "--method", "nope", "--out", "{tmp}/r"],
     "invalid choice: 'nope'"),
    ("collect", ["trainer", "collect", "--episodes", "0", "--out", "{tmp}/c"],
     "0 must be >= 1"),
    ("evaluate", ["trainer", "evaluate", "--checkpoints", "{tmp}/no.pt", "--out", "{tmp}/e"],
     "no.pt: no such file"),
    ("aggregate", ["trainer", "aggregate", "--results", "{tmp}/nothing", "--out", "{tmp}/g"],
     "nothing: no results.json"),
    ("pack_episodes", ["trainer", "pack_episodes", "{tmp}/nothing", "--out", "{tmp}/p.jsonl.gz"],
     "nothing: no such episode record"),
    ("breakdown", ["trainer", "breakdown", "{tmp}/nothing"], "nothing: no such episode record"),
    ("live_eval", ["trainer", "live_eval", "--checkpoint", "{tmp}/no.pt", "--out", "{tmp}/l"],
     "no.pt: no such file"),
    ("action_deviation", ["trainer", "action_deviation", "--bag", "{tmp}/nobag",
                          "--checkpoint", "{tmp}/no.pt", "--out", "{tmp}/a"], "no"),
]


def one_line(stderr: str) -> list[str]:
    """The lines that are not argparse's usage text (which comes before its error line)."""
    return [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith("usage:")
            and not ln.startswith(" ")]


@pytest.mark.parametrize("argv, expect", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_ros2_run_answers_bad_input_with_one_line(ros_system, tmp_path, argv, expect):
    subs = {"tmp": str(tmp_path), "key": str(ros_system.key_file),
            "damaged": str(_damaged_bag(tmp_path)) if "{damaged}" in " ".join(argv) else ""}
    cmd = ["ros2", "run", *[a.format(**subs) for a in argv]]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=ros_system.env,
                         cwd=tmp_path)
    assert res.returncode not in (0, None), res
    assert "Traceback" not in res.stderr, res.stderr
    lines = one_line(res.stderr)
    assert len(lines) == 1 and expect in lines[0], res.stderr
    if argv[1] == "replay" and "damaged" in expect:
        assert "ros2 run trainer bag_repair" in lines[0], "the repair command is named"


@pytest.mark.parametrize("args, env, expect", [
    (["--fast"], {}, "setup.sh takes no arguments (got: --fast)"),
    ([], {"RCCMARL_VENV": "/etc/hostname"}, "exists and is not a directory"),
])
def test_setup_sh_answers_bad_input_with_one_line(tmp_path, args, env, expect):
    import os

    res = subprocess.run(["bash", str(REPO / "ros_ws" / "setup.sh"), *args], text=True,
                         capture_output=True, timeout=60, env={**os.environ, **env})
    assert res.returncode != 0
    lines = one_line(res.stderr)
    assert len(lines) == 1 and expect in lines[0], res.stderr
