"""House style is checked, not hoped for: ruff (99 columns, pyflakes, pycodestyle) on the whole
tree and mypy on the pure cores (configured in ruff.toml and mypy.ini at the repo root)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO, text=True,
                          capture_output=True, timeout=600)


def test_ruff_is_clean():
    out = _run("ruff", "check", "--no-cache", ".")
    assert out.returncode == 0, out.stdout + out.stderr


def test_mypy_is_clean_on_the_cores():
    out = _run("mypy", "--no-incremental")
    assert out.returncode == 0, out.stdout + out.stderr


#: the word for one sitting of the team's work, spelled in two parts so this file passes its own
#: check: history is dated (2026-12-21) or named by commit, never counted in such periods
WORK_PERIOD = re.compile(r"\b" + "ses" + r"sions?\b", re.IGNORECASE)
#: technical phrases with that word that may stay, each with its reason (none: a POSIX one
#: is written "process group", and ``start_new_session`` does not match the word)
WORK_PERIOD_ALLOWED: tuple[str, ...] = ()
#: tracked files that are not text
BINARY_SUFFIXES = (".pt", ".png", ".jpg", ".gz", ".mcap", ".db3", ".zip", ".npz", ".npy", ".pdf")
#: folders of an export without .git that hold no tracked text (build output, runs, bags)
UNTRACKED_DIRS = {"build", "install", "log", "results", "runs", "bags", "__pycache__"}


def _tracked_files() -> list[Path]:
    """The checkout's tracked files (git's list; in an export without .git, its tree)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True,
                             check=True, timeout=60).stdout
        return [REPO / p for p in out.decode().split("\0") if p]
    except (OSError, subprocess.SubprocessError):
        return [p for p in REPO.rglob("*") if p.is_file() and not any(
            part.startswith(".") or part in UNTRACKED_DIRS
            for part in p.relative_to(REPO).parts[:-1])]


def test_history_is_dated_not_counted_in_work_periods():
    bad = []
    for path in _tracked_files():
        if path.suffix in BINARY_SUFFIXES or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data:
            continue
        for number, line in enumerate(data.decode("utf-8", "replace").splitlines(), 1):
            if WORK_PERIOD.search(line) and not any(a in line for a in WORK_PERIOD_ALLOWED):
                bad.append(f"{path.relative_to(REPO)}:{number}: {line.strip()[:90]}")
    assert not bad, ("history counted in work periods; date it (2026-12-21) or name the "
                     "commit instead:\n" + "\n".join(bad))
