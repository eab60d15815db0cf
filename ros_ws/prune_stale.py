"""Drop the copies of modules that a package's source no longer has, from build/ and install/.

setuptools copies a package's files into ``build/<pkg>/build/lib`` and from there into
``install/<pkg>/lib/python3.X/site-packages``; it never deletes. A module that was moved or
removed in the source would still import from a reused workspace (after the trainer's split,
``trainer.losses`` did). ``ros_ws/setup.sh`` runs this before every build:

    python ros_ws/prune_stale.py REPO WS
"""

from __future__ import annotations

import sys
from pathlib import Path


def copies_of(ws: Path, pkg: str) -> list[Path]:
    """The folders where colcon keeps copies of package ``pkg``'s modules."""
    roots = [ws / "build" / pkg / "build" / "lib" / pkg]
    roots += sorted((ws / "install" / pkg / "lib").glob(f"python3*/site-packages/{pkg}"))
    return [r for r in roots if r.is_dir()]


def prune(repo: Path, ws: Path) -> list[Path]:
    """Remove every copied ``.py`` file of each ament_python package (``REPO/<pkg>/setup.py``)
    that ``REPO/<pkg>/<pkg>/`` does not have; return what was removed."""
    removed = []
    for setup in sorted(repo.glob("*/setup.py")):
        pkg = setup.parent.name
        src = setup.parent / pkg
        for root in copies_of(ws, pkg):
            for copy in sorted(root.rglob("*.py")):
                if not (src / copy.relative_to(root)).exists():
                    copy.unlink()
                    removed.append(copy)
    return removed


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: prune_stale.py REPO WS", file=sys.stderr)
        return 2
    ws = Path(argv[1])
    for path in prune(Path(argv[0]), ws):
        print(f"[setup] removed stale {path.relative_to(ws)} (no longer in the source)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
