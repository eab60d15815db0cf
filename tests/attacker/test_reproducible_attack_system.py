"""Same seed, same bits: an attacked lockstep episode recorded twice under load (issue 30).

The README's attacked episode (recorder, attacker on all three cameras with the ``kl`` loss
and its seeded random start, sim, three agents reading ``camera/image_attacked``) runs twice,
once with one CPU-bound process beside it and once with two. ``trainer.bags.compare`` keys
every camera, attacked camera, features, control and state message by topic and stamp and
compares their payload digests: the two bags must be identical, message by message.
"""

from __future__ import annotations

import sys

import pytest

from trainer.bags.compare import DEFAULT_LEAVES, compare_bags
from trainer.live.live_eval import agent_ready, attacker_ready

pytestmark = [pytest.mark.system, pytest.mark.slow]

IDS = (1, 2, 3)
TICKS = 15
BURN = ("import signal, time\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "end = time.monotonic() + 300\nwhile time.monotonic() < end:\n    pass\n")
ATTACK = {"targets": list(IDS), "loss": "kl", "eps": 0.1, "iterations": 5,
          "variant": "projected"}


def attacked_episode(ros_system, bag, load: int) -> None:
    """One attacked lockstep episode of TICKS ticks, recorded into ``bag``, beside ``load``
    CPU-bound processes."""
    from rccmarl_msgs.msg import EncodedFeatures

    burners = [ros_system.start_command([sys.executable, "-c", BURN], name=f"burn{i}")
               for i in range(load)]
    rec = ros_system.start("trainer", "record", name="record", params={"output": str(bag)})
    rec.wait_for_log("recording into", timeout_s=60)
    attacker = ros_system.start("attacker_node", "attacker", name="attacker", params=ATTACK)
    agents = [ros_system.start("agent_node", "agent", name=f"agent{k}",
                               namespace=f"/vehicle_{k}", params={"vehicle_id": k},
                               remaps={"camera/image_raw": "camera/image_attacked"})
              for k in IDS]
    ros_system.wait_ready([*attacker_ready(IDS), *(agent_ready(k) for k in IDS)],
                          timeout_s=120.0, watch=[attacker, *agents])
    features = {k: ros_system.collect(f"/vehicle_{k}/features", EncodedFeatures) for k in IDS}
    sim = ros_system.start("sim_node", "sim", params={"scenario": "S1", "seed": 5,
                                                      "max_ticks": TICKS, "recorders": 1})
    assert sim.wait_exit(240) == 0, sim.log()[-3000:]
    for k in IDS:  # the agents answer the last tick after the sim exited
        features[k].wait_for(where=lambda m: m.tick == TICKS, timeout_s=60)
    ros_system.stop(attacker)
    for node in agents:
        ros_system.stop(node)
    ros_system.stop(rec)
    for node in burners:
        ros_system.stop(node)
    assert "matched every publisher to record: ready" in rec.log()
    stop = next(ln for ln in attacker.log().splitlines() if "stopping:" in ln)
    assert " 0 attacked without every input of the tick" in stop, stop


def test_an_attacked_lockstep_episode_gives_the_same_bits_under_any_load(ros_system, tmp_path):
    one, two = tmp_path / "one_burner", tmp_path / "two_burners"
    attacked_episode(ros_system, one, load=1)
    attacked_episode(ros_system, two, load=2)
    diff = compare_bags(one, two)
    # every leaf of every vehicle, every tick (controls only while the vehicle is live)
    assert diff.counts[0] >= len(IDS) * (TICKS + 1) * (len(DEFAULT_LEAVES) - 1), diff.counts
    assert diff.identical, "\n".join(diff.lines())
