"""The committed episode archives (``docs/episodes/*.jsonl.gz``, ``trainer.pack_episodes``) read
back cleanly, hold only episodes of committed checkpoints, and give back the committed seed
tables (``trainer.aggregate``): the warm-start runs' ``docs/seed_tables/<scenario>/`` over 10
episodes per seed and ``docs/seed_tables/S1_50/`` over 50 (``S1_50_paper/``: the same with the
printed eq. 6 attack), and the protocol's test evaluations ``docs/seed_tables/S1_protocol*/``
and ``docs/seed_tables/S2_protocol*/``
(docs/protocol.md: every method from the clean clone, the test seeds, ``--batch 8``), with
its channel evaluation ``docs/seed_tables/S1_channel/`` (the V2V and message attacks)."""

from __future__ import annotations

import re
import statistics
from collections import defaultdict
from functools import cache
from pathlib import Path

import pytest

from agent_node.checkpoint import load_checkpoint
from trainer.reporting.records import episode_key, read_record

REPO = Path(__file__).resolve().parents[2]
ARCHIVES = {p.name.split(".")[0]: p
            for p in sorted((REPO / "docs" / "episodes").glob("*.jsonl.gz"))}
#: the seed tables' label of each ``--method`` folder under a table's models folder
LABELS = {"mappo": "MAPPO", "risk_only": "risk-only", "rccmarl": "R-CCMARL", "ernie": "ERNIE"}
#: the paper's attack: BIM-20 at eps 0.1 (intent loss); each table names its variant
PAPER_ATTACK = {"eps": 0.1, "iterations": 20, "loss": "intent", "max_ticks": None}
#: the attacked conditions of a five-condition table, in its column order
CONDITIONS = ("agent1", "agent2", "agent3", "all")
#: seed table folder under docs/seed_tables/ -> (scenario, episode seeds, the models folder of
#: its checkpoints (models/<folder>/<method>/seed*.pt), the episodes' settings besides the
#: scenario, its attacked conditions)
TABLES = {
    # the warm-start runs: every method from the adversarial clone, validation seeds
    "S1": ("S1", range(1000, 1010), "S1_adv_start", {**PAPER_ATTACK, "variant": "projected"},
           CONDITIONS),
    "S2": ("S2", range(1000, 1010), "S2_adv_start", {**PAPER_ATTACK, "variant": "projected"},
           CONDITIONS),
    "S1_50": ("S1", range(1000, 1050), "S1_adv_start", {**PAPER_ATTACK, "variant": "projected"},
              CONDITIONS),
    "S1_50_paper": ("S1", range(1000, 1050), "S1_adv_start", {**PAPER_ATTACK, "variant": "paper"},
                    CONDITIONS),
    # the protocol's test evaluation: every method from the clean clone, the test seeds
    "S1_protocol": ("S1", range(30000, 30050), "S1",
                    {**PAPER_ATTACK, "variant": "projected", "batch": 8}, CONDITIONS),
    "S1_protocol_eps0.15": ("S1", range(30000, 30050), "S1",
                            {**PAPER_ATTACK, "eps": 0.15, "variant": "projected", "batch": 8},
                            ("all",)),
    "S2_protocol": ("S2", range(30000, 30050), "S2",
                    {**PAPER_ATTACK, "variant": "projected", "batch": 8}, CONDITIONS),
    "S2_protocol_eps0.15": ("S2", range(30000, 30050), "S2",
                            {**PAPER_ATTACK, "eps": 0.15, "variant": "projected", "batch": 8},
                            ("all",)),
    # held-out BIM-50 with the KL loss and a random start drawn from the evaluation's --seed
    "S2_protocol_bim50_kl": ("S2", range(30000, 30050), "S2",
                             {**PAPER_ATTACK, "iterations": 50, "loss": "kl",
                              "random_start": 0.1, "attack_seed": 30000,
                              "variant": "projected", "batch": 8}, ("all",)),
    # the channel evaluation (docs/protocol.md, 2026-12-24): V2V and message attacks
    "S1_channel": ("S1", range(30000, 30050), "S1",
                   {**PAPER_ATTACK, "variant": "projected", "batch": 8},
                   ("v2v1", "v2v2", "v2v3", "v2v_all", "camera_v2v_all", "drop_all",
                    "silent_all")),
}
#: the V2V attack's settings as the channel evaluation recorded them (its defaults)
_V2V = {"v2v": {"v2v_eps": 0.5, "v2v_iterations": 10, "v2v_loss": "intent",
                "spread_episodes": 5, "spread_seed": 40000}}
#: what a condition's episodes depend on besides the table's settings
CONDITION_SETTINGS = {**{c: _V2V for c in ("v2v1", "v2v2", "v2v3", "v2v_all",
                                           "camera_v2v_all")},
                      "drop_all": {"drop_p": 0.5}}


@cache
def committed() -> dict[str, Path]:
    """checkpoint id -> committed checkpoint (models/ and the shipped default policy)."""
    paths = [*sorted((REPO / "models").rglob("*.pt")),
             REPO / "agent_node" / "agent_node" / "data" / "default.pt"]
    return {load_checkpoint(p).checkpoint_id: p for p in paths}


def test_both_scenarios_are_archived_with_committed_checkpoints_only() -> None:
    assert set(ARCHIVES) == {"S1", "S2"}
    ids = committed()
    for scenario, path in ARCHIVES.items():
        keys = [episode_key(e) for e in read_record([path])]
        assert len(keys) == len(set(keys)), f"{path.name} repeats an episode"
        assert keys == sorted(keys), f"{path.name} is not in pack_episodes' order"
        for e in read_record([path]):
            assert e["settings"]["scenario"] == scenario, path.name
            assert e["checkpoint_id"] in ids, (
                f"{path.name}: episodes of checkpoint {e['checkpoint_id']} ({e['label']}), "
                "which is not committed")


def _table_success(path: Path) -> dict[str, list[str]]:
    """Method (without its ``(n=3)``) -> the cells of its Success rate row."""
    rows = {}
    for line in path.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 2 and cells[1] == "Success rate":
            rows[re.sub(r" \(n=\d+\)$", "", cells[0])] = cells[2:]
    return rows


@pytest.mark.parametrize("table", sorted(TABLES))
def test_the_seed_tables_come_back_from_the_archive(table: str) -> None:
    scenario, seeds_run, models, settings, conditions = TABLES[table]
    ids = {p: i for i, p in committed().items()}
    per: dict[tuple[str, str], list[list[float]]] = defaultdict(list)
    want_settings = {"scenario": scenario, **settings}
    for e in read_record([ARCHIVES[scenario]]):
        extra = CONDITION_SETTINGS.get(e["condition"], {})
        if (e["settings"] == {**want_settings, **extra}
                and e["episode"]["seed"] in seeds_run):
            per[(e["checkpoint_id"], e["condition"])].append(
                [float(s) for s in e["episode"]["success"]])
    folder_path = REPO / "docs" / "seed_tables" / table
    attacks = _table_success(folder_path / "table_attacks.md")
    # a table of attacked conditions only (a held-out attack) has no clean table
    normal = (_table_success(folder_path / "table_normal.md")
              if (folder_path / "table_normal.md").exists() else None)
    assert attacks and (normal is None or set(normal) == set(attacks))
    for folder, label in LABELS.items():
        if label not in attacks:
            continue
        seeds = sorted((REPO / "models" / models / folder).glob("seed*.pt"))
        assert seeds, f"{label} is in the {scenario} table but has no checkpoint"

        def cells(cond: str) -> list[str]:
            rates = []  # per training seed: the success rate of each agent over seeds_run
            for ckpt in seeds:
                eps = per[(ids[ckpt], cond)]
                assert len(eps) == len(seeds_run), f"{ckpt.name} {cond}: {len(eps)} episodes"
                rates.append([sum(col) / len(eps) for col in zip(*eps)])
            out = []
            for agent in zip(*rates):
                mean = statistics.fmean(agent)
                out.append(f"{mean:.2f}" if len(agent) == 1 else
                           f"{mean:.2f} ± {statistics.stdev(agent):.2f}")
            return out

        if normal is not None:
            assert normal[label] == cells("none"), f"{table} {label}: no attack"
        assert attacks[label] == [c for cond in conditions for c in cells(cond)], \
            f"{table} {label}: attacks"
