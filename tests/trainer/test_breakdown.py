"""``trainer.breakdown``: evaluation episodes split by the junction geometry their seed drew."""

from __future__ import annotations

import csv
import gzip
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim_node.core.env import drawn_geometry
from trainer.reporting.breakdown import breakdown, main

SETTINGS = {"scenario": "S1", "eps": 0.1, "iterations": 20, "variant": "projected",
            "loss": "intent", "max_ticks": None}


def _entry(seed: int, success: list[bool], reward: float, condition: str = "none",
           label: str = "A", ckpt: str = "c1") -> dict:
    return {"checkpoint_id": ckpt, "label": label, "condition": condition,
            "settings": SETTINGS,
            "episode": {"seed": seed, "success": success, "returns": [0.0] * 3,
                        "risks": [0.0] * 3, "team_reward": reward, "team_risk": 0.0,
                        "ticks": 10, "statuses": [1 if s else 2 for s in success]}}


def _seeds_by_geometry(first: int, count: int) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {0: [], 1: []}
    for seed in range(first, first + count):
        out[drawn_geometry(seed, "S1")].append(seed)
    return out


def test_rows_split_success_and_reward_by_the_drawn_geometry() -> None:
    seeds = _seeds_by_geometry(1000, 10)
    assert seeds[0] and seeds[1]
    # geometry 0: agent 2 always fails; geometry 1: every agent succeeds
    entries = [_entry(s, [True, False, True], 10.0) for s in seeds[0]]
    entries += [_entry(s, [True, True, True], 30.0) for s in seeds[1]]
    entries.append(_entry(999, [False] * 3, -50.0))  # outside the seed block
    entries.append(_entry(1001, [False] * 3, -50.0, condition="all"))
    rows = breakdown(entries, first_seed=1000, episodes=10, conditions=["none"])
    by_geometry = {r["geometry"]: r for r in rows}
    assert [r["geometry"] for r in rows] == [0, 1, "all"]
    assert by_geometry[0]["episodes"] == len(seeds[0])
    assert by_geometry[0]["success"] == [1.0, 0.0, 1.0]
    assert by_geometry[1]["success"] == [1.0, 1.0, 1.0]
    assert by_geometry[0]["team_reward"] == 10.0 and by_geometry[1]["team_reward"] == 30.0
    n0, n1 = len(seeds[0]), len(seeds[1])
    assert by_geometry["all"]["episodes"] == 10
    assert by_geometry["all"]["success"][1] == round(n1 / 10, 3)
    assert by_geometry["all"]["team_reward"] == round((10.0 * n0 + 30.0 * n1) / 10, 2)
    # without a seed block the out-of-block episode counts; other labels are separate groups
    # the same episode read from two sources (a folder and the archive) counts once
    assert breakdown(entries + entries, first_seed=1000, episodes=10,
                     conditions=["none"]) == rows
    everything = breakdown(entries + [_entry(1000, [True] * 3, 1.0, label="B", ckpt="c2")])
    groups = {(r["label"], r["condition"]) for r in everything}
    assert groups == {("A", "none"), ("A", "all"), ("B", "none")}
    assert next(r for r in everything if r["label"] == "A" and r["condition"] == "none"
                and r["geometry"] == "all")["episodes"] == 11


def test_cli_reads_an_archive_prints_the_table_and_writes_csv(tmp_path: Path,
                                                              capsys) -> None:
    seeds = _seeds_by_geometry(1000, 6)
    lines = [_entry(s, [True, s in seeds[1], True], 5.0) for s in range(1000, 1006)]
    archive = tmp_path / "eps.jsonl.gz"
    with gzip.open(archive, "wt") as fh:
        fh.writelines(json.dumps(e) + "\n" for e in lines)
    assert main([str(archive), "--seed", "1000", "--episodes", "6",
                 "--csv", str(tmp_path / "out.csv")]) == 0
    out = capsys.readouterr().out
    assert "| A | c1 | none | projected eps 0.1 | 1 |" in out
    assert "1.00 / 1.00 / 1.00" in out and "1.00 / 0.00 / 1.00" in out
    with open(tmp_path / "out.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["geometry"] for r in rows] == ["0", "1", "all"]
    assert rows[2]["success_agent2"] == str(round(len(seeds[1]) / 6, 3))


@pytest.mark.parametrize("argv,message", [
    (["missing_folder"], "missing_folder: no such episode record"),
    (["{archive}", "--episodes", "5"], "--episodes needs --seed"),
    (["{archive}", "--seed", "5000"], "no episode of the sources matches"),
    (["{archive}", "--episodes", "0", "--seed", "1"], "--episodes"),
])
def test_bad_arguments_stop_with_one_line(tmp_path: Path, argv: list[str], message: str) -> None:
    archive = tmp_path / "episodes.jsonl"
    archive.write_text(json.dumps(_entry(1000, [True] * 3, 1.0)) + "\n")
    argv = [a.replace("{archive}", str(tmp_path)) for a in argv]
    proc = subprocess.run([sys.executable, "-m", "trainer.breakdown", *argv],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode != 0
    assert message in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
