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
* :func:`load_policy`: a checkpoint, or a :class:`TrainerError` naming the file and what is
  wrong with it.
* :func:`add_config_arguments` / :func:`config_kwargs`: a config dataclass's fields as options
  (``--field-name``, typed from the annotation, documented from the field's comment) and back.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import inspect
import io
import os
import re
import shutil
import sys
import tokenize
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from trainer.errors import TrainerError

__all__ = ["add_config_arguments", "config_field_help", "config_kwargs", "existing_file",
           "guarded", "load_policy", "nonnegative_int", "positive_int", "prepare_output",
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


def load_policy(path: str | os.PathLike[str]) -> Any:
    """``agent_node.checkpoint.load_checkpoint(path)``; a missing or damaged file is a
    :class:`TrainerError` ("cannot load checkpoint PATH: why") for the one-line error path."""
    from agent_node.checkpoint import CheckpointError, load_checkpoint  # torch: where used

    try:
        return load_checkpoint(path)
    except CheckpointError as exc:
        raise TrainerError(f"cannot load checkpoint {path}: {exc}") from exc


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


# ------------------------------------------------------------------ config dataclasses -> CLI


def config_field_help(cls: type) -> dict[str, str]:
    """Each field's documentation: its trailing ``# comment``, else the ``#`` lines just above
    it (a section rule ``# -- name ----`` is not documentation)."""
    source = inspect.getsource(cls)
    help_of: dict[str, str] = {}
    above: list[str] = []
    line_field: dict[int, str] = {}
    for number, line in enumerate(source.splitlines(), 1):
        m = re.match(r"\s{4}(\w+)\s*:", line)
        if m and not line.lstrip().startswith("#"):
            line_field[number] = m.group(1)
    trailing: dict[int, str] = {}
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            text = tok.string.lstrip("#:").strip()
            if tok.line.strip().startswith("#"):
                comments[tok.start[0]] = text
            else:
                trailing[tok.start[0]] = text
    for number in range(1, len(source.splitlines()) + 1):
        if number in comments:
            text = comments[number]
            above = [] if text.startswith("--") else [*above, text]
            continue
        name = line_field.get(number)
        if name is not None:
            help_of[name] = trailing.get(number) or " ".join(above)
        above = []
    return help_of


def _optional(kind: Callable[[str], Any]) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        return None if text.lower() == "none" else kind(text)
    parse.__name__ = getattr(kind, "__name__", "value")
    return parse


def _names(text: str) -> tuple[str, ...]:
    """A comma-separated list of names."""
    return tuple(c.strip() for c in text.split(",") if c.strip())


_KINDS: dict[str, Callable[[str], Any]] = {"int": int, "float": float, "str": str,
                                           "tuple[str,...]": _names}


def add_config_arguments(
    parser: argparse.ArgumentParser | Any, cls: type, *, skip: Sequence[str] = (),
    aliases: Mapping[str, Sequence[str]] | None = None,
    choices: Mapping[str, Sequence[str]] | None = None, prefix: str = "",
    defaults: Mapping[str, Any] | None = None,
    types: Mapping[str, Callable[[str], Any]] | None = None,
) -> None:
    """One option per field of the dataclass ``cls`` (except ``skip``): ``--field-name`` (and
    its ``aliases``, e.g. names kept from before), typed from the field's annotation (``X |
    None`` also takes ``none``; a bool is ``--x`` / ``--no-x``; a tuple of names is one
    comma-separated word; ``types`` names a checked parser such as :func:`positive_int`), its
    default the field's (or the command's own in ``defaults``),
    its help the field's comment (:func:`config_field_help`). The option's ``dest`` is the
    field's name (with ``prefix``: ``--<prefix>-field-name``, dest ``<prefix>_<field>``), so
    :func:`config_kwargs` reads it back."""
    head = f"{prefix}_" if prefix else ""
    docs = config_field_help(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        dest = head + f.name
        flags = [f"--{dest.replace('_', '-')}", *((aliases or {}).get(f.name, ()))]
        factory: Any = f.default_factory
        default = f.default if f.default is not dataclasses.MISSING else factory()
        default = (defaults or {}).get(f.name, default)
        text = docs.get(f.name, "").replace("%", "%%")
        annotation = str(f.type).replace(" ", "")
        if annotation == "bool":
            parser.add_argument(*flags, dest=dest, action=argparse.BooleanOptionalAction,
                                default=default, help=f"{text} (default %(default)s)".strip())
            continue
        optional = annotation.endswith("|None")
        kind = (types or {}).get(f.name) or _KINDS.get(annotation.removesuffix("|None"))
        if kind is None:
            raise TypeError(f"{cls.__name__}.{f.name}: no option for type {f.type}")
        shown = ",".join(default) if isinstance(default, tuple) else "%(default)s"
        parser.add_argument(*flags, dest=dest, type=_optional(kind) if optional else kind,
                            default=default, choices=(choices or {}).get(f.name),
                            metavar=None if (choices or {}).get(f.name) else f.name.upper(),
                            help=f"{text} (default {shown})".strip())


def config_kwargs(cls: type, args: argparse.Namespace, skip: Sequence[str] = (),
                  prefix: str = "") -> dict[str, Any]:
    """The fields of ``cls`` (except ``skip``) that ``args`` holds (under ``prefix`` as
    :func:`add_config_arguments` named them), as constructor keywords."""
    head = f"{prefix}_" if prefix else ""
    return {f.name: getattr(args, head + f.name) for f in dataclasses.fields(cls)
            if f.name not in skip and hasattr(args, head + f.name)}
