"""Full system: sim + 3 agents remapped to image_attacked + the attacker on agent 2 / all (S1)."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytestmark = [pytest.mark.system]

IDS = (1, 2, 3)
TICKS = 12  # every check holds from the first ticks on; a longer episode proves nothing more


@pytest.mark.parametrize("targets", [(2,), (1, 2, 3)], ids=["agent2", "all"])
def test_attack_perturbs_exactly_the_targets(ros_system, targets):
    from sensor_msgs.msg import Image

    from rccmarl_msgs.msg import AttackReport, StepInfo, VehicleControl

    raw = {k: ros_system.collect(f"/vehicle_{k}/camera/image_raw", Image) for k in IDS}
    att = {k: ros_system.collect(f"/vehicle_{k}/camera/image_attacked", Image) for k in IDS}
    ctls = {k: ros_system.collect(f"/vehicle_{k}/control", VehicleControl) for k in IDS}
    reports = ros_system.collect("/attacker/report", AttackReport)
    infos = ros_system.collect("/sim/step_info", StepInfo)

    # the paper's attack (eq. 6, eps 0.1, 20 iterations), in the path before anyone ticks
    attacker = ros_system.start("attacker_node", "attacker",
                                params={"targets": list(targets), "eps": 0.1, "iterations": 20,
                                        "variant": "paper", "loss": "intent"})
    attacker.wait_for_log("attacker.*targets", timeout_s=60)
    agents = {k: ros_system.start("agent_node", "agent", name=f"agent{k}",
                                  namespace=f"/vehicle_{k}", params={"vehicle_id": k},
                                  remaps={"camera/image_raw": "camera/image_attacked"})
              for k in IDS}
    for k in IDS:
        ros_system.wait_for_topic(f"/vehicle_{k}/control")
        # the agent and the probe read the attacked topic; the attacker and the probe the raw
        ros_system.wait_for_subscribers(f"/vehicle_{k}/camera/image_attacked", subscribers=2)
        ros_system.wait_for_subscribers(f"/vehicle_{k}/camera/image_raw", subscribers=2)
    time.sleep(0.5)
    # the sim last; its settle time lets the probe match the sim's topics before tick 0
    # BIM-20 on three frames runs past the 80 ms deadline on 2 cores (benchmarks/bench_lockstep
    # measures the pace); the sim waits up to 10 s for each tick's controls, so the lockstep
    # holds as long as no attacked frame is lost
    sim = ros_system.start("sim_node", "sim", params={"scenario": "S1", "max_ticks": TICKS,
                                                      "seed": 3, "settle_s": 2.0,
                                                      "control_timeout_s": 10.0})
    ros_system.wait_for_topic("/sim/step_info")
    for k in IDS:
        ros_system.wait_for_topic(f"/vehicle_{k}/camera/image_raw")
    assert sim.wait_exit(120) == 0
    time.sleep(0.5)

    steps = infos.snapshot()
    assert steps and steps[-1].episode_done
    assert not any(any(m.control_timed_out) for m in steps), "the attacker kept the lockstep"
    ticks = steps[-1].tick + 1
    stamp = lambda m: (m.header.stamp.sec, m.header.stamp.nanosec)  # noqa: E731
    assert {r.vehicle_id for r in reports.snapshot()} == set(targets)
    for k in IDS:
        clean = {stamp(m): bytes(m.data) for m in raw[k].snapshot()}
        seen = {stamp(m): bytes(m.data) for m in att[k].snapshot()}
        # the attacker relayed every tick, and the probe got every raw frame too
        assert len(seen) == ticks, f"vehicle {k}: a frame on image_attacked every tick"
        both = set(seen) & set(clean)
        assert len(both) == ticks, f"vehicle {k}: probe got {len(both)} of {ticks} raw frames"
        same = [s for s in both if seen[s] == clean[s]]
        if k not in targets:
            assert len(same) == len(both), f"vehicle {k} sees the clean frames"
            continue
        mine = {stamp(r): r for r in reports.snapshot() if r.vehicle_id == k}
        assert set(mine) <= set(seen)
        for s, r in mine.items():
            assert r.outcome in (AttackReport.OUTCOME_ATTACKED, AttackReport.OUTCOME_DELAYED)
            assert r.linf > 0.1 and r.loss_after >= r.loss_before
            if s in both:
                assert seen[s] != clean[s]
                delta = np.abs(np.frombuffer(seen[s], np.uint8).astype(int)
                               - np.frombuffer(clean[s], np.uint8).astype(int))
                assert delta.max() / 255 == pytest.approx(r.linf, abs=1e-6)
        # frames without a report are those of a done vehicle (passed on clean)
        assert all(s not in mine for s in same)
        assert len(mine) >= len(ctls[k].snapshot())
    for k in IDS:
        assert f"camera topic /vehicle_{k}/camera/image_attacked" in agents[k].log()
    for k in IDS:
        assert ctls[k].snapshot(), f"agent {k} drove"
    ros_system.stop(attacker)
    assert "0 failed attacks" in attacker.log()
