"""Ship a training run into ``models/<scenario>/<method>/``: policy, curve and figure.

Usage::

    python -m trainer.ship --run runs/S1_mappo_seed0 --seed 0 [--models models] [--resumable]
    python -m trainer.ship --policy-of CHECKPOINT --out PATH

Writes ``models/<scenario>/<method>/seed<k>.pt`` (the run's ``ckpt_last.pt`` without the
trainer state: a policy checkpoint the agent node loads with ``-p checkpoint:=...``; with
``--resumable`` the trainer state is kept so ``trainer.learning.train --resume`` can continue the
run on another machine), ``seed<k>.csv`` (the run's ``curves.csv``) and ``curves.png`` over every
``seed*.csv`` of that method (``trainer.learning.curves``). Scenario and method come from the run's
checkpoint; an unfinished run is refused unless ``--resumable``.

``--policy-of`` writes the policy of one trainer checkpoint (a run's ``ckpt_last.pt``, a copy of
it kept after some iteration, or a file shipped with ``--resumable``) to ``--out`` without its
trainer state: how a run stopped early on purpose, at an iteration picked by validation,
becomes a policy the agent node loads (the default policy is made this way). Its ``extra``
records the iteration it stopped at.
"""

from __future__ import annotations

import argparse
import logging
import shutil
from pathlib import Path
from typing import Any

from agent_node.checkpoint import LoadedCheckpoint, load_checkpoint, save_checkpoint
from agent_node.errors import CheckpointError
from trainer.cli import guarded
from trainer.errors import TrainerError
from trainer.learning.curves import plot_curves

__all__ = ["main", "ship_policy", "ship_run"]

_LOG = logging.getLogger(__name__)

_TITLES = {"mappo": "MAPPO", "risk_only": "risk-only", "rccmarl": "R-CCMARL", "ernie": "ERNIE"}


def _trainer_state(loaded: LoadedCheckpoint, path: str | Path) -> dict[str, Any]:
    """The trainer state inside ``loaded`` (read from ``path``), or a one-line error."""
    state = loaded.meta.get("trainer_state")
    if not isinstance(state, dict):
        raise TrainerError(f"{path} carries no trainer state (not a trainer.train checkpoint; "
                           "a policy file already?)")
    return state


def _run_facts(loaded: LoadedCheckpoint, state: dict[str, Any], shipped_from: str
               ) -> dict[str, Any]:
    """The shipped policy's ``extra``: where its run stood, where it came from, and its
    making (``init_checkpoint_id`` and ``lineage``, trainer.learning.lineage)."""
    cfg = state["train_config"]
    facts = {"iteration": int(state["iteration"]), "iterations": int(cfg["iterations"]),
             "seed": int(cfg["seed"]), "scenario": str(cfg["scenario"]),
             "shipped_from": shipped_from}
    for key in ("init_checkpoint_id", "lineage"):
        if key in loaded.meta:
            facts[key] = loaded.meta[key]
    return facts


def ship_run(run: str | Path, seed: int, models: str | Path = "models",
             resumable: bool = False) -> Path:
    """Copy ``run`` into the models tree (see the module docstring); return the .pt path."""
    run = Path(run)
    ckpt_path = run / "ckpt_last.pt"
    if not ckpt_path.is_file():
        raise TrainerError(f"{run} has no ckpt_last.pt (a trainer.train run folder?)")
    if not (run / "curves.csv").is_file():
        raise TrainerError(f"{run} has no curves.csv (written by trainer.train each iteration)")
    loaded = load_checkpoint(ckpt_path)
    state = _trainer_state(loaded, ckpt_path)
    cfg = state["train_config"]
    done, total = int(state["iteration"]), int(cfg["iterations"])
    if done < total and not resumable:
        raise TrainerError(f"{run} is at iteration {done} of {total}; finish it, or pass "
                           "--resumable to ship it with its trainer state")
    out_dir = Path(models) / str(cfg["scenario"]) / loaded.method
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / f"seed{seed}.pt"
    extra = _run_facts(loaded, state, str(run))
    if resumable:
        extra["trainer_state"] = state
    save_checkpoint(out, loaded.model, method=loaded.method, extra=extra)
    shutil.copyfile(run / "curves.csv", out_dir / f"seed{seed}.csv")
    curves = sorted(out_dir.glob("seed*.csv"))
    plot_curves(curves, out_dir / "curves.png",
                f"{cfg['scenario']} {_TITLES.get(loaded.method, loaded.method)}: "
                f"{len(curves)} seed(s)")
    return out


def ship_policy(checkpoint: str | Path, out: str | Path) -> str:
    """Write the policy of trainer checkpoint ``checkpoint`` to ``out``; return its id."""
    loaded = load_checkpoint(checkpoint)
    state = _trainer_state(loaded, checkpoint)
    extra = _run_facts(loaded, state, str(loaded.meta.get("shipped_from", checkpoint)))
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    return save_checkpoint(out, loaded.model, method=loaded.method, extra=extra)


@guarded("python -m trainer.ship")
def main(argv: list[str] | None = None) -> int:
    """CLI (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m trainer.ship",
                                     description="Ship a training run into models/.")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", help="trainer.train run folder")
    source.add_argument("--policy-of", metavar="CHECKPOINT",
                        help="write this trainer checkpoint's policy to --out")
    parser.add_argument("--seed", type=int, help="k of seed<k>.pt (with --run)")
    parser.add_argument("--models", default="models")
    parser.add_argument("--resumable", action="store_true",
                        help="keep the trainer state (an unfinished run can be resumed)")
    parser.add_argument("--out", help="policy file to write (with --policy-of)")
    args = parser.parse_args(argv)
    if args.run is not None and args.seed is None:
        parser.error("--run needs --seed")
    if args.policy_of is not None and args.out is None:
        parser.error("--policy-of needs --out")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.policy_of is not None:
            ckpt_id = ship_policy(args.policy_of, args.out)
            _LOG.info("wrote the policy of %s to %s (id %s)", args.policy_of, args.out, ckpt_id)
            return 0
        out = ship_run(args.run, args.seed, args.models, args.resumable)
    except CheckpointError as exc:
        raise TrainerError(str(exc)) from None
    _LOG.info("shipped %s -> %s", args.run, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
