"""A bag recorded from the live ROS system and one from the in-process collector look the same
to the trainer: same topics, same EpisodeData layout, and both train."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytestmark = [pytest.mark.system, pytest.mark.slow]

TICKS = 15


def record_live_episode(ros_system, bag):
    rec = ros_system.start("trainer", "record", params={"output": str(bag),
                                                        "discovery_period_s": 0.1})
    rec.wait_for_log("recording into")
    sim = ros_system.start("sim_node", "sim", params={"scenario": "S1", "seed": 4,
                                                      "max_ticks": TICKS, "settle_s": 1.0})
    rec.wait_for_log("recording /vehicle_3/camera/image_raw")
    for k in (1, 2, 3):
        ros_system.start("agent_node", "agent", name=f"agent{k}", namespace=f"/vehicle_{k}",
                         params={"vehicle_id": k, "deterministic": False, "seed": k})
    assert sim.wait_exit(120) == 0
    ros_system.stop(rec)
    assert "messages" in rec.log()


def test_live_and_collector_bags_give_the_same_schema(ros_system, tmp_path):
    from trainer.collector import main as collect_main
    from trainer.dataset import load_episodes
    from trainer.schema import EpisodeData

    live_bag = tmp_path / "live"
    record_live_episode(ros_system, live_bag)
    sim_bag = tmp_path / "collected"
    assert collect_main(["--episodes", "1", "--max-ticks", str(TICKS), "--seed", "4",
                         "--out", str(sim_bag), "--threads", "1"]) == 0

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


def test_trainer_learns_from_a_live_bag(ros_system, tmp_path):
    from trainer.train import main as train_main

    bag = tmp_path / "live"
    record_live_episode(ros_system, bag)
    out = tmp_path / "run"
    assert train_main(["--method", "mappo", "--data", str(bag), "--iterations", "1",
                       "--out", str(out), "--no-progress", "--threads", "1"]) == 0
    assert (out / "ckpt_last.pt").is_file()


def test_collector_live_mode_records_training_data(tmp_path):
    """`collector --live --adversarial` runs the nodes and records clean + shadow frames."""
    from trainer.collector import main as collect_main
    from trainer.dataset import load_episodes

    bag = tmp_path / "live"
    assert collect_main(["--live", "--adversarial", "--attack-iterations", "2", "--episodes",
                         "1", "--max-ticks", str(TICKS), "--out", str(bag)]) == 0
    result = load_episodes([bag], require_adversarial=True)
    (ep,) = result.episodes
    assert ep.num_ticks == TICKS and ep.adv_images is not None
    live = ep.alive
    assert (ep.adv_images[live] != ep.images[live]).any(), "shadow frames are perturbed"
    assert not (ep.raw_actions[live] == 0.5).all(), "agents sampled their actions"
