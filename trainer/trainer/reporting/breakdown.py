"""Evaluation episodes split by the junction geometry each one drew.

``python -m trainer.breakdown docs/episodes/S1.jsonl.gz --seed 1000 --episodes 50``

S1 has two junction geometries (``sim_node.core.config.GEOMETRY_COUNT``), drawn from the episode
seed as the first draw of ``reset`` (``sim_node.core.env.drawn_geometry``). A block of episode
seeds need not draw them in equal shares (seeds 1000-1049 draw geometry 1 in 30 of 50, seeds
5000-5019 in 6 of 20), so a policy that drives one geometry better than the other scores
differently on two blocks. This prints, for every label, checkpoint, condition and attack
setting found in the sources (evaluation folders, record files or packed archives, as
``trainer.evaluate --reuse`` reads them), the episode count, the success rate of each agent and
the mean team reward per geometry and over all of them; ``--csv`` writes the same rows.
"""

from __future__ import annotations

import argparse
import csv
import logging
import os
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from sim_node.core.env import drawn_geometry
from trainer.cli import guarded, nonnegative_int, positive_int
from trainer.errors import TrainerError
from trainer.reporting.records import read_record, unique_records

__all__ = ["COLUMNS", "breakdown", "format_markdown", "main"]

#: The columns of a row, in order.
COLUMNS = ("label", "checkpoint_id", "condition", "variant", "eps", "geometry", "episodes",
           "success", "team_reward")


def breakdown(entries: list[dict[str, Any]], *, first_seed: int | None = None,
              episodes: int | None = None, labels: list[str] | None = None,
              conditions: list[str] | None = None) -> list[dict[str, Any]]:
    """Rows of :data:`COLUMNS`: per geometry, then ``"all"``, for every group of ``entries``.

    ``first_seed`` and ``episodes`` keep the episode seeds ``first_seed .. first_seed +
    episodes - 1`` (the block ``trainer.evaluate --seed --episodes`` runs); ``labels`` and
    ``conditions`` keep those only. An episode read twice (same checkpoint, condition, seed and
    attack settings: ``--resume``'s key) counts once. ``success`` is the per-agent success rate,
    ``team_reward`` the mean team reward.
    """
    groups: dict[tuple[str, str, str, str, float], dict[int | str, list[dict[str, Any]]]]
    groups = defaultdict(lambda: defaultdict(list))
    for entry in unique_records(entries)[0]:
        episode, settings = entry["episode"], entry["settings"]
        seed = int(episode["seed"])
        if first_seed is not None and seed < first_seed:
            continue
        if first_seed is not None and episodes is not None and seed >= first_seed + episodes:
            continue
        label = str(entry.get("label", ""))
        if labels and label not in labels:
            continue
        if conditions and entry["condition"] not in conditions:
            continue
        key = (label, str(entry["checkpoint_id"]), str(entry["condition"]),
               str(settings.get("variant", "")), float(settings.get("eps", 0.0)))
        geometry = drawn_geometry(seed, str(settings.get("scenario", "S1")))
        groups[key][geometry].append(episode)
        groups[key]["all"].append(episode)
    rows = []
    for key in sorted(groups):
        by_geometry = groups[key]
        order: list[int | str] = [*sorted(g for g in by_geometry if isinstance(g, int)), "all"]
        for part in order:
            eps_ = by_geometry[part]
            success = np.mean([[bool(s) for s in e["success"]] for e in eps_], axis=0)
            rows.append(dict(zip(COLUMNS, (*key, part, len(eps_),
                                           [round(float(s), 3) for s in success],
                                           round(float(np.mean([e["team_reward"] for e in eps_])),
                                                 2)), strict=True)))
    return rows


def format_markdown(rows: list[dict[str, Any]]) -> str:
    """A markdown table of ``rows`` (success rates as ``a / b / c``)."""
    head = ("| label | checkpoint | condition | attack | geometry | episodes | success | "
            "team reward |\n|---|---|---|---|---|---|---|---|\n")
    body = "".join(
        f"| {r['label']} | {r['checkpoint_id']} | {r['condition']} | {r['variant']} "
        f"eps {r['eps']:g} | {r['geometry']} | {r['episodes']} | "
        f"{' / '.join(f'{s:.2f}' for s in r['success'])} | {r['team_reward']:.1f} |\n"
        for r in rows)
    return head + body


def _write_csv(path: str | os.PathLike[str], rows: list[dict[str, Any]]) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        n_agents = max((len(r["success"]) for r in rows), default=0)
        writer.writerow([*COLUMNS[:-2], *(f"success_agent{k + 1}" for k in range(n_agents)),
                         "team_reward"])
        for r in rows:
            writer.writerow([*(r[c] for c in COLUMNS[:-2]), *r["success"], r["team_reward"]])


@guarded("python -m trainer.breakdown")
def main(argv: list[str] | None = None) -> int:
    """CLI entry point; see the module docstring."""
    parser = argparse.ArgumentParser(
        prog="python -m trainer.breakdown",
        description="Success rates and team reward of evaluation episodes, split by the "
        "junction geometry each episode seed drew.")
    parser.add_argument("sources", nargs="+",
                        help="evaluation folders, episodes.jsonl files or .jsonl.gz archives")
    parser.add_argument("--seed", type=nonnegative_int, default=None,
                        help="first episode seed to keep (with --episodes: a block of seeds)")
    parser.add_argument("--episodes", type=positive_int, default=None,
                        help="how many episode seeds from --seed to keep")
    parser.add_argument("--labels", nargs="+", default=None, help="keep these labels only")
    parser.add_argument("--conditions", default=None,
                        help="comma-separated conditions to keep (none,agent1,...,all)")
    parser.add_argument("--csv", default=None, help="also write the rows to this CSV file")
    args = parser.parse_args(argv)
    if args.episodes is not None and args.seed is None:
        parser.error("--episodes needs --seed (the first seed of the block)")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    conditions = args.conditions.split(",") if args.conditions else None
    rows = breakdown(list(read_record(args.sources)), first_seed=args.seed,
                     episodes=args.episodes, labels=args.labels, conditions=conditions)
    if not rows:
        raise TrainerError("no episode of the sources matches the given seeds, labels and "
                           "conditions")
    print(format_markdown(rows), end="")
    if args.csv:
        _write_csv(args.csv, rows)
        print(f"wrote {args.csv}")
    return 0
