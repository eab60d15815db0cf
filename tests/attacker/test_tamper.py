"""attacker_node.tamper: what goes out, when, for each message-level attack."""

from __future__ import annotations

import pytest

from attacker_node.errors import AttackError
from attacker_node.tamper import TamperBook, TamperConfig

TOPIC = "/vehicle_2/features"


def _run(book: TamperBook, n: int) -> list[tuple[int, str]]:
    out = []
    for i in range(n):
        out += [(m, kind) for _, m, kind in book.arrive(i, float(i))]
    return out


def test_drop_all_none_and_some_reproducibly() -> None:
    assert _run(TamperBook(TamperConfig(topic=TOPIC, mode="drop", probability=1.0)), 5) == []
    assert _run(TamperBook(TamperConfig(topic=TOPIC, mode="drop", probability=0.0)), 3) == [
        (0, "relay"), (1, "relay"), (2, "relay")]
    some = TamperBook(TamperConfig(topic=TOPIC, mode="drop", probability=0.5, seed=4))
    kept = _run(some, 200)
    assert 60 < len(kept) < 140 and some.counters["dropped"] == 200 - len(kept)
    again = _run(TamperBook(TamperConfig(topic=TOPIC, mode="drop", probability=0.5, seed=4)),
                 200)
    assert again == kept  # seeded, in arrival order


def test_delay_by_ticks_sends_each_message_that_many_messages_late() -> None:
    book = TamperBook(TamperConfig(topic=TOPIC, mode="delay", delay_ticks=2))
    assert _run(book, 5) == [(0, "stale"), (1, "stale"), (2, "stale")]
    assert book.pending() == 2


def test_delay_by_time_goes_out_when_due() -> None:
    book = TamperBook(TamperConfig(topic=TOPIC, mode="delay", delay_s=0.5))
    assert book.arrive("a", 0.0) == [] and book.arrive("b", 0.3) == []
    assert book.due(0.4) == []
    assert [m for _, m, _ in book.due(0.6)] == ["a"]
    assert [m for _, m, _ in book.due(0.9)] == ["b"] and book.pending() == 0


def test_replay_resends_the_message_from_replay_ticks_back() -> None:
    book = TamperBook(TamperConfig(topic=TOPIC, mode="replay", replay_ticks=2))
    assert _run(book, 4) == [(0, "relay"), (1, "relay"), (2, "relay"), (0, "stale"),
                             (3, "relay"), (1, "stale")]
    assert book.counters["replayed"] == 2


def test_forge_follows_each_message_with_a_forgery() -> None:
    book = TamperBook(TamperConfig(topic=TOPIC, mode="forge"))
    assert _run(book, 2) == [(0, "relay"), (0, "forge"), (1, "relay"), (1, "forge")]


@pytest.mark.parametrize("kw,match", [
    ({}, "topic must name"), ({"topic": "/nope"}, "not a topic of the wire contract"),
    ({"topic": TOPIC, "mode": "jam"}, "mode 'jam' is unknown"),
    ({"topic": TOPIC, "probability": 2.0}, "probability must be in"),
    ({"topic": TOPIC, "delay_ticks": 0}, "delay_ticks"),
    ({"topic": TOPIC, "output": TOPIC}, "is the attacked topic itself")])
def test_bad_settings_are_named(kw: dict, match: str) -> None:
    with pytest.raises(AttackError, match=match):
        TamperConfig(**kw)
