"""Copy a bag into a fresh, properly closed rosbag2 MCAP bag: repair, convert, filter.

``python -m trainer.bag_repair SRC DST [--topics GLOB ...]`` reads SRC with
:func:`trainer.bags.bagio.open_bag` (so it also takes a recorder's SIGKILLed bag without
metadata.yaml, a bag with a stale metadata.yaml, or a sqlite3 bag from ``ros2 bag record``) and
writes every message (or the selected topics), bytes unchanged, into DST with a summary and a
metadata.yaml, so tools that need an index (``ros2 bag info``, Foxglove seeking) work on it.
Pure: no rclpy.
"""

from __future__ import annotations

import argparse
import fnmatch
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from trainer.bags.bagio import BagError, BagWriter, WriteSummary, open_bag

__all__ = ["convert_bag", "main"]

_LOG = logging.getLogger(__name__)


def convert_bag(src: str | os.PathLike[str], dst: str | os.PathLike[str], *,
                topics: Sequence[str] = (), chunk_size_bytes: int = 1024 * 1024
                ) -> WriteSummary:
    """Copy ``src`` into the new bag ``dst`` (topics: globs to keep; empty keeps all)."""
    bag = open_bag(src)
    with BagWriter(dst, chunk_size_bytes=chunk_size_bytes,
                   custom_data={"rccmarl.writer": "convert", "rccmarl.source": str(src)}) as out:
        for raw in bag.messages():
            if topics and not any(fnmatch.fnmatchcase(raw.topic, p) for p in topics):
                continue
            if not out.has_topic(raw.topic):
                if raw.msgtype not in out.store.types:
                    _LOG.warning("skipping %s: type %s unknown to the typestore", raw.topic,
                                 raw.msgtype)
                    continue
                out.add_topic(raw.topic, raw.msgtype)
            out.write_raw(raw.topic, raw.log_time_ns, raw.data)
        counts, first, last = dict(out.counts), out.first_time_ns or 0, out.last_time_ns
    for note in bag.notes:
        _LOG.info("%s", note)
    if not counts or not sum(counts.values()):
        raise BagError(f"{src}: nothing to convert (no messages on the selected topics)")
    return WriteSummary(path=Path(dst), message_counts=counts, start_time_ns=first,
                        end_time_ns=last, next_time_ns=last,
                        size_bytes=sum(p.stat().st_size for p in Path(dst).glob("*")))


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m trainer.bag_repair SRC DST [--topics GLOB ...]``."""
    parser = argparse.ArgumentParser(prog="python -m trainer.bag_repair", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("src", help="bag directory, .mcap or .db3 file")
    parser.add_argument("dst", help="new bag directory (must not exist)")
    parser.add_argument("--topics", nargs="*", default=[], help="topic globs to keep")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        summary = convert_bag(args.src, args.dst, topics=args.topics)
    except BagError as exc:
        print(f"convert: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {summary.num_messages} messages on {len(summary.message_counts)} topics, "
          f"{summary.size_bytes / 2**20:.2f} MiB: {summary.path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
