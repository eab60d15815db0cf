"""The agent's start-up gate: a peer counts as linked only when features flow both ways."""

from __future__ import annotations

from agent_node.runner import peers_not_linked


def test_a_peer_is_linked_when_it_reads_us_and_we_matched_its_writer():
    readers = {"/vehicle_2", "/vehicle_3"}
    assert peers_not_linked((2, 3), readers, {2: 1, 3: 1}) == []


def test_a_peer_that_does_not_read_our_features_yet_is_not_linked():
    # a recorder reading our features does not stand in for the peer
    assert peers_not_linked((2, 3), {"/vehicle_2", "/"}, {2: 1, 3: 1}) == [3]


def test_a_peer_whose_writer_we_have_not_matched_is_not_linked():
    assert peers_not_linked((2, 3), {"/vehicle_2", "/vehicle_3"}, {2: 1, 3: 0}) == [3]
    assert peers_not_linked((2, 3), {"/vehicle_2", "/vehicle_3"}, {2: 1}) == [3]


def test_no_peers_means_nothing_to_wait_for():
    assert peers_not_linked((), set(), {}) == []
