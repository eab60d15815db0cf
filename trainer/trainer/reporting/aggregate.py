"""Tables and figures over training seeds: the mean and the spread of several evaluations.

``python -m trainer.aggregate --results results/S1_seed0 results/S1_seed1 results/S1_seed2
--out results/S1_seeds``

Each ``--results`` folder is one ``trainer.evaluate`` output (its ``results.json``) holding the
checkpoints of one training seed, labelled by method (``--labels MAPPO R-CCMARL ...``). A label
that appears in several folders is one method trained with several seeds: every number of the
per-seed tables (success rate, return and risk per agent, team reward and team risk) is
averaged over its seeds and shown as ``mean ± sd`` (sample standard deviation over the seeds,
0 with one seed), with the number of seeds. The folders must share the evaluation protocol (the
same episode seeds, scenario, attack and episode length), and one label must name a different
checkpoint in each folder: the same checkpoint twice is not two seeds.

Outputs under ``--out``: ``table_normal.{md,csv}`` (Tables 3/4), ``table_attacks.{md,csv}``
(Tables 2/5), ``table_team.{md,csv}``, ``fig_team_reward.png`` (Fig. 6-7: the team reward of each
episode seed, mean over the training seeds, with a band of one sd), ``fig_team_risk.png``
(Fig. 9, error bars over the training seeds), ``fig_action_deviation_<method>.png`` (Fig. 8: the
first attacked-on-all episode's deviation, mean over the training seeds) and ``seeds.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from trainer.cli import guarded, prepare_output
from trainer.errors import TrainerError
from trainer.reporting.episodes import deviation_from_json
from trainer.reporting.evaluate import (
    _METRICS,
    _safe,
    attack_caption,
    plot_action_deviation,
    plot_team_reward,
    plot_team_risk,
    write_result_tables,
)

__all__ = ["aggregate", "load_results", "shared_conditions", "write_seed_outputs", "main"]

_LOG = logging.getLogger(__name__)

#: results.json config keys that must agree between the folders (the evaluation protocol).
_PROTOCOL = ("scenario", "episodes", "seed", "eps", "iterations", "variant", "loss",
             "random_start", "max_ticks", "v2v_eps", "v2v_iterations", "v2v_loss")


def load_results(folder: str | Path) -> dict[str, Any]:
    """The ``results.json`` of one evaluation folder (or the file itself)."""
    path = Path(folder)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        raise TrainerError(f"{folder}: no results.json (run trainer.evaluate with --out there)")
    try:
        data = json.loads(path.read_text())
        missing = [k for k in ("config", "methods") if k not in data]
        if missing:
            raise KeyError(", ".join(missing))
    except (ValueError, KeyError, TypeError) as exc:
        raise TrainerError(f"{path} is damaged or not a trainer.evaluate results.json "
                           f"({type(exc).__name__}: {exc})") from exc
    if data.get("source") == "bags":
        raise TrainerError(f"{path} was computed from bags; aggregate in-process evaluations")
    return data


def _mean_sd(values: list[Any]) -> tuple[Any, Any]:
    arr = np.asarray(values, np.float64)
    sd = arr.std(axis=0, ddof=1) if arr.shape[0] > 1 else np.zeros_like(arr[0])
    return arr.mean(axis=0), sd


def shared_conditions(results: list[dict[str, Any]], names: list[str]) -> list[str]:
    """The conditions every folder ran, after checking they share the evaluation protocol."""
    if not results:
        raise TrainerError("no --results given")
    first = results[0]["config"]
    for data, name in zip(results[1:], names[1:]):
        cfg = data["config"]
        diff = [f"{k}: {cfg.get(k)!r} vs {first.get(k)!r}" for k in _PROTOCOL
                if cfg.get(k) != first.get(k)]
        if diff:
            raise TrainerError(
                f"{name} was evaluated with another protocol than {names[0]} (differs in "
                f"{', '.join(diff)}); evaluate every seed with the same options")
    conditions = [c for c in first["conditions"]
                  if all(c in d["config"]["conditions"] for d in results)]
    if not conditions:
        raise TrainerError("the --results folders share no condition")
    return conditions


def aggregate(results: list[dict[str, Any]], names: list[str]) -> dict[str, Any]:
    """Mean and sd over the folders of every method (label) and condition."""
    conditions = shared_conditions(results, names)
    first = results[0]["config"]
    labels: list[str] = []
    for data in results:
        labels += [lb for lb in data["methods"] if lb not in labels]
    methods: dict[str, Any] = {}
    for label in labels:
        runs = [(name, data["methods"][label]) for data, name in zip(results, names)
                if label in data["methods"]]
        ids: dict[str, str] = {}
        for name, m in runs:
            cid = str(m.get("checkpoint_id", ""))
            if cid in ids:
                raise TrainerError(
                    f"label {label!r} is the same checkpoint ({cid}) in {ids[cid]} and {name}; "
                    "each folder must hold another training seed")
            ids[cid] = name
        per_cond: dict[str, Any] = {}
        for cond in conditions:
            sums = [m["conditions"][cond]["summary"] for _, m in runs]
            entry: dict[str, Any] = {}
            for _, key in _METRICS:
                mean, sd = _mean_sd([s[key] for s in sums])
                entry[key] = {"mean": mean.tolist(), "sd": sd.tolist(),
                              "per_seed": [s[key] for s in sums]}
            for key in ("team_reward_mean", "team_risk_mean"):
                mean, sd = _mean_sd([s[key] for s in sums])
                entry[key.removesuffix("_mean")] = {
                    "mean": float(mean), "sd": float(sd), "per_seed": [s[key] for s in sums]}
            mean, sd = _mean_sd([s["team_rewards"] for s in sums])
            entry["team_rewards_by_episode"] = {"mean": mean.tolist(), "sd": sd.tolist()}
            devs = [m["conditions"][cond]["episodes"][0].get("deviation") for _, m in runs]
            if cond == "all" and all(d is not None for d in devs):
                entry["deviation_first_episode"] = _mean_deviation(devs)
            per_cond[cond] = entry
        methods[label] = {"seeds": len(runs), "folders": [n for n, _ in runs],
                          "checkpoints": [m.get("checkpoint", "") for _, m in runs],
                          "checkpoint_ids": list(ids), "conditions": per_cond}
    return {"config": {k: first.get(k) for k in _PROTOCOL} | {"conditions": conditions},
            "folders": names, "methods": methods}


def _mean_deviation(devs: list[Any]) -> list[list[list[float | None]]]:
    """Per tick, agent and channel, the mean over the seeds that still drive (NaN-padded)."""
    arrays = [deviation_from_json(d) for d in devs]
    ticks = max(a.shape[0] for a in arrays)
    stack = np.full((len(arrays), ticks, *arrays[0].shape[1:]), np.nan)
    for i, a in enumerate(arrays):
        stack[i, :a.shape[0]] = a
    with warnings.catch_warnings():  # "mean of empty slice" where no seed's agent drives
        warnings.simplefilter("ignore", category=RuntimeWarning)
        mean = np.nanmean(stack, axis=0)
    return [[[None if np.isnan(x) else float(x) for x in a] for a in t] for t in mean]


def _pm(mean: float, sd: float, seeds: int) -> str:
    """``mean ± sd``; the mean alone for one seed, whose spread over seeds is undefined."""
    return f"{mean:.2f}" if seeds == 1 else f"{mean:.2f} ± {sd:.2f}"


def write_seed_outputs(out: str | Path, agg: dict[str, Any]) -> list[str]:
    """Write the tables, figures and ``seeds.json`` of :func:`aggregate` under ``out``."""
    target = Path(out)
    target.mkdir(parents=True, exist_ok=True)
    cfg = agg["config"]
    conds = cfg["conditions"]
    methods = agg["methods"]
    label_of = {f"{lb} (n={m['seeds']})": lb for lb, m in methods.items()}

    def cells(label: str, cond: str, key: str) -> list[str]:
        m = methods[label_of[label]]
        s = m["conditions"][cond][key]
        return [_pm(mean, sd, m["seeds"]) for mean, sd in zip(s["mean"], s["sd"])]

    def team(label: str, cond: str) -> tuple[str, str]:
        m = methods[label_of[label]]
        s = m["conditions"][cond]
        return (_pm(s["team_reward"]["mean"], s["team_reward"]["sd"], m["seeds"]),
                _pm(s["team_risk"]["mean"], s["team_risk"]["sd"], m["seeds"]))

    over = "mean ± sd over training seeds"
    written = write_result_tables(target, list(label_of), conds, cells, team, {
        "normal": f"Individual performance, no attack ({cfg['scenario']}; {over})",
        "attacks": f"Individual performance under attacks ({cfg['scenario']}, "
                   f"{attack_caption(cfg)}; {over})",
        "team": "Team reward and team risk (per seed the mean over episodes; here "
                f"{over})"})
    written += _write_seed_figures(target, agg)
    (target / "seeds.json").write_text(json.dumps(agg, indent=1, allow_nan=False))
    _LOG.info("wrote %s and seeds.json to %s", ", ".join(written), target)
    return written


def _write_seed_figures(target: Path, agg: dict[str, Any]) -> list[str]:
    conds = agg["config"]["conditions"]
    methods = agg["methods"]
    written = []
    series: dict[str, dict[str, tuple[Any, Any, Any, float | None]]] = {}
    for lb, m in methods.items():
        by_cond: dict[str, tuple[Any, Any, Any, float | None]] = {}
        series[f"{lb} (n={m['seeds']})"] = by_cond
        for c in conds:
            by_ep = m["conditions"][c]["team_rewards_by_episode"]
            mean, sd = np.array(by_ep["mean"]), np.array(by_ep["sd"])
            by_cond[c] = (mean, mean - sd, mean + sd, None)
    plot_team_reward(target / "fig_team_reward.png", conds, series,
                     "team reward (mean over seeds)")
    written.append("fig_team_reward.png")
    for lb, m in methods.items():
        dev = m["conditions"].get("all", {}).get("deviation_first_episode")
        if dev is None:
            continue
        arr = deviation_from_json(dev)
        name = f"fig_action_deviation_{_safe(lb)}.png"
        plot_action_deviation(target / name, f"{lb} (mean of {m['seeds']} seeds)",
                              {a + 1: (np.arange(arr.shape[0]), arr[:, a, 0], arr[:, a, 1])
                               for a in range(arr.shape[1])})
        written.append(name)
    plot_team_risk(target / "fig_team_risk.png", list(methods), {
        c: ([m["conditions"][c]["team_risk"]["mean"] for m in methods.values()],
            [m["conditions"][c]["team_risk"]["sd"] for m in methods.values()])
        for c in conds}, "team risk (mean ± sd over seeds)")
    written.append("fig_team_risk.png")
    return written


@guarded("python -m trainer.aggregate")
def main(argv: list[str] | None = None) -> int:
    """CLI entry point; see the module docstring."""
    parser = argparse.ArgumentParser(
        prog="python -m trainer.aggregate",
        description="Mean and spread over training seeds of several trainer.evaluate outputs "
        "(one folder per seed, methods by label).")
    parser.add_argument("--results", nargs="+", required=True,
                        help="trainer.evaluate output folders, one per training seed")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    loaded = [load_results(r) for r in args.results]
    agg = aggregate(loaded, [str(r) for r in args.results])
    prepare_output(args.out, overwrite=args.overwrite)
    write_seed_outputs(args.out, agg)
    return 0
