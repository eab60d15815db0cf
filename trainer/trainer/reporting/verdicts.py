"""The protocol's comparison rule applied to evaluations: "A beats B", with its interval.

``python -m trainer.verdicts --results results/S1_seed0 results/S1_seed1 results/S1_seed2
--pairs R-CCMARL:MAPPO R-CCMARL:ERNIE --out results/S1_verdicts``
(also ``ros2 run trainer verdicts ...``)

Each ``--results`` folder is one ``trainer.evaluate`` output holding one training seed of every
method (the folders of ``trainer.aggregate``), in the same seed order for every method: folder
k is training seed k of A and of B. For each pair ``A:B``, each condition the folders share and
each metric, the per-episode values of A and B are arranged as (training seeds, test
episodes), paired by episode seed, and :func:`trainer.reporting.bootstrap.paired_bootstrap`
gives the 95 % interval of mean(A) - mean(B) and its verdict (docs/protocol.md, "Comparison
rule"): ``A ahead``, ``B ahead`` or ``not distinguishable``. Metrics: ``team_reward``,
``team_risk`` (higher is safer: risks are negative sums), ``success`` (the share of the
episode's agents that reached their goal).

Outputs under ``--out``: ``table_verdicts.{md,csv}`` and ``verdicts.json``.

``--effects-of BASELINE`` (instead of, or besides, ``--pairs``) compares each method with
itself: for every label and every other shared condition C, the per-episode values under C
against those under BASELINE on the same training seeds and episode seeds (what an attack does
to a method, e.g. ``--effects-of none``), into ``table_effects.{md,csv}`` and
``effects.json``; the verdict says which condition is higher or ``not distinguishable``.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from trainer.cli import guarded, prepare_output
from trainer.errors import TrainerError
from trainer.reporting.aggregate import load_results, shared_conditions
from trainer.reporting.bootstrap import paired_bootstrap
from trainer.reporting.evaluate import _CONDITION_TITLES

__all__ = ["METRICS", "effects", "episode_matrix", "verdicts", "write_effects", "write_verdicts",
           "main"]

_LOG = logging.getLogger(__name__)

#: metric name -> its value in one stored episode
METRICS: dict[str, Any] = {
    "team_reward": lambda e: float(e["team_reward"]),
    "team_risk": lambda e: float(e["team_risk"]),
    "success": lambda e: float(np.mean([bool(s) for s in e["success"]])),
}


def episode_matrix(results: list[dict[str, Any]], names: list[str], label: str,
                   condition: str, metric: str) -> tuple[np.ndarray, list[int]]:
    """(training seeds, episodes) values of ``metric`` for ``label`` under ``condition``, the
    columns in episode-seed order, and those episode seeds."""
    rows, seeds = [], None
    for data, name in zip(results, names):
        method = data["methods"].get(label)
        if method is None:
            raise TrainerError(f"{name} has no method {label!r} (its labels: "
                               f"{sorted(data['methods'])})")
        episodes = sorted(method["conditions"][condition]["episodes"], key=lambda e: e["seed"])
        these = [int(e["seed"]) for e in episodes]
        if seeds is None:
            seeds = these
        elif these != seeds:
            raise TrainerError(f"{name}: {label}/{condition} has other episode seeds than "
                               f"{names[0]}; evaluate every seed on the same episodes")
        rows.append([METRICS[metric](e) for e in episodes])
    return np.asarray(rows, np.float64), seeds or []


def verdicts(results: list[dict[str, Any]], names: list[str], pairs: list[tuple[str, str]],
             metrics: list[str], conditions: list[str] | None = None) -> dict[str, Any]:
    """Every pair x condition x metric: the paired bootstrap interval and its verdict."""
    shared = shared_conditions(results, names)
    conds = shared if conditions is None else conditions
    missing = [c for c in conds if c not in shared]
    if missing:
        raise TrainerError(f"conditions {missing} are not in every --results folder (shared: "
                           f"{shared})")
    unknown = [m for m in metrics if m not in METRICS]
    if unknown:
        raise TrainerError(f"unknown metric(s) {unknown}; use some of {list(METRICS)}")
    rows = []
    for a, b in pairs:
        for cond in conds:
            for metric in metrics:
                va, seeds = episode_matrix(results, names, a, cond, metric)
                vb, seeds_b = episode_matrix(results, names, b, cond, metric)
                if seeds != seeds_b:
                    raise TrainerError(f"{a} and {b} ran other episodes under {cond}; the "
                                       "comparison pairs them by episode seed")
                c = paired_bootstrap(va, vb)
                rows.append({"a": a, "b": b, "condition": cond, "metric": metric,
                             "a_mean": float(va.mean()), "b_mean": float(vb.mean()),
                             "difference": c.mean, "low": c.low, "high": c.high,
                             "verdict": {"A ahead": f"{a} ahead", "B ahead": f"{b} ahead"}
                             .get(c.verdict, c.verdict),
                             "seeds": int(va.shape[0]), "episodes": int(va.shape[1])})
    return {"folders": names, "level": 0.95, "rows": rows}


def effects(results: list[dict[str, Any]], names: list[str], baseline: str,
            metrics: list[str]) -> dict[str, Any]:
    """Every label x shared condition other than ``baseline`` x metric: the paired bootstrap
    interval of mean(condition) - mean(baseline) for that label, and its verdict."""
    shared = shared_conditions(results, names)
    if baseline not in shared:
        raise TrainerError(f"condition {baseline!r} is not in every --results folder (shared: "
                           f"{shared})")
    labels = sorted(set.intersection(*(set(r["methods"]) for r in results)),
                    key=list(results[0]["methods"]).index)
    rows = []
    for label in labels:
        for cond in (c for c in shared if c != baseline):
            for metric in metrics:
                va, seeds = episode_matrix(results, names, label, cond, metric)
                vb, seeds_b = episode_matrix(results, names, label, baseline, metric)
                if seeds != seeds_b:
                    raise TrainerError(f"{label} ran other episodes under {cond} than under "
                                       f"{baseline}; the comparison pairs them by episode seed")
                c = paired_bootstrap(va, vb)
                rows.append({"label": label, "condition": cond, "baseline": baseline,
                             "metric": metric, "mean": float(va.mean()),
                             "baseline_mean": float(vb.mean()), "difference": c.mean,
                             "low": c.low, "high": c.high,
                             "verdict": {"A ahead": f"{cond} higher",
                                         "B ahead": f"{baseline} higher"}
                             .get(c.verdict, c.verdict),
                             "seeds": int(va.shape[0]), "episodes": int(va.shape[1])})
    return {"folders": names, "level": 0.95, "baseline": baseline, "rows": rows}


def write_effects(out: str | Path, result: dict[str, Any]) -> None:
    """``table_effects.{md,csv}`` and ``effects.json`` under ``out``."""
    base = _CONDITION_TITLES.get(result["baseline"], result["baseline"])
    header = ["Method", "Condition", "Metric", "Mean", f"{base}: mean", "Difference",
              "95 % interval", "Verdict", "Seeds x episodes"]
    table = [[r["label"], _CONDITION_TITLES.get(r["condition"], r["condition"]), r["metric"],
              f"{r['mean']:.3f}", f"{r['baseline_mean']:.3f}", f"{r['difference']:+.3f}",
              f"[{r['low']:+.3f}, {r['high']:+.3f}]", r["verdict"],
              f"{r['seeds']} x {r['episodes']}"] for r in result["rows"]]
    _write_table(Path(out), "effects", header, table, result)


def _write_table(out: Path, name: str, header: list[str], table: list[list[str]],
                 result: dict[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"table_{name}.csv", "w", newline="") as fh:
        csv.writer(fh).writerows([header, *table])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in table]
    (out / f"table_{name}.md").write_text("\n".join(lines) + "\n")
    (out / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")


def write_verdicts(out: str | Path, result: dict[str, Any]) -> None:
    """``table_verdicts.{md,csv}`` and ``verdicts.json`` under ``out``."""
    header = ["A", "B", "Condition", "Metric", "A mean", "B mean", "A - B", "95 % interval",
              "Verdict", "Seeds x episodes"]
    table = []
    for r in result["rows"]:
        table.append([r["a"], r["b"], _CONDITION_TITLES.get(r["condition"], r["condition"]),
                      r["metric"], f"{r['a_mean']:.3f}", f"{r['b_mean']:.3f}",
                      f"{r['difference']:+.3f}", f"[{r['low']:+.3f}, {r['high']:+.3f}]",
                      r["verdict"], f"{r['seeds']} x {r['episodes']}"])
    _write_table(Path(out), "verdicts", header, table, result)


def _pair(text: str) -> tuple[str, str]:
    a, sep, b = text.partition(":")
    if not sep or not a or not b or a == b:
        raise argparse.ArgumentTypeError(f"{text!r}: a pair is A:B of two different labels")
    return a, b


@guarded("python -m trainer.verdicts")
def main(argv: list[str] | None = None) -> int:
    """CLI entry point; see the module docstring."""
    parser = argparse.ArgumentParser(
        prog="python -m trainer.verdicts",
        description="Apply the protocol's comparison rule (paired bootstrap over training seeds "
        "and test episodes) to trainer.evaluate folders, one per training seed.")
    parser.add_argument("--results", nargs="+", required=True,
                        help="evaluation folders, one per training seed, the same order for "
                        "every method")
    parser.add_argument("--pairs", nargs="+", type=_pair, default=[], metavar="A:B")
    parser.add_argument("--effects-of", default=None, metavar="BASELINE",
                        help="also compare each method's conditions with its own BASELINE "
                        "condition (e.g. none): table_effects")
    parser.add_argument("--metrics", default=",".join(METRICS),
                        help=f"comma-separated subset of {','.join(METRICS)} (default: all)")
    parser.add_argument("--conditions", default=None,
                        help="comma-separated conditions (default: every shared one)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    if not args.pairs and args.effects_of is None:
        parser.error("give --pairs A:B ..., --effects-of BASELINE or both")
    prepare_output(args.out, overwrite=args.overwrite)
    results = [load_results(f) for f in args.results]
    conds = ([c.strip() for c in args.conditions.split(",") if c.strip()]
             if args.conditions else None)
    metrics = [m.strip() for m in args.metrics.split(",") if m.strip()]
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.pairs:
        result = verdicts(results, list(args.results), args.pairs, metrics, conds)
        write_verdicts(args.out, result)
        for r in result["rows"]:
            _LOG.info("%s vs %s, %s, %s: %+.3f [%+.3f, %+.3f] -> %s", r["a"], r["b"],
                      r["condition"], r["metric"], r["difference"], r["low"], r["high"],
                      r["verdict"])
    if args.effects_of is not None:
        result = effects(results, list(args.results), args.effects_of, metrics)
        write_effects(args.out, result)
        for r in result["rows"]:
            _LOG.info("%s, %s vs %s, %s: %+.3f [%+.3f, %+.3f] -> %s", r["label"],
                      r["condition"], r["baseline"], r["metric"], r["difference"], r["low"],
                      r["high"], r["verdict"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
