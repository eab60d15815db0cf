"""trainer.live.live_eval and trainer.live.action_deviation through ``ros2 run`` (bags, tables,
Fig. 8).

One short live evaluation (no attack and attack on agent 2, one 20-tick episode, BIM-2) is
shared by the tests; the Fig. 8 replay runs on its clean bag. Needs the colcon install to be
current (`bash ros_ws/setup.sh`) and a shell after `source ros_ws/env.sh`.
"""

from __future__ import annotations

import csv
import json
import logging
import re
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch
from test_ppo import TINY_MODEL

from agent_node.checkpoint import save_checkpoint
from agent_node.model import UniversalPolicy

pytestmark = [pytest.mark.system, pytest.mark.slow]

pytest.importorskip("matplotlib")
if shutil.which("ros2") is None:
    pytest.skip("needs `source ros_ws/env.sh` (ros2 on PATH)", allow_module_level=True)

_SHORT = ["--episodes", "1", "--max-ticks", "20", "--iterations", "2", "--seed", "3"]


def _rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> str:
    path = tmp_path_factory.mktemp("ck") / "tiny.pt"
    torch.manual_seed(5)
    save_checkpoint(path, UniversalPolicy(TINY_MODEL), method="init")
    return str(path)


@pytest.fixture(scope="module")
def live_run(ckpt: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from trainer.live.live_eval import main

    out = tmp_path_factory.mktemp("live") / "r"
    assert main(["--checkpoint", ckpt, "--label", "Tiny", "--conditions", "none,agent2",
                 *_SHORT, "--videos", "1", "--out", str(out)]) == 0
    return out


def test_live_eval_bags_and_tables(live_run: Path) -> None:
    for cond in ("none", "agent2"):
        assert (live_run / "bags" / f"Tiny_{cond}" / "metadata.yaml").is_file()
    normal = _rows(live_run / "table_normal.csv")
    assert normal[0] == ["Method", "Metrics", "Agent 1", "Agent 2", "Agent 3"]
    assert len(normal) == 1 + 3 and normal[1][0] == "Tiny"
    attacks = _rows(live_run / "table_attacks.csv")
    assert len(attacks) == 1 + 3 and len(attacks[0]) == 2 + 3
    assert attacks[0][2].startswith("Attack on Agent 2")
    team = _rows(live_run / "table_team.csv")
    assert [r[1] for r in team[1:]] == ["No attack", "Attack on Agent 2"]
    for name in ("fig_team_reward.png", "fig_team_risk.png"):
        assert (live_run / name).stat().st_size > 1000
    res = json.loads((live_run / "results.json").read_text())
    assert res["source"].startswith("live ROS") and res["seeds"] == [3]
    method = res["methods"]["Tiny"]
    assert method["checkpoint_id"]
    for cond in ("none", "agent2"):
        (episode,) = method["conditions"][cond]["episodes"]
        assert episode["seed"] == 3 and episode["ticks"] == 20
    # the attack reached agent 2 only: the attacker's reports name it alone
    log = (live_run / "logs" / "Tiny_agent2" / "attacker.log").read_text()
    assert "targets [2]" in log
    # every frame of agent 2 was attacked: in time ("attacked") or, on a busy machine, after
    # the 80 ms deadline ("delayed": late_policy delay still publishes the attacked frame);
    # the pace itself is benchmarks/bench_lockstep.py's to measure, not a test's
    counts = re.search(r"frames (\d+): attacked (\d+), delayed (\d+)", log)
    assert counts and int(counts.group(2)) + int(counts.group(3)) > 0, log[-2000:]


def test_live_eval_writes_episode_videos(live_run: Path) -> None:
    """--videos 1: one video per condition from its bag, the attacked frames beside the clean
    ones where the attacker was in the path."""
    import cv2

    widths = {}
    for cond in ("none", "agent2"):
        cap = cv2.VideoCapture(str(live_run / "videos" / f"Tiny_{cond}_episode0.mp4"))
        assert cap.isOpened(), cond
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 20
        widths[cond] = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        cap.release()
    # the attacker relays camera/image_attacked in both conditions (pass-through in "none")
    assert widths["none"] == widths["agent2"] >= 1500


def test_action_deviation_from_replayed_bag(live_run: Path, ckpt: str, tmp_path: Path) -> None:
    from trainer.live.action_deviation import main, read_controls

    clean_bag = live_run / "bags" / "Tiny_none"
    out = tmp_path / "fig8"
    assert main(["--bag", str(clean_bag), "--checkpoint", ckpt, "--iterations", "2",
                 "--seconds-per-tick", "0.25", "--out", str(out)]) == 0
    assert (out / "fig_action_deviation.png").stat().st_size > 1000
    rows = _rows(out / "action_deviation.csv")
    assert rows[0][:4] == ["episode", "tick", "vehicle_id", "stamp_ns"]
    clean = read_controls(clean_bag)
    attacked = read_controls(out / "bags" / "attacked")
    both = set(clean) & set(attacked)
    assert len(rows) - 1 == len(both) > 0
    assert {(int(r[2]), int(r[3])) for r in rows[1:]} == both
    for r in rows[1:]:
        assert float(r[6]) == pytest.approx(abs(float(r[5]) - float(r[4])))
        assert float(r[9]) == pytest.approx(abs(float(r[8]) - float(r[7])))
    summary = json.loads((out / "action_deviation.json").read_text())
    assert summary["rows"] == len(both)
    assert summary["unmatched_clean"] == len(clean) - len(both)


def test_bad_input_stops_with_a_message(live_run: Path, ckpt: str, tmp_path: Path,
                                        caplog: pytest.LogCaptureFixture,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    from trainer.live.action_deviation import main as deviation
    from trainer.live.live_eval import main as live

    def status_and_text(main: Any, argv: list[str]) -> tuple[int, str]:
        """Exit status (a return or argparse's SystemExit) and every line it wrote."""
        caplog.clear()
        capsys.readouterr()
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
        return int(code), caplog.text + capsys.readouterr().err

    caplog.set_level(logging.ERROR)
    code, text = status_and_text(deviation, ["--bag", str(tmp_path / "nope"), "--checkpoint",
                                             ckpt, "--out", str(tmp_path / "a")])
    assert code == 2 and "no such" in text and "Traceback" not in text
    # a bag of controls only (no camera or state topics) cannot be replayed
    controls_only = tmp_path / "ctl"
    from trainer.bags.bagio import BagWriter, open_bag

    with BagWriter(controls_only) as writer:
        for raw in open_bag(live_run / "bags" / "Tiny_none").messages():
            if raw.topic.endswith("/control"):
                if not writer.has_topic(raw.topic):
                    writer.add_topic(raw.topic, raw.msgtype)
                writer.write_raw(raw.topic, raw.log_time_ns, raw.data)
    code, text = status_and_text(deviation, ["--bag", str(controls_only), "--checkpoint", ckpt,
                                             "--out", str(tmp_path / "b")])
    assert code == 2 and "no /vehicle_1/camera/image_raw" in text
    code, text = status_and_text(live, ["--checkpoint", str(tmp_path / "missing.pt"), "--out",
                                        str(tmp_path / "c")])
    assert code == 2 and "missing.pt" in text and "Traceback" not in text
    code, text = status_and_text(deviation, ["--bag", str(live_run / "bags" / "Tiny_none"),
                                             "--checkpoint", str(tmp_path / "missing.pt"),
                                             "--out", str(tmp_path / "d")])
    assert code == 2 and "missing.pt" in text and "Traceback" not in text
