"""The main job (``make demo``, ``bash scripts/demo.sh``): two full multi-node episodes with the
default policy, each recorded: one clean, one with the attacker node on all three cameras.

The clean episode is exactly what a user does by hand in five terminals (see README.md)::

    ros2 run trainer record --ros-args -p output:=bags/<name>_clean
    ros2 run sim_node sim --ros-args -p scenario:=S1 -p mode:=lockstep
    ros2 run agent_node agent --ros-args -r __ns:=/vehicle_k -p vehicle_id:=k   (k = 1, 2, 3)

and the attacked one adds the man in the middle and remaps the agents' cameras onto it::

    ros2 run attacker_node attacker --ros-args -p "targets:=[1, 2, 3]"
    ros2 run agent_node agent --ros-args -r __ns:=/vehicle_k -p vehicle_id:=k \
        -r camera/image_raw:=camera/image_attacked

(projected BIM-20 at eps 0.1, the attacker's defaults: the paper's "attack on all"). For each
episode it prints each agent's outcome, return and risk, how each node stopped, and the bag's
path. Options through the environment: SCENARIO (S1), SEED (0), MAX_TICKS (300), CHECKPOINT
(the shipped default policy; the attacker attacks the same one), ATTACK (1; 0 runs the clean
episode only), DEMO_BAGS (the folder the bags go into, relative to the current directory;
default: the checkout's bags/). ``--dry-run`` prints the commands it would start and exits.

The nodes run in a :class:`rccmarl_common.processes.ProcessGroup` on the shell's
``ROS_DOMAIN_ID`` (``DEMO_DOMAIN_ID`` if set; a private domain if neither is), so ``ros2 topic
echo`` in another terminal of the checkout sees the demo. That domain is claimed with the
project's lock: a demo never lands in the middle of a test or another demo (a one-line error
says who holds it). The nodes are stopped with SIGINT, as Ctrl-C would, and SIGKILL only if
one does not stop; Ctrl-C or SIGTERM to the demo stops them the same way.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

PROG = "demo"
AGENT_IDS = (1, 2, 3)


class DemoError(Exception):
    """A one-line reason the demo cannot run (printed as ``demo: ...``)."""


def _env(name: str, default: str) -> str:
    return os.environ.get(name) or default  # empty counts as unset, as bash's ${X:=default}


def settings() -> dict[str, Any]:
    """The demo's settings from the environment (validated)."""
    values: dict[str, Any] = {"scenario": _env("SCENARIO", "S1"),
                              "checkpoint": os.environ.get("CHECKPOINT", "")}
    for key, default in (("SEED", "0"), ("MAX_TICKS", "300")):
        text = _env(key, default)
        try:
            values[key.lower()] = int(text)
        except ValueError:
            raise DemoError(f"{key}={text!r} is not an integer") from None
    attack = _env("ATTACK", "1")
    if attack not in ("0", "1"):
        raise DemoError(f"ATTACK={attack!r} must be 1 (also the attacked episode) or 0")
    values["attack"] = attack == "1"
    repo = os.environ.get("RCCMARL_REPO")
    default_bags = str(Path(repo) / "bags") if repo else "bags"
    values["bags"] = _env("DEMO_BAGS", default_bags)
    return values


def shared_domain() -> int | None:
    """The domain the demo is meant to share: DEMO_DOMAIN_ID, else the shell's ROS_DOMAIN_ID
    (None: neither is set, so a private one)."""
    for name in ("DEMO_DOMAIN_ID", "ROS_DOMAIN_ID"):
        text = os.environ.get(name, "").strip()
        if text:
            try:
                return int(text)
            except ValueError:
                raise DemoError(f"{name}={text!r} is not a domain id (0..232)") from None
    return None


#: the demo's episodes: (name, attacked)
EPISODES = (("clean", False), ("attack on all", True))


def episodes(cfg: dict[str, Any], base: str) -> list[tuple[str, bool, str]]:
    """The episodes to run: (name, attacked, bag path)."""
    return [(name, attacked, f"{base}_{'attack_all' if attacked else 'clean'}")
            for name, attacked in EPISODES if cfg["attack"] or not attacked]


def commands(cfg: dict[str, Any], bag: str, attacked: bool = False) -> dict[str, list[str]]:
    """The command line of every node of one episode, by name (record, [attacker,] sim,
    agent1..3), in the order they are started."""
    from rccmarl_common import contract as wire
    from rccmarl_common.node_util import ros2_run_command

    cmds = {"record": ros2_run_command("trainer", "record",
                                       params={"output": bag, "discovery_period_s": 0.1})}
    if attacked:
        params: dict[str, Any] = {"targets": list(AGENT_IDS)}
        if cfg["checkpoint"]:
            params["checkpoint"] = cfg["checkpoint"]
        cmds["attacker"] = ros2_run_command("attacker_node", "attacker", params=params)
    cmds["sim"] = ros2_run_command("sim_node", "sim", params={
        "scenario": cfg["scenario"], "seed": cfg["seed"], "mode": "lockstep",
        "max_ticks": cfg["max_ticks"], "episodes": 1, "settle_s": 1.0,
        "recorders": 1})
    for k in AGENT_IDS:
        params = {"vehicle_id": k}
        if cfg["checkpoint"]:
            params["checkpoint"] = cfg["checkpoint"]
        remaps = {wire.LEAF_IMAGE: wire.LEAF_ATTACKED_IMAGE} if attacked else None
        cmds[f"agent{k}"] = ros2_run_command("agent_node", "agent", params=params,
                                             remaps=remaps, namespace=wire.vehicle_namespace(k))
    return cmds


def _strip_prefix(line: str) -> str:
    """``[INFO] [1712.5] [sim]: text`` -> ``text``."""
    return re.sub(r"^.*?\]: ", "", line, count=1)


def summary(logs: dict[str, str], name: str = "") -> str:
    """The episode summary, the agents' last words, the attacker's and the recorder's report."""
    sim = logs["sim"].splitlines()
    out = ["", f"== episode summary{f': {name}' if name else ''} (sim_node)"]
    start = next((i for i, ln in enumerate(sim) if "finished after" in ln), None)
    if start is not None:
        end = next((i for i in range(start, len(sim)) if "vehicle 3: outcome" in sim[i]),
                   len(sim) - 1)
        out += [re.sub(r"^\[INFO\] \[[0-9.]*\] \[sim\]: ", "", ln) for ln in sim[start:end + 1]]
    out += ["  " + _strip_prefix(ln) for ln in sim if "ticks/s wall time" in ln]
    out += ["", "== agents"]
    for k in AGENT_IDS:
        out += [f"  vehicle {k}: " + _strip_prefix(ln)
                for ln in logs[f"agent{k}"].splitlines() if "stopping:" in ln]
    if "attacker" in logs:
        out += ["", "== attacker"]
        out += ["  " + _strip_prefix(ln) for ln in logs["attacker"].splitlines()
                if "stopping:" in ln]
    out += ["", "== recorder"]
    rec = logs["record"].splitlines()
    first = next((i for i, ln in enumerate(rec) if ln.startswith("recorded ")), len(rec))
    out += ["  " + ln for ln in rec[first:]]
    return "\n".join(out)


def _terminate(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def run(cfg: dict[str, Any], base: str) -> int:
    """Run each episode: start its nodes, wait for the episode, stop them, print its
    summary."""
    from rccmarl_common.processes import claim_domain

    if shutil.which("ros2") is None:
        raise DemoError("run inside 'source ros_ws/env.sh'")
    claim = claim_domain(shared_domain())
    logs_dir = Path(tempfile.mkdtemp(prefix="rccmarl_demo.", dir=os.environ.get("TMPDIR")))
    signal.signal(signal.SIGTERM, _terminate)  # stop the nodes as on Ctrl-C
    with claim:
        print(f"== rccmarl demo: {cfg['scenario']}, seed {cfg['seed']}, ROS_DOMAIN_ID="
              f"{claim.domain_id}, logs in {logs_dir}", flush=True)
        Path(cfg["bags"]).mkdir(parents=True, exist_ok=True)
        bags = []
        for name, attacked, bag in episodes(cfg, base):
            print(f"\n== episode: {name}", flush=True)
            logs = _episode(cfg, bag, attacked, claim, logs_dir / name.replace(" ", "_"))
            if logs is None:
                return 1
            print(summary(logs, name))
            bags.append(f"bag ({name}): {bag}")
    print("\n" + "\n".join(bags))
    return 0


def _episode(cfg: dict[str, Any], bag: str, attacked: bool, claim: Any,
             logs_dir: Path) -> dict[str, str] | None:
    """One recorded episode; the logs of its nodes by name (None: the sim failed)."""
    from rccmarl_common import contract as wire
    from rccmarl_common.processes import ProcessGroup, publisher
    from trainer.live.live_eval import agent_ready, attacker_ready, recorder_ready

    cmds = commands(cfg, bag, attacked)
    with ProcessGroup(logs_dir, claim, key_file=False) as group:
        rec = group.start_command(cmds["record"], name="record")
        group.wait_ready(recorder_ready([wire.vehicle_topic(3, wire.LEAF_IMAGE)]), 30.0,
                         watch=[rec])
        first = [rec]
        if attacked:  # in the path (checkpoint loaded, attack warmed up) before the sim ticks
            att = group.start_command(cmds["attacker"], name="attacker")
            group.wait_ready(attacker_ready(AGENT_IDS), 120.0, watch=[rec, att])
            first.append(att)
        sim = group.start_command(cmds["sim"], name="sim")
        group.wait_ready([publisher(wire.vehicle_topic(3, wire.LEAF_IMAGE), node="/sim")],
                         60.0, watch=[*first, sim])
        agents = [group.start_command(cmds[f"agent{k}"], name=f"agent{k}") for k in AGENT_IDS]
        group.wait_ready([agent_ready(k) for k in AGENT_IDS], 120.0,
                         watch=[*first, sim, *agents])
        status = group.wait_exit(sim, 3600.0, watch=[*first, *agents])
        if status != 0:
            print(f"demo: the simulator failed (exit {status}):\n{sim.tail(30)}",
                  file=sys.stderr)
            return None
        time.sleep(0.5)  # let the recorder take the last tick's messages
        group.stop_all()
        print("\n== nodes")
        for p in group.processes:
            print(f"  {p.name}: {p.exit_text()}")
        return {p.name: p.log() for p in group.processes}


def main(argv: list[str] | None = None) -> int:
    """``python -m trainer.live.demo [--dry-run]``; see the module docstring."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) > 1 or (args and args[0] != "--dry-run"):
        print(f"{PROG}: unknown argument '{args[0]}' (the only one is --dry-run)",
              file=sys.stderr)
        return 2
    try:
        cfg = settings()
        base = f"{cfg['bags'].rstrip('/') or '/'}/demo_{cfg['scenario']}_" \
               f"{time.strftime('%Y%m%d_%H%M%S')}"
        if args:  # --dry-run: the commands, nothing started or made
            domain = shared_domain()
            print(f"ROS_DOMAIN_ID={domain if domain is not None else '(a private one)'}")
            for name, attacked, bag in episodes(cfg, base):
                print(f"# episode: {name}")
                for cmd in commands(cfg, bag, attacked).values():
                    print(" ".join(shlex.quote(t) for t in cmd))
                print(f"bag ({name}): {bag}")
            return 0
        return run(cfg, base)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; the nodes were stopped", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the expected ones become one line
        from rccmarl_common.processes import ProcessError

        if isinstance(exc, ProcessError):  # a node's failure keeps its log tail
            print(f"{PROG}: {exc}", file=sys.stderr)
            return 1
        if isinstance(exc, (DemoError, OSError)):
            print(f"{PROG}: {' '.join(str(exc).split())}", file=sys.stderr)
            return 1
        raise


if __name__ == "__main__":
    raise SystemExit(main())
