"""`ros2 bag record|play` turn into `ros2 run trainer record|replay` with the options the user
gave; an option left out keeps the node's own default (one place: the node's config)."""

from __future__ import annotations

import argparse

from rccmarl_common.ros2cli import RunRequest, add_verbs
from trainer.nodes.replay import ReplayConfig


def _request(*argv: str) -> RunRequest | int | str | None:
    parser = argparse.ArgumentParser(prog="ros2")
    add_verbs(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(list(argv))
    return args.handler(args)


def _params(request: object) -> dict[str, str]:
    assert isinstance(request, RunRequest), request
    argv = list(request.argv)
    assert argv[0] == "--ros-args" and argv[1::2] == ["-p"] * (len(argv) // 2), argv
    return dict(p.split(":=", 1) for p in argv[2::2])


def test_play_without_rate_or_delay_leaves_the_players_defaults() -> None:
    req = _request("bag", "play", "some_bag")
    assert isinstance(req, RunRequest) and (req.package, req.executable) == ("trainer", "replay")
    params = _params(req)
    assert params == {"bag": "some_bag"}
    # what the player then uses (the one place these defaults live)
    cfg = ReplayConfig(bag="some_bag")
    assert (cfg.rate, cfg.delay_s) == (1.0, 0.0)


def test_play_passes_the_given_options() -> None:
    params = _params(_request("bag", "play", "b", "--rate", "4", "--delay", "2",
                              "--wait-for-subscribers", "20", "--remap", "a:=/b"))
    assert params["rate"] == "4.0" and params["delay_s"] == "2.0"
    assert params["wait_for_subscribers_s"] == "20.0"
    assert params["remap"] == "[/a=/b]"


def test_play_refuses_a_malformed_remap_with_one_line() -> None:
    assert _request("bag", "play", "b", "--remap", "nope") == (
        "remap 'nope' must be old_topic:=new_topic")
