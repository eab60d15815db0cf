"""Compare two bags message by message: are two recorded episodes the same bits?

    ros2 run trainer bag_compare BAG_A BAG_B [--leaves LEAF ...]

Every message on the per-vehicle topics whose leaf is given (by default the camera frames, the
attacked frames, features, controls and states: what a lockstep episode computes) is keyed by
topic and header stamp (simulation time, so the key is the same in both runs whatever the
wall clock did) and reduced to the SHA-256 of its serialised payload. The command prints how
many messages each bag holds on those topics and, where they differ, the earliest keys that
differ, per topic; exit 0 when the bags hold the same payloads, 1 when they differ, 2 when a
bag cannot be read. Timing-dependent topics (attack reports with durations, step info with
wall-clock rates) are left out on purpose. Pure: no rclpy.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from rccmarl_common import contract as wire
from trainer.bags.bagio import BagError, deserialize, open_bag, stamp_to_ns

__all__ = ["DEFAULT_LEAVES", "BagDiff", "compare_bags", "digests", "main"]

#: the per-vehicle leaves a lockstep episode computes
DEFAULT_LEAVES = (wire.LEAF_IMAGE, wire.LEAF_ATTACKED_IMAGE, wire.LEAF_FEATURES,
                  wire.LEAF_CONTROL, wire.LEAF_STATE)

Key = tuple[str, int]  # (topic, header stamp in ns)


def digests(path: str | os.PathLike[str], leaves: Iterable[str] = DEFAULT_LEAVES
            ) -> dict[Key, list[str]]:
    """SHA-256 of every message on ``/vehicle_k/<leaf>``, by (topic, stamp), in bag order
    (a key can hold several messages: a republished frame, say)."""
    wanted = tuple(leaves)
    out: dict[Key, list[str]] = defaultdict(list)
    for raw in open_bag(path).messages():
        parsed = wire.parse_vehicle_topic(raw.topic)
        if parsed is None or parsed[1] not in wanted:
            continue
        stamp = stamp_to_ns(deserialize(raw.data, raw.msgtype).header.stamp)
        out[(raw.topic, stamp)].append(hashlib.sha256(bytes(raw.data)).hexdigest())
    return dict(out)


@dataclass
class BagDiff:
    """Where two bags' digests differ: per topic, the stamps in one only or with other bytes."""

    counts: tuple[int, int]
    only_a: dict[str, list[int]] = field(default_factory=dict)
    only_b: dict[str, list[int]] = field(default_factory=dict)
    changed: dict[str, list[int]] = field(default_factory=dict)

    @property
    def identical(self) -> bool:
        return not (self.only_a or self.only_b or self.changed)

    def first_difference_ns(self) -> int | None:
        """The earliest stamp at which the bags differ (None when identical)."""
        stamps = [s for part in (self.only_a, self.only_b, self.changed)
                  for v in part.values() for s in v]
        return min(stamps) if stamps else None

    def lines(self, show: int = 3) -> list[str]:
        """A human report: the counts, then each differing topic's earliest stamps."""
        out = [f"messages compared: {self.counts[0]} in A, {self.counts[1]} in B"]
        for label, part in (("differ", self.changed), ("only in A", self.only_a),
                            ("only in B", self.only_b)):
            for topic in sorted(part):
                stamps = sorted(part[topic])
                head = ", ".join(f"{s / 1e9:.3f} s" for s in stamps[:show])
                more = f" (+{len(stamps) - show} more)" if len(stamps) > show else ""
                out.append(f"{topic}: {len(stamps)} {label}, first at {head}{more}")
        first = self.first_difference_ns()
        out.append("identical" if first is None
                   else f"first difference at simulation time {first / 1e9:.3f} s")
        return out


def compare_bags(a: str | os.PathLike[str], b: str | os.PathLike[str],
                 leaves: Iterable[str] = DEFAULT_LEAVES) -> BagDiff:
    """Compare the digests of two bags (see the module docstring)."""
    leaves = tuple(leaves)
    da, db = digests(a, leaves), digests(b, leaves)
    diff = BagDiff(counts=(sum(map(len, da.values())), sum(map(len, db.values()))))
    for key in sorted(da.keys() | db.keys()):
        topic, stamp = key
        if key not in db:
            diff.only_a.setdefault(topic, []).append(stamp)
        elif key not in da:
            diff.only_b.setdefault(topic, []).append(stamp)
        elif da[key] != db[key]:
            diff.changed.setdefault(topic, []).append(stamp)
    return diff


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``ros2 run trainer bag_compare BAG_A BAG_B [--leaves LEAF ...]``."""
    parser = argparse.ArgumentParser(prog="ros2 run trainer bag_compare", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag_a", help="bag directory or .mcap file")
    parser.add_argument("bag_b", help="bag directory or .mcap file")
    parser.add_argument("--leaves", nargs="+", default=list(DEFAULT_LEAVES), metavar="LEAF",
                        help="per-vehicle topic leaves to compare (default: %(default)s)")
    args = parser.parse_args(argv)
    try:
        diff = compare_bags(args.bag_a, args.bag_b, args.leaves)
    except BagError as exc:
        print(f"bag_compare: {exc}", file=sys.stderr)
        return 2
    if not sum(diff.counts):
        print(f"bag_compare: no messages on the leaves {', '.join(args.leaves)} in either bag",
              file=sys.stderr)
        return 2
    print("\n".join(diff.lines()))
    return 0 if diff.identical else 1


if __name__ == "__main__":
    sys.exit(main())
