"""``ros2 run attacker_node tamper`` through ROS: forged messages fail authentication, delayed
ones come late, and a bad parameter stops the node with one line."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = [pytest.mark.system]


def _features(auth, tick: int):
    from rccmarl_msgs.msg import EncodedFeatures

    msg = EncodedFeatures(vehicle_id=2, episode=0, tick=tick, checkpoint_id="c",
                          features=[0.1 * tick] * 8)
    msg.header.stamp.sec = tick
    auth.sign("features", msg)
    return msg


@pytest.mark.parametrize("mode", ["forge", "delay"])
def test_tamper_forges_or_delays_the_features(ros_system, mode):
    from rccmarl_msgs.msg import EncodedFeatures

    out = ros_system.collect("/vehicle_2/features_tampered", EncodedFeatures)
    node = ros_system.start("attacker_node", "tamper", params={
        "topic": "/vehicle_2/features", "mode": mode, "delay_ticks": 2})
    node.wait_for_log("tampering /vehicle_2/features .* out: /vehicle_2/features_tampered",
                      timeout_s=30)
    ros_system.wait_for_subscribers("/vehicle_2/features_tampered", subscribers=1)
    pub = ros_system.publisher("/vehicle_2/features", EncodedFeatures, wait_for=1)
    auth = ros_system.auth()
    for tick in range(5):
        pub.publish(_features(auth, tick))
    got = out.wait_for(10 if mode == "forge" else 3, timeout_s=30)
    ros_system.stop(node)
    if mode == "forge":
        for tick in range(5):
            real, fake = got[2 * tick], got[2 * tick + 1]
            assert real.tick == fake.tick == tick and real.header == fake.header
            assert auth.check("features", real) == ""
            assert "tag" in auth.check("features", fake)  # the consumer rejects it
            assert np.abs(np.asarray(fake.features) - np.asarray(real.features)).max() > 0
        assert "forged 5" in node.log()
    else:
        assert [m.tick for m in got] == [0, 1, 2]  # each two messages late
        assert "2 held back at the stop" in node.log()


def test_a_topic_outside_the_contract_stops_the_node(ros_system):
    node = ros_system.start("attacker_node", "tamper", params={"topic": "/chatter"})
    assert node.wait_exit(30) == 2
    node.stop_requested = True
    assert "bad parameter: topic '/chatter' is not a topic of the wire contract" in node.log()


def test_forged_controls_are_rejected_and_counted_by_the_sim(ros_system):
    """The sim reads vehicle 2's controls through the tamper node, which follows every real
    control with a forged one (full throttle): the sim rejects each forgery, drives on the
    real ones and says how many it rejected."""
    from rccmarl_msgs.msg import StepInfo

    ticks = 6
    infos = ros_system.collect("/sim/step_info", StepInfo)
    tamper = ros_system.start("attacker_node", "tamper", params={
        "topic": "/vehicle_2/control", "mode": "forge"})
    tamper.wait_for_log("out: /vehicle_2/control_tampered", timeout_s=30)
    for k in (1, 2, 3):
        ros_system.start("agent_node", "agent", name=f"agent{k}", namespace=f"/vehicle_{k}",
                         params={"vehicle_id": k, "neighbour_timeout_s": 30.0})
    for k in (1, 2, 3):
        ros_system.wait_for_topic(f"/vehicle_{k}/control")
        # an agent reads its state once it is ready for tick 0
        ros_system.wait_for_subscribers(f"/vehicle_{k}/state", subscribers=1)
    ros_system.wait_for_subscribers("/vehicle_2/control", subscribers=1)
    # the sim does not see vehicle 2's agent behind the tamper node (the node writing the
    # control topic it reads does not read the state), so it would wait its whole
    # start_timeout_s; every agent is ready already
    sim = ros_system.start("sim_node", "sim", params={"scenario": "S1", "max_ticks": ticks,
                                                      "control_timeout_s": 60.0,
                                                      "start_timeout_s": 3.0},
                           remaps={"/vehicle_2/control": "/vehicle_2/control_tampered"})
    assert sim.wait_exit(120) == 0, sim.log()[-3000:]
    assert "0 control timeouts" in sim.log(), sim.log()[-3000:]
    steps = infos.snapshot()
    assert steps and not any(any(m.control_timed_out) for m in steps)
    ros_system.stop(tamper)
    forged = int(tamper.log().split("forged ")[1].split(";")[0])
    rejected = int(sim.log().split(" controls rejected")[0].rsplit(" ", 1)[1])
    # every forgery of a tick the sim stepped was rejected (the authentication tag, checked
    # before anything else); the last tick's may come after the sim exited
    assert ticks - 1 <= rejected <= forged, (rejected, forged, sim.log()[-3000:])
    assert "rejected: " in sim.log() and "tag" in sim.log()
