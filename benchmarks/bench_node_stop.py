"""How long a node takes to stop: Ctrl-C to exit, with and without the project's DDS profile.

    source ros_ws/env.sh && python benchmarks/bench_node_stop.py [--repeats 3]

Each repeat starts the README's graph (``ros2 run sim_node sim`` in lockstep with
``episodes:=0``, three ``ros2 run agent_node agent``) on a private domain through the
project's process runner, lets it tick for a few seconds, then sends SIGINT to every node at
once and times each node from the signal to its exit. A stopping node waits (bounded,
``node_util.FLUSH_BUDGET_S``) until its readers have acknowledged its last messages; a Fast
DDS reader acknowledges small samples when the writer's heartbeat asks.

Two cases, alternated in one run so the machine's load is the same:

- ``default``: Fast DDS's own writer heartbeat (3 s): ``FASTRTPS_DEFAULT_PROFILES_FILE``
  names a profile with no settings, so the nodes keep every default;
- ``project``: the nodes' own profile (:mod:`rccmarl_common.fastdds`, heartbeat 0.1 s).

Prints per case each node's median stop time, the slowest stop, and the ratio to default.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import tempfile
import time
from pathlib import Path

NODES = ("sim", "agent1", "agent2", "agent3")
EMPTY_PROFILE = ('<?xml version="1.0" encoding="UTF-8" ?>\n<profiles xmlns='
                 '"http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"/>\n')


def one_stop(case: str, workdir: Path, tick_s: float) -> dict[str, float]:
    """Start the graph, let it tick, SIGINT every node at once; seconds to exit per node."""
    from rccmarl_common import contract as wire
    from rccmarl_common import fastdds
    from rccmarl_common.node_util import ros2_run_command
    from rccmarl_common.processes import ProcessGroup, publisher
    from trainer.live.live_eval import agent_ready

    env: dict[str, str] = {}
    if case == "default":
        empty = workdir / "empty_profile.xml"
        empty.write_text(EMPTY_PROFILE)
        env[fastdds.PROFILES_ENV] = str(empty)
    group = ProcessGroup(Path(tempfile.mkdtemp(prefix=f"stop_{case}_", dir=workdir)),
                         stop_timeout_s=20.0)
    try:
        procs = {"sim": group.start_command(ros2_run_command("sim_node", "sim", params={
            "mode": "lockstep", "episodes": 0, "max_ticks": 100000}), name="sim", env=env)}
        for k in (1, 2, 3):
            procs[f"agent{k}"] = group.start_command(ros2_run_command(
                "agent_node", "agent", params={"vehicle_id": k},
                namespace=wire.vehicle_namespace(k)), name=f"agent{k}", env=env)
        group.wait_ready([publisher(wire.TOPIC_STEP_INFO, node="/sim"),
                          *(agent_ready(k) for k in (1, 2, 3))], 120.0,
                         watch=list(procs.values()))
        time.sleep(tick_s)
        start = time.monotonic()
        for p in procs.values():
            p.signal_group(signal.SIGINT)
        took: dict[str, float] = {}
        while len(took) < len(procs) and time.monotonic() - start < 30.0:
            for name, p in procs.items():
                if name not in took and not p.running():
                    took[name] = time.monotonic() - start
            time.sleep(0.01)
        return took
    finally:
        group.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--tick-s", type=float, default=3.0,
                        help="how long the graph ticks before the stop")
    args = parser.parse_args()
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # the network rule
    workdir = Path(tempfile.mkdtemp(prefix="bench_node_stop_"))
    runs: dict[str, list[dict[str, float]]] = {"default": [], "project": []}
    for _ in range(args.repeats):
        for case in runs:
            runs[case].append(one_stop(case, workdir, args.tick_s))
    medians = {}
    for case, stops in runs.items():
        per_node = {n: statistics.median(s.get(n, float("nan")) for s in stops) for n in NODES}
        medians[case] = statistics.median(per_node.values())
        worst = max(max(s.values()) for s in stops)
        print(f"{case:8s} median stop per node: "
              + ", ".join(f"{n} {v:.2f} s" for n, v in per_node.items())
              + f"; slowest {worst:.2f} s")
    print(f"project / default (median of the nodes' medians): "
          f"{medians['project'] / medians['default']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
