"""trainer.rollout.step: the one in-process tick the collector, the evaluation and cloning
share."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

from agent_node.model import ModelConfig, UniversalPolicy, images_to_tensor
from trainer.learning.ppo import forward_frames
from trainer.rollout import step as rollout
from trainer.rollout.step import neighbour_slots

TINY = ModelConfig(feature_dim=16, conv_channels=(4, 4, 4, 4), cnn_hidden=16,
                   neighbour_hidden=16, head_hidden=16)


def _obs(vid: int, x: float, done: bool = False, seed: int = 0) -> SimpleNamespace:
    rng = np.random.default_rng(vid + 10 * seed)
    return SimpleNamespace(
        image=rng.integers(0, 256, (80, 160, 3), dtype=np.uint8),
        features=rng.normal(size=5).astype(np.float64), x_m=x, y_m=0.0, yaw_rad=0.1 * vid,
        done=done)


def test_observe_stacks_in_vehicle_order():
    obs = {3: _obs(3, 30.0), 1: _obs(1, 10.0), 2: _obs(2, 20.0, done=True)}
    tick = rollout.observe(obs)
    assert tick.vids == [1, 2, 3]
    assert tick.positions[:, 0].tolist() == [10.0, 20.0, 30.0]
    assert tick.alive.tolist() == [True, False, True]
    assert tick.numeric.dtype == np.float32 and tick.images.shape == (3, 80, 160, 3)
    assert np.array_equal(tick.images[2], obs[3].image)


def test_policy_step_is_the_policy_ppo_trains():
    """The collector, the evaluation and cloning act with exactly what PPO's update computes."""
    torch.manual_seed(0)
    model = UniversalPolicy(TINY).eval()
    obs = {1: _obs(1, 0.0), 2: _obs(2, 5.0), 3: _obs(3, 50.0)}
    tick = rollout.observe(obs)
    step = rollout.policy_step(model, tick)
    idx, mask = neighbour_slots(tick.positions[None], tick.alive[None], TINY.max_neighbours)
    with torch.no_grad():
        want, _ = forward_frames(model, images_to_tensor(tick.images),
                                 torch.from_numpy(tick.numeric), torch.from_numpy(idx),
                                 torch.from_numpy(mask))
    assert torch.allclose(step.out.alpha, want.alpha, atol=1e-6)
    assert torch.allclose(step.out.value, want.value, atol=1e-6)
    assert torch.equal(step.features, step.clean_features)


def test_a_features_hook_changes_what_the_agent_acts_on_and_shares():
    torch.manual_seed(0)
    model = UniversalPolicy(TINY).eval()
    tick = rollout.observe({1: _obs(1, 0.0), 2: _obs(2, 5.0), 3: _obs(3, 9.0)})
    clean = rollout.policy_step(model, tick)

    def zero_agent_0(x, num, feats, idx, mask):
        out = feats.clone()
        out[0] = 0.0
        return out

    hooked = rollout.policy_step(model, tick, zero_agent_0)
    assert torch.equal(hooked.clean_features, clean.clean_features)
    assert float(hooked.features[0].abs().sum()) == 0.0
    # agent 0 acts on the changed features, and agent 1's heads see them as its neighbour's
    assert not torch.equal(hooked.out.alpha[0], clean.out.alpha[0])
    slot = int(np.flatnonzero(hooked.idx[1].numpy() == 0)[0])
    assert bool(hooked.mask[1, slot]) and float(hooked.neighbours[1, slot].abs().sum()) == 0.0


def test_commands_only_for_live_vehicles_and_in_range():
    tick = rollout.observe({1: _obs(1, 0.0), 2: _obs(2, 5.0, done=True), 3: _obs(3, 9.0)})
    cmds = rollout.commands(tick, np.array([1.5, 0.2, -0.3]), np.array([0.5, 0.5, 2.0]))
    assert sorted(cmds) == [1, 3]
    assert (cmds[1].steer, cmds[1].throttle) == (1.0, 0.5)
    assert (cmds[3].steer, cmds[3].throttle) == (-0.3, 1.0)


def test_in_vehicle_order_reorders_a_step_info_field():
    info = SimpleNamespace(vehicle_ids=[3, 1, 2], p_tot=[0.3, 0.1, 0.2])
    assert rollout.in_vehicle_order(info, "p_tot", [1, 2, 3]).tolist() == [0.1, 0.2, 0.3]
