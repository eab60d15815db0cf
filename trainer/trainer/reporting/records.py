"""Episode records of the evaluation: reading them, and packing them into a committed archive.

``python -m trainer.evaluate`` appends every finished episode to ``<out>/episodes.jsonl`` (one
JSON object a line: ``checkpoint_id``, ``label``, ``condition``, ``settings`` and ``episode``).
Those folders live under the ignored ``results/``; this module makes their content survive a
machine change (the command is :mod:`trainer.reporting.pack_episodes`)::

    python -m trainer.pack_episodes --out docs/episodes/S1.jsonl.gz results/S1_50_seed0 ...

merges the records of the given folders or files (and of ``--out`` itself, if it exists) into one
gzip archive, one line per distinct episode (same checkpoint id, condition, episode seed and
attack settings: the key ``--resume`` uses), sorted, with the per-tick action deviations of
Fig. 8 rounded to ``--deviation-decimals`` (3: a thousandth of an action, invisible in the
figure, a fifth of the size). ``python -m trainer.evaluate --reuse docs/episodes/S1.jsonl.gz``
reads such an archive (or any episode folder) back instead of running those episodes again.
"""

from __future__ import annotations

import gzip
import json
import logging
import os
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from trainer.errors import TrainerError

__all__ = ["RecordFile", "episode_key", "pack", "read_record", "record_files",
           "unique_records"]

_LOG = logging.getLogger(__name__)

#: One record line: what it must hold (``--resume``'s key and the episode's metrics).
_FIELDS = ("checkpoint_id", "condition", "settings", "episode")


def episode_key(entry: dict[str, Any]) -> tuple[str, str, int, str]:
    """What makes two record lines the same episode: checkpoint id, condition, seed, settings."""
    return (str(entry["checkpoint_id"]), str(entry["condition"]),
            int(entry["episode"]["seed"]), json.dumps(entry["settings"], sort_keys=True))


class RecordFile:
    """The readable lines of one record file (``.jsonl``, or ``.jsonl.gz`` for an archive).

    ``entries`` are the parsed lines; ``good_bytes`` is the length of the file without a partial
    last line (a run killed while writing leaves one: it is dropped with a warning). Any other
    unreadable line, or a gzip stream that does not decompress, raises a :class:`TrainerError`
    that names the file as damaged.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
            raw = self.path.read_bytes()
        except OSError as exc:
            raise TrainerError(f"episode record {self.path} cannot be read "
                               f"({exc.strerror or exc})") from None
        gz = self.path.name.endswith(".gz")
        if gz:
            try:
                raw = gzip.decompress(raw)
            except (OSError, EOFError, zlib.error) as exc:
                raise TrainerError(f"episode archive {self.path} is damaged (not a complete "
                                   f"gzip stream: {exc})") from None
        self.entries: list[dict[str, Any]] = []
        self.good_bytes = len(raw)
        lines = raw.split(b"\n")
        for number, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
                if not isinstance(entry, dict) or any(k not in entry for k in _FIELDS):
                    raise KeyError(f"a line needs {', '.join(_FIELDS)}")
                episode_key(entry)
            except (ValueError, KeyError, TypeError) as exc:
                if not gz and number == len(lines) and not raw.endswith(b"\n"):
                    _LOG.warning("%s: dropped a partial last line (a run stopped while "
                                 "writing it); that episode runs again", self.path)
                    self.good_bytes = len(raw) - len(line)
                    break
                raise TrainerError(f"episode record {self.path} is damaged at line {number} "
                                   f"({type(exc).__name__}: {exc}); remove that line or the "
                                   "file to run those episodes again") from None
            self.entries.append(entry)


def record_files(source: str | os.PathLike[str]) -> list[Path]:
    """The record files of ``source``: itself if a file, else its ``episodes*.jsonl`` and
    ``*.jsonl.gz`` (sorted); a missing source or a folder without records is an error."""
    p = Path(source)
    if p.is_file():
        return [p]
    if not p.is_dir():
        raise TrainerError(f"{p}: no such episode record (give an evaluation folder, its "
                           "episodes.jsonl or a .jsonl.gz archive)")
    found = sorted(set(p.glob("episodes*.jsonl")) | set(p.glob("*.jsonl.gz")))
    if not found:
        raise TrainerError(f"{p} holds no episode records (episodes*.jsonl or *.jsonl.gz)")
    return found


def read_record(sources: list[str | os.PathLike[str]]) -> Iterator[dict[str, Any]]:
    """Every record line of ``sources`` (folders or files, in the order given)."""
    for source in sources:
        for path in record_files(source):
            yield from RecordFile(path).entries


def unique_records(entries: Iterable[dict[str, Any]]) -> tuple[list[dict[str, Any]], int]:
    """The first line of every distinct episode (:func:`episode_key`), in reading order, and the
    number of later lines dropped as repeats (an episode reused into a folder and also read from
    its archive)."""
    seen: set[tuple[str, str, int, str]] = set()
    kept = []
    repeats = 0
    for entry in entries:
        key = episode_key(entry)
        if key in seen:
            repeats += 1
            continue
        seen.add(key)
        kept.append(entry)
    return kept, repeats


def _round_deviation(dev: Any, decimals: int) -> Any:
    return [[[None if x is None else round(float(x), decimals) for x in a] for a in t]
            for t in dev]


def pack(sources: list[str | os.PathLike[str]], out: str | os.PathLike[str],
         deviation_decimals: int = 3) -> dict[str, int]:
    """Merge the records of ``sources`` (and of ``out`` if it exists) into the archive ``out``.

    One line per distinct episode (:func:`episode_key`; the first one read wins), sorted by that
    key, deviations rounded; written to a temporary file and renamed, so an interrupted run
    leaves the old archive. Returns the counts (``episodes``, ``duplicates``, ``bytes``).
    """
    out_path = Path(out)
    if not out_path.name.endswith(".jsonl.gz"):
        raise TrainerError(f"--out {out_path} must end in .jsonl.gz (a gzip of JSON lines)")
    inputs: list[str | os.PathLike[str]] = [out_path] if out_path.exists() else []
    entries, duplicates = unique_records(read_record([*inputs, *sources]))
    merged: dict[tuple[str, str, int, str], dict[str, Any]] = {}
    for entry in entries:
        episode = dict(entry["episode"])
        if episode.get("deviation") is not None:
            episode["deviation"] = _round_deviation(episode["deviation"], deviation_decimals)
        merged[episode_key(entry)] = {**entry, "episode": episode}
    body = "".join(json.dumps(merged[k], separators=(",", ":"), allow_nan=False) + "\n"
                   for k in sorted(merged))
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + ".tmp")
    with open(tmp, "wb") as fh:
        # mtime 0 and no file name: the same episodes give the same bytes (a quiet git diff)
        with gzip.GzipFile(filename="", mode="wb", fileobj=fh, compresslevel=9, mtime=0) as gz:
            gz.write(body.encode())
    os.replace(tmp, out_path)
    return {"episodes": len(merged), "duplicates": duplicates,
            "bytes": out_path.stat().st_size}
