"""Training runs end to end on tiny data: offline (synthetic episodes) and in-process (sim)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from agent_node.checkpoint import load_checkpoint, save_checkpoint
from agent_node.model import ModelConfig, UniversalPolicy
from trainer.errors import TrainerError
from trainer.train import Trainer, main

from test_ppo import fake_episode, tiny_config


def _weights(model: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.state_dict().values()]


def _offline(tmp: Path, method: str = "rccmarl", iterations: int = 3, **kw: object) -> Trainer:
    cfg = tiny_config(method, iterations=iterations, episodes_per_iter=1, **kw)
    eps = [fake_episode(s, ticks=4) for s in range(3)]
    return Trainer(cfg, tmp, episodes=eps, progress=False)


def test_offline_training_logs_and_checkpoints(tmp_path: Path) -> None:
    trainer = _offline(tmp_path)
    history = trainer.train()
    assert len(history) == 3
    for key in ("c1", "c2", "alpha", "beta", "reg", "policy_loss", "explained_variance"):
        assert key in history[-1]
    loaded = load_checkpoint(tmp_path / "ckpt_last.pt")
    assert loaded.method == "rccmarl" and loaded.meta["iteration"] == 3
    assert any((tmp_path / "tb").iterdir())


def test_same_seed_same_weights(tmp_path: Path) -> None:
    a = _offline(tmp_path / "a", "ernie")
    a.train()
    b = _offline(tmp_path / "b", "ernie")
    b.train()
    for x, y in zip(_weights(a.model), _weights(b.model)):
        assert torch.equal(x, y)


@pytest.mark.parametrize("method", ["rccmarl", "ernie"])
def test_resume_is_bit_exact(tmp_path: Path, method: str) -> None:
    full = _offline(tmp_path / "full", method, iterations=3)
    full.train()
    part = _offline(tmp_path / "part", method, iterations=3)
    part.train(stop_after=1)
    assert part.iteration == 1
    rest = _offline(tmp_path / "part", method, iterations=3)
    rest.resume(tmp_path / "part" / "ckpt_last.pt")
    rest.train()
    for x, y in zip(_weights(full.model), _weights(rest.model)):
        assert torch.equal(x, y)
    assert full.multipliers == rest.multipliers


def test_checkpoint_of_another_shape_is_a_clear_error(tmp_path: Path) -> None:
    other = UniversalPolicy(ModelConfig(feature_dim=8, conv_channels=(2, 2, 2, 2),
                                        cnn_hidden=8, neighbour_hidden=8, head_hidden=8))
    path = tmp_path / "other.pt"
    save_checkpoint(path, other, method="mappo")
    cfg = tiny_config("mappo")
    with pytest.raises(TrainerError, match="network shape"):
        Trainer(cfg, tmp_path / "run", init_checkpoint=path, episodes=[fake_episode(0)],
                progress=False)


def test_cli_unknown_method_exits_with_message(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--method", "sac", "--out", "x"])
    assert "invalid choice" in capsys.readouterr().err

