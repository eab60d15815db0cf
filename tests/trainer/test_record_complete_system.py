"""Recorded episodes are complete from tick 0 and lockstep is reproducible, also under load.

The nodes are started as the README's five terminals do (recorder first, the sim with
``recorders:=1`` and otherwise its defaults: no ``step_info_subscribers``), once on a quiet
machine and once with CPU-bound processes beside them (issue 13, items 1 and 5). Every
per-vehicle topic must hold one message per tick (controls: per live tick), and the two bags
must hold the same trajectories.
"""

from __future__ import annotations

import sys
import time
from collections import defaultdict

import pytest

pytestmark = [pytest.mark.system, pytest.mark.slow]

IDS = (1, 2, 3)
TICKS = 30
# (Ctrl-C handler installed explicitly: a process started from a background job of a
# non-interactive shell inherits SIGINT ignored, and Python then keeps it ignored)
BURN = ("import signal, time\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "end = time.monotonic() + 300\nwhile time.monotonic() < end:\n    pass\n")


def run_recorded_episode(ros_system, bag, load: int) -> str:
    """One episode as by hand; returns the recorder's summary."""
    burners = [ros_system.start_command([sys.executable, "-c", BURN], name=f"burn{i}")
               for i in range(load)]
    rec = ros_system.start("trainer", "record", name="record", params={"output": str(bag)})
    rec.wait_for_log("recording into", timeout_s=60)
    from rccmarl_msgs.msg import EncodedFeatures

    # the agents answer the sim's last tick after the sim has exited: under load agent 3's last
    # features came more than 1 s later (30 of 31 recorded), so wait for them, not for a time;
    # the sim holds tick 0 until the probe has matched every agent's features publisher
    features = {k: ros_system.collect(f"/vehicle_{k}/features", EncodedFeatures,
                                      hold_start=True) for k in IDS}
    sim = ros_system.start("sim_node", "sim", params={"scenario": "S1", "seed": 5,
                                                      "max_ticks": TICKS, "recorders": 1})
    agents = [ros_system.start("agent_node", "agent", name=f"agent{k}",
                               namespace=f"/vehicle_{k}", params={"vehicle_id": k})
              for k in IDS]
    assert sim.wait_exit(240) == 0
    for k in IDS:
        features[k].wait_for(where=lambda m: m.tick == TICKS, timeout_s=60)
    time.sleep(0.5)
    ros_system.stop(rec)
    for node in [*agents, *burners]:
        ros_system.stop(node)
    assert "matched every publisher to record: ready" in rec.log()
    return rec.log()


def read_bag(bag):
    from trainer.bags.bagio import deserialize, open_bag, parse_vehicle_topic

    counts: dict[str, int] = defaultdict(int)
    controls: dict[tuple[int, int], tuple[float, float, bool]] = {}
    infos = []
    for raw in open_bag(bag).messages():
        counts[raw.topic] += 1
        parsed = parse_vehicle_topic(raw.topic)
        if parsed and parsed[1] == "control":
            m = deserialize(raw.data, raw.msgtype)
            controls[(int(m.vehicle_id), int(m.tick))] = (
                float(m.steer), float(m.throttle), bool(m.neighbours_timed_out))
        elif raw.topic == "/sim/step_info":
            infos.append(deserialize(raw.data, raw.msgtype))
    return counts, controls, infos


def assert_complete(bag, summary: str) -> None:
    counts, controls, infos = read_bag(bag)
    ticks = len(infos)
    assert ticks == TICKS + 1 and [m.tick for m in infos] == list(range(ticks))
    assert counts["/clock"] == ticks
    for j, k in enumerate(IDS):
        for leaf in ("camera/image_raw", "state", "features"):
            assert counts[f"/vehicle_{k}/{leaf}"] == ticks, (k, leaf, counts)
        live = sum(not m.done[j] for m in infos)
        assert counts[f"/vehicle_{k}/control"] == live, (k, counts)
        assert {t for (v, t) in controls if v == k} == {
            m.tick for m in infos if not m.done[j]}
    assert "WARNING" not in summary


def test_episodes_are_complete_and_identical_with_and_without_load(ros_system, tmp_path):
    quiet, loaded = tmp_path / "quiet", tmp_path / "loaded"
    s1 = run_recorded_episode(ros_system, quiet, load=0)
    s2 = run_recorded_episode(ros_system, loaded, load=2)
    assert_complete(quiet, s1)
    assert_complete(loaded, s2)
    _, c1, i1 = read_bag(quiet)
    _, c2, i2 = read_bag(loaded)
    assert c1 == c2, "the same seed and policy give the same commands whatever the load"
    assert not any(flag for (_s, _t, flag) in c1.values()), "every neighbour was waited for"
    assert [list(m.status) for m in i1] == [list(m.status) for m in i2]
    assert [list(m.reward) for m in i1] == [list(m.reward) for m in i2]


def test_the_summary_warns_about_a_topic_with_fewer_messages_than_ticks(ros_system, tmp_path):
    """Vehicle 3 is answered by nobody: its controls are missing and the summary says so."""
    bag = tmp_path / "short"
    rec = ros_system.start("trainer", "record", name="record", params={"output": str(bag)})
    rec.wait_for_log("recording into", timeout_s=60)
    sim = ros_system.start("sim_node", "sim", params={
        "scenario": "S1", "seed": 5, "max_ticks": 8, "control_timeout_s": 0.2,
        "wait_for_cameras": False, "start_timeout_s": 8.0})
    ros_system.start("sim_node", "driver", params={"vehicle_ids": [1, 2]})
    assert sim.wait_exit(120) == 0
    time.sleep(0.5)
    ros_system.stop(rec)
    assert "WARNING: /vehicle_3/control has 0 messages, the recorded episodes need" in rec.log()


def test_a_stranger_on_the_control_topic_does_not_make_the_recorder_ready(ros_system, tmp_path):
    """Publishers on every core topic, but no node reads vehicle 1's state: still pending.
    Once the node that publishes the control also reads the state (a controller), ready."""
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image

    from rccmarl_msgs.msg import (
        EncodedFeatures,
        StepInfo,
        TrafficState,
        VehicleControl,
        VehicleState,
    )

    rec = ros_system.start("trainer", "record", name="record",
                           params={"output": str(tmp_path / "bag"), "expect_vehicles": [1]})
    rec.wait_for_log("recording into", timeout_s=60)
    for topic, kind in (("/clock", Clock), ("/sim/step_info", StepInfo),
                        ("/sim/traffic", TrafficState), ("/vehicle_1/camera/image_raw", Image),
                        ("/vehicle_1/state", VehicleState),
                        ("/vehicle_1/features", EncodedFeatures),
                        ("/vehicle_1/control", VehicleControl)):
        ros_system.publisher(topic, kind, wait_for=1)
    time.sleep(3.0)  # the recorder checks every 50 ms: long enough to have turned ready
    assert "ready" not in rec.log().split("recording into")[-1], rec.log()[-2000:]
    ros_system.collect("/vehicle_1/state", VehicleState)  # the probe now reads the state too
    rec.wait_for_log("matched every publisher to record: ready", timeout_s=30)
    assert ros_system.stop(rec) == 0
