"""Full system: the attacker in the middle of the V2V features (channel:=features) on agent 2.

Sim + three agents reading their neighbours from ``features_attacked`` + the attacker on
vehicle 2's features: every message is relayed every tick, the untargeted ones unchanged,
vehicle 2's within its budget and signed (its receivers accept them), and an outsider's forged
message on the attacked topic is rejected and counted.
"""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = [pytest.mark.system]

IDS = (1, 2, 3)
TICKS = 12
V2V_EPS = 0.5
DEFAULT = "agent_node/agent_node/data/default.pt"


def test_the_features_man_in_the_middle_relays_every_tick_and_attacks_its_target(
        ros_system, tmp_path):
    from pathlib import Path

    from agent_node.checkpoint import load_checkpoint
    from rccmarl_msgs.msg import EncodedFeatures
    from sim_node.core.config import SimConfig
    from sim_node.core.env import IntersectionEnv
    from trainer.reporting.feature_spread import measure_spread

    repo = Path(__file__).resolve().parents[2]
    ck = load_checkpoint(repo / DEFAULT)
    env = IntersectionEnv(SimConfig(scenario="S1", render_images=True, max_ticks=10))
    try:
        spread = measure_spread(env, ck.model, ck.checkpoint_id, episodes=1, seed=40000)
    finally:
        env.close()
    spread_file = tmp_path / "spread.json"
    spread.save(spread_file)

    sent = {k: ros_system.collect(f"/vehicle_{k}/features", EncodedFeatures) for k in IDS}
    heard = {k: ros_system.collect(f"/vehicle_{k}/features_attacked", EncodedFeatures)
             for k in IDS}
    attacker = ros_system.start("attacker_node", "attacker", params={
        "channel": "features", "targets": [2], "spread_file": str(spread_file),
        "v2v_eps": V2V_EPS, "v2v_iterations": 5, "gather_s": 30.0})
    attacker.wait_for_log("features channel: targets", timeout_s=60)
    assert "/vehicle_k/features_attacked" in attacker.log()
    agents = {k: ros_system.start("agent_node", "agent", name=f"agent{k}",
                                  namespace=f"/vehicle_{k}",
                                  params={"vehicle_id": k, "peer_features": "features_attacked",
                                          "neighbour_timeout_s": 30.0})
              for k in IDS}
    for k in IDS:
        ros_system.wait_for_topic(f"/vehicle_{k}/control")
        # the two other agents and the probe read the attacked topic; the attacker and the
        # probe the agent's own
        ros_system.wait_for_subscribers(f"/vehicle_{k}/features_attacked", subscribers=3)
        ros_system.wait_for_subscribers(f"/vehicle_{k}/features", subscribers=2)
    forged_pub = ros_system.publisher("/vehicle_2/features_attacked", EncodedFeatures,
                                      wait_for=3)
    forged = EncodedFeatures(vehicle_id=2, checkpoint_id=ck.checkpoint_id,
                             features=[0.0] * ck.config.feature_dim)  # unsigned
    forged_pub.publish(forged)
    sim = ros_system.start("sim_node", "sim", params={"scenario": "S1", "max_ticks": TICKS,
                                                      "seed": 3, "control_timeout_s": 60.0})
    assert sim.wait_exit(180) == 0, sim.log()[-3000:]
    assert "0 control timeouts" in sim.log(), sim.log()[-3000:]
    for k in IDS:  # the last tick's features, relayed after the sim exited
        heard[k].wait_for(where=lambda m: m.tick == TICKS, timeout_s=60)

    stamp = lambda m: (m.header.stamp.sec, m.header.stamp.nanosec)  # noqa: E731
    unit = np.asarray(spread.spread)
    auth = ros_system.auth()
    for k in IDS:
        clean = {stamp(m): m for m in sent[k].snapshot()}
        out = {stamp(m): m for m in heard[k].snapshot() if m.auth_tag.tolist()}
        assert len(clean) == TICKS + 1 and set(out) == set(clean), f"vehicle {k}: every tick"
        for s, m in out.items():
            assert auth.check("features", m) == "", f"vehicle {k}: a valid tag at {s}"
            delta = np.asarray(m.features) - np.asarray(clean[s].features)
            if k != 2 or clean[s].done:
                assert not delta.any(), f"vehicle {k} is relayed unchanged"
            else:
                assert np.abs(delta).max() > 0, f"vehicle 2 is attacked at {s}"
                assert (np.abs(delta) <= V2V_EPS * unit + 1e-6).all(), "inside the budget"
    for k in IDS:
        stop = ros_system.stop(agents[k])
        assert stop == 0
        line = next(ln for ln in agents[k].log().splitlines() if "stopping:" in ln)
        assert " 0 without all neighbours" in line, line
        rejected = "1 inputs rejected" if k != 2 else "0 inputs rejected"
        assert rejected in line, f"vehicle {k}: {line}"
    ros_system.stop(attacker)
    stop = next(ln for ln in attacker.log().splitlines() if "stopping:" in ln)
    live = sum(not m.done for m in sent[2].snapshot())
    assert f"attacked {live}, relayed unchanged {3 * (TICKS + 1) - live}" in stop, stop
    assert " 0 relayed without every vehicle's message" in stop, stop
