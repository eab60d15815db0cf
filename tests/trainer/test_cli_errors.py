"""Every trainer command line answers bad input with one line and status 2, before any work."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from trainer.cli import prepare_output, unique_labels

ROOT = Path(__file__).resolve().parents[2]
# the sources as edited come first (as pytest.ini's pythonpath does for this process)
SOURCES = os.pathsep.join(str(ROOT / p) for p in ("trainer", "agent_node", "attacker_node",
                                                   "sim_node"))


def run(*args: str, cwd=None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=SOURCES + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                          timeout=120, cwd=cwd, env=env)


def one_line_error(res: subprocess.CompletedProcess[str], expect: str) -> None:
    assert res.returncode == 2, res
    assert "Traceback" not in res.stderr, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip() and not ln.startswith("usage:")
             and not ln.startswith(" ")]
    assert len(lines) == 1 and expect in lines[0], res.stderr


@pytest.fixture
def truncated(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"PK\x03\x04 not really a checkpoint")
    return str(bad)


def test_evaluate_missing_truncated_checkpoint_and_existing_output(tmp_path, truncated):
    out = str(tmp_path / "x")
    one_line_error(run("trainer.evaluate", "--checkpoints", "missing.pt", "--out", out),
                   "missing.pt: no such file")
    one_line_error(run("trainer.evaluate", "--checkpoints", truncated, "--out", out,
                       "--episodes", "1", "--conditions", "none"), "bad.pt")
    one_line_error(run("trainer.evaluate", "--checkpoints", truncated, "--out", out,
                       "--episodes", "0"), "0 must be >= 1")
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "results.json").write_text("{}")
    one_line_error(run("trainer.evaluate", "--checkpoints", truncated, "--out", out),
                   "exists already; choose a new one or pass --overwrite")


def test_collector_refuses_bad_counts_and_an_existing_bag(tmp_path):
    one_line_error(run("trainer.collect", "--episodes", "-1", "--out", str(tmp_path / "b")),
                   "-1 must be >= 1")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "metadata.yaml").write_text("x")
    one_line_error(run("trainer.collect", "--episodes", "1", "--out", str(tmp_path / "b")),
                   "output bag")


def test_train_refuses_an_existing_run_unless_resumed_or_overwritten(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "ckpt_last.pt").write_bytes(b"x")
    one_line_error(run("trainer.train", "--method", "mappo", "--out", str(run_dir)),
                   "--resume CHECKPOINT to go on with it, or pass --overwrite")
    one_line_error(run("trainer.train", "--method", "rccmarl", "--lagrange-lr", "-1",
                       "--out", str(tmp_path / "new")), "lagrange_lr must be >= 0, got -1.0")
    one_line_error(run("trainer.train", "--method", "mappo", "--lr-start", "1e-5", "--lr-end",
                       "1e-4", "--out", str(tmp_path / "new")),
                   "lr_end (0.0001) must be <= lr_start (1e-05)")
    one_line_error(run("trainer.train", "--method", "rccmarl", "--alpha-init", "-0.5",
                       "--out", str(tmp_path / "new")), "alpha_init must be >= 0, got -0.5")


def test_live_eval_and_action_deviation_refuse_missing_inputs(tmp_path):
    one_line_error(run("trainer.live_eval", "--checkpoint", "nope.pt", "--out",
                       str(tmp_path / "o")), "nope.pt: no such file")
    ckpt = tmp_path / "c.pt"
    ckpt.write_bytes(b"x")
    one_line_error(run("trainer.live_eval", "--checkpoint", str(ckpt), "--episodes", "0",
                       "--out", str(tmp_path / "o")), "must be >= 1")
    one_line_error(run("trainer.live_eval", "--checkpoint", str(ckpt), "--conditions",
                       "none,v2v_all", "--v2v-eps", "-1", "--out", str(tmp_path / "o")),
                   "v2v")
    one_line_error(run("trainer.feature_spread", "--checkpoint", "nope.pt", "--out",
                       str(tmp_path / "s.json")), "nope.pt: no such file")
    one_line_error(run("trainer.feature_spread", "--checkpoint", str(ckpt), "--out",
                       str(tmp_path / "s.json")), "cannot load checkpoint")
    one_line_error(run("trainer.action_deviation", "--bag", str(tmp_path / "nobag"),
                       "--checkpoint", str(ckpt), "--out", str(tmp_path / "o")),
                   "no such bag")


def test_a_damaged_bag_is_named_with_the_repair_command(tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9\n")
    (bag / "bag_0.db3").write_bytes(b"SQLite format 3\x00garbage")
    one_line_error(run("trainer.train", "--method", "mappo", "--data", str(bag), "--out",
                       str(tmp_path / "r"), "--iterations", "1"), "ros2 bag reindex")


def test_default_labels_are_unique_and_overwrite_replaces(tmp_path):
    assert unique_labels(["runs/a/ckpt_last.pt", "runs/b/ckpt_last.pt"]) == ["a", "b"]
    assert unique_labels(["x.pt", "y.pt"]) == ["x", "y"]
    out = tmp_path / "o"
    out.mkdir()
    (out / "f").write_text("old")
    prepare_output(out, overwrite=True)
    assert not out.exists()
    prepare_output(out, overwrite=False)  # a missing (or empty) output is fine
