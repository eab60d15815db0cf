"""Pure-core tests of attacker_node.runner: config errors, the tick's attack, frame outcomes."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from agent_node.checkpoint import CheckpointError
from agent_node.runner import AgentConfig, PolicyRunner
from attacker_node.errors import AttackError
from attacker_node.runner import (
    AttackBook,
    AttackEngine,
    AttackerConfig,
    FrameAttack,
    Outcome,
    StateInfo,
    VehicleInput,
    frame_seed,
)

H, W = 80, 160
NUMERIC = np.array([0.5, 5.0, 0.1, 0.2, 0.05], np.float32)


class FakeMsg:
    """Stands in for a sensor_msgs/Image: the book only passes it around."""

    def __init__(self, vid: int, key: int) -> None:
        self.vid, self.key = vid, key


def image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def state(vid: int, done: bool = False, numeric: np.ndarray | None = NUMERIC) -> StateInfo:
    return StateInfo(numeric, (3.0 * vid, 1.0), done, episode=4, tick=7,
                     error="" if numeric is not None else "state has non-finite steer")


def fake_result(vid: int, clean: np.ndarray) -> FrameAttack:
    adv = clean.copy()
    adv[0, 0, 0] ^= 1
    return FrameAttack(vid, adv, 1 / 255, 1 / 255, 0.1, 0.2, 0.0, 0.1, 0.5, 0.6, 2, 3, 0.01)


# --- config ---------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, name", [
    (dict(eps=-0.1), "eps"),
    (dict(eps=math.nan), "eps"),
    (dict(targets=(2,), iterations=0), "iterations"),
    (dict(targets=(4,)), "targets"),
    (dict(targets=(0,)), "targets"),
    (dict(targets=(2, 2)), "targets"),
    (dict(variant="pgd"), "variant"),
    (dict(loss="cw"), "loss"),
    (dict(late_policy="drop"), "late_policy"),
    (dict(deadline_s=0.0), "deadline_s"),
    (dict(step_size=-1.0), "step_size"),
    (dict(num_agents=0), "num_agents"),
    (dict(random_start=float("nan")), "random_start"),
])
def test_config_errors_name_the_parameter(kwargs: dict, name: str) -> None:
    with pytest.raises(AttackError, match=rf"^{name}\b"):
        AttackerConfig(**kwargs)


def test_random_start_reaches_the_attack_and_negative_means_the_loss_default() -> None:
    assert AttackerConfig(random_start=0.02).attack_config().random_start == 0.02
    assert AttackerConfig(random_start=0.0).attack_config().random_start == 0.0
    assert AttackerConfig().attack_config().random_start is None


def test_config_iterations_zero_is_fine_without_targets_and_eps_zero_is_a_placebo() -> None:
    AttackerConfig(targets=(), iterations=0)
    cfg = AttackerConfig(targets=(1, 2, 3), eps=0.0)
    assert cfg.attack_config().resolved_step_size() == 0.0
    assert AttackerConfig(variant="projected", iterations=10, eps=0.1,
                          step_size=0.0).attack_config().resolved_step_size() == 0.025


def test_engine_checkpoint_errors(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="no such file"):
        AttackEngine(AttackerConfig(checkpoint=str(tmp_path / "missing.pt")))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        AttackEngine(AttackerConfig(checkpoint=str(bad)))
    with pytest.raises(AttackError, match="^expect_checkpoint_id"):
        AttackEngine(AttackerConfig(expect_checkpoint_id="0123456789abcdef"))


# --- the attack of a tick -------------------------------------------------------------------
@pytest.fixture(scope="module")
def engine() -> AttackEngine:
    return AttackEngine(AttackerConfig(targets=(1, 2, 3), eps=0.05, iterations=3,
                                       variant="projected"))


def vehicles() -> dict[int, VehicleInput]:
    return {k: VehicleInput(k, image(k), NUMERIC, (3.0 * k, 1.0), False) for k in (1, 2, 3)}


def test_projected_attack_within_eps_after_quantisation(engine: AttackEngine) -> None:
    veh = vehicles()
    results = engine.attack_tick([1, 2, 3], veh)  # attack on all: one batch
    assert [r.vehicle_id for r in results] == [1, 2, 3]
    for r in results:
        delta = r.image.astype(int) - veh[r.vehicle_id].image.astype(int)
        assert r.image.dtype == np.uint8 and r.image.shape == (H, W, 3)
        assert np.abs(delta).max() <= math.floor(0.05 * 255)
        assert r.linf == pytest.approx(np.abs(delta).max() / 255) and 0 < r.linf <= 0.05
        assert r.l2 == pytest.approx(np.linalg.norm(delta / 255), rel=1e-5)
        assert r.loss_after >= r.loss_before
        assert -1 <= r.steer_attacked <= 1 and 0 <= r.throttle_attacked <= 1
        assert r.neighbours_used == 2


def test_paper_attack_bound_is_iterations_times_eps() -> None:
    eng = AttackEngine(AttackerConfig(targets=(2,), eps=0.02, iterations=3, variant="paper"))
    veh = vehicles()
    (r,) = eng.attack_tick([2], veh)
    delta = np.abs(r.image.astype(int) - veh[2].image.astype(int))
    assert delta.max() <= round(3 * 0.02 * 255) and r.linf > 0.02  # unprojected: > one step
    assert r.step_size == pytest.approx(0.02) and r.iterations == 3


def test_placebo_eps_zero_publishes_clean_bytes() -> None:
    eng = AttackEngine(AttackerConfig(targets=(2,), eps=0.0))
    veh = vehicles()
    (r,) = eng.attack_tick([2], veh)
    assert np.array_equal(r.image, veh[2].image) and r.linf == 0 and r.iterations == 0


def test_neighbour_features_equal_the_agents_own(engine: AttackEngine) -> None:
    """The attacker computes neighbours' features as the neighbour agents do (same model)."""
    agent = PolicyRunner(AgentConfig(vehicle_id=1))
    assert agent.checkpoint_id == engine.checkpoint_id
    mine = engine._encode([vehicles()[1]])[1]
    np.testing.assert_allclose(mine, agent.encode(image(1), NUMERIC), atol=1e-6)


def test_done_and_missing_neighbours_are_masked(engine: AttackEngine) -> None:
    veh = vehicles()
    veh[1] = replace(veh[1], done=True)
    veh[3] = replace(veh[3], image=None)
    (r,) = engine.attack_tick([2], veh)
    assert r.neighbours_used == 0


# --- frame bookkeeping ----------------------------------------------------------------------
def cfg(**kw) -> AttackerConfig:
    base = dict(targets=(2,), deadline_s=0.08, gather_s=0.02, late_policy="delay")
    base.update(kw)
    return AttackerConfig(**base)


def feed_tick(book: AttackBook, key: int, now: float, states: tuple[int, ...] = (1, 2, 3)):
    msgs, emits = {}, []
    for k in (1, 2, 3):
        msgs[k] = FakeMsg(k, key)
        emits += book.add_frame(k, key, msgs[k], image(k), "", now)
    for k in states:
        emits += book.add_state(k, key, state(k), now)
    return msgs, emits


def test_untargeted_frames_pass_through_as_the_same_object() -> None:
    book = AttackBook(cfg())
    msgs, emits = feed_tick(book, 100, 0.0)
    assert [(e.vehicle_id, e.msg is msgs[e.vehicle_id], e.image, e.publish, e.report)
            for e in emits] == [(1, True, None, True, None), (3, True, None, True, None)]


def test_no_targets_relays_everything_unchanged() -> None:
    book = AttackBook(AttackerConfig(targets=()))
    msgs, emits = feed_tick(book, 100, 0.0)
    assert [e.msg for e in emits] == [msgs[1], msgs[2], msgs[3]]
    assert all(e.image is None and e.publish and e.report is None for e in emits)
    assert book.poll(1.0) == ([], []) and book.undecided() == 0


def test_targeted_frame_is_attacked_in_time(engine: AttackEngine) -> None:
    book = AttackBook(cfg(targets=(1, 2, 3)))
    msgs, _ = feed_tick(book, 100, 0.0)
    jobs, emits = book.poll(0.001)
    assert emits == [] and len(jobs) == 1 and jobs[0].targets == (1, 2, 3)  # one batch
    results = engine.attack_tick(list(jobs[0].targets), jobs[0].vehicles)
    out = book.complete(jobs[0].job_id, results, 12.5, 0.05)
    assert [e.vehicle_id for e in out] == [1, 2, 3]
    for e in out:
        assert e.publish and e.msg is msgs[e.vehicle_id] and e.image is not None
        assert e.report.outcome is Outcome.ATTACKED and e.report.duration_ms == 12.5
        assert (e.report.episode, e.report.tick) == (4, 7)
    assert book.counters["attacked"] == 3 and book.undecided() == 0


def test_attack_waits_for_neighbours_up_to_gather_s() -> None:
    book = AttackBook(cfg())
    feed_tick(book, 100, 0.0, states=(1, 2))  # vehicle 3's state missing
    assert book.poll(0.01) == ([], [])
    jobs, _ = book.poll(0.02)
    assert len(jobs) == 1 and jobs[0].vehicles[3].numeric is None
    assert jobs[0].missing == (3,) and book.counters["incomplete"] == 1


def test_a_complete_tick_is_attacked_at_once_and_not_counted_incomplete() -> None:
    book = AttackBook(cfg())
    feed_tick(book, 100, 0.0)
    (job,), _ = book.poll(0.0)
    assert job.missing == () and book.counters["incomplete"] == 0


def test_the_default_gather_s_outlasts_a_loaded_machine_s_lag() -> None:
    """Frames of one tick 0.1 s apart (a loaded machine) are still attacked together."""
    book = AttackBook(AttackerConfig(targets=(2,)))
    feed_tick(book, 100, 0.0, states=(1, 2))
    assert book.poll(0.1) == ([], [])
    book.add_state(3, 100, state(3), 0.1)
    (job,), _ = book.poll(0.1)
    assert job.missing == () and book.counters["incomplete"] == 0


def test_frame_seed_depends_on_the_seed_the_vehicle_and_the_stamp_only() -> None:
    seeds = {frame_seed(s, v, k) for s in (0, 1) for v in (1, 2) for k in (0, 10**11)}
    assert len(seeds) == 8 and frame_seed(0, 2, 5) == frame_seed(0, 2, 5)
    assert 0 <= frame_seed(-1, 1, 0) < 2**32


def test_late_pass_policy_passes_clean_and_discards_the_result() -> None:
    book = AttackBook(cfg(late_policy="pass"))
    msgs, _ = feed_tick(book, 100, 0.0)
    (job,), _ = book.poll(0.0)
    _, emits = book.poll(0.08)
    (e,) = emits
    assert e.msg is msgs[2] and e.image is None and e.publish
    assert e.report.outcome is Outcome.PASSED_LATE and e.report.attack is None
    assert "deadline_s" in e.warning
    assert book.complete(job.job_id, [fake_result(2, image(2))], 90.0, 0.09) == []
    assert book.counters["discarded_results"] == 1 and book.counters["passed_late"] == 1


def test_late_pass_policy_missing_state() -> None:
    book = AttackBook(cfg(late_policy="pass"))
    msgs, _ = feed_tick(book, 100, 0.0, states=(1, 3))
    assert book.poll(0.05) == ([], [])
    _, (e,) = book.poll(0.081)
    assert e.msg is msgs[2] and e.report.outcome is Outcome.PASSED_LATE
    assert "state did not arrive" in e.warning
    book.add_state(2, 100, state(2), 0.1)
    assert book.poll(0.1) == ([], [])  # decided: not attacked any more


def test_late_delay_policy_publishes_when_done() -> None:
    book = AttackBook(cfg(late_policy="delay"))
    msgs, _ = feed_tick(book, 100, 0.0)
    (job,), _ = book.poll(0.0)
    assert book.poll(0.2) == ([], [])  # nothing passed at the deadline
    (e,) = book.complete(job.job_id, [fake_result(2, image(2))], 150.0, 0.2)
    assert e.report.outcome is Outcome.DELAYED and e.image is not None and e.msg is msgs[2]
    assert book.counters["late"] == 1 and book.counters["delayed"] == 1


def test_delay_policy_missing_state_passes_clean_when_the_next_frame_comes() -> None:
    book = AttackBook(cfg(late_policy="delay"))
    msgs, _ = feed_tick(book, 100, 0.0, states=(1, 3))
    assert book.poll(1.0) == ([], [])  # still waiting for the state
    _, emits = feed_tick(book, 200, 1.1, states=())
    _, emits = book.poll(1.1)
    (e,) = emits
    assert e.msg is msgs[2] and e.report.outcome is Outcome.PASSED_LATE


def test_malformed_frame_passes_on_as_is_with_a_report() -> None:
    book = AttackBook(cfg())
    msg = FakeMsg(2, 100)
    (e,) = book.add_frame(2, 100, msg, None, "image is 10x10, expected 160x80", 0.0)
    assert e.msg is msg and e.image is None and e.publish
    assert e.report.outcome is Outcome.PASSED_MALFORMED and "10x10" in e.warning
    assert book.counters["passed_malformed"] == 1


def _frame_then_state(**state_kw: Any) -> tuple[list[Any], Any, FakeMsg]:
    """Vehicle 2's frame of stamp 100, then its state built with ``state_kw``; one poll:
    (jobs, the one emission, the frame's message)."""
    book = AttackBook(cfg())
    msg = FakeMsg(2, 100)
    book.add_frame(2, 100, msg, image(2), "", 0.0)
    book.add_state(2, 100, state(2, **state_kw), 0.0)
    jobs, (e,) = book.poll(0.0)
    return jobs, e, msg


def test_unusable_state_passes_frame_on_malformed() -> None:
    _, e, msg = _frame_then_state(numeric=None)
    assert e.msg is msg and e.report.outcome is Outcome.PASSED_MALFORMED
    assert "non-finite" in e.warning


def test_done_vehicle_passes_without_report() -> None:
    jobs, e, msg = _frame_then_state(done=True)
    assert jobs == [] and e.msg is msg and e.report is None and e.publish


def test_shadow_mode_publishes_only_adversarial_frames() -> None:
    book = AttackBook(cfg(shadow=True, late_policy="pass"))
    _, emits = feed_tick(book, 100, 0.0)
    assert emits and not any(e.publish for e in emits)  # untargeted: nothing on the shadow
    (job,), _ = book.poll(0.0)
    assert book.poll(0.5) == ([], [])  # nobody waits for the shadow: no pass at deadline
    (e,) = book.complete(job.job_id, [fake_result(2, image(2))], 1.0, 0.5)
    assert e.publish and e.image is not None and e.report.outcome is Outcome.DELAYED


def test_failed_attack_and_flush_pass_frames_clean() -> None:
    book = AttackBook(cfg(targets=(1, 2)))
    msgs, _ = feed_tick(book, 100, 0.0)
    (job,), _ = book.poll(0.0)
    out = book.failed(job.job_id, "RuntimeError: boom", 0.01)
    assert [(e.msg is msgs[e.vehicle_id], e.report.outcome) for e in out] == [
        (True, Outcome.PASSED_MALFORMED), (True, Outcome.PASSED_MALFORMED)]
    msgs, _ = feed_tick(book, 200, 1.0, states=())
    out = book.flush(1.0)
    assert [e.msg for e in out] == [msgs[1], msgs[2]] and book.undecided() == 0


def test_duplicate_stamp_is_passed_on() -> None:
    book = AttackBook(cfg())
    book.add_frame(2, 100, FakeMsg(2, 100), image(2), "", 0.0)
    dup = FakeMsg(2, 100)
    (e,) = book.add_frame(2, 100, dup, image(2), "", 0.0)
    assert e.msg is dup and e.report is None and book.counters["duplicates"] == 1


def test_a_malformed_frame_does_not_take_the_slot_of_the_real_one() -> None:
    """Fuzzing: a malformed frame with the real frame's stamp is passed on as it came, and the
    real frame that follows is still attacked, not passed on as a duplicate."""
    book = AttackBook(cfg())
    junk = FakeMsg(2, 100)
    (e,) = book.add_frame(2, 100, junk, None, "image encoding is 'bgr8'", 0.0)
    assert e.msg is junk and e.report.outcome is Outcome.PASSED_MALFORMED
    msgs, _ = feed_tick(book, 100, 0.0)
    (job,), _ = book.poll(0.0)
    assert job.targets == (2,) and book.counters["duplicates"] == 0
    (out,) = book.complete(job.job_id, [fake_result(2, image(2))], 1.0, 0.01)
    assert out.msg is msgs[2] and out.report.outcome is Outcome.ATTACKED


def test_an_unusable_state_neither_replaces_nor_blocks_a_usable_one() -> None:
    book = AttackBook(cfg())
    book.add_state(2, 100, state(2, numeric=None), 0.0)  # NaN state first
    msgs, _ = feed_tick(book, 100, 0.0)  # then the real tick
    book.add_state(2, 100, state(2, numeric=None), 0.0)  # and NaN after it
    (job,), emits = book.poll(0.0)
    assert job.targets == (2,) and not emits
    assert book.counters["bad_states"] == 2


TICK_NS = 100_000_000  # stamps are nanoseconds, 10 Hz


def test_a_flood_of_future_frames_does_not_evict_the_tick_in_progress() -> None:
    book = AttackBook(cfg(), keep_ticks=16)
    now_key = 100 * TICK_NS
    msgs, _ = feed_tick(book, now_key, 0.0)
    flood = []
    future = now_key + 100 * 10**9  # the fuzzer's stamps, 100 s ahead
    for i in range(200):
        key = future + i
        flood += book.add_frame(2, key, FakeMsg(2, key), image(2), "", 0.0)
    assert all(e.msg.key >= future for e in flood), "only the junk is evicted"
    (job,), _ = book.poll(0.0)
    assert job.key == now_key and job.targets == (2,)


def test_a_future_junk_frame_does_not_supersede_a_frame_waiting_for_its_state() -> None:
    """Only a genuine next frame tells that a frame's state will not come: a junk frame
    stamped 100 s ahead (the fuzzer's) must not get the waiting frame passed on clean."""
    book = AttackBook(cfg(late_policy="delay"), keep_ticks=16)
    now_key = 100 * TICK_NS
    feed_tick(book, now_key, 0.0, states=(1, 3))  # vehicle 2's state still on its way
    future = now_key + 100 * 10**9
    emits = book.add_frame(2, future, FakeMsg(2, future), image(2), "", 0.0)
    jobs, more = book.poll(0.1)
    assert (jobs, [e for e in emits + more if e.msg.key == now_key]) == ([], [])
    book.add_state(2, now_key, state(2), 0.2)
    (job,), _ = book.poll(0.2)
    assert job.key == now_key and job.targets == (2,)


def test_next_ticks_early_frames_are_not_taken_for_junk(engine: AttackEngine) -> None:
    """In lockstep a tick's frames arrive before its states; past keep_ticks ticks that new
    tick must not be the one evicted (a regression: every tick after the 16th was passed on
    clean, 'still unattacked after 16 newer ticks')."""
    book = AttackBook(cfg(), keep_ticks=16)
    emits = []
    for t in range(40):
        key = t * TICK_NS
        for k in (1, 2, 3):
            emits += book.add_frame(k, key, FakeMsg(k, key), image(k), "", float(t))
        jobs, more = book.poll(float(t))
        emits += more
        for k in (1, 2, 3):
            emits += book.add_state(k, key, state(k), float(t))
        jobs, more = book.poll(float(t))
        emits += more
        for job in jobs:
            results = engine.attack_tick(list(job.targets), job.vehicles)
            emits += book.complete(job.job_id, results, 5.0, float(t) + 0.01)
    late = [e for e in emits if e.report is not None
            and e.report.outcome is Outcome.PASSED_LATE]
    assert not late, [(e.vehicle_id, e.msg.key // TICK_NS) for e in late]
