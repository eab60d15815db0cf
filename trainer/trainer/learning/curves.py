"""Learning curves of training runs: ``curves.csv`` files -> one PNG per method.

Usage::

    python -m trainer.curves --runs runs/S1_mappo_seed0 runs/S1_mappo_seed1 --out mappo.png
    python -m trainer.curves --runs models/S1/rccmarl/seed*.csv --title "S1 R-CCMARL"

Each run is a folder holding ``curves.csv`` (written by ``trainer.learning.train`` every iteration)
or the CSV itself. The figure has one panel per quantity: team return, success rate, mean risk
(P_tot per alive agent-tick) and, where the runs logged them, the multipliers alpha and beta
and the constraints C_pi and C2. Every run is one thin line; with several runs the mean is a
thick line over them (``--no-mean`` leaves it out: runs that are not seeds of one setting
are not to be averaged). Iterations of the first run's critic warm-up (no policy step) are
shaded.
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from trainer.errors import TrainerError

__all__ = ["load_curve", "main", "plot_curves"]

_LOG = logging.getLogger(__name__)

PANELS: tuple[tuple[str, str], ...] = (
    ("mean_return", "team return (training episodes)"),
    ("success_rate", "success rate (training episodes)"),
    ("mean_risk", "mean P_tot per agent-tick"),
    ("alpha", "alpha (perturbation constraint)"),
    ("beta", "beta (CBF constraint)"),
    ("c_pi", "C_pi = mu_pi - D"),
    ("c2", "C2 (mean CBF value)"),
)


def load_curve(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of one ``curves.csv`` (a run folder or the file) as float arrays (NaN = empty)."""
    p = Path(path)
    if p.is_dir():
        p = p / "curves.csv"
    if not p.is_file():
        raise TrainerError(f"{path}: no curves.csv (a run folder of trainer.train, or the CSV)")
    with p.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows or "iteration" not in rows[0]:
        raise TrainerError(f"{p}: not a trainer.train curves.csv (no 'iteration' column)")
    out: dict[str, np.ndarray] = {}
    for name in rows[0]:
        try:
            out[name] = np.array([float(r[name]) if r[name] not in ("", None) else math.nan
                                  for r in rows])
        except ValueError as exc:
            raise TrainerError(f"{p}: column {name!r} is not numeric ({exc})") from None
    return out


def plot_curves(runs: Sequence[str | Path], out: str | Path, title: str = "",
                mean: bool = True) -> Path:
    """Draw the panels of :data:`PANELS` that any run has; return the PNG path. ``mean``
    adds the mean over the runs (for seeds of one setting)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = [load_curve(r) for r in runs]
    panels = [(k, label) for k, label in PANELS
              if any(k in c and np.isfinite(c[k]).any() for c in curves)]
    cols = 2
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(11, 3.0 * rows), squeeze=False)
    for ax, (key, label) in zip(axes.flat, panels, strict=False):
        ys = []
        for run, c in zip(runs, curves, strict=True):
            if key not in c or not np.isfinite(c[key]).any():
                continue
            ax.plot(c["iteration"], c[key], lw=0.8, alpha=0.6, label=Path(run).stem)
            ys.append((c["iteration"], c[key]))
        if mean and len(ys) > 1:
            n = min(len(x) for x, _ in ys)
            with warnings.catch_warnings():  # iterations where no run logged this value
                warnings.simplefilter("ignore", category=RuntimeWarning)
                avg = np.nanmean(np.stack([y[:n] for _, y in ys]), axis=0)
            ax.plot(ys[0][0][:n], avg, lw=2.2, color="black", label="mean")
        warm = curves[0].get("critic_only")
        if warm is not None and np.nansum(warm) > 0:
            last = float(curves[0]["iteration"][warm > 0].max())
            ax.axvspan(0.5, last + 0.5, color="0.9", zorder=0)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=90)
    plt.close(fig)
    return out_path


def main(argv: list[str] | None = None) -> int:
    """CLI (see the module docstring); exit 2 with one line on bad input."""
    parser = argparse.ArgumentParser(prog="python -m trainer.curves",
                                     description="Plot trainer.train learning curves to PNG.")
    parser.add_argument("--runs", nargs="+", required=True,
                        help="run folders (with curves.csv) or curves CSV files")
    parser.add_argument("--out", required=True, help="PNG to write")
    parser.add_argument("--title", default="")
    parser.add_argument("--no-mean", action="store_true",
                        help="no mean line (the runs are not seeds of one setting)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        path = plot_curves(args.runs, args.out, args.title, mean=not args.no_mean)
    except TrainerError as exc:
        _LOG.error("%s", exc)
        return 2
    _LOG.info("wrote %s", path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
