"""Every shipped policy file has a card in models/README.md, and every card names a shipped file.

A card is a ``### `PATH``` heading (what the file is, its lineage, the command that made it and
its figures); a file listed only in a table row does not count, since a table row is where a
removed file is remembered. The shipped files are the tracked ``models/**/*.pt`` and the agent
node's default policy.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CARDS = REPO / "models" / "README.md"
DEFAULT = "agent_node/agent_node/data/default.pt"


def shipped() -> set[str]:
    """The policy files of the checkout (git's list where there is one, else the tree's)."""
    try:
        out = subprocess.run(["git", "ls-files", "models/**/*.pt", "models/*.pt"], cwd=REPO,
                             text=True, capture_output=True, check=True, timeout=60).stdout
        files = set(out.split())
    except (OSError, subprocess.SubprocessError):
        files = set()
    if not files:  # an export without .git
        files = {p.relative_to(REPO).as_posix() for p in (REPO / "models").rglob("*.pt")}
    return files | {DEFAULT}


def cards() -> set[str]:
    return set(re.findall(r"^### `([^`]+)`\s*$", CARDS.read_text(), re.MULTILINE))


def test_every_shipped_checkpoint_has_a_card():
    missing = sorted(shipped() - cards())
    assert not missing, f"models/README.md has no card (### `PATH`) for: {', '.join(missing)}"


def test_every_card_names_a_shipped_checkpoint():
    stale = sorted(c for c in cards() - shipped() if not (REPO / c).is_file())
    assert not stale, f"models/README.md has cards for files that are not shipped: {stale}"


def test_every_card_says_what_where_from_how_made_and_what_it_measured():
    text = CARDS.read_text()
    for path in sorted(cards()):
        body = text.split(f"### `{path}`", 1)[1].split("\n### ", 1)[0].split("\n## ", 1)[0]
        for field in ("**What:**", "**Lineage:**", "**Made**", "**Figures"):
            assert field in body, f"models/README.md, card of {path}: no {field}"


#: docs/protocol.md: every method of the comparison starts from its scenario's clean clone
PROTOCOL_METHODS = ("mappo", "risk_only", "rccmarl", "ernie")


def test_the_protocol_checkpoints_say_their_making_and_start_from_the_clean_clone():
    from agent_node.checkpoint import load_checkpoint

    checked = 0
    for scenario in ("S1", "S2"):
        clone = REPO / "models" / scenario / "bc" / "clone_seed0.pt"
        files = [REPO / f for f in sorted(shipped())
                 if re.fullmatch(rf"models/{scenario}/({'|'.join(PROTOCOL_METHODS)})/seed\d+\.pt",
                                 f)]
        if not files:
            continue
        clone_id = load_checkpoint(clone).checkpoint_id
        for path in files:
            ck = load_checkpoint(path)
            lineage = ck.meta.get("lineage")
            assert isinstance(lineage, list) and lineage, f"{path}: no lineage in the file"
            own = lineage[-1]
            assert own["method"] == ck.method, path
            assert own["iterations"] == ck.meta["iteration"] == ck.meta["iterations"], path
            assert own["init"] == ck.meta["init_checkpoint_id"] == clone_id, (
                f"{path} started from {own['init']}, not the clean clone {clone_id}")
            checked += 1
    assert checked >= 1
