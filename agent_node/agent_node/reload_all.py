"""``ros2 run agent_node reload_all PATH``: every agent of the graph loads one checkpoint.

Agents share encoded features only between equal checkpoints (a neighbour's features carry its
checkpoint id, and an agent rejects those of another model), so reloading one agent alone
cuts it off from its neighbours until they load the same file. This command finds every
``/vehicle_k/reload_checkpoint`` service in the graph (waiting until discovery settles, or
for every agent of ``--vehicles`` when given), calls them all at once and prints each
agent's answer. PATH is made absolute against the caller's folder when it exists there
(agents resolve a relative path against their own). Exit status 0 when every agent loaded
it and all now run the same checkpoint id, 1 when one refused (it keeps its old policy) or
did not answer, 2 for a usage error (no agent found, bad arguments).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from rccmarl_common import contract as wire


def _reload_services(services: dict[str, list[str]]) -> list[str]:
    """The agents' reload services among ``services`` (the graph's names), sorted."""
    suffix = "/" + wire.SERVICE_RELOAD_CHECKPOINT
    return sorted(n for n in services if n.startswith("/vehicle_") and n.endswith(suffix))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reload_all", description=__doc__.splitlines()[0])
    parser.add_argument("path", help="checkpoint file every agent loads")
    parser.add_argument("--vehicles", type=int, nargs="+", default=None, metavar="K",
                        help="the vehicle ids that must answer (default: every agent found)")
    parser.add_argument("--timeout-s", type=float, default=10.0,
                        help="longest wait for discovery and for the answers (default 10)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run agent_node reload_all``."""
    args = build_parser().parse_args(argv)
    if not args.timeout_s > 0:
        print("reload_all: --timeout-s must be > 0", file=sys.stderr)
        return 2
    path = os.path.abspath(args.path) if os.path.exists(args.path) else args.path
    from rccmarl_common.ros2cli import SPIN_TIME_S, Graph
    from rccmarl_msgs.srv import ReloadCheckpoint

    graph = Graph()
    try:
        want = ({wire.vehicle_topic(k, wire.SERVICE_RELOAD_CHECKPOINT)
                 for k in args.vehicles} if args.vehicles else None)
        # as a listing waits: an agent's services can be discovered seconds after another's
        graph.settle(lambda: (set(_reload_services(graph.services())) >= want) if want
                     else bool(_reload_services(graph.services())),
                     timeout_s=args.timeout_s, min_s=0.0 if want else SPIN_TIME_S)
        names = _reload_services(graph.services())
        if want:
            missing = sorted(want - set(names))
            if missing:
                print(f"reload_all: no agent answers on {', '.join(missing)} within "
                      f"{args.timeout_s:g} s", file=sys.stderr)
                return 2
            names = sorted(want)
        if not names:
            print(f"reload_all: no agent's {wire.SERVICE_RELOAD_CHECKPOINT} service in the "
                  f"graph within {args.timeout_s:g} s (ROS_DOMAIN_ID "
                  f"{os.environ.get('ROS_DOMAIN_ID', '0')})", file=sys.stderr)
            return 2
        clients = {n: graph.node.create_client(ReloadCheckpoint, n) for n in names}
        futures = {}
        for name, client in clients.items():
            if client.wait_for_service(timeout_sec=args.timeout_s):
                futures[name] = client.call_async(ReloadCheckpoint.Request(path=path))
        deadline = time.monotonic() + args.timeout_s
        while not all(f.done() for f in futures.values()) and time.monotonic() < deadline:
            graph.spin(0.05)
        status, ids = 0, set()
        for name in names:
            future = futures.get(name)
            if future is None or not future.done():
                print(f"{name}: no answer within {args.timeout_s:g} s")
                status = 1
                continue
            resp = future.result()
            ids.add(resp.checkpoint_id)
            print(f"{name}: {resp.message}" if resp.success
                  else f"{name}: refused, keeps {resp.checkpoint_id}: {resp.message}")
            status = status if resp.success else 1
        if len(ids) > 1:
            print(f"reload_all: the agents now run different checkpoints {sorted(ids)}",
                  file=sys.stderr)
            status = 1
        return status
    except KeyboardInterrupt:
        return 130
    finally:
        graph.close()


if __name__ == "__main__":
    raise SystemExit(main())
