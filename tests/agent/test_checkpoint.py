"""Pure-core tests of agent_node.checkpoint: round trip, id stability, every error message."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from agent_node.checkpoint import (
    FORMAT_VERSION,
    checkpoint_id_of,
    default_checkpoint_path,
    load_checkpoint,
    save_checkpoint,
)
from agent_node.errors import AgentError, CheckpointError
from agent_node.model import ModelConfig, UniversalPolicy


@pytest.fixture(scope="module")
def model() -> UniversalPolicy:
    torch.manual_seed(5)
    net = UniversalPolicy(ModelConfig())
    with torch.no_grad():  # non-zero gammas so the neighbour path is part of the round trip
        net.attention1.gamma.fill_(0.3)
        net.attention2.gamma.fill_(-0.2)
    return net.eval()


@pytest.fixture()
def saved(tmp_path: Path, model: UniversalPolicy) -> Path:
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model, method="rccmarl", extra={"iteration": 12, "tag": ["a", 1.5]})
    return path


def _outputs(net: UniversalPolicy) -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(2, 3, 80, 160, generator=gen)
    numeric = torch.rand(2, 5, generator=gen)
    neigh = torch.rand(2, 2, 64, generator=gen)
    mask = torch.tensor([[True, False], [True, True]])
    with torch.no_grad():
        out = net(images, numeric, neigh, mask)
    return torch.cat((out.alpha, out.beta, out.value[:, None], out.safety[:, None]), dim=1)


def test_round_trip(saved: Path, model: UniversalPolicy) -> None:
    loaded = load_checkpoint(saved, expect_config=ModelConfig())
    assert loaded.method == "rccmarl" and loaded.config == model.config
    assert not loaded.model.training
    assert torch.equal(_outputs(loaded.model), _outputs(model))
    assert loaded.checkpoint_id == checkpoint_id_of(model.config, model.state_dict())
    assert len(loaded.checkpoint_id) == 16
    assert loaded.meta["iteration"] == 12 and loaded.meta["tag"] == ["a", 1.5]
    # Saving the loaded model again keeps the id: it names the weights, not the file.
    again = saved.with_name("again.pt")
    assert save_checkpoint(again, loaded.model, method="rccmarl") == loaded.checkpoint_id
    assert load_checkpoint(again).checkpoint_id == loaded.checkpoint_id


def test_id_changes_with_weights(model: UniversalPolicy) -> None:
    other = UniversalPolicy(model.config)
    other.load_state_dict(model.state_dict())
    before = checkpoint_id_of(other.config, other.state_dict())
    with torch.no_grad():
        other.project.bias[0] += 1e-3
    assert checkpoint_id_of(other.config, other.state_dict()) != before


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"nope\.pt: no such file"):
        load_checkpoint(tmp_path / "nope.pt")


def test_garbage_and_truncated(tmp_path: Path, saved: Path) -> None:
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"this is not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt: not a readable checkpoint"):
        load_checkpoint(junk)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(saved.read_bytes()[: saved.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="cut.pt: not a readable checkpoint"):
        load_checkpoint(cut)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="other.pt: not an rccmarl policy checkpoint"):
        load_checkpoint(other)


def _rewrite(path: Path, edit: Any) -> Path:
    payload = torch.load(path, weights_only=True)
    edit(payload)
    out = path.with_name("edited.pt")
    torch.save(payload, out)
    return out


def test_wrong_format_version(saved: Path) -> None:
    path = _rewrite(saved, lambda p: p.update(format_version=FORMAT_VERSION + 1))
    with pytest.raises(CheckpointError, match=f"edited.pt: format version {FORMAT_VERSION + 1}"):
        load_checkpoint(path)


def test_config_mismatch_names_fields(saved: Path) -> None:
    want = ModelConfig(feature_dim=32, head_hidden=16)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(saved, expect_config=want)
    message = str(info.value)
    assert "ckpt.pt" in message and "feature_dim: file 64 != expected 32" in message
    assert "head_hidden" in message and "cnn_hidden" not in message


def test_shape_mismatch_names_tensor(saved: Path) -> None:
    def shrink(payload: dict[str, Any]) -> None:
        payload["state_dict"]["project.weight"] = torch.zeros(3, 3)

    with pytest.raises(CheckpointError, match=r"tensor 'project.weight' has shape \(3, 3\)"):
        load_checkpoint(_rewrite(saved, shrink))

    def drop(payload: dict[str, Any]) -> None:
        del payload["state_dict"]["critic.0.bias"]

    with pytest.raises(CheckpointError, match=r"missing tensors \['critic.0.bias'\]"):
        load_checkpoint(_rewrite(saved, drop))


def test_tampered_weights_detected(saved: Path) -> None:
    def tamper(payload: dict[str, Any]) -> None:
        payload["state_dict"]["project.bias"] = payload["state_dict"]["project.bias"] + 1.0

    with pytest.raises(CheckpointError, match="corrupted or was edited"):
        load_checkpoint(_rewrite(saved, tamper))


def test_save_errors(tmp_path: Path, model: UniversalPolicy) -> None:
    with pytest.raises(CheckpointError, match="unknown training method 'ppo'"):
        save_checkpoint(tmp_path / "x.pt", model, method="ppo")
    with pytest.raises(CheckpointError, match="extra\\['opt'\\] has type object"):
        save_checkpoint(tmp_path / "x.pt", model, method="mappo", extra={"opt": object()})
    assert not (tmp_path / "x.pt").exists()
    assert issubclass(CheckpointError, AgentError)


def test_default_checkpoint_ships_and_loads() -> None:
    path = default_checkpoint_path()
    assert path.is_file() and path.stat().st_size < 5 * 1024 * 1024
    loaded = load_checkpoint(path, expect_config=ModelConfig())
    assert loaded.method in ("init", "bc", "mappo", "risk_only", "rccmarl", "ernie")
    assert len(loaded.checkpoint_id) == 16
