"""House style is checked, not hoped for: ruff (99 columns, pyflakes, pycodestyle) on the whole
tree and mypy on the pure cores (configured in ruff.toml and mypy.ini at the repo root)."""

from __future__ import annotations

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
