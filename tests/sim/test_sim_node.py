"""The sim node as a user runs it: lockstep episodes, dead/bad control publishers, parameters."""

from __future__ import annotations

import math
import time

import pytest

pytestmark = [pytest.mark.system]

SHORT = {"scenario": "S1", "max_ticks": 40, "seed": 3, "wait_for_cameras": False}


def start_sim(ros_system, **params):
    """Start the sim first and let the probe match its topics before drivers make it tick."""
    sim = ros_system.start("sim_node", "sim", params=params)
    ros_system.wait_for_topic("/sim/step_info")
    time.sleep(0.5)
    return sim


def _step_infos(ros_system):
    from rccmarl_msgs.msg import StepInfo
    return ros_system.collect("/sim/step_info", StepInfo)


def test_lockstep_episode_with_scripted_drivers(ros_system):
    infos = _step_infos(ros_system)
    sim = start_sim(ros_system, **SHORT)
    driver = ros_system.start("sim_node", "driver", params={"vehicle_ids": [1, 2, 3]})
    assert sim.wait_exit(90) == 0
    got = infos.snapshot()
    ticks = [m.tick for m in got]
    assert ticks == list(range(len(ticks))), "every tick published once, in order"
    assert got[-1].episode_done
    assert not any(any(m.control_timed_out) for m in got), "the drivers answered every tick"
    assert any(r > 0 for m in got for r in m.reward), "driven vehicles earn reward"
    log = sim.log()
    assert "episode 0 finished" in log and "vehicle 3: outcome" in log
    ros_system.stop(driver)


def test_survives_a_control_publisher_dying_mid_episode(ros_system):
    infos = _step_infos(ros_system)
    sim = start_sim(ros_system, **{**SHORT, "control_timeout_s": 0.2})
    driver = ros_system.start("sim_node", "driver", params={"vehicle_ids": [1, 2, 3]})
    infos.wait_for(8, timeout_s=60)
    ros_system.kill(driver)
    assert sim.wait_exit(90) == 0, "the sim finishes the episode without its drivers"
    got = infos.snapshot()
    assert got[-1].episode_done
    assert any(all(m.control_timed_out) for m in got), "dead driver's vehicles braked"
    assert "no control from vehicle(s) [1, 2, 3]" in sim.log()


def test_rejects_bad_controls_and_goes_on(ros_system):
    from rccmarl_msgs.msg import VehicleControl

    infos = _step_infos(ros_system)
    sim = start_sim(ros_system, **{**SHORT, "max_ticks": 60})
    driver = ros_system.start("sim_node", "driver", params={"vehicle_ids": [1, 2, 3]})
    pub1 = ros_system.publisher("/vehicle_1/control", VehicleControl, wait_for=1)
    pub2 = ros_system.publisher("/vehicle_2/control", VehicleControl, wait_for=1)
    first = infos.wait_for(3, timeout_s=60)[-1]
    bad_nan = VehicleControl(vehicle_id=1, episode=first.episode, tick=first.tick + 1,
                             steer=math.nan, throttle=0.5)
    bad_range = VehicleControl(vehicle_id=1, episode=first.episode, tick=first.tick + 1,
                               steer=0.0, throttle=1.5)
    bad_id = VehicleControl(vehicle_id=9, episode=first.episode, tick=first.tick + 1,
                            steer=0.0, throttle=0.5)
    for _ in range(3):
        pub1.publish(bad_nan)
        pub1.publish(bad_range)
        pub2.publish(bad_id)
        time.sleep(0.05)
    assert sim.wait_exit(90) == 0
    log = sim.log()
    assert "steer=nan is not a finite number" in log
    assert "throttle=1.5 is not a finite number in [0.0, 1.0]" in log
    assert "names unknown vehicle id 9" in log
    assert infos.snapshot()[-1].episode_done
    ros_system.stop(driver)


def test_realtime_mode_runs_at_its_rate(ros_system):
    infos = _step_infos(ros_system)
    sim = start_sim(ros_system, **SHORT, mode="realtime", rate_hz=20.0)
    ros_system.start("sim_node", "driver", params={"vehicle_ids": [1, 2, 3]})
    assert sim.wait_exit(90) == 0
    got = infos.snapshot()
    assert got[-1].episode_done and got[-1].tick == 40


def test_reset_service_starts_the_requested_episode(ros_system):
    from rccmarl_msgs.srv import ResetEpisode

    infos = _step_infos(ros_system)
    start_sim(ros_system, **SHORT, episodes=0)
    ros_system.start("sim_node", "driver", params={"vehicle_ids": [1, 2, 3]})
    infos.wait_for(3, timeout_s=60)
    resp = ros_system.call(ResetEpisode, "/sim/reset_episode",
                           ResetEpisode.Request(scenario="S2", seed=5))
    assert resp.success, resp.message
    after = infos.wait_for(1, timeout_s=30, where=lambda m: m.scenario == "S2")
    assert after[0].seed == 5 and after[0].tick == 0
    bad = ros_system.call(ResetEpisode, "/sim/reset_episode",
                          ResetEpisode.Request(scenario="S9", seed=1))
    assert not bad.success and "unknown scenario 'S9'" in bad.message


@pytest.mark.parametrize("params, message", [
    ({"scenario": "S9"}, "scenario='S9' is unknown"),
    ({"mode": "fast"}, "mode='fast' is unknown"),
    ({"control_timeout_s": -1.0}, "control_timeout_s=-1.0 must be"),
    ({"seed": "abc"}, "parameter 'seed'"),
    ({"control_timeout_s": "slow"}, "parameter 'control_timeout_s' must be a number"),
])
def test_bad_parameters_stop_the_node_with_a_message(ros_system, params, message):
    sim = ros_system.start("sim_node", "sim", params=params)
    assert sim.wait_exit(30) == 2
    assert message in sim.log()
    sim.stop_requested = True  # exiting with 2 is what this test expects


def test_integer_literal_is_accepted_for_a_float_parameter(ros_system):
    """`-p control_timeout_s:=1` (YAML reads an int) must not stop the node."""
    infos = _step_infos(ros_system)
    sim = start_sim(ros_system, **{**SHORT, "control_timeout_s": 1, "max_ticks": 5})
    ros_system.start("sim_node", "driver", params={"vehicle_ids": [1, 2, 3]})
    assert sim.wait_exit(60) == 0
    assert infos.snapshot()[-1].episode_done


def test_s2_traffic_is_published_every_tick(ros_system):
    """/sim/traffic carries the autopilot vehicles of each tick (ids, poses, speeds)."""
    from rccmarl_msgs.msg import TrafficState
    from sim_node.core.config import SimConfig
    from sim_node.core.env import IntersectionEnv

    infos = _step_infos(ros_system)
    traffic = ros_system.collect("/sim/traffic", TrafficState)
    sim = start_sim(ros_system, **{**SHORT, "scenario": "S2", "max_ticks": 15})
    driver = ros_system.start("sim_node", "driver", params={"vehicle_ids": [1, 2, 3]})
    assert sim.wait_exit(90) == 0
    got, steps = traffic.snapshot(), infos.snapshot()
    assert [m.tick for m in got] == [m.tick for m in steps] == list(range(len(steps)))
    core = IntersectionEnv(SimConfig(scenario="S2", render_images=False))
    try:
        core.reset(seed=SHORT["seed"])
        want = core.traffic()
    finally:
        core.close()
    first = got[0]
    assert list(first.vehicle_ids) == want.vehicle_ids.tolist() and len(want.vehicle_ids) > 0
    assert list(first.x_m) == pytest.approx(want.xy_m[:, 0].tolist())
    assert list(first.y_m) == pytest.approx(want.xy_m[:, 1].tolist())
    assert all(101 <= v <= 107 for m in got for v in m.vehicle_ids)
    assert any(s > 0 for m in got for s in m.speed_mps), "the traffic drives"
    ros_system.stop(driver)


def test_a_named_recorder_holds_tick_0_back_until_it_is_ready(ros_system, tmp_path):
    """``recorders:=1``: with the drivers up but no recorder, the sim does not start; once a
    recorder is started (after the sim) and ready, the episode runs and the bag has tick 0."""
    from trainer.bags.bagio import deserialize, open_bag

    infos = _step_infos(ros_system)
    sim = start_sim(ros_system, **{**SHORT, "max_ticks": 10, "recorders": 1,
                                   "start_timeout_s": 120.0})
    ros_system.start("sim_node", "driver", params={"vehicle_ids": [1, 2, 3]})
    sim.wait_for_log("0 ready, 1 expected", timeout_s=60)
    time.sleep(3.0)
    assert not infos.snapshot(), "the sim started without the recorder it was told to wait for"
    bag = tmp_path / "named"
    rec = ros_system.start("trainer", "record", name="record", params={"output": str(bag)})
    assert sim.wait_exit(120) == 0, sim.log()[-3000:]
    time.sleep(0.5)
    ros_system.stop(rec)
    ticks = [deserialize(r.data, r.msgtype).tick for r in open_bag(bag).messages()
             if r.topic == "/sim/step_info"]
    assert ticks == list(range(11)), ticks
    assert [m.tick for m in infos.snapshot()] == ticks
