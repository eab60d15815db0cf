"""Collect training episodes from the live ROS system into a bag (``collector --live``).

The in-process collector (:mod:`trainer.rollout.collector`) runs the sim core and the model without
ROS; this runs the real nodes instead, as a user would start them, and records them:

* ``ros2 run trainer record`` into the output bag,
* ``ros2 run sim_node sim`` for N episodes (lockstep),
* three ``ros2 run agent_node agent`` acting stochastically (sampled Beta actions, seeded),
* with ``adversarial``: ``ros2 run attacker_node attacker -p shadow:=true`` on every vehicle,
  so the bag holds the BIM adversarial frame beside each clean one (Algorithm 1, line 7),
  while the agents act on the clean frames.

The bag has the same topics and types as the in-process collector's, so
``python -m trainer.train --data BAG`` learns from either.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from attacker_node.bim import DEFAULT_VARIANT
from rccmarl_common import contract as wire
from trainer.errors import TrainerError
from trainer.live.live_eval import (
    AGENT_IDS,
    NodeStartError,
    agent_ready,
    attacker_params,
    attacker_ready,
    node_group,
    recorder_ready,
)

_LOG = logging.getLogger(__name__)


def collect_live(out: str | Path, *, checkpoint: str, episodes: int, scenario: str, seed: int,
                 max_ticks: int | None, adversarial: bool, attack_iterations: int,
                 settle_s: float = 3.0, start_timeout_s: float = 60.0,
                 episode_timeout_s: float = 600.0) -> Path:
    """Run ``episodes`` live episodes and record them into the bag ``out``; return its path."""
    bag = Path(out)
    if bag.exists():
        raise TrainerError(f"output bag {bag} exists already; choose a new name")
    if episodes < 1:
        raise TrainerError(f"episodes must be >= 1, got {episodes}")
    logs = bag.parent / f"{bag.name}_logs"
    with node_group(logs) as group:  # on a private domain
        rec = group.start("record", "trainer", "record",
                          params={"output": str(bag), "discovery_period_s": 0.1})
        ready = recorder_ready()
        watch = [rec]
        if adversarial:
            att = group.start("attacker", "attacker_node", "attacker", params={
                **attacker_params(AGENT_IDS, checkpoint, 0.1, attack_iterations, DEFAULT_VARIANT,
                                  "intent", seed), "shadow": True})
            ready += attacker_ready(shadow=True)
            watch.append(att)
        sim_params: dict[str, Any] = {"scenario": scenario, "seed": seed,
                                      "episodes": episodes, "settle_s": settle_s,
                                      "start_timeout_s": start_timeout_s,
                                      "recorders": 1}
        if max_ticks is not None:
            sim_params["max_ticks"] = max_ticks
        sim = group.start("sim", "sim_node", "sim", params=sim_params)
        group.wait_ready(ready, start_timeout_s, watch=[*watch, sim])
        agents = [group.start(f"agent{k}", "agent_node", "agent",
                              namespace=wire.vehicle_namespace(k),
                              params={"vehicle_id": k, "checkpoint": checkpoint,
                                      "deterministic": False, "seed": seed * 10 + k})
                  for k in AGENT_IDS]
        group.wait_ready([agent_ready(k) for k in AGENT_IDS], start_timeout_s,
                         watch=[*watch, sim, *agents])
        t0 = time.perf_counter()
        rc = group.wait_exit(sim, episode_timeout_s * episodes, watch=[rec, *agents])
        if rc != 0:
            raise NodeStartError(f"sim failed (exit status {rc}); log tail:\n{sim.tail()}")
        if adversarial:
            # the shadow attacker may lag the sim by a few ticks: on its way out it finishes
            # the attacks it has queued and publishes them, so it stops before the recorder
            group.stop(att)
        time.sleep(0.5)  # let the recorder take the last tick's messages
        group.stop_all()
        if "recorded" not in rec.log():
            raise NodeStartError(f"the recorder did not close {bag}; log tail:\n{rec.tail()}")
    _LOG.info("recorded %d live episode(s) in %.1f s into %s (node logs in %s)", episodes,
              time.perf_counter() - t0, bag, logs)
    return bag
