"""trainer.live_eval under a V2V condition: the features man in the middle through ``ros2 run``
attacks the condition's sender, the bag holds the sent and the attacked features, and the
outcome is the in-process evaluation's."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
import torch
from test_evaluate import listening_checkpoint
from test_ppo import TINY_MODEL

from agent_node.checkpoint import save_checkpoint
from agent_node.model import UniversalPolicy

pytestmark = [pytest.mark.system, pytest.mark.slow]

if shutil.which("ros2") is None:
    pytest.skip("needs `source ros_ws/env.sh` (ros2 on PATH)", allow_module_level=True)

_SETTINGS = ["--conditions", "v2v2", "--episodes", "1", "--max-ticks", "20", "--seed", "3",
             "--spread-episodes", "1", "--v2v-iterations", "3", "--v2v-eps", "2.0"]


def test_a_v2v_condition_runs_live_and_agrees_with_the_in_process_evaluation(
        tmp_path: Path) -> None:
    from trainer.bags.bagio import open_bag
    from trainer.live.live_eval import main as live
    from trainer.reporting.evaluate import main as in_process

    ckpt = tmp_path / "tiny.pt"
    torch.manual_seed(5)
    save_checkpoint(ckpt, UniversalPolicy(TINY_MODEL), method="init")
    assert live(["--checkpoint", str(ckpt), "--label", "Tiny", *_SETTINGS,
                 "--out", str(tmp_path / "live")]) == 0
    assert in_process(["--checkpoints", str(ckpt), "--labels", "Tiny", *_SETTINGS,
                       "--batch", "1", "--no-progress", "--out", str(tmp_path / "ip")]) == 0

    log = (tmp_path / "live" / "logs" / "Tiny_v2v2" / "feature_attacker.log").read_text()
    assert "features channel: targets [2]" in log
    counts = re.search(r"features (\d+): attacked (\d+), relayed unchanged (\d+); (\d+) "
                       r"complete ticks, (\d+) relayed without", log)
    assert counts, log[-2000:]
    # 21 states (the first and one after each of the 20 ticks), every one complete: vehicle
    # 2's message attacked in each state it acts in (20), relayed unchanged in the last
    # (done at the time limit), vehicles 1 and 3 always relayed unchanged (42)
    assert int(counts.group(4)) == 21 and int(counts.group(5)) == 0, log[-2000:]
    assert int(counts.group(2)) == 20 and int(counts.group(3)) == 43, log[-2000:]
    topics = set(open_bag(tmp_path / "live" / "bags" / "Tiny_v2v2").topics)
    assert {"/vehicle_2/features", "/vehicle_2/features_attacked"} <= topics

    def episode(out: str) -> dict:
        res = json.loads((tmp_path / out / "results.json").read_text())
        (ep,) = res["methods"]["Tiny"]["conditions"]["v2v2"]["episodes"]
        return ep

    live_ep, ip_ep = episode("live"), episode("ip")
    assert live_ep["seed"] == ip_ep["seed"] == 3
    assert live_ep["ticks"] == ip_ep["ticks"] and live_ep["statuses"] == ip_ep["statuses"]
    assert live_ep["team_reward"] == pytest.approx(ip_ep["team_reward"], abs=0.05)
    spread = json.loads((tmp_path / "live" / "spread" / "Tiny.json").read_text())
    assert spread["episodes"] == 1 and spread["seed"] == 40000


def test_withheld_features_run_live_through_tamper_nodes_and_agree_in_process(
        tmp_path: Path) -> None:
    """silent_all: a tamper node in the middle of every features topic drops every message;
    the agents act alone after their neighbour timeout, as the in-process condition has them
    act; drop_all (drawn per episode, tick and sender in-process) is refused live."""
    from trainer.live.live_eval import main as live
    from trainer.reporting.evaluate import main as in_process

    ckpt = listening_checkpoint(tmp_path / "listens.pt")
    settings = ["--conditions", "silent_all", "--episodes", "1", "--max-ticks", "12",
                "--seed", "0"]
    assert live(["--checkpoint", str(ckpt), "--label", "Tiny", *settings,
                 "--neighbour-timeout-s", "0.2", "--out", str(tmp_path / "live")]) == 0
    assert in_process(["--checkpoints", str(ckpt), "--labels", "Tiny", *settings,
                       "--conditions", "none,silent_all", "--batch", "1", "--no-progress",
                       "--out", str(tmp_path / "ip")]) == 0
    logs = tmp_path / "live" / "logs" / "Tiny_silent_all"
    for k in (1, 2, 3):
        log = (logs / f"tamper{k}.log").read_text()
        dropped = re.search(r"messages (\d+): relayed 0, dropped (\d+)", log)
        assert dropped and dropped.group(1) == dropped.group(2) != "0", log[-2000:]
    agent = (logs / "agent1.log").read_text()
    # it waits once, then acts without the silent neighbours (and names the tamper nodes as
    # foreign writers: they are outside the trust boundary)
    assert "tick 0: acted without features of vehicle(s) [2, 3]" in agent, agent[-2000:]
    assert "foreign writer on /vehicle_2/features_attacked: node /tamper_2" in agent

    def episode(out: str, condition: str = "silent_all") -> dict:
        res = json.loads((tmp_path / out / "results.json").read_text())
        (ep,) = res["methods"]["Tiny"]["conditions"][condition]["episodes"]
        return ep

    live_ep, ip_ep = episode("live"), episode("ip")
    # the policy listens: withholding its neighbours' features changes its episode
    assert abs(episode("ip", "none")["team_reward"] - ip_ep["team_reward"]) > 1e-3
    assert live_ep["ticks"] == ip_ep["ticks"] and live_ep["statuses"] == ip_ep["statuses"]
    # (measured 2026-12-24: in-process 0.0013976728376, live 0.0013976728424)
    assert live_ep["team_reward"] == pytest.approx(ip_ep["team_reward"], abs=1e-6)
    assert live(["--checkpoint", str(ckpt), "--label", "Tiny", "--conditions", "drop_all",
                 "--out", str(tmp_path / "refused")]) == 2
