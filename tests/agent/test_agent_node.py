"""The agent node as a user runs it: full lockstep system, dead neighbour, bad input, reload."""

from __future__ import annotations

import math
import re
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.system]


def start_agents(ros_system, ids=(1, 2, 3), **params):
    """Start agents and wait until the probe sees their feature/control publishers."""
    agents = {k: ros_system.start("agent_node", "agent", name=f"agent{k}",
                                  namespace=f"/vehicle_{k}", params={"vehicle_id": k, **params})
              for k in ids}
    for k in ids:
        ros_system.wait_for_topic(f"/vehicle_{k}/features")
        ros_system.wait_for_topic(f"/vehicle_{k}/control")
    time.sleep(0.5)  # graph discovery comes just before endpoint matching
    return agents


def start_sim(ros_system, **params):
    """Start the sim first and let the probe match its topics before agents make it tick."""
    sim = ros_system.start("sim_node", "sim", params=params)
    ros_system.wait_for_topic("/sim/step_info")
    ros_system.wait_for_topic("/vehicle_1/state")
    time.sleep(0.5)
    return sim


def collect_all(ros_system):
    from rccmarl_msgs.msg import EncodedFeatures, StepInfo, VehicleControl
    # the sim holds tick 0 until the probe has matched every agent's features and control
    feats = {k: ros_system.collect(f"/vehicle_{k}/features", EncodedFeatures, hold_start=True)
             for k in (1, 2, 3)}
    ctls = {k: ros_system.collect(f"/vehicle_{k}/control", VehicleControl, hold_start=True)
            for k in (1, 2, 3)}
    return feats, ctls, ros_system.collect("/sim/step_info", StepInfo)


def test_full_lockstep_system_completes_an_episode(ros_system):
    feats, ctls, infos = collect_all(ros_system)
    # Agents first, the sim last: the sim's start (tick 0) is then gated on the probe too.
    # Started the other way round, an agent could pass its own "every reader matched" check
    # before it had even discovered the probe's readers (under load discovery lags), subscribe
    # to its state and let the sim tick while the probe was not yet matched: the probe missed
    # a vehicle's first features. Now every probe subscription is matched with its writer
    # (graph-based, no settle time) before the sim exists.
    agents = start_agents(ros_system)
    for k in (1, 2, 3):
        ros_system.wait_for_subscribers(f"/vehicle_{k}/state")  # the agent passed its check
    # step_info_subscribers: tick 0 waits for the probe's step-info reader too (else a
    # 0.5 s episode can end before that reader is matched: CI saw none of the 31 step infos)
    sim = ros_system.start("sim_node", "sim", params={"scenario": "S1", "max_ticks": 30,
                                                      "step_info_subscribers": 1})
    ros_system.wait_for_topic("/sim/step_info", timeout_s=60)
    assert sim.wait_exit(120) == 0
    steps = infos.snapshot()
    assert steps[-1].episode_done and not any(any(m.control_timed_out) for m in steps)
    for k in (1, 2, 3):
        col = k - 1
        live_ticks = [m.tick for m in steps if not m.done[col]]
        live_ticks += [steps[-1].tick] if not steps[-1].done[col] else []
        f_ticks = Counter(m.tick for m in feats[k].snapshot())
        c = ctls[k].snapshot()
        assert set(f_ticks) == {m.tick for m in steps}, f"vehicle {k} features every tick"
        assert max(f_ticks.values()) == 1
        c_ticks = [m.tick for m in c]
        # a control for every tick the vehicle was live at (the final tick needs none)
        assert c_ticks == [t for t in range(steps[-1].tick)], f"vehicle {k} controls"
        assert all(m.neighbours_used == 2 and not m.neighbours_timed_out for m in c)
        assert all(m.checkpoint_id == feats[k].snapshot()[0].checkpoint_id for m in c)
        assert all(math.isfinite(m.log_prob) and 0 < m.raw_action[1] < 1 for m in c)
    for a in agents.values():
        ros_system.stop(a)
    assert "0 without all neighbours, 0 inputs rejected" in agents[2].log()


def _lose_neighbour_3(ros_system, lose):
    """S1, 100 ticks, agent 3 lost at tick 8 or later: agent 1's controls, the step infos."""
    feats, ctls, infos = collect_all(ros_system)
    # control_timeout_s is the guard for the lost agent only: 0.5 s was once shorter than
    # agent 1's own tick beside the kill and the suite's other worker (CI, 2026-12-23), and
    # vehicle 1 timed out on the tick agent 3 died; 2 s leaves the live agents a margin
    sim = start_sim(ros_system, scenario="S1", max_ticks=100, control_timeout_s=2.0)
    # started without start_agents' waits: the sim ticks as soon as the agents are up, and on
    # a quiet machine (66 ticks/s) its 0.5 s settle alone let vehicle 3 reach its goal first
    agents = {k: ros_system.start("agent_node", "agent", name=f"agent{k}",
                                  namespace=f"/vehicle_{k}",
                                  params={"vehicle_id": k, "neighbour_timeout_s": 0.1})
              for k in (1, 2, 3)}
    # on the sim's own tick, not on the probe's count of agent 1's controls: that reader can
    # match late, and on a quiet machine the 100 ticks were over before it counted 8 (CI)
    infos.wait_for(1, where=lambda m: m.tick >= 8, timeout_s=60)
    lose(agents[3])
    assert sim.wait_exit(120) == 0
    # (another vehicle may time out on the same tick: agent 1 is checked below, on step info)
    assert re.search(r"no control from vehicle\(s\) \[(\d+, )*3\]", sim.log()), \
        f"agent 3 was lost mid-episode:\n{sim.log()[-3000:]}"
    infos.wait_for(1, where=lambda m: m.episode_done, timeout_s=10)
    steps = infos.snapshot()
    # the sim's own account (the probe's control reader may match after the first ticks):
    # vehicle 1 answered in time on every tick it was live
    live1 = [m for m in steps if not m.done[0]]
    assert len(live1) >= 8 and not any(m.control_timed_out[0] for m in live1), \
        "agent 1 answered every tick until the end of the episode"
    assert any(m.control_timed_out[2] for m in steps)
    return agents, ctls[1].snapshot(), max(m.tick for m in live1)


def test_agent_keeps_driving_when_a_neighbour_dies(ros_system):
    agents, c1, last_live = _lose_neighbour_3(ros_system, ros_system.kill)
    assert c1[-1].tick == last_live
    assert c1[-1].neighbours_used == 1, "and fuses only the live neighbour"


def test_agent_keeps_driving_when_a_neighbour_hangs(ros_system):
    # A stopped reader never takes its samples; in Fast DDS's 512 KiB shared-memory segment
    # its camera frames starved every camera within 14 ticks, until the sim stopped sending
    # frames to an unresponsive vehicle but every UNRESPONSIVE_FRAME_EVERY-th.
    agents, c1, last_live = _lose_neighbour_3(ros_system, ros_system.pause)
    ros_system.kill(agents[3])
    assert c1[-1].tick == last_live


def _image(h=80, w=160, enc="rgb8", sec=5):
    from sensor_msgs.msg import Image
    msg = Image(height=h, width=w, encoding=enc, step=w * 3)
    msg.data = bytes(np.full(h * w * 3, 90, np.uint8))
    msg.header.stamp.sec = sec
    return msg


def _state(sec=5, auth=None, **kw):
    """A state of vehicle 1 at ``sec``; signed as the sim signs it when ``auth`` is given."""
    from rccmarl_msgs.msg import VehicleState
    msg = VehicleState(vehicle_id=1, episode=0, tick=sec, velocity_mps=3.0, **kw)
    msg.header.stamp.sec = sec
    if auth is not None:
        auth.sign("state", msg)
    return msg


def test_bad_input_is_rejected_and_the_agent_keeps_running(ros_system):
    from sensor_msgs.msg import Image

    from rccmarl_msgs.msg import EncodedFeatures, VehicleControl, VehicleState

    agent = start_agents(ros_system, ids=(1,), neighbour_timeout_s=0.05)[1]
    ctl = ros_system.collect("/vehicle_1/control", VehicleControl)
    img_pub = ros_system.publisher("/vehicle_1/camera/image_raw", Image, wait_for=1)
    st_pub = ros_system.publisher("/vehicle_1/state", VehicleState, wait_for=1)
    nb_pub = ros_system.publisher("/vehicle_2/features", EncodedFeatures, wait_for=1)
    img_pub.publish(_image(w=100, sec=1))
    img_pub.publish(_image(enc="bgr8", sec=2))
    auth = ros_system.auth()
    st_pub.publish(_state(sec=3))  # unsigned: not the sim's
    agent.wait_for_log("rejected state: it carries no auth tag")
    st_pub.publish(_state(sec=3, steer=math.nan, auth=auth))
    other_model = EncodedFeatures(vehicle_id=2, checkpoint_id="another-model",
                                  features=[0.0] * 64)
    nb_pub.publish(other_model)  # unsigned: not from this system
    agent.wait_for_log("rejected features on /vehicle_2/features: it carries no auth tag")
    ros_system.auth().sign("features", other_model)  # signed, but of another model
    nb_pub.publish(other_model)
    agent.wait_for_log("rejected features of vehicle 2: checkpoint 'another-model'")
    agent.wait_for_log(r"rejected camera image: image is 100x80, expected 160x80")
    agent.wait_for_log(r"rejected camera image: image encoding is 'bgr8'")
    agent.wait_for_log(r"rejected state: state has non-finite steer")
    assert not ctl.snapshot(), "no control from rejected input"
    img_pub.publish(_image(sec=4))
    st_pub.publish(_state(sec=4, auth=auth))
    got = ctl.wait_for(1, timeout_s=20)[0]
    assert got.tick == 4 and got.neighbours_timed_out and got.neighbours_used == 0
    assert agent.is_running()


def test_reload_checkpoint_service(ros_system, tmp_path):
    from agent_node.checkpoint import make_default_checkpoint
    from rccmarl_msgs.srv import ReloadCheckpoint

    other = tmp_path / "other.pt"
    other_id = make_default_checkpoint(other, seed=5)
    agent = start_agents(ros_system, ids=(1,))[1]
    agent.wait_for_log("checkpoint [0-9a-f]{16}")
    def call(path):
        return ros_system.call(ReloadCheckpoint, "/vehicle_1/reload_checkpoint",
                               ReloadCheckpoint.Request(path=path))

    def checkpoint_param():
        return _get_param(ros_system, "/vehicle_1/agent", "checkpoint")

    from agent_node.checkpoint import default_checkpoint_path
    shown = Path(checkpoint_param())  # the agent's installed copy of the shipped default
    assert shown.name == "default.pt" and shown.read_bytes() == \
        default_checkpoint_path().read_bytes(), "left unset, the parameter names the default"
    resp = call(str(other))
    assert resp.success and resp.checkpoint_id == other_id
    assert checkpoint_param() == str(other), "after a reload the parameter names the new file"
    resp = call(str(tmp_path / "missing.pt"))
    assert not resp.success and "missing.pt" in resp.message
    assert resp.checkpoint_id == other_id, "a failed reload keeps the loaded policy"
    assert checkpoint_param() == str(other)
    assert agent.is_running()


def _parameter_client(ros_system, node):
    """The probe's parameter client of ``node``, its services matched."""
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(ros_system.probe.node, node)
    assert client.wait_for_services(timeout_sec=30)
    return client


def _get_param(ros_system, node, name):
    client = _parameter_client(ros_system, node)
    return ros_system.wait_future(client.get_parameters([name])).values[0].string_value


def test_bad_parameters_stop_the_agent(ros_system, tmp_path):
    bad = ros_system.start("agent_node", "agent", params={"vehicle_id": 7})
    assert bad.wait_exit(60) == 2 and "vehicle_id must be in 1..num_agents=3" in bad.log()
    bad.stop_requested = True
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    bad2 = ros_system.start("agent_node", "agent", params={"vehicle_id": 1,
                                                           "checkpoint": str(junk)})
    assert bad2.wait_exit(60) == 2 and "junk.pt" in bad2.log()
    bad2.stop_requested = True


def test_setting_the_checkpoint_parameter_reloads(ros_system, tmp_path):
    from rclpy.parameter import Parameter

    from agent_node.checkpoint import make_default_checkpoint

    other = tmp_path / "other.pt"
    other_id = make_default_checkpoint(other, seed=9)
    agent = start_agents(ros_system, ids=(1,))[1]
    client = _parameter_client(ros_system, "/vehicle_1/agent")

    def set_param(name, value):
        fut = client.set_parameters([Parameter(name, value=value)])
        return ros_system.wait_future(fut).results[0]

    assert set_param("checkpoint", str(other)).successful
    agent.wait_for_log(f"loaded checkpoint {other_id}")
    refused = set_param("checkpoint", str(tmp_path / "missing.pt"))
    assert not refused.successful and "missing.pt" in refused.reason
    fixed = set_param("vehicle_id", 2)
    assert not fixed.successful and "only be set at start" in fixed.reason
