"""Compare the episodes of two evaluation record sets, e.g. ``--batch 8`` against ``--batch 1``.

    PYTHONPATH=sim_node:agent_node:attacker_node:trainer:rccmarl_common \\
        python benchmarks/compare_records.py A B [--conditions none,all] [--ignore batch]

``A`` and ``B`` are evaluation folders, ``episodes*.jsonl`` files or archives of
``trainer.pack_episodes``. Episodes are matched by checkpoint id, condition and seed, and by
their settings apart from the ``--ignore`` fields (default ``batch``: the comparison of a batched
run with a one-at-a-time one). Per condition it prints how many matched episodes end with the
same status for every agent, how many are bit-identical, the mean absolute difference of the
team reward, and every episode whose statuses differ.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from typing import Any

from trainer.reporting.records import read_record


def _index(source: str, ignore: set[str], conditions: set[str] | None
           ) -> dict[tuple[str, str, int, str], dict[str, Any]]:
    out = {}
    for e in read_record([source]):
        if conditions is not None and e["condition"] not in conditions:
            continue
        settings = {k: v for k, v in e["settings"].items() if k not in ignore}
        key = (e["checkpoint_id"], e["condition"], int(e["episode"]["seed"]),
               json.dumps(settings, sort_keys=True))
        out[key] = e["episode"]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a")
    parser.add_argument("b")
    parser.add_argument("--conditions", default=None, help="comma-separated (default: all)")
    parser.add_argument("--ignore", default="batch",
                        help="comma-separated settings not compared (default batch)")
    args = parser.parse_args()
    ignore = {f for f in args.ignore.split(",") if f}
    conds = None if args.conditions is None else set(args.conditions.split(","))
    a, b = _index(args.a, ignore, conds), _index(args.b, ignore, conds)
    common = sorted(set(a) & set(b))
    if not common:
        print(f"no episode of {args.a} matches one of {args.b}")
        return 1
    per: dict[str, list[tuple[int, dict[str, Any], dict[str, Any]]]] = defaultdict(list)
    for key in common:
        per[key[1]].append((key[2], a[key], b[key]))
    for cond, rows in sorted(per.items()):
        same = [s for s, x, y in rows if x["statuses"] == y["statuses"]]
        bits = sum(x == y for _, x, y in rows)
        diff = sum(abs(x["team_reward"] - y["team_reward"]) for _, x, y in rows) / len(rows)
        print(f"{cond}: {len(rows)} episodes; every agent's status the same in {len(same)}, "
              f"bit-identical {bits}; mean |team reward A - B| {diff:.2f}")
        for seed, x, y in rows:
            if x["statuses"] != y["statuses"]:
                print(f"  seed {seed}: statuses {x['statuses']} vs {y['statuses']}, team reward "
                      f"{x['team_reward']:.1f} vs {y['team_reward']:.1f}, ticks {x['ticks']} vs "
                      f"{y['ticks']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
