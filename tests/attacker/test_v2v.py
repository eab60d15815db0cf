"""attacker_node.v2v: the feature-channel PGD stays inside its budget, beats a random
perturbation of the same size, and touches only what the receivers hear."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from agent_node.checkpoint import load_checkpoint
from attacker_node.errors import AttackError
from attacker_node.v2v import FeatureSpread, V2VAttackConfig, receivers_of, v2v_attack

pytest.importorskip("pybullet")

REPO = Path(__file__).resolve().parents[2]
#: a shipped, trained checkpoint: its attention module 1 listens to the neighbours
CHECKPOINT = REPO / "models" / "S1_adv_start" / "mappo" / "seed0.pt"


@pytest.fixture(scope="module")
def tick() -> dict:
    """The shipped MAPPO policy, the features of a few clean ticks and their spread."""
    from agent_node.model import raw_to_command
    from sim_node.core.config import SimConfig
    from sim_node.core.env import IntersectionEnv
    from trainer.reporting.feature_spread import measure_spread
    from trainer.rollout.step import commands, observe, policy_step

    torch.set_num_threads(1)
    ck = load_checkpoint(CHECKPOINT)
    env = IntersectionEnv(SimConfig(scenario="S1", render_images=True, max_ticks=30))
    try:
        spread = measure_spread(env, ck.model, ck.checkpoint_id, episodes=1, seed=40000)
        obs = env.reset(seed=40001)
        for _ in range(5):  # a few ticks in: the vehicles move
            view = observe(obs)
            step = policy_step(ck.model, view)
            steer, throttle = raw_to_command(step.out.mean())
            obs = env.step(commands(view, steer, throttle)).observations
        step = policy_step(ck.model, observe(obs))
    finally:
        env.close()
    return {"model": ck.model, "step": step, "spread": spread}


def _attack(t: dict, senders: list[int], cfg: V2VAttackConfig) -> object:
    s = t["step"]
    return v2v_attack(t["model"], s.features, s.features, s.idx, s.mask, senders, t["spread"],
                      cfg)


@pytest.mark.parametrize("loss", ["intent", "kl"])
def test_the_attack_stays_inside_its_budget_and_touches_only_the_senders(tick: dict,
                                                                         loss: str) -> None:
    cfg = V2VAttackConfig(eps=0.5, iterations=10, loss=loss)
    res = _attack(tick, [0], cfg)
    clean = tick["step"].features
    unit = tick["spread"].tensor()
    delta = res.shared - clean
    assert bool((delta[0].abs() <= cfg.eps * unit + 1e-6).all())
    assert float(res.linf_units.max()) <= cfg.eps + 1e-5
    assert float(delta[0].abs().max()) > 0  # it did change what agent 1 sends
    assert bool((res.shared >= -1).all() and (res.shared <= 1).all())  # the encoder's range
    assert torch.equal(res.shared[1:], clean[1:])  # the other senders are as they were
    assert res.receivers == receivers_of([0], tick["step"].idx, tick["step"].mask)
    assert 0 not in res.receivers and res.receivers  # a sender does not hear itself


def test_a_dimension_without_spread_gets_no_budget(tick: dict) -> None:
    spread = tick["spread"].tensor().clone()
    spread[::2] = 0.0
    s = tick["step"]
    res = v2v_attack(tick["model"], s.features, s.features, s.idx, s.mask, [1], spread,
                     V2VAttackConfig())
    assert torch.equal(res.shared[1, ::2], s.features[1, ::2])


@pytest.mark.parametrize("loss", ["intent", "kl"])
def test_the_attack_raises_its_loss_above_random_perturbations_of_its_size(
        tick: dict, loss: str) -> None:
    from attacker_node.bim import LOSSES

    cfg = V2VAttackConfig(eps=0.5, iterations=10, loss=loss)
    res = _attack(tick, [0, 1, 2], cfg)
    s, model, unit = tick["step"], tick["model"], tick["spread"].tensor()
    recv = torch.tensor(res.receivers)
    with torch.no_grad():
        clean_out = model.heads(s.features[recv], s.features[s.idx[recv]], s.mask[recv])
        gen = torch.Generator().manual_seed(0)
        random_losses = []
        for _ in range(20):  # corners of the same box: the largest random changes it allows
            sign = torch.randint(0, 2, s.features.shape, generator=gen) * 2.0 - 1.0
            heard = (s.features + sign * cfg.eps * unit).clamp(-1, 1)
            out = model.heads(s.features[recv], heard[s.idx[recv]], s.mask[recv])
            random_losses.append(float(LOSSES[loss](out, clean_out).sum()))
    attacked = float(res.loss_after.sum())
    assert attacked > float(res.loss_before.sum())
    assert attacked > max(random_losses), (attacked, max(random_losses))


def test_no_receiver_or_no_budget_changes_nothing(tick: dict) -> None:
    s = tick["step"]
    alone = torch.zeros_like(s.mask)
    res = v2v_attack(tick["model"], s.features, s.features, s.idx, alone, [0], tick["spread"])
    assert res.receivers == [] and torch.equal(res.shared, s.features)
    res = _attack(tick, [0], V2VAttackConfig(eps=0.0))
    assert torch.equal(res.shared, s.features)


def test_the_spread_file_round_trips_and_a_damaged_one_is_named(tmp_path: Path,
                                                               tick: dict) -> None:
    path = tmp_path / "spread.json"
    tick["spread"].save(path)
    assert FeatureSpread.load(path) == tick["spread"]
    assert len(tick["spread"].digest()) == 16
    path.write_text('{"checkpoint_id": "x", "spread": [0.1, "a"]')
    with pytest.raises(AttackError, match=f"feature spread file {path} is damaged"):
        FeatureSpread.load(path)
    with pytest.raises(AttackError, match="does not exist"):
        FeatureSpread.load(tmp_path / "nope.json")
    with pytest.raises(AttackError, match="at least 2 feature rows"):
        FeatureSpread.measure("x", [[0.0, 1.0]], 1, 0)


@pytest.mark.parametrize("field,value,match", [
    ("eps", -0.1, "v2v eps"), ("iterations", 1.5, "v2v iterations"),
    ("loss", "nope", "v2v loss 'nope' is unknown"), ("step_size", 0.0, "v2v step_size")])
def test_bad_settings_are_named(field: str, value: object, match: str) -> None:
    with pytest.raises(AttackError, match=match):
        V2VAttackConfig(**{field: value})


def test_bad_senders_and_a_spread_of_the_wrong_size_are_named(tick: dict) -> None:
    s = tick["step"]
    with pytest.raises(AttackError, match=r"senders \[7\] are not rows"):
        _attack(tick, [7], V2VAttackConfig())
    with pytest.raises(AttackError, match="feature spread has"):
        v2v_attack(tick["model"], s.features, s.features, s.idx, s.mask, [0], torch.ones(3))
