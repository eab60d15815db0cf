"""``python -m trainer.pack_episodes``: evaluation episode records into one archive.

    python -m trainer.pack_episodes --out docs/episodes/S1.jsonl.gz results/S1_50_seed0 ...

What it merges and how is :func:`trainer.reporting.records.pack`'s (see that module).
"""

from __future__ import annotations

import argparse
import logging

from trainer.cli import guarded, nonnegative_int
from trainer.reporting.records import pack

__all__ = ["main"]


@guarded("python -m trainer.pack_episodes")
def main(argv: list[str] | None = None) -> int:
    """CLI entry point; see the module docstring."""
    parser = argparse.ArgumentParser(
        prog="python -m trainer.pack_episodes",
        description="Merge evaluation episode records (folders of `trainer.evaluate`, their "
        "episodes.jsonl, or archives) into one gzip archive that `trainer.evaluate --reuse` "
        "reads back.")
    parser.add_argument("sources", nargs="+", help="evaluation folders or record files")
    parser.add_argument("--out", required=True,
                        help="the archive (.jsonl.gz); an existing one is merged in")
    parser.add_argument("--deviation-decimals", type=nonnegative_int, default=3,
                        help="decimals kept of Fig. 8's per-tick action deviations")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    counts = pack(args.sources, args.out, args.deviation_decimals)
    print(f"{args.out}: {counts['episodes']} episodes ({counts['duplicates']} duplicate lines "
          f"dropped), {counts['bytes']} bytes")
    return 0
