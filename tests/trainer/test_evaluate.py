"""trainer.reporting.evaluate: tables, figures and results.json; seeded reproducibility; bad
input."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from test_ppo import TINY_MODEL

from agent_node.checkpoint import save_checkpoint
from agent_node.model import ModelConfig, UniversalPolicy
from trainer.reporting.evaluate import PAPER_CONDITIONS as CONDITIONS
from trainer.reporting.evaluate import attack_caption, main

pytest.importorskip("pybullet")
pytest.importorskip("matplotlib")

#: Small model so the test stays fast on 2 loaded cores (the default one works the same).
_FAST = ["--episodes", "2", "--max-ticks", "15", "--iterations", "2", "--no-progress",
         "--threads", "1"]


def _ckpt(path: Path, seed: int, config: ModelConfig = TINY_MODEL) -> str:
    torch.manual_seed(seed)
    save_checkpoint(path, UniversalPolicy(config), method="init", extra={"seed": seed})
    return str(path)


def listening_checkpoint(path: Path) -> Path:
    """A tiny policy that listens to its neighbours (its gamma1 starts at 0 otherwise)."""
    torch.manual_seed(3)
    model = UniversalPolicy(TINY_MODEL)
    with torch.no_grad():
        model.attention1.gamma.fill_(1.0)
    save_checkpoint(path, model, method="init", extra={"seed": 3})
    return path


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    d = tmp_path_factory.mktemp("ck")
    return [_ckpt(d / "a.pt", 1), _ckpt(d / "b.pt", 2)]


@pytest.fixture(scope="module")
def full_run(ckpts: list[str], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ev") / "r"
    assert main(["--checkpoints", *ckpts, "--labels", "MAPPO", "R-CCMARL", *_FAST,
                 "--out", str(out)]) == 0
    return out


def _rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def test_every_table_and_figure(full_run: Path) -> None:
    for name in ("table_normal", "table_attacks", "table_team"):
        assert (full_run / f"{name}.md").read_text().count("|") > 10
    normal = _rows(full_run / "table_normal.csv")
    assert normal[0] == ["Method", "Metrics", "Agent 1", "Agent 2", "Agent 3"]
    assert len(normal) == 1 + 2 * 3  # methods x (success, return, risk)
    assert [r[0] for r in normal[1:] if r[0]] == ["MAPPO", "R-CCMARL"]
    attacks = _rows(full_run / "table_attacks.csv")
    assert len(attacks[0]) == 2 + 4 * 3 and len(attacks) == 1 + 2 * 3
    team = _rows(full_run / "table_team.csv")
    assert len(team) == 1 + 2 * len(CONDITIONS)
    for fig in ("fig_team_reward.png", "fig_team_risk.png", "fig_action_deviation_MAPPO.png",
                "fig_action_deviation_R-CCMARL.png"):
        assert (full_run / fig).stat().st_size > 1000
    res = json.loads((full_run / "results.json").read_text())
    assert res["config"]["iterations"] == 2 and res["seeds"] == [0, 1]
    cond = res["methods"]["MAPPO"]["conditions"]
    assert set(cond) == set(CONDITIONS)
    for c in CONDITIONS:
        eps = cond[c]["episodes"]
        assert [e["seed"] for e in eps] == [0, 1]
        assert len(cond[c]["summary"]["team_rewards"]) == 2
        for e in eps:
            assert all(r <= 0 for r in e["risks"]) and e["team_risk"] <= 0
            assert e["team_reward"] == pytest.approx(sum(e["returns"]))
    dev = cond["all"]["episodes"][0]["deviation"]
    assert len(dev) == cond["all"]["episodes"][0]["ticks"] and len(dev[0]) == 3
    assert any(x is not None and x > 0 for t in dev for a in t for x in a)
    assert "deviation" not in cond["none"]["episodes"][0]


def test_same_seeds_same_numbers(ckpts: list[str], full_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "again"
    assert main(["--checkpoints", ckpts[0], "--labels", "MAPPO", *_FAST,
                 "--conditions", "none,all", "--out", str(out)]) == 0
    first = json.loads((full_run / "results.json").read_text())["methods"]["MAPPO"]
    again = json.loads((out / "results.json").read_text())["methods"]["MAPPO"]
    for c in ("none", "all"):
        assert again["conditions"][c] == first["conditions"][c]
    assert len(_rows(out / "table_attacks.csv")[0]) == 2 + 3  # only "all" besides "none"


@pytest.mark.parametrize("bad", ["unknown", "other_shape", "missing", "none_given"])
def test_bad_input_is_a_clear_error(bad: str, ckpts: list[str], tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    args = ["--checkpoints", ckpts[0], *_FAST, "--out", str(tmp_path / "x")]
    if bad == "unknown":
        args += ["--conditions", "none,agent7"]
        match = "unknown condition.*agent7"
    elif bad == "other_shape":
        other = _ckpt(tmp_path / "wide.pt", 0, ModelConfig(feature_dim=32))
        args[1:2] = [ckpts[0], other]
        match = "wide.pt has another network shape than .*a.pt"
    elif bad == "missing":
        args[1] = str(tmp_path / "nope.pt")
        match = "nope.pt: no such file"
    else:
        args = args[2:]
        match = "give --checkpoints or --bags"
    # one line and status 2 (argparse's usage errors exit 2 as well), never a traceback
    try:
        status = main(args)
    except SystemExit as exc:
        status = exc.code
    assert status == 2
    assert re.search(match, capsys.readouterr().err)
    assert not (tmp_path / "x" / "results.json").exists()


def test_metrics_from_bags(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from test_ppo import tiny_config

    from trainer.rollout.collector import Collector, write_bag

    torch.manual_seed(0)
    collector = Collector(UniversalPolicy(TINY_MODEL), tiny_config("mappo", max_ticks=6))
    try:
        episodes, _ = collector.collect(2)
    finally:
        collector.close()
    write_bag(tmp_path / "bag", episodes)
    out = tmp_path / "out"
    assert main(["--bags", str(tmp_path / "bag"), "--labels", "X", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    got = res["methods"]["X"]["conditions"]["none"]["episodes"]
    assert [e["returns"] for e in got] == [
        pytest.approx(ep.rewards.sum(axis=0).tolist(), abs=1e-5) for ep in episodes]
    assert len(_rows(out / "table_normal.csv")) == 1 + 3
    assert main(["--bags", str(tmp_path / "nope"), "--out", str(tmp_path / "o2")]) == 2
    assert "nope: no such bag" in capsys.readouterr().err


def test_resume_reads_recorded_episodes_back(ckpts: list[str], full_run: Path,
                                             tmp_path: Path) -> None:
    out = tmp_path / "chunked"
    base = ["--checkpoints", ckpts[0], "--labels", "MAPPO", *_FAST[2:], "--conditions",
            "none,all", "--out", str(out)]
    assert main([*base, "--episodes", "1"]) == 0
    record = out / "episodes.jsonl"
    assert len(record.read_text().splitlines()) == 2  # one episode per condition
    # Without --resume the folder is refused; with it, episode 0 is read back and 1 is run.
    assert main([*base, "--episodes", "2"]) == 2
    assert main([*base, "--episodes", "2", "--resume"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["reused_episodes"] == 2
    assert set(res["seconds_per_episode"]) == {"MAPPO/none", "MAPPO/all"}  # episode 1 ran
    assert len(record.read_text().splitlines()) == 4
    first = json.loads((full_run / "results.json").read_text())["methods"]["MAPPO"]
    for c in ("none", "all"):  # the same numbers as one uninterrupted run
        assert res["methods"]["MAPPO"]["conditions"][c] == first["conditions"][c]
    # Other attack settings are other episodes: nothing is reused.
    assert main([*base, "--episodes", "1", "--resume", "--eps", "0.05"]) == 0
    assert json.loads((out / "results.json").read_text())["reused_episodes"] == 0


def test_a_partial_last_line_is_dropped_and_a_damaged_one_named(
        ckpts: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str],
        caplog: pytest.LogCaptureFixture) -> None:
    out = tmp_path / "killed"
    base = ["--checkpoints", ckpts[0], *_FAST[2:], "--episodes", "1", "--conditions", "none",
            "--out", str(out)]
    assert main(base) == 0
    record = out / "episodes.jsonl"
    whole = record.read_text()
    record.write_text(whole + whole[: len(whole) // 2])  # a run killed mid-line
    assert main([*base, "--resume"]) == 0
    assert record.read_text() == whole  # the partial line was cut, the episode reused
    assert json.loads((out / "results.json").read_text())["reused_episodes"] == 1
    assert "dropped a partial last line" in caplog.text
    record.write_text("not json\n" + whole)
    assert main([*base, "--resume"]) == 2
    assert re.search(r"episodes.jsonl is damaged at line 1", capsys.readouterr().err)


def test_reuse_reads_other_folders_and_packed_archives(ckpts: list[str], full_run: Path,
                                                       tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    from trainer.reporting.pack_episodes import main as pack_main

    base = ["--checkpoints", ckpts[0], "--labels", "MAPPO", *_FAST[2:], "--conditions",
            "none,all"]
    first = tmp_path / "ten"
    assert main([*base, "--episodes", "1", "--out", str(first)]) == 0
    # A fresh folder that starts from another one's episodes: episode 0 read back, 1 run.
    grown = tmp_path / "fifty"
    assert main([*base, "--episodes", "2", "--out", str(grown), "--reuse", str(first)]) == 0
    res = json.loads((grown / "results.json").read_text())
    assert res["reused_episodes"] == 2
    assert set(res["seconds_per_episode"]) == {"MAPPO/none", "MAPPO/all"}
    lines = (grown / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 4 and {json.loads(x)["label"] for x in lines} == {"MAPPO"}
    whole = json.loads((full_run / "results.json").read_text())["methods"]["MAPPO"]
    for c in ("none", "all"):
        assert res["methods"]["MAPPO"]["conditions"][c] == whole["conditions"][c]
    # Packed into one archive (twice: duplicates dropped, the same bytes), then read back.
    archive = tmp_path / "docs" / "S1.jsonl.gz"
    assert pack_main([str(first), str(grown), "--out", str(archive)]) == 0
    assert "4 episodes (2 duplicate lines dropped)" in capsys.readouterr().out
    packed = archive.read_bytes()
    assert pack_main([str(grown), "--out", str(archive)]) == 0
    assert archive.read_bytes() == packed
    again = tmp_path / "fresh_machine"
    assert main([*base, "--episodes", "2", "--out", str(again), "--reuse", str(archive)]) == 0
    res = json.loads((again / "results.json").read_text())
    assert res["reused_episodes"] == 4 and res["seconds_per_episode"] == {}  # nothing ran
    for c in ("none", "all"):
        got, want = res["methods"]["MAPPO"]["conditions"][c], whole["conditions"][c]
        assert got["summary"] == want["summary"]
        assert len(got["episodes"]) == len(want["episodes"]) == 2
        for g, w in zip(got["episodes"], want["episodes"]):
            assert {k: v for k, v in g.items() if k != "deviation"} == \
                {k: v for k, v in w.items() if k != "deviation"}
            if c == "all":  # Fig. 8's deviations, rounded to 3 decimals in the archive
                assert len(g["deviation"]) == len(w["deviation"]) > 0
                assert all(x is None or abs(x - y) <= 5e-4 for ta, tb in
                           zip(g["deviation"], w["deviation"]) for a, b in zip(ta, tb)
                           for x, y in zip(a, b))
    # A missing source and a damaged archive are named, before any episode runs.
    assert main([*base, "--out", str(tmp_path / "x1"), "--reuse", str(tmp_path / "nope")]) == 2
    assert "nope: no such episode record" in capsys.readouterr().err
    bad = tmp_path / "bad.jsonl.gz"
    bad.write_bytes(packed[: len(packed) // 2])
    assert main([*base, "--out", str(tmp_path / "x2"), "--reuse", str(bad)]) == 2
    assert re.search(r"episode archive .*bad.jsonl.gz is damaged", capsys.readouterr().err)
    assert pack_main([str(first), "--out", str(tmp_path / "a.zip")]) == 2
    assert "must end in .jsonl.gz" in capsys.readouterr().err


def test_v2v_conditions_attack_the_channel_and_key_their_records(tmp_path: Path) -> None:
    ck = listening_checkpoint(tmp_path / "listens.pt")
    out = tmp_path / "v2v"
    base = ["--checkpoints", str(ck), "--labels", "M", *_FAST[2:], "--episodes", "1",
            "--spread-episodes", "1", "--out", str(out)]
    conds = "none,v2v1,v2v_all,camera_v2v_all"
    assert main([*base, "--conditions", conds]) == 0
    res = json.loads((out / "results.json").read_text())
    m = res["methods"]["M"]
    assert m["v2v_spread"]["episodes"] == 1 and m["v2v_spread"]["seed"] == 40000
    assert len(m["v2v_spread"]["spread"]) == TINY_MODEL.feature_dim
    for c in ("v2v_all", "camera_v2v_all"):
        dev = m["conditions"][c]["episodes"][0]["deviation"]
        assert any(x is not None and x > 0 for t in dev for a in t for x in a), c
    assert "deviation" not in m["conditions"]["v2v1"]["episodes"][0]
    assert "V2V attack on all features" in (out / "table_team.md").read_text()
    # another V2V budget: the V2V episodes run again, the camera-only one is read back
    assert main([*base, "--conditions", conds, "--resume", "--v2v-eps", "0.25"]) == 0
    assert json.loads((out / "results.json").read_text())["reused_episodes"] == 1
    assert main([*base, "--conditions", conds, "--resume", "--v2v-eps", "0.25"]) == 0
    assert json.loads((out / "results.json").read_text())["reused_episodes"] == 4


def test_message_conditions_withhold_features_and_key_their_records(tmp_path: Path) -> None:
    """drop_all with a tiny probability is the clean episode, with probability 1 it is
    silent_all, and withholding every message changes what a listening policy does; drop_all's
    records are keyed by --drop-p, silent_all's are not."""
    ck = listening_checkpoint(tmp_path / "listens.pt")
    base = ["--checkpoints", str(ck), "--labels", "M", *_FAST[2:], "--episodes", "2",
            "--max-ticks", "40", "--conditions", "none,drop_all,silent_all"]

    def run(out: str, *extra: str) -> tuple[dict, Path]:
        assert main([*base, *extra, "--out", str(tmp_path / out)]) == 0
        res = json.loads((tmp_path / out / "results.json").read_text())
        return res["methods"]["M"]["conditions"], tmp_path / out

    def outcome(cond: dict) -> list[tuple]:
        return [(e["ticks"], e["statuses"], e["team_reward"]) for e in cond["episodes"]]

    rare, _ = run("rare", "--drop-p", "1e-12")
    assert outcome(rare["drop_all"]) == outcome(rare["none"])
    assert outcome(rare["silent_all"]) != outcome(rare["none"])
    every, out = run("every", "--drop-p", "1")
    assert outcome(every["drop_all"]) == outcome(every["silent_all"]) == outcome(
        rare["silent_all"])
    assert "Features messages withheld" in (out / "table_team.md").read_text()
    entries = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    keyed = {e["condition"]: e["settings"] for e in entries}
    assert keyed["drop_all"]["drop_p"] == 1.0
    assert "drop_p" not in keyed["silent_all"] and "drop_p" not in keyed["none"]


def test_lost_messages_depend_on_the_episode_tick_and_probability_only() -> None:
    from trainer.reporting.episodes import lost_messages

    assert lost_messages(7, 3, 3, (0, 1, 2), 1.0).tolist() == [True, True, True]
    assert lost_messages(7, 3, 3, (1,), 1.0).tolist() == [False, True, False]
    assert lost_messages(7, 3, 2, (1, 2), 1.0).tolist() == [False, True]  # 2 agents left
    draws = np.array([lost_messages(7, t, 3, (0, 1, 2), 0.3) for t in range(2000)])
    assert 0.27 < draws.mean() < 0.33
    again = np.array([lost_messages(7, t, 3, (0, 1, 2), 0.3) for t in range(2000)])
    assert (draws == again).all()
    other = np.array([lost_messages(8, t, 3, (0, 1, 2), 0.3) for t in range(2000)])
    assert (draws != other).any()
    # a sender left out keeps its messages, the others' draws stay as they were
    part = np.array([lost_messages(7, t, 3, (0, 2), 0.3) for t in range(2000)])
    assert not part[:, 1].any() and (part[:, [0, 2]] == draws[:, [0, 2]]).all()


def test_bad_drop_probability_stops_at_start(ckpts: list[str], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--checkpoints", ckpts[0], *_FAST, "--conditions", "drop_all", "--drop-p",
                 "0", "--out", str(tmp_path / "x")]) == 2
    assert "--drop-p must be in (0, 1], got 0.0" in capsys.readouterr().err


def test_bad_v2v_settings_stop_at_start(ckpts: list[str], tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    args = ["--checkpoints", ckpts[0], *_FAST, "--conditions", "v2v1", "--out",
            str(tmp_path / "x")]
    assert main([*args, "--v2v-eps", "-1"]) == 2
    assert "bad V2V attack settings: v2v eps must be" in capsys.readouterr().err


def test_the_random_start_is_settable_and_keys_the_records(ckpts: list[str],
                                                           tmp_path: Path) -> None:
    out = tmp_path / "rs"
    base = ["--checkpoints", ckpts[0], "--labels", "M", *_FAST[2:], "--episodes", "1",
            "--conditions", "none,all", "--loss", "kl", "--out", str(out)]
    assert main(base) == 0
    record = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert all("random_start" not in r["settings"] for r in record)  # the loss's default
    assert main([*base, "--resume", "--random-start", "0.1"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["config"]["random_start"] == 0.1 and res["reused_episodes"] == 0
    wide = res["methods"]["M"]["conditions"]["all"]["episodes"][0]
    assert main([*base[:-2], "--out", str(tmp_path / "rs2"), "--random-start", "0.1"]) == 0
    again = json.loads((tmp_path / "rs2" / "results.json").read_text())
    assert again["methods"]["M"]["conditions"]["all"]["episodes"][0] == wide  # seeded
    assert main([*base[:-2], "--out", str(tmp_path / "rs3"), "--random-start", "-1"]) == 2


def test_a_random_start_episode_is_keyed_by_the_seed_its_start_was_drawn_from(
        ckpts: list[str], tmp_path: Path) -> None:
    """The random start is one draw from --seed, so env seed 1 run as the second episode of
    --seed 0 is not env seed 1 run first: a resumed run must not read one back as the other
    (found on 2026-12-25, when a run split by --seed gave other episodes than the whole run)."""
    out = tmp_path / "split"
    base = ["--checkpoints", ckpts[0], "--labels", "M", *_FAST[2:], "--conditions", "all",
            "--loss", "kl", "--random-start", "0.1", "--out", str(out)]
    assert main([*base, "--episodes", "2", "--seed", "0"]) == 0
    record = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert {r["settings"]["attack_seed"] for r in record} == {0}
    assert main([*base, "--episodes", "1", "--seed", "1", "--resume"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["reused_episodes"] == 0, "the episode of another start was read back"
    # an attack without a random start does not depend on --seed: nothing more in its key
    plain = tmp_path / "plain"
    assert main(["--checkpoints", ckpts[0], "--labels", "M", *_FAST[2:], "--conditions", "all",
                 "--episodes", "1", "--out", str(plain)]) == 0
    assert all("attack_seed" not in json.loads(x)["settings"]
               for x in (plain / "episodes.jsonl").read_text().splitlines())


def test_every_eval_config_field_is_an_option_of_both_evaluations() -> None:
    """The evaluation options are EvalConfig's fields (issue 33 item 4), each with its comment
    as help; the live evaluation has all but --batch (it steps one episode at a time)."""
    import argparse
    from dataclasses import fields

    from trainer.reporting.evaluate import (
        DEFAULT_BATCH,
        EvalConfig,
        add_eval_arguments,
        eval_config_from_args,
    )

    for batch in (True, False):
        parser = argparse.ArgumentParser()
        add_eval_arguments(parser, episodes=3, batch=batch)
        actions = {a.dest: a for a in parser._actions}
        for f in fields(EvalConfig):
            if f.name == "batch" and not batch:
                assert "batch" not in actions
                continue
            assert f.name in actions, f"EvalConfig.{f.name} has no option"
            assert not str(actions[f.name].help).startswith("(default"), f.name
        args = parser.parse_args(["--conditions", "none, v2v2", "--random-start", "0.05",
                                  "--max-ticks", "9", "--v2v-loss", "kl"])
        cfg = eval_config_from_args(args)
        assert cfg.conditions == ("none", "v2v2") and cfg.random_start == 0.05
        assert cfg.max_ticks == 9 and cfg.v2v_loss == "kl" and cfg.episodes == 3
        assert cfg.batch == (DEFAULT_BATCH if batch else 1)


def test_the_attack_caption_names_the_loss_and_a_set_random_start():
    paper = {"eps": 0.1, "iterations": 20, "variant": "projected", "loss": "intent",
             "random_start": None}
    assert attack_caption(paper) == "eps=0.1, BIM-20 projected, intent loss"
    held_out = {**paper, "iterations": 50, "loss": "kl", "random_start": 0.1}
    assert attack_caption(held_out) == "eps=0.1, BIM-50 projected, kl loss, random start 0.1"
