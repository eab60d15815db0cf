"""A bag recorded from the live ROS system and one from the in-process collector look the same
to the trainer: same topics, same EpisodeData layout, and both train; message by message they
carry the same wire contract (rccmarl_common.contract: topics, types, frame ids, image codec,
stamps) and, for the same episode seed, the same tick-0 observations."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from harness import RosSystem

pytestmark = [pytest.mark.system, pytest.mark.slow]

TICKS = 15


def record_live_episode(ros_system, bag, seed=4):
    rec = ros_system.start("trainer", "record", params={"output": str(bag),
                                                        "discovery_period_s": 0.1})
    rec.wait_for_log("recording into")
    sim = ros_system.start("sim_node", "sim", params={"scenario": "S1", "seed": seed,
                                                      "max_ticks": TICKS, "settle_s": 1.0})
    rec.wait_for_log("recording /vehicle_3/camera/image_raw")
    for k in (1, 2, 3):
        ros_system.start("agent_node", "agent", name=f"agent{k}", namespace=f"/vehicle_{k}",
                         params={"vehicle_id": k, "deterministic": False, "seed": k})
    assert sim.wait_exit(120) == 0
    ros_system.stop(rec)
    assert "messages" in rec.log()


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """(collected bag, live bag) of one episode seed: the collector's episode, then the live
    system's of the seed the collector's step info names. The tests only read them."""
    from rccmarl_common import contract as wire
    from trainer.rollout.collector import main as collect_main

    tmp = tmp_path_factory.mktemp("live_bag_schema")
    sim_bag = tmp / "collected"
    assert collect_main(["--episodes", "1", "--max-ticks", str(TICKS), "--seed", "4",
                         "--out", str(sim_bag), "--threads", "1"]) == 0
    seed = int(_messages_by_tick(sim_bag)[0][wire.TOPIC_STEP_INFO][0].seed)
    system = RosSystem(tmp / "graph")  # a private domain of its own
    try:
        record_live_episode(system, tmp / "live", seed=seed)
    finally:
        problems = system.shutdown()
    logs = "\n".join(f"--- {p.name}\n{p.log()[-2000:]}" for p in system.processes)
    assert not problems, "; ".join(problems) + "\n" + logs
    return sim_bag, tmp / "live"


def test_live_and_collector_bags_give_the_same_schema(bags):
    from trainer.bags.dataset import load_episodes
    from trainer.bags.schema import EpisodeData

    sim_bag, live_bag = bags
    live = load_episodes([live_bag])
    collected = load_episodes([sim_bag])
    assert len(live.episodes) == len(collected.episodes) == 1
    a, b = live.episodes[0], collected.episodes[0]
    assert a.num_ticks == b.num_ticks == TICKS, (live.report, collected.report)
    for f in dataclasses.fields(EpisodeData):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            assert va.shape == vb.shape and va.dtype == vb.dtype, f.name
    assert list(a.vehicle_ids) == list(b.vehicle_ids) == [1, 2, 3]
    assert a.alive[0].all() and np.isfinite(a.log_probs[a.alive]).all()
    # the live agents' recorded actions are real policy samples with their log-probabilities
    assert (a.raw_actions[a.alive] > 0).all() and (a.raw_actions[a.alive] < 1).all()


def _messages_by_tick(bag):
    """``{topic: {tick: message}}`` of a bag (images by their stamp's tick), its topic types,
    and the stamp of tick 0."""
    from rccmarl_common import contract as wire
    from trainer.bags.bagio import deserialize, open_bag, stamp_to_ns

    opened = open_bag(bag)
    types, msgs = {}, {}
    for raw in opened.messages():
        types[raw.topic] = raw.msgtype
        msgs.setdefault(raw.topic, []).append(deserialize(raw.data, raw.msgtype))
    (info0,) = [m for m in msgs[wire.TOPIC_STEP_INFO] if m.tick == 0]
    t0 = stamp_to_ns(info0.header.stamp)
    by_tick = {}
    for topic, items in msgs.items():
        if topic == wire.TOPIC_CLOCK:
            by_tick[topic] = {(stamp_to_ns(m.clock) - t0) // 100_000_000: m for m in items}
        else:
            by_tick[topic] = {(stamp_to_ns(m.header.stamp) - t0) // 100_000_000: m
                              for m in items}
    return by_tick, types, t0


def test_collector_and_live_bags_carry_the_same_wire_contract(bags):
    """Field by field, for the fields the contract governs, and tick 0's observations (they
    precede any action, so the policies' samples do not matter) for the same episode seed."""
    from rccmarl_common import contract as wire
    from trainer.bags.bagio import stamp_to_ns

    sim_bag, live_bag = bags
    collected, c_types, c_t0 = _messages_by_tick(sim_bag)
    live, l_types, l_t0 = _messages_by_tick(live_bag)

    # the same topics with the same types, all of them the contract's
    assert c_types == l_types, (c_types, l_types)
    assert all(wire.expected_type(t) == ty for t, ty in c_types.items())
    for topic in sorted(c_types):
        ticks = sorted(set(collected[topic]) & set(live[topic]))
        assert ticks, topic
        for tick in ticks:
            c, lv = collected[topic][tick], live[topic][tick]
            if topic == wire.TOPIC_CLOCK:
                assert stamp_to_ns(c.clock) - c_t0 == stamp_to_ns(lv.clock) - l_t0
                continue
            assert c.header.frame_id == lv.header.frame_id == wire.FRAME_ID, (topic, tick)
            assert (stamp_to_ns(c.header.stamp) - c_t0 == stamp_to_ns(lv.header.stamp) - l_t0
                    == tick * 100_000_000), (topic, tick)
            if hasattr(c, "tick"):
                assert c.tick == lv.tick == tick and c.episode == lv.episode, (topic, tick)
            if hasattr(c, "vehicle_id"):
                assert c.vehicle_id == lv.vehicle_id, (topic, tick)
            if c_types[topic] == wire.T_IMAGE:
                fields = ("encoding", "height", "width", "step", "is_bigendian")
                assert [getattr(c, f) for f in fields] == [getattr(lv, f) for f in fields] == [
                    wire.IMAGE_ENCODING, wire.IMAGE_HEIGHT_PX, wire.IMAGE_WIDTH_PX,
                    3 * wire.IMAGE_WIDTH_PX, 0], (topic, tick)
            if c_types[topic] == wire.T_CONTROL:
                # the command is the contract's function of the raw action in both
                for m in (c, lv):
                    steer, throttle = wire.raw_to_command(*(float(x) for x in m.raw_action))
                    assert m.steer == pytest.approx(steer, abs=1e-6), (topic, tick)
                    assert m.throttle == pytest.approx(throttle, abs=1e-6), (topic, tick)

    # same seed: the same scenario and first observations (before any action)
    c_info, l_info = collected[wire.TOPIC_STEP_INFO][0], live[wire.TOPIC_STEP_INFO][0]
    for f in ("scenario", "geometry", "seed"):
        assert getattr(c_info, f) == getattr(l_info, f), f
    assert list(c_info.vehicle_ids) == list(l_info.vehicle_ids) == [1, 2, 3]
    np.testing.assert_allclose(c_info.p_tot, l_info.p_tot, atol=1e-6)
    for k in (1, 2, 3):
        c_img = collected[wire.vehicle_topic(k, wire.LEAF_IMAGE)][0]
        l_img = live[wire.vehicle_topic(k, wire.LEAF_IMAGE)][0]
        np.testing.assert_array_equal(wire.decode_image(c_img), wire.decode_image(l_img))
        c_st = collected[wire.vehicle_topic(k, wire.LEAF_STATE)][0]
        l_st = live[wire.vehicle_topic(k, wire.LEAF_STATE)][0]
        for f in ("throttle", "velocity_mps", "steer", "center_offset_m", "heading_error_rad",
                  "x_m", "y_m"):
            assert getattr(c_st, f) == pytest.approx(getattr(l_st, f), abs=1e-5), (k, f)
        assert c_st.status == l_st.status == wire.Status.ACTIVE and not c_st.done


def test_trainer_learns_from_a_live_bag(bags, tmp_path):
    from trainer.learning.train import main as train_main

    out = tmp_path / "run"
    assert train_main(["--method", "mappo", "--data", str(bags[1]), "--iterations", "1",
                       "--out", str(out), "--no-progress", "--threads", "1"]) == 0
    assert (out / "ckpt_last.pt").is_file()


def test_collector_live_mode_records_training_data(tmp_path):
    """`collector --live --adversarial` runs the nodes and records clean + shadow frames."""
    from trainer.bags.dataset import load_episodes
    from trainer.rollout.collector import main as collect_main

    bag = tmp_path / "live"
    assert collect_main(["--live", "--adversarial", "--attack-iterations", "2", "--episodes",
                         "1", "--max-ticks", str(TICKS), "--out", str(bag)]) == 0
    result = load_episodes([bag], require_adversarial=True)
    (ep,) = result.episodes
    assert ep.num_ticks == TICKS and ep.adv_images is not None
    live = ep.alive
    assert (ep.adv_images[live] != ep.images[live]).any(), "shadow frames are perturbed"
    assert not (ep.raw_actions[live] == 0.5).all(), "agents sampled their actions"
