"""trainer.reporting.aggregate: mean and spread over training seeds of trainer.evaluate outputs."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import Any

import pytest

from trainer.reporting.aggregate import main

pytest.importorskip("matplotlib")

_CONFIG = {"scenario": "S1", "episodes": 2, "seed": 1000, "eps": 0.1, "iterations": 20,
           "variant": "projected", "loss": "intent", "max_ticks": None,
           "conditions": ["none", "all"]}


def _cond(success: list[float], team: list[float], deviation: bool) -> dict[str, Any]:
    episodes = [{"seed": 1000 + i, "team_reward": r} for i, r in enumerate(team)]
    if deviation:
        episodes[0]["deviation"] = [[[0.1, 0.2], [0.3, None], [0.0, 0.0]]]
    return {"summary": {"success_rate": success, "return": [10.0, 20.0, 30.0],
                        "risk": [-1.0, -2.0, -3.0], "team_reward_mean": sum(team) / len(team),
                        "team_risk_mean": -6.0, "team_rewards": team},
            "episodes": episodes}


def _results(folder: Path, methods: dict[str, tuple[str, list[float]]],
             **config: Any) -> Path:
    folder.mkdir(parents=True)
    data = {"config": {**_CONFIG, **config}, "source": "in-process", "methods": {
        label: {"checkpoint": f"{label}.pt", "checkpoint_id": cid, "method": label,
                "conditions": {"none": _cond([1.0, 1.0, 1.0], [300.0, 310.0], False),
                               "all": _cond(success, [100.0, 200.0], True)}}
        for label, (cid, success) in methods.items()}}
    (folder / "results.json").write_text(json.dumps(data))
    return folder


def _rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def test_mean_and_sample_sd_over_seeds(tmp_path: Path) -> None:
    a = _results(tmp_path / "s0", {"MAPPO": ("m0", [0.6, 0.3, 1.0]),
                                   "R-CCMARL": ("r0", [1.0, 0.5, 1.0])})
    b = _results(tmp_path / "s1", {"MAPPO": ("m1", [0.4, 0.1, 0.8]),
                                   "R-CCMARL": ("r1", [0.8, 0.7, 1.0])})
    c = _results(tmp_path / "s2", {"R-CCMARL": ("r2", [0.9, 0.6, 1.0])})
    out = tmp_path / "agg"
    assert main(["--results", str(a), str(b), str(c), "--out", str(out)]) == 0
    agg = json.loads((out / "seeds.json").read_text())
    rcc = agg["methods"]["R-CCMARL"]
    assert rcc["seeds"] == 3 and agg["methods"]["MAPPO"]["seeds"] == 2
    succ = rcc["conditions"]["all"]["success_rate"]
    assert succ["mean"] == pytest.approx([0.9, 0.6, 1.0])
    assert succ["sd"] == pytest.approx([0.1, 0.1, 0.0])  # sample sd (n - 1)
    mappo = _rows(out / "table_attacks.csv")[1]
    assert mappo[:3] == ["MAPPO (n=2)", "Success rate", "0.50 ± 0.14"]
    assert mappo[3:5] == ["0.20 ± 0.14", "0.90 ± 0.14"]
    team = _rows(out / "table_team.csv")
    assert team[1] == ["MAPPO (n=2)", "No attack", "305.00 ± 0.00", "-6.00 ± 0.00"]
    dev = rcc["conditions"]["all"]["deviation_first_episode"]
    assert dev == [[[pytest.approx(0.1), pytest.approx(0.2)], [pytest.approx(0.3), None],
                    [0.0, 0.0]]]
    for fig in ("fig_team_reward.png", "fig_team_risk.png",
                "fig_action_deviation_R-CCMARL.png"):
        assert (out / fig).stat().st_size > 1000


def test_a_method_with_one_seed_gets_its_mean_without_a_spread(tmp_path: Path) -> None:
    # The sd of one seed is undefined: its cells print the mean alone, the others mean ± sd.
    a = _results(tmp_path / "s0", {"ERNIE": ("e0", [0.2, 0.4, 0.6]),
                                   "R-CCMARL": ("r0", [1.0, 0.5, 1.0])})
    b = _results(tmp_path / "s1", {"R-CCMARL": ("r1", [0.8, 0.7, 1.0])})
    out = tmp_path / "agg"
    assert main(["--results", str(a), str(b), "--out", str(out)]) == 0
    rows = {r[0]: r for r in _rows(out / "table_attacks.csv")[1:] if r[1] == "Success rate"}
    assert rows["ERNIE (n=1)"][2:5] == ["0.20", "0.40", "0.60"]
    assert rows["R-CCMARL (n=2)"][2:5] == ["0.90 ± 0.14", "0.60 ± 0.14", "1.00 ± 0.00"]
    team = {(r[0], r[1]): r[2:] for r in _rows(out / "table_team.csv")[1:]}
    assert team[("ERNIE (n=1)", "No attack")] == ["305.00", "-6.00"]
    assert team[("R-CCMARL (n=2)", "No attack")] == ["305.00 ± 0.00", "-6.00 ± 0.00"]


@pytest.mark.parametrize("bad", ["protocol", "same_checkpoint", "missing", "damaged"])
def test_folders_that_cannot_be_seeds_are_refused(bad: str, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    a = _results(tmp_path / "s0", {"MAPPO": ("m0", [0.6, 0.3, 1.0])})
    if bad == "protocol":
        b = _results(tmp_path / "s1", {"MAPPO": ("m1", [0.6, 0.3, 1.0])}, eps=0.05)
        match = r"s1 was evaluated with another protocol than .*s0 \(differs in eps"
    elif bad == "same_checkpoint":
        b = _results(tmp_path / "s1", {"MAPPO": ("m0", [0.6, 0.3, 1.0])})
        match = "label 'MAPPO' is the same checkpoint \\(m0\\) in"
    elif bad == "missing":
        b = tmp_path / "nothing"
        match = "nothing: no results.json"
    else:
        b = tmp_path / "s1"
        b.mkdir()
        (b / "results.json").write_text('{"config": ')
        match = "results.json is damaged or not a trainer.evaluate results.json"
    status = main(["--results", str(a), str(b), "--out", str(tmp_path / "agg")])
    assert status == 2
    err = capsys.readouterr().err
    assert re.search(match, err) and "Traceback" not in err
    assert not (tmp_path / "agg").exists()
