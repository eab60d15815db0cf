"""The live system under faults and intruders: a dead agent, a dead attacker, a stranger.

Each test runs sim + three agents as a user would (``ros2 run``) and checks the episode
finishes at nearly full pace with an outcome for every vehicle (issue 13, items 2 and 3).
"""

from __future__ import annotations

import statistics
import time

import pytest

pytestmark = [pytest.mark.system, pytest.mark.slow]

IDS = (1, 2, 3)
TICKS = 50
TIMEOUT_S = 0.5  # the sim's control_timeout_s in these tests
MISS_LIMIT = 3


def start_system(ros_system, remap2: bool = False, **sim_params):
    """Agents first (agent 2 possibly behind the attacker's topic), then the sim."""
    agents = {}
    for k in IDS:
        remaps = ({"camera/image_raw": "camera/image_attacked"} if remap2 and k == 2 else {})
        agents[k] = ros_system.start("agent_node", "agent", name=f"agent{k}",
                                     namespace=f"/vehicle_{k}",
                                     params={"vehicle_id": k, "neighbour_timeout_s": 0.3},
                                     remaps=remaps)
    for k in IDS:
        ros_system.wait_for_topic(f"/vehicle_{k}/control")
    sim = ros_system.start("sim_node", "sim", params={
        "scenario": "S1", "seed": 2, "max_ticks": TICKS, "control_timeout_s": TIMEOUT_S,
        "control_miss_limit": MISS_LIMIT, "settle_s": 1.0, "step_info_subscribers": 1,
        **sim_params})
    ros_system.wait_for_topic("/sim/step_info")
    return sim, agents


def others_never_dropped_for_good(steps, dead: int = 1) -> None:
    """The vehicles other than index ``dead`` are heard from again after every unresponsive
    spell, and spend few ticks in one.

    A SIGKILLed process leaves its DDS readers matched until it is found dead, and Fast DDS's
    shared-memory transport can hold up a writer's deliveries to its other readers meanwhile
    (eProsima/Fast-DDS#5469): the camera frames or features of a healthy agent arrive late, and
    on a loaded machine (the CI run of 2026-12-24 beside a training run) that reached the sim's
    miss limit for a few ticks. What the system promises is that a healthy agent is waited for
    again as soon as it answers, not that DDS never stalls."""
    for i in range(len(steps[-1].unresponsive)):
        if i == dead:
            continue
        flagged = [m.tick for m in steps if m.unresponsive[i]]
        assert not steps[-1].unresponsive[i], (i, flagged)
        assert len(flagged) <= TICKS // 4, (i, flagged)


def outcomes_logged(sim) -> None:
    log = sim.log()
    assert "episode 0 finished" in log
    for k in IDS:
        assert f"vehicle {k}: outcome" in log


def test_a_killed_agent_is_braked_and_the_others_go_on_at_full_pace(ros_system):
    from rccmarl_msgs.msg import StepInfo

    infos = ros_system.collect("/sim/step_info", StepInfo)
    arrivals: list[float] = []
    ros_system.probe.node.create_subscription(
        StepInfo, "/sim/step_info", lambda _m: arrivals.append(time.monotonic()), 100)
    sim, agents = start_system(ros_system)
    infos.wait_for(8, timeout_s=90)
    ros_system.kill(agents[2])
    killed_at = len(infos.snapshot())
    assert sim.wait_exit(120) == 0
    steps = infos.snapshot()
    assert steps[-1].episode_done and steps[-1].tick == TICKS
    timed_out = [m.tick for m in steps if m.control_timed_out[1]]
    # vehicle 2 was waited for MISS_LIMIT ticks (give or take the tick it died in), never again
    assert MISS_LIMIT <= len(timed_out) <= MISS_LIMIT + 1, timed_out
    flagged = [m.tick for m in steps if m.unresponsive[1]]
    assert flagged and flagged[0] <= timed_out[-1] + 1
    assert all(m.unresponsive[1] for m in steps if m.tick > flagged[0] and not m.done[1])
    # The others are never dropped for good. Now and then one of their ticks still waits out
    # the sim's 0.5 s control timeout on 2 cores (0-3 per run seen on a quiet machine; a
    # neighbour wait of 0.3 s plus a busy scheduler, or DDS finding the dead reader): counted
    # and bounded.
    others_never_dropped_for_good(steps)
    late_others = [m.tick for m in steps if m.control_timed_out[0] or m.control_timed_out[2]]
    assert len(late_others) <= TICKS // 4, late_others
    # After it was dropped the others run at full pace: no tick waits for the timeout. "Full
    # pace" is the pace of this run before the kill (a ratio, not a wall-clock figure: a loaded
    # CI machine ticks at ~0.05 s where this one ticks at ~0.03 s); a sim still waiting for
    # vehicle 2 would take at least TIMEOUT_S per tick.
    before = arrivals[1:killed_at]
    before_gaps = [b - a for a, b in zip(before, before[1:])]
    after = arrivals[killed_at + MISS_LIMIT + 2:]
    gaps = [b - a for a, b in zip(after, after[1:])]
    assert before_gaps and gaps
    pace = statistics.median(gaps)
    assert pace < 0.5 * TIMEOUT_S, gaps
    assert pace <= 2.0 * statistics.median(before_gaps) + 0.02, (before_gaps, gaps)
    assert sum(g >= TIMEOUT_S for g in gaps) <= 3, f"ticks waiting out the timeout: {gaps}"
    assert "vehicle 2 is unresponsive" in sim.log()
    outcomes_logged(sim)


def test_a_killed_attacker_starves_its_agent_which_says_so_and_the_episode_finishes(ros_system):
    from sensor_msgs.msg import Image

    from rccmarl_msgs.msg import StepInfo

    infos = ros_system.collect("/sim/step_info", StepInfo)
    # the attacker subscribes to the cameras once every output topic has a reader (or after
    # its output_wait_s, 30 s); agents 1 and 3 read their raw cameras, so the probe reads
    # their relayed frames
    for k in (1, 3):
        ros_system.collect(f"/vehicle_{k}/camera/image_attacked", Image)
    attacker = ros_system.start("attacker_node", "attacker", params={"targets": []})
    attacker.wait_for_log("targets none", timeout_s=60)
    sim, agents = start_system(ros_system, remap2=True)
    infos.wait_for(8, timeout_s=90)
    t_kill = time.monotonic()
    ros_system.kill(attacker)
    assert sim.wait_exit(120) == 0
    elapsed = time.monotonic() - t_kill
    steps = infos.snapshot()
    assert steps[-1].episode_done
    # at most MISS_LIMIT (+1) waits of TIMEOUT_S, the rest at full pace
    assert elapsed < TICKS * 0.15 + (MISS_LIMIT + 1) * TIMEOUT_S + 10, elapsed
    flagged = [m.tick for m in steps if m.unresponsive[1]]
    assert flagged
    # starved for good: no frame comes again, so vehicle 2 is never heard from again
    assert all(m.unresponsive[1] for m in steps if m.tick > flagged[0] and not m.done[1])
    others_never_dropped_for_good(steps)
    agents[2].wait_for_log("camera topic is silent", timeout_s=10)
    outcomes_logged(sim)
    assert "relaying anyway" not in attacker.log(), "it had a reader on every output"


def test_an_intruder_answering_each_tick_changes_nothing_and_is_reported(ros_system):
    from rccmarl_msgs.msg import StepInfo, VehicleControl, VehicleState

    infos = ros_system.collect("/sim/step_info", StepInfo)
    states = ros_system.collect("/vehicle_2/state", VehicleState)
    controls = ros_system.collect("/vehicle_2/control", VehicleControl)
    intruder = ros_system.publisher("/vehicle_2/control", VehicleControl)
    sent = []

    def answer(info: StepInfo) -> None:
        # well formed, right id, episode and tick, sent at once: hard left, full throttle
        msg = VehicleControl(vehicle_id=2, episode=info.episode, tick=info.tick, steer=1.0,
                             throttle=1.0, checkpoint_id="intruder")
        msg.header.stamp = info.header.stamp
        intruder.publish(msg)
        sent.append(info.tick)

    ros_system.probe.node.create_subscription(StepInfo, "/sim/step_info", answer, 100)
    sim, _agents = start_system(ros_system)
    assert sim.wait_exit(120) == 0
    steps = infos.snapshot()
    assert steps[-1].episode_done and len(sent) > 10
    log = sim.log()
    assert "foreign writer on /vehicle_2/control: node /harness_probe" in log
    assert "it carries no auth tag" in log
    assert all(m.foreign_writers[1] >= 1 for m in steps[1:]), "counted in every StepInfo"
    assert steps[-1].rejected_controls[1] >= 10
    # the applied steer (state of tick t+1) is the agent's command of tick t, never the
    # intruder's hard left
    agent = {m.tick: m.steer for m in controls.snapshot() if m.checkpoint_id != "intruder"}
    applied = {m.tick: m.steer for m in states.snapshot()}
    checked = 0
    for tick, steer in agent.items():
        if tick + 1 in applied and not steps[tick + 1].done[1]:
            assert abs(applied[tick + 1] - steer) < 1e-5, (tick, applied[tick + 1], steer)
            checked += 1
    assert checked > 10
    assert not any(abs(applied[t] - 1.0) < 1e-6 for t in applied if t > 0)
