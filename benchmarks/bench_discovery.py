"""How long a participant that joins a running graph takes to see every node of it.

    source ros_ws/env.sh && python benchmarks/bench_discovery.py [--joins 10] [--load 2]
        [--profiles before,now]

For each profile it starts the README's lockstep graph (``ros2 run trainer record``, the sim
with ``episodes:=0``, three agents) on a private domain (the project's domain lock, loopback
only), with every process of the case, joiners included, on that Fast DDS profile
(``FASTRTPS_DEFAULT_PROFILES_FILE``):

- ``before``: the profile the nodes ran with until 2026-12-24, the writers' heartbeat alone
  (``fastdds.profile_xml(discovery=False)``);
- ``now``: the project's profile (:mod:`rccmarl_common.fastdds`: also the participants'
  announcement period and UDP receive buffer).

Once the episodes run, ``--joins`` times one after another a fresh process makes a
participant (as ``ros2 node list`` does) and polls the graph every 20 ms until it has seen all
five nodes (15 s at most). ``--load`` CPU-bound processes run beside the whole case, as the
test suite's own processes do in CI. Prints per profile the seconds to the last node (median,
max over joins) and the UDP datagrams the kernel dropped for a full receive buffer during the
joins (``RcvbufErrors`` in /proc/net/snmp: machine-wide, so run it alone).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

NODES = ("/sim", "/recorder", "/vehicle_1/agent", "/vehicle_2/agent", "/vehicle_3/agent")

#: the joiner: prints the seconds until it saw every node of NODES (or 99 if it never did)
JOINER = """
import sys, time
t0 = time.monotonic()
import rclpy
rclpy.init()
node = rclpy.create_node('_bench_joiner', start_parameter_services=False)
want, last = set(sys.argv[1:]), 99.0
while time.monotonic() - t0 < 15.0:
    rclpy.spin_once(node, timeout_sec=0.02)
    seen = {ns.rstrip('/') + '/' + n for n, ns in node.get_node_names_and_namespaces()}
    if want <= seen:
        last = time.monotonic() - t0
        break
print(f'{last:.3f}')
"""


def rcvbuf_errors() -> int:
    """The kernel's count of UDP datagrams dropped for a full receive buffer."""
    with open("/proc/net/snmp") as f:
        rows = [line.split() for line in f if line.startswith("Udp:")]
    return int(rows[1][rows[0].index("RcvbufErrors")])


def _burn() -> None:
    while True:
        pass


def run_case(profile: str, joins: int) -> tuple[list[float], int]:
    """The lockstep graph on ``profile``; seconds to see every node per join, drops."""
    from rccmarl_common import fastdds
    from rccmarl_common.processes import ProcessGroup, publisher

    logdir = tempfile.mkdtemp(prefix=f"bench_discovery_{profile}_")
    xml = os.path.join(logdir, "profile.xml")
    with open(xml, "w") as f:
        f.write(fastdds.profile_xml(discovery=profile == "now"))
    group = ProcessGroup(logdir, stop_signals=(signal.SIGINT,), stop_timeout_s=20.0,
                         env={fastdds.PROFILES_ENV: xml})
    try:
        group.start_command(["ros2", "run", "trainer", "record", "--ros-args", "-p",
                             f"output:={logdir}/bag"], name="recorder")
        sim = group.start_command(
            ["ros2", "run", "sim_node", "sim", "--ros-args", "-p", "scenario:=S1", "-p",
             "mode:=lockstep", "-p", "recorders:=1", "-p", "episodes:=0"], name="sim")
        for k in (1, 2, 3):
            group.start_command(["ros2", "run", "agent_node", "agent", "--ros-args", "-r",
                                 f"__ns:=/vehicle_{k}", "-p", f"vehicle_id:={k}"],
                                name=f"agent{k}")
        group.wait_ready([publisher("/sim/step_info", node="/sim")], 120.0, watch=[sim])
        deadline = time.monotonic() + 180.0
        while "episode 1:" not in sim.log():  # the first episode ended: the graph is up
            group.check_alive([sim])
            if time.monotonic() > deadline:
                raise RuntimeError(f"no episode ended in 180 s; logs in {logdir}")
            time.sleep(0.5)
        before = rcvbuf_errors()
        times = []
        for _ in range(joins):
            out = subprocess.run([sys.executable, "-c", JOINER, *NODES], env=group.env,
                                 capture_output=True, text=True, timeout=60, check=True)
            times.append(float(out.stdout.split()[-1]))
        return times, rcvbuf_errors() - before
    finally:
        group.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--joins", type=int, default=10)
    p.add_argument("--load", type=int, default=2, help="CPU-bound processes beside")
    p.add_argument("--profiles", default="before,now")
    args = p.parse_args(argv)
    profiles = args.profiles.split(",")
    if args.joins < 1 or args.load < 0 or not set(profiles) <= {"before", "now"}:
        p.error("--joins >= 1, --load >= 0, --profiles from before,now")
    burners = [multiprocessing.Process(target=_burn, daemon=True) for _ in range(args.load)]
    for b in burners:
        b.start()
    try:
        for profile in profiles:
            times, drops = run_case(profile, args.joins)
            t = np.array(times)
            print(f"{profile:6s}: last node seen after median {np.median(t):.2f} s, "
                  f"max {t.max():.2f} s over {len(t)} joins "
                  f"({int((t > 3.0).sum())} over 3 s); datagrams dropped: {drops}")
    finally:
        for b in burners:
            b.terminate()
    return 0


if __name__ == "__main__":
    sys.exit(main())
