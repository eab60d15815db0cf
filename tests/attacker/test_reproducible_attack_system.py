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
#: The wall-clock guards, each only for an input that never comes (docs/architecture.md, "Same
#: seed, same bits"), set far above any lag of this loaded machine: with the defaults (sim 2 s,
#: agents 1 s, attacker 0.5 s) a first attacked tick beside the burners and the suite's other
#: worker once took over 2 s, the sim braked every vehicle at tick 0 and the run differed from
#: there on. Whether a guard fired is asserted below, so a failure names its cause.
GUARDS_SIM = {"control_timeout_s": 60.0}
GUARDS_AGENT = {"neighbour_timeout_s": 30.0}
GUARDS_ATTACKER = {"gather_s": 30.0}


def attacked_episode(ros_system, bag, load: int) -> None:
    """One attacked lockstep episode of TICKS ticks, recorded into ``bag``, beside ``load``
    CPU-bound processes."""
    from rccmarl_msgs.msg import EncodedFeatures

    burners = [ros_system.start_command([sys.executable, "-c", BURN], name=f"burn{i}")
               for i in range(load)]
    rec = ros_system.start("trainer", "record", name="record", params={"output": str(bag)})
    rec.wait_for_log("recording into", timeout_s=60)
    attacker = ros_system.start("attacker_node", "attacker", name="attacker",
                                params={**ATTACK, **GUARDS_ATTACKER})
    agents = [ros_system.start("agent_node", "agent", name=f"agent{k}",
                               namespace=f"/vehicle_{k}",
                               params={"vehicle_id": k, **GUARDS_AGENT},
                               remaps={"camera/image_raw": "camera/image_attacked"})
              for k in IDS]
    ros_system.wait_ready([*attacker_ready(IDS), *(agent_ready(k) for k in IDS)],
                          timeout_s=120.0, watch=[attacker, *agents])
    features = {k: ros_system.collect(f"/vehicle_{k}/features", EncodedFeatures,
                                      hold_start=True) for k in IDS}
    sim = ros_system.start("sim_node", "sim", params={"scenario": "S1", "seed": 5,
                                                      "max_ticks": TICKS, "recorders": 1,
                                                      **GUARDS_SIM})
    assert sim.wait_exit(240) == 0, sim.log()[-3000:]
    assert "0 control timeouts" in sim.log(), f"the sim's guard fired:\n{sim.log()[-3000:]}"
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
    for node in agents:
        line = next(ln for ln in node.log().splitlines() if "stopping:" in ln)
        assert " 0 without all neighbours" in line, f"an agent's guard fired: {line}"


def test_an_attacked_lockstep_episode_gives_the_same_bits_under_any_load(ros_system, tmp_path):
    one, two = tmp_path / "one_burner", tmp_path / "two_burners"
    attacked_episode(ros_system, one, load=1)
    attacked_episode(ros_system, two, load=2)
    diff = compare_bags(one, two)
    # every leaf of every vehicle, every tick (controls only while the vehicle is live)
    assert diff.counts[0] >= len(IDS) * (TICKS + 1) * (len(DEFAULT_LEAVES) - 1), diff.counts
    assert diff.identical, "\n".join(diff.lines())
