"""ControlGate, the pure lockstep bookkeeping: timeouts, unresponsive vehicles, first wins."""

from __future__ import annotations

import pytest

from sim_node.core.config import SimConfig
from sim_node.core.env import VehicleCommand
from sim_node.core.errors import SimError
from sim_node.gate import BRAKE, ControlGate, SimNodeConfig

GO = VehicleCommand(steer=0.0, throttle=0.8)
LEFT = VehicleCommand(steer=0.5, throttle=0.8)


def run_tick(gate: ControlGate, tick: int, answers: dict[int, VehicleCommand],
             live: set[int] | None = None):
    gate.open(0, tick, live or {1, 2, 3}, now_s=float(tick), timeout_s=0.5)
    for vid, cmd in answers.items():
        assert gate.offer(vid, 0, tick, cmd) == ""
    return gate.take()


def test_a_silent_vehicle_becomes_unresponsive_after_k_misses_and_is_not_awaited():
    gate = ControlGate((1, 2, 3), miss_limit=3)
    for tick in range(2):
        out = run_tick(gate, tick, {1: GO, 3: GO})
        assert out.timed_out == [2] and out.lost == [] and out.commands[2] == BRAKE
    out = run_tick(gate, 2, {1: GO, 3: GO})
    assert out.lost == [2] and gate.unresponsive == {2}
    # from now on the tick is complete without vehicle 2, which still brakes
    gate.open(0, 3, {1, 2, 3}, now_s=3.0, timeout_s=0.5)
    assert gate.waiting_for == {1, 3}
    gate.offer(1, 0, 3, GO)
    assert not gate.complete()
    gate.offer(3, 0, 3, GO)
    assert gate.complete() and not gate.expired(3.1)
    out = gate.take()
    assert out.timed_out == [] and out.unresponsive == [2] and out.commands[2] == BRAKE


def test_an_unresponsive_vehicle_heard_again_is_taken_back():
    gate = ControlGate((1, 2), miss_limit=1)
    run_tick(gate, 0, {1: GO}, {1, 2})
    assert gate.unresponsive == {2}
    gate.open(0, 1, {1, 2}, now_s=1.0, timeout_s=0.5)
    # a late control of tick 0 is rejected, but shows the agent is alive
    assert "waiting for episode 0 tick 1" in gate.offer(2, 0, 0, GO)
    assert gate.unresponsive == set() and gate.recovered == [2]
    gate.offer(1, 0, 1, GO)
    out = gate.take()
    assert out.commands[2] == BRAKE and out.timed_out == []  # not awaited in this tick yet
    gate.open(0, 2, {1, 2}, now_s=2.0, timeout_s=0.5)
    assert gate.waiting_for == {1, 2}


def test_the_first_control_of_a_tick_wins_and_a_conflicting_one_is_rejected():
    gate = ControlGate((1, 2))
    gate.open(0, 5, {1, 2}, now_s=0.0, timeout_s=1.0)
    assert gate.offer(2, 0, 5, GO) == ""
    assert gate.offer(2, 0, 5, GO) == ""  # the same again: harmless
    assert "first one stays" in gate.offer(2, 0, 5, LEFT)
    gate.offer(1, 0, 5, GO)
    assert gate.take().commands[2] == GO


def test_all_unresponsive_steps_at_once_and_a_new_episode_awaits_everyone():
    gate = ControlGate((1,), miss_limit=1)
    run_tick(gate, 0, {}, {1})
    gate.open(0, 1, {1}, now_s=1.0, timeout_s=0.5)
    assert gate.is_open and gate.complete()
    gate.take()
    assert not gate.is_open
    gate.reset()
    gate.open(1, 0, {1}, now_s=2.0, timeout_s=0.5)
    assert gate.waiting_for == {1}


def test_unknown_and_stale_controls_are_rejected_with_a_reason():
    gate = ControlGate((1, 2))
    gate.open(3, 7, {1, 2}, now_s=0.0, timeout_s=1.0)
    assert "unknown vehicle id 9" in gate.offer(9, 3, 7, GO)
    assert "for episode 3 tick 8" in gate.offer(1, 3, 8, GO)
    assert "for episode 2 tick 7" in gate.offer(1, 2, 7, GO)
    assert gate.missing() == [1, 2]


def test_the_node_config_hands_its_world_fields_to_the_core_with_the_cores_defaults():
    world = ("scenario", "geometry", "max_ticks", "traffic_count", "render_images")
    assert [getattr(SimNodeConfig(), f) for f in world] == [getattr(SimConfig(), f) for f in world]
    core = SimNodeConfig(scenario="S2", geometry=0, max_ticks=50, traffic_count=3,
                         render_images=False).sim_config()
    assert [getattr(core, f) for f in world] == ["S2", 0, 50, 3, False]
    assert core.dt_s == SimConfig().dt_s  # the rest: the core's own
    with pytest.raises(SimError, match="scenario='S9' is unknown"):
        SimNodeConfig(scenario="S9").sim_config()
