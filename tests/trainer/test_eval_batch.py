"""trainer.reporting.episodes: episodes stepped together are the episodes run alone (batch 1,
bit for bit against a loop of their own), depend only on their seed and the batch size
(batch > 1), and are keyed by the batch size in the evaluation's records."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from test_ppo import TINY_MODEL

from agent_node.checkpoint import save_checkpoint
from agent_node.model import UniversalPolicy, raw_to_command
from attacker_node.bim import AttackConfig
from attacker_node.v2v import V2VAttackConfig
from trainer.errors import TrainerError
from trainer.reporting.episodes import EpisodeRunner, EpisodeTask, episode_to_json
from trainer.reporting.evaluate import main
from trainer.rollout.step import (
    attacked_features,
    commands,
    in_vehicle_order,
    observe,
    policy_step,
)

pytest.importorskip("pybullet")

_TICKS = 12
_ALL = (0, 1, 2)


def _env() -> Any:
    from sim_node.core.config import SimConfig
    from sim_node.core.env import IntersectionEnv

    return IntersectionEnv(SimConfig(scenario="S1", render_images=True, max_ticks=_TICKS))


@pytest.fixture(scope="module")
def model() -> UniversalPolicy:
    torch.manual_seed(3)
    return UniversalPolicy(TINY_MODEL).eval()


def _runner(model: UniversalPolicy, batch: int, loss: str = "intent") -> EpisodeRunner:
    return EpisodeRunner(model, _env, AttackConfig(eps=0.1, iterations=3, loss=loss),
                         V2VAttackConfig(), batch)


def _json(eps: list[Any]) -> list[dict[str, Any]]:
    return [episode_to_json(e) for e in eps]


@torch.no_grad()
def _alone(model: UniversalPolicy, seed: int, attack: AttackConfig) -> dict[str, Any]:
    """One attack-on-all episode by the step functions behaviour cloning drives with."""
    env = _env()
    obs = env.reset(seed=seed)
    vids = sorted(obs)
    returns, risks, team_risk, ticks = np.zeros(3), np.zeros(3), 0.0, 0
    info = env.last_info
    while True:
        tick = observe(obs, vids)
        sel = [i for i in _ALL if tick.alive[i]]

        def hook(x: Any, num: Any, clean: Any, idx: Any, mask: Any) -> Any:
            return attacked_features(model, attack, sel, x, num, clean, idx, mask)[0]

        step = policy_step(model, tick, hook if sel else None)
        steer, throttle = raw_to_command(step.out.mean())
        risks -= np.where(tick.alive, in_vehicle_order(info, "p_tot", vids), 0.0)
        team_risk -= float(info.p_tot_system)
        res = env.step(commands(tick, steer, throttle))
        returns += np.array([res.rewards.get(v, 0.0) if tick.alive[i] else 0.0
                             for i, v in enumerate(vids)])
        ticks += 1
        info, obs = res.info, res.observations
        if bool(info.episode_done) or all(obs[v].done for v in vids):
            break
    env.close()
    return {"returns": [float(r) for r in returns], "risks": [float(r) for r in risks],
            "team_risk": team_risk, "ticks": ticks,
            "statuses": [int(obs[v].status) for v in vids]}


def test_batch_one_is_the_episode_run_alone(model: UniversalPolicy) -> None:
    runner = _runner(model, 1)
    try:
        got = _json(runner.run([EpisodeTask(5), EpisodeTask(6)], _ALL))
    finally:
        runner.close()
    for seed, e in zip((5, 6), got):
        want = _alone(model, seed, runner.attack)
        assert {k: e[k] for k in want} == want
        assert e["seed"] == seed


@pytest.mark.parametrize("loss", ["intent", "kl"])  # kl: with its seeded random start
def test_a_batched_episode_depends_on_its_seed_and_the_batch_only(model: UniversalPolicy,
                                                                  loss: str) -> None:
    runner = _runner(model, 3, loss)
    done: list[int] = []
    try:
        five = _json(runner.run([EpisodeTask(s) for s in range(5)], _ALL, deviation=True,
                                on_done=lambda e: done.append(e.seed)))
        # another set in flight, another order, fewer tasks than slots: the same bits
        two = _json(runner.run([EpisodeTask(4), EpisodeTask(1)], _ALL, deviation=True))
    finally:
        runner.close()
    assert [e["seed"] for e in five] == list(range(5))  # returned in the order of the tasks
    assert sorted(done) == list(range(5))
    assert two == [five[4], five[1]]
    assert all(e["ticks"] == _TICKS for e in five)
    assert all(np.asarray(e["deviation"]).shape == (_TICKS, 3, 2) for e in five)
    assert len({json.dumps(e["returns"]) for e in five}) == 5  # five different episodes


def test_batched_and_one_at_a_time_agree_on_outcomes(model: UniversalPolicy) -> None:
    one, three = _runner(model, 1), _runner(model, 3)
    try:
        a = _json(one.run([EpisodeTask(s) for s in range(3)], _ALL))
        b = _json(three.run([EpisodeTask(s) for s in range(3)], _ALL))
    finally:
        one.close()
        three.close()
    assert [e["statuses"] for e in a] == [e["statuses"] for e in b]
    for x, y in zip(a, b):  # the kernels' order differs in the last bits only
        assert np.allclose(x["returns"], y["returns"], atol=0.05)


def test_a_bad_batch_is_refused(model: UniversalPolicy, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(TrainerError, match="batch must be >= 1"):
        _runner(model, 0)
    ck = tmp_path / "a.pt"
    save_checkpoint(ck, model, method="init")
    with pytest.raises(SystemExit) as exc:
        main(["--checkpoints", str(ck), "--batch", "0", "--out", str(tmp_path / "r")])
    assert exc.value.code == 2
    assert "--batch" in capsys.readouterr().err


def test_records_are_keyed_by_the_batch(model: UniversalPolicy, tmp_path: Path) -> None:
    ck = tmp_path / "a.pt"
    save_checkpoint(ck, model, method="init")
    out = tmp_path / "r"
    common = ["--checkpoints", str(ck), "--episodes", "3", "--max-ticks", "6", "--iterations",
              "2", "--conditions", "none,all", "--no-progress", "--threads", "1", "--out",
              str(out)]
    assert main([*common, "--batch", "1"]) == 0
    assert main([*common, "--resume", "--batch", "2"]) == 0
    entries = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(entries) == 12  # batch 2 reused none of batch 1's six episodes
    assert [("batch" in e["settings"]) for e in entries] == [False] * 6 + [True] * 6
    assert {e["settings"].get("batch") for e in entries[6:]} == {2}
    assert json.loads((out / "results.json").read_text())["config"]["batch"] == 2
    assert main([*common, "--resume", "--batch", "2"]) == 0  # all read back now
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 12
    assert main([*common, "--resume"]) == 0  # the default, 8: a batch of its own
    entries = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(entries) == 18 and {e["settings"].get("batch") for e in entries[12:]} == {8}
