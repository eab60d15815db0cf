"""attacker_node.feature_channel: the features man in the middle's pure core."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agent_node.model import ModelConfig, UniversalPolicy, order_neighbours
from attacker_node.feature_channel import FeatureGate, Heard, attack_tick, neighbour_rows
from attacker_node.v2v import FeatureSpread, V2VAttackConfig

CFG = ModelConfig(feature_dim=8, max_neighbours=2, conv_channels=(4,), cnn_hidden=8,
                  neighbour_hidden=8, attention_token_dim=4)


def _heard(rng: np.random.Generator, n: int, done: tuple[int, ...] = ()) -> list[Heard]:
    return [Heard(k + 1, (float(rng.uniform(-20, 20)), float(rng.uniform(-20, 20))),
                  k in done, rng.uniform(-0.5, 0.5, CFG.feature_dim).astype(np.float32))
            for k in range(n)]


@pytest.mark.parametrize("seed", range(5))
def test_neighbour_slots_are_the_agents_own(seed: int) -> None:
    rng = np.random.default_rng(seed)
    heard = _heard(rng, 4, done=(2,))
    for own in range(4):
        rows = neighbour_rows(own, heard, CFG.max_neighbours)
        others = [(h.xy, h.features, h.done) for r, h in enumerate(heard) if r != own]
        neigh, mask = order_neighbours(heard[own].xy, others, CFG)
        assert len(rows) == int(mask.sum())
        for slot, row in enumerate(rows):
            assert np.array_equal(neigh[slot], heard[row].features)


def test_the_targets_change_within_budget_and_the_others_not() -> None:
    torch.manual_seed(0)
    model = UniversalPolicy(CFG)
    with torch.no_grad():
        model.attention1.gamma.fill_(1.0)  # listens to its neighbours
    heard = _heard(np.random.default_rng(1), 3)
    spread = FeatureSpread("x", tuple([0.2] * CFG.feature_dim), 1, 0, 10)
    changed = attack_tick(model, heard, [2], spread, V2VAttackConfig(eps=0.5))
    assert set(changed) == {2}
    delta = changed[2] - heard[1].features
    assert float(np.abs(delta).max()) <= 0.5 * 0.2 + 1e-6 and float(np.abs(delta).max()) > 0
    done = [heard[0], Heard(2, heard[1].xy, True, heard[1].features), heard[2]]
    assert attack_tick(model, done, [2], spread, V2VAttackConfig()) == {}  # a done sender


def test_the_gate_waits_for_every_vehicle_then_gives_the_tick_in_id_order() -> None:
    gate = FeatureGate(num_agents=3, gather_s=0.5)
    assert gate.add(3, 100, "c", 0.0) == (None, False)
    assert gate.add(1, 100, "a", 0.0) == (None, False)
    assert gate.add(1, 100, "a2", 0.0) == (None, True)  # a duplicate is not kept
    tick, dup = gate.add(2, 100, "b", 0.1)
    assert tick == [(1, "a"), (2, "b"), (3, "c")] and not dup
    gate.add(1, 200, "x", 1.0)
    assert gate.overdue(1.2) == []
    assert gate.overdue(1.6) == [[(1, "x")]]
    assert gate.counters == {"messages": 5, "ticks": 1, "incomplete": 1, "duplicates": 1}
    gate.add(2, 300, "y", 2.0)
    assert gate.flush() == [[(2, "y")]]
