"""trainer.learning.ship: a run becomes models/<scenario>/<method>/seed<k>.{pt,csv} +
curves.png."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_ppo import fake_episode, tiny_config

from agent_node.checkpoint import load_checkpoint
from trainer.learning.ship import main
from trainer.learning.train import Trainer


def _run(tmp: Path, iterations: int, stop_after: int | None = None) -> Path:
    cfg = tiny_config("risk_only", iterations=iterations, episodes_per_iter=1)
    trainer = Trainer(cfg, tmp / "run", episodes=[fake_episode(0, ticks=4)], progress=False)
    trainer.train(stop_after=stop_after)
    return tmp / "run"


def test_ships_a_finished_run(tmp_path: Path) -> None:
    run = _run(tmp_path, 2)
    assert main(["--run", str(run), "--seed", "3", "--models", str(tmp_path / "m")]) == 0
    out = tmp_path / "m" / "S1" / "risk_only"
    ck = load_checkpoint(out / "seed3.pt")
    assert ck.method == "risk_only" and ck.meta["iteration"] == 2
    assert "trainer_state" not in ck.meta  # a policy checkpoint, as the agent loads it
    assert ck.checkpoint_id == load_checkpoint(run / "ckpt_last.pt").checkpoint_id
    assert (out / "seed3.csv").read_text() == (run / "curves.csv").read_text()
    assert (out / "curves.png").stat().st_size > 10_000
    # its making travels with it: the run's start and lineage
    run_meta = load_checkpoint(run / "ckpt_last.pt").meta
    assert ck.meta["lineage"] == run_meta["lineage"]
    assert ck.meta["lineage"][-1]["method"] == "risk_only"
    assert ck.meta["lineage"][-1]["iterations"] == 2
    assert "init_checkpoint_id" in ck.meta


def test_unfinished_run_needs_resumable(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                        ) -> None:
    run = _run(tmp_path, 3, stop_after=1)
    models = str(tmp_path / "m")
    assert main(["--run", str(run), "--seed", "0", "--models", models]) == 2
    assert "at iteration 1 of 3" in capsys.readouterr().err
    assert main(["--run", str(run), "--seed", "0", "--models", models, "--resumable"]) == 0
    shipped = tmp_path / "m" / "S1" / "risk_only" / "seed0.pt"
    assert load_checkpoint(shipped).meta["trainer_state"]["iteration"] == 1
    # the shipped file resumes the run
    cfg = tiny_config("risk_only", iterations=3, episodes_per_iter=1)
    again = Trainer(cfg, tmp_path / "again", episodes=[fake_episode(0, ticks=4)],
                    progress=False)
    again.resume(shipped)
    assert again.iteration == 1


def test_policy_of_a_stopped_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = _run(tmp_path, 3, stop_after=2)
    ckpt = run / "ckpt_last.pt"
    out = tmp_path / "policy" / "p.pt"
    assert main(["--policy-of", str(ckpt), "--out", str(out)]) == 0
    policy = load_checkpoint(out)
    assert "trainer_state" not in policy.meta
    assert policy.meta["iteration"] == 2 and policy.meta["iterations"] == 3
    assert policy.checkpoint_id == load_checkpoint(ckpt).checkpoint_id
    assert policy.meta["lineage"] == load_checkpoint(ckpt).meta["lineage"]
    # a policy without trainer state is refused, with the reason on one line
    assert main(["--policy-of", str(out), "--out", str(tmp_path / "again.pt")]) == 2
    assert "carries no trainer state" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--policy-of", str(ckpt)])  # --out is needed
