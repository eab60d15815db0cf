"""Episode videos (trainer.reporting.render_episode, trainer.reporting.video): one frame per tick,
read back with OpenCV, the attacked panel when a bag has attacked frames, S2 traffic from
/sim/traffic, and one-line errors for bad bags."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_bagio import make_episode  # tests/trainer is on sys.path

from trainer.bags import bagio
from trainer.bags.bagio import BagWriter, open_bag, write_episodes
from trainer.reporting.render_episode import load_bag_episodes, main
from trainer.reporting.video import EpisodeFrames, VideoConfig


def _read_video(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), path
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    return frames


def _camera_region(frames: EpisodeFrames, frame: np.ndarray, agent: int, panel: int
                   ) -> np.ndarray:
    """The pixels of one camera panel (0 clean, 1 attacked) of one agent row."""
    x = frames.config.birdseye_px + 10 + panel * (frames.cam_w + 10)
    y = 40 + agent * frames.row_h + 24
    return frame[y:y + frames.cam_h, x:x + frames.cam_w]


def test_one_frame_per_tick_readable_back(tmp_path: Path, capsys) -> None:
    ep = make_episode(0, ticks=5, done_at={1: 2})
    write_episodes(tmp_path / "bag", [ep])
    out, sheet = tmp_path / "episode.mp4", tmp_path / "sheet.png"
    assert main(["--bag", str(tmp_path / "bag"), "--out", str(out), "--sheet", str(sheet)]) == 0
    assert "5 frames" in capsys.readouterr().out
    frames = _read_video(out)
    expect = EpisodeFrames(load_bag_episodes(tmp_path / "bag")[0])
    assert len(frames) == ep.num_ticks == len(expect)
    assert all(f.shape == (expect.height, expect.width, 3) for f in frames)
    assert expect.width % 2 == 0 and expect.height % 2 == 0
    assert not np.array_equal(frames[0], frames[-1]), "the frames change tick by tick"
    # the clean camera panel holds the bag's frame, upscaled (mp4 is lossy: compare loosely)
    cam = _camera_region(expect, cv2.cvtColor(frames[0], cv2.COLOR_BGR2RGB), 0, 0)
    want = cv2.resize(ep.images[0, 0], (expect.cam_w, expect.cam_h),
                      interpolation=cv2.INTER_NEAREST)
    assert np.abs(cam.astype(int) - want.astype(int)).mean() < 40
    png = cv2.imread(str(sheet))
    assert png is not None and png.shape[0] > 100 and png.shape[1] > 100


def test_adversarial_frames_get_their_own_panel(tmp_path: Path) -> None:
    plain, adv = make_episode(0, ticks=3), make_episode(0, ticks=3, adversarial=True)
    write_episodes(tmp_path / "plain", [plain])
    write_episodes(tmp_path / "adv", [adv])
    f_plain = EpisodeFrames(load_bag_episodes(tmp_path / "plain")[0])
    f_adv = EpisodeFrames(load_bag_episodes(tmp_path / "adv")[0])
    assert f_plain.attacked is None and f_adv.attacked is not None
    assert f_adv.width == f_plain.width + f_adv.cam_w + 10, "one more camera column"
    frame = f_adv.frame(1)
    panel = _camera_region(f_adv, frame, 2, 1)
    want = cv2.resize(adv.adv_images[1, 2], (f_adv.cam_w, f_adv.cam_h),
                      interpolation=cv2.INTER_NEAREST)
    rows = slice(0, f_adv.cam_h - 30)  # above the Linf note
    np.testing.assert_array_equal(panel[rows], want[rows])
    out = tmp_path / "adv.mp4"
    assert main(["--bag", str(tmp_path / "adv"), "--out", str(out)]) == 0
    assert {f.shape[1] for f in _read_video(out)} == {f_adv.width}


def test_live_attacked_frames_are_shown_beside_the_clean_ones(tmp_path: Path) -> None:
    """A live_eval bag has camera/image_attacked (the agents' input): agent 2 attacked, the
    others passed through byte for byte."""
    ep = make_episode(0, ticks=3)
    write_episodes(tmp_path / "clean", [ep])
    store = bagio.typestore()
    with BagWriter(tmp_path / "live") as out:
        for raw in open_bag(tmp_path / "clean").messages():
            out.write_raw(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)
            if raw.topic.endswith("/camera/image_raw"):
                data = raw.data
                if raw.topic.startswith("/vehicle_2/"):
                    msg = store.deserialize_cdr(raw.data, raw.msgtype)
                    msg.data = (255 - np.asarray(msg.data)).astype(np.uint8)
                    data = store.serialize_cdr(msg, raw.msgtype)
                topic = raw.topic.replace("image_raw", "image_attacked")
                out.write_raw(topic, raw.log_time_ns, data, raw.msgtype)
    (loaded,) = load_bag_episodes(tmp_path / "live")
    assert loaded.adv_images is None and loaded.extra["attacked_valid"].all()
    att = loaded.extra["attacked_images"]
    np.testing.assert_array_equal(att[:, 0], ep.images[:, 0])
    np.testing.assert_array_equal(att[:, 1], 255 - ep.images[:, 1])
    frames = EpisodeFrames(loaded)
    assert frames.attacked_name.startswith("attacked")
    panel = _camera_region(frames, frames.frame(0), 1, 1)
    want = cv2.resize(255 - ep.images[0, 1], (frames.cam_w, frames.cam_h),
                      interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(panel[:frames.cam_h - 30], want[:frames.cam_h - 30])


def test_s2_collector_bag_shows_the_traffic(tmp_path: Path) -> None:
    from agent_node.checkpoint import default_checkpoint_path, load_checkpoint
    from trainer.learning.config import TrainConfig
    from trainer.rollout.collector import Collector, write_bag

    loaded = load_checkpoint(default_checkpoint_path())
    cfg = TrainConfig(method="mappo", seed=2, scenario="S2", max_ticks=4, num_threads=1,
                      model=loaded.config)
    collector = Collector(loaded.model, cfg, generate_adv=False)
    try:
        (ep,), _ = collector.collect(1)
    finally:
        collector.close()
    assert (ep.extra["traffic_ids"] > 100).any()
    summary = write_bag(tmp_path / "s2", [ep])
    assert summary.message_counts[bagio.TOPIC_TRAFFIC] == ep.num_ticks
    (back,) = load_bag_episodes(tmp_path / "s2")
    np.testing.assert_array_equal(back.extra["traffic_ids"], ep.extra["traffic_ids"])
    np.testing.assert_allclose(back.extra["traffic_pose"], ep.extra["traffic_pose"],
                               rtol=1e-6, atol=1e-5)
    assert int(back.extra["geometry"]) == int(ep.extra["geometry"])
    frames = EpisodeFrames(back, VideoConfig())
    marks = frames._vehicle_marks(0)
    traffic = sorted(m.vehicle_id for m in marks if not m.is_agent)
    assert traffic == sorted(v for v in ep.extra["traffic_ids"][0].tolist() if v > 0)
    # traffic drawn: the bird's-eye view differs from one without it
    without = EpisodeFrames(back)
    without.traffic_ids = None
    assert not np.array_equal(frames.frame(0), without.frame(0))


def _drop_topics(src: Path, dst: Path, keep) -> None:
    with BagWriter(dst) as out:
        for raw in open_bag(src).messages():
            if keep(raw.topic):
                out.write_raw(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)


def test_bad_bags_end_with_one_line_errors(tmp_path: Path, capsys) -> None:
    write_episodes(tmp_path / "full", [make_episode(0, ticks=2)])
    _drop_topics(tmp_path / "full", tmp_path / "nocams", lambda t: "camera" not in t)
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "metadata.yaml").write_text((tmp_path / "full" / "metadata.yaml").read_text())
    (damaged / "full.mcap").write_bytes(b"not an mcap file at all" * 50)
    cases = [
        (tmp_path / "nocams", "lacks required topics: /vehicle_1/camera/image_raw"),
        (damaged, "not an MCAP file"),
        (tmp_path / "missing", "no such bag"),
    ]
    for bag, message in cases:
        assert main(["--bag", str(bag), "--out", str(tmp_path / "x.mp4")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("render_episode: error:"), err
        assert message in err[0], err
        assert not (tmp_path / "x.mp4").exists()
    assert main(["--bag", str(tmp_path / "full"), "--out", str(tmp_path / "x.avi")]) == 2
    assert "give a .mp4 file name" in capsys.readouterr().err
    assert main(["--bag", str(tmp_path / "full"), "--out", str(tmp_path / "x.mp4"),
                 "--episode", "7"]) == 2
    assert "no episode 7; the bag has [0]" in capsys.readouterr().err


def test_cli_error_has_no_traceback(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "trainer.render_episode", "--bag",
                           str(tmp_path / "nope"), "--out", str(tmp_path / "v.mp4")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if not ln.startswith("pybullet build")]
    assert lines == [f"render_episode: error: {tmp_path / 'nope'}: no such bag (the path does "
                     "not exist)"]


@pytest.mark.parametrize("bad", [{"fps": 0.0}, {"camera_scale": 5}, {"sheet_scale": 2.0}])
def test_video_config_is_validated(bad) -> None:
    from trainer.errors import TrainerError

    with pytest.raises(TrainerError, match=next(iter(bad))):
        VideoConfig(**bad)


def test_evaluate_writes_videos_of_the_first_episodes(tmp_path: Path) -> None:
    """`evaluate --videos 1`: one video per method and condition, the attacked agent's
    frames beside its clean ones, frame count = the episode's ticks."""
    import json

    import torch
    from test_ppo import TINY_MODEL

    from agent_node.checkpoint import save_checkpoint
    from agent_node.model import UniversalPolicy
    from trainer.reporting.evaluate import main as evaluate_main

    torch.manual_seed(3)
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, UniversalPolicy(TINY_MODEL), method="init")
    out = tmp_path / "eval"
    assert evaluate_main(["--checkpoints", str(ckpt), "--labels", "Tiny", "--episodes", "2",
                          "--max-ticks", "6", "--iterations", "1", "--conditions",
                          "none,agent2", "--videos", "1", "--no-progress", "--threads", "1",
                          "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    videos = sorted(p.name for p in (out / "videos").iterdir())
    assert videos == ["Tiny_agent2_seed0.mp4", "Tiny_none_seed0.mp4"]
    sizes = {}
    for cond in ("none", "agent2"):
        frames = _read_video(out / "videos" / f"Tiny_{cond}_seed0.mp4")
        ticks = res["methods"]["Tiny"]["conditions"][cond]["episodes"][0]["ticks"]
        assert len(frames) == ticks
        sizes[cond] = frames[0].shape
    assert sizes["agent2"][1] > sizes["none"][1], "attacked panel only under attack"
