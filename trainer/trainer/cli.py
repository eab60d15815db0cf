"""What every ``trainer`` command line shares: one-line errors, checked counts, paths, outputs.

* :func:`guarded` wraps a ``main``: an expected error (bad input, missing or damaged file,
  existing output) ends the command with one line ``prog: error: ...`` on stderr and exit
  status 2, never a traceback (``RCCMARL_TRACEBACK=1`` shows it for debugging).
* :func:`positive_int`, :func:`nonnegative_int`, :func:`existing_file`: argparse types, so an
  invalid count or path is refused before any work starts (argparse's own one-line usage
  error, status 2).
* :func:`prepare_output`: the one policy for an existing output of every command: refused,
  unless ``--overwrite`` (replaced) or, where a command can, ``--resume``.
* :func:`unique_labels`: default labels of checkpoints, unique also for ``a/ckpt_last.pt``
  and ``b/ckpt_last.pt``.
"""

from __future__ import annotations

import argparse
import functools
import os
import shutil
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from trainer.errors import TrainerError

__all__ = ["existing_file", "guarded", "nonnegative_int", "positive_int", "prepare_output",
           "unique_labels"]


def _expected_errors() -> tuple[type[BaseException], ...]:
    errors: list[type[BaseException]] = [TrainerError, OSError, ValueError]
    for module, name in (("agent_node.errors", "AgentError"),
                         ("attacker_node.errors", "AttackError"),
                         ("sim_node.core.errors", "SimError"),
                         # the live tools' process runner (a node that did not get ready)
                         ("rccmarl_common.processes", "ProcessError")):
        try:
            mod = __import__(module, fromlist=[name])
            errors.append(getattr(mod, name))
        except (ImportError, AttributeError):
            pass
    return tuple(errors)


def guarded(prog: str) -> Callable[[Callable[..., int]], Callable[..., int]]:
    """Decorator for a ``main(argv) -> int``: expected errors become one line and status 2."""
    def wrap(main: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(main)
        def run(argv: list[str] | None = None) -> int:
            try:
                return main(argv)
            except KeyboardInterrupt:
                print(f"{prog}: interrupted", file=sys.stderr)
                return 130
            except _expected_errors() as exc:
                if os.environ.get("RCCMARL_TRACEBACK"):
                    raise
                text = " ".join(str(exc).split()) or type(exc).__name__
                print(f"{prog}: error: {text}", file=sys.stderr, flush=True)
                return 2
        return run
    return wrap


def _int_at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"{value} must be >= {low}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _int_at_least(text, 1)


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _int_at_least(text, 0)


def add_attack_arguments(parser: argparse.ArgumentParser) -> None:
    """``--eps --iterations --variant --loss --random-start``: the evaluation attack (BIM), as
    the attacker node's parameters of the same names."""
    from attacker_node.bim import DEFAULT_VARIANT, VARIANTS  # torch: only where it is used

    parser.add_argument("--eps", type=float, default=0.1, help="L-inf budget (default 0.1)")
    parser.add_argument("--iterations", type=nonnegative_int, default=20,
                        help="BIM iterations (default 20; 0: no attack)")
    parser.add_argument("--variant", default=DEFAULT_VARIANT, choices=list(VARIANTS))
    parser.add_argument("--loss", default="intent", help="attack objective (default intent)")
    parser.add_argument("--random-start", type=float, default=None, metavar="WIDTH",
                        help="half-width of the attack's uniform random start in pixel units "
                        "(default: the loss's, 1e-3 for kl and 0 otherwise)")


def existing_file(text: str) -> str:
    """argparse type: a path to an existing regular file."""
    p = Path(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"{text}: not a file")
    return text


def prepare_output(path: str | os.PathLike[str], *, overwrite: bool, what: str = "output",
                   resume_hint: bool = False) -> Path:
    """Refuse an existing, non-empty ``path`` unless ``overwrite`` (then it is removed)."""
    p = Path(path)
    if p.exists() and (p.is_file() or any(p.iterdir())):
        if not overwrite:
            also = ", --resume CHECKPOINT to go on with it," if resume_hint else ""
            raise TrainerError(f"{what} {p} exists already; choose a new one{also} or pass "
                               "--overwrite to replace it")
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    return p


def unique_labels(paths: Sequence[str]) -> list[str]:
    """File stems, made unique with the parent folders where stems repeat."""
    parts = [Path(p).resolve().parts for p in paths]
    for depth in range(1, max((len(x) for x in parts), default=1) + 1):
        labels = []
        for x in parts:
            tail = list(x[-depth:])
            tail[-1] = Path(tail[-1]).stem
            # runs/a/ckpt_last.pt and runs/b/ckpt_last.pt -> a, b (the run names)
            labels.append("/".join(tail[:-1]) if depth > 1 and len(set(
                Path(p).stem for p in paths)) == 1 else "/".join(tail))
        if len(set(labels)) == len(labels):
            return labels
    return [f"{i + 1}:{Path(p).stem}" for i, p in enumerate(paths)]
