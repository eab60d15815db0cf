"""trainer.reporting.verdicts: the comparison rule over evaluation folders (one per seed)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from trainer.reporting.verdicts import episode_matrix, main, verdicts

CONFIG = {"scenario": "S1", "episodes": 4, "seed": 30000, "eps": 0.1, "iterations": 20,
          "variant": "projected", "loss": "intent", "max_ticks": None,
          "conditions": ["none", "all"]}


def _episodes(rewards: list[float], seeds: list[int]) -> list[dict]:
    return [{"seed": s, "team_reward": r, "team_risk": -r / 100.0,
             "success": [r > 100, True, r > 200]} for s, r in zip(seeds, rewards)]


def _folder(tmp: Path, k: int, shift_all: float, seeds: list[int] | None = None) -> Path:
    """Training seed k: method A is B plus ``shift_all`` under attack on all, equal clean."""
    seeds = seeds or [30000, 30001, 30002, 30003]
    rng = np.random.default_rng(k)
    base = {c: [float(x) for x in rng.uniform(50, 250, size=len(seeds))] for c in ("none", "all")}
    methods = {}
    for label, shift in (("A", shift_all), ("B", 0.0)):
        conds = {c: {"episodes": _episodes([r + (shift if c == "all" else 0.0) for r in base[c]],
                                           seeds)} for c in base}
        methods[label] = {"checkpoint_id": f"{label}{k}", "conditions": conds}
    folder = tmp / f"seed{k}"
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps({"config": CONFIG, "methods": methods}))
    return folder


def test_a_clear_gain_is_a_verdict_and_no_gain_is_not_distinguishable(tmp_path: Path) -> None:
    folders = [_folder(tmp_path, k, shift_all=30.0) for k in range(3)]
    out = tmp_path / "v"
    assert main(["--results", *map(str, folders), "--pairs", "A:B", "--metrics",
                 "team_reward,success", "--out", str(out)]) == 0
    rows = {(r["condition"], r["metric"]): r
            for r in json.loads((out / "verdicts.json").read_text())["rows"]}
    gain = rows[("all", "team_reward")]
    assert gain["difference"] == pytest.approx(30.0) and gain["low"] > 0
    assert gain["verdict"] == "A ahead" and (gain["seeds"], gain["episodes"]) == (3, 4)
    same = rows[("none", "team_reward")]
    assert same["difference"] == 0.0 and same["verdict"] == "not distinguishable"
    table = list(csv.reader(open(out / "table_verdicts.csv")))
    assert table[0][:4] == ["A", "B", "Condition", "Metric"] and len(table) == 1 + 4
    assert "Attack on all" in (out / "table_verdicts.md").read_text()


def test_the_pairing_is_by_episode_seed_and_other_episodes_are_refused(tmp_path: Path) -> None:
    folders = [_folder(tmp_path, 0, 5.0), _folder(tmp_path, 1, 5.0, seeds=[1, 2, 3, 4])]
    from trainer.errors import TrainerError
    from trainer.reporting.aggregate import load_results

    results = [load_results(f) for f in folders]
    with pytest.raises(TrainerError, match="other episode seeds"):
        verdicts(results, ["s0", "s1"], [("A", "B")], ["team_reward"])
    matrix, seeds = episode_matrix(results[:1], ["s0"], "A", "all", "success")
    assert matrix.shape == (1, 4) and seeds == [30000, 30001, 30002, 30003]


@pytest.mark.parametrize("args,expect", [
    (["--pairs", "A"], "a pair is A:B"),
    (["--pairs", "A:C"], "has no method 'C'"),
    (["--pairs", "A:B", "--metrics", "speed"], "unknown metric(s) ['speed']"),
    (["--pairs", "A:B", "--conditions", "agent1"], "conditions ['agent1'] are not in every"),
])
def test_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                               args: list[str], expect: str) -> None:
    folder = _folder(tmp_path, 0, 1.0)
    try:
        status = main(["--results", str(folder), *args, "--out", str(tmp_path / "o")])
    except SystemExit as exc:
        status = exc.code
    assert status == 2
    assert expect in capsys.readouterr().err


def test_effects_compare_each_method_with_its_own_baseline_condition(tmp_path: Path) -> None:
    """In every folder A's "all" episodes are B's plus 30 and their "none" episodes equal, so
    A's effect of "all" against "none" is B's plus 30."""
    folders = [_folder(tmp_path, k, shift_all=30.0) for k in range(3)]
    out = tmp_path / "e"
    assert main(["--results", *map(str, folders), "--effects-of", "none", "--metrics",
                 "team_reward", "--out", str(out)]) == 0
    rows = {r["label"]: r for r in json.loads((out / "effects.json").read_text())["rows"]}
    assert set(rows) == {"A", "B"} and all(r["condition"] == "all" for r in rows.values())
    assert rows["A"]["difference"] == pytest.approx(rows["B"]["difference"] + 30.0)
    for r in rows.values():
        assert r["low"] <= r["difference"] <= r["high"] and (r["seeds"], r["episodes"]) == (3, 4)
        assert r["verdict"] in ("all higher", "none higher", "not distinguishable")
    assert not (out / "verdicts.json").exists()
    assert "| A | Attack on all | team_reward |" in (out / "table_effects.md").read_text()
    assert main(["--results", *map(str, folders), "--effects-of", "agent1", "--out",
                 str(tmp_path / "bad")]) == 2


def test_verdicts_need_pairs_or_effects(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--results", str(_folder(tmp_path, 0, 1.0)), "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    assert "give --pairs A:B ..., --effects-of BASELINE or both" in capsys.readouterr().err
