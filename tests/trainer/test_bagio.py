"""bagio: typestore, write_episodes -> load_episodes round trip, bad-input errors (no ROS)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from trainer.bags import bagio
from trainer.bags.bagio import BagError, BagWriter, open_bag, write_episodes
from trainer.bags.dataset import load_episodes
from trainer.bags.schema import EpisodeData

ARRAYS = ("vehicle_ids", "images", "numeric", "positions", "raw_actions", "log_probs", "values",
          "safety", "rewards", "dones", "alive", "p_tot", "credit", "p_tot_system", "status")


def make_episode(episode: int = 0, ticks: int = 6, n: int = 3, seed: int = 0,
                 done_at: dict[int, int] | None = None, adversarial: bool = False,
                 features_dim: int = 0) -> EpisodeData:
    """A random episode obeying the schema: vehicle j done in transition done_at[j] -> +1."""
    rng = np.random.default_rng(seed + 1000 * episode)
    done_at = done_at or {}
    alive = np.ones((ticks, n), bool)
    dones = np.zeros((ticks, n), bool)
    for j, t in done_at.items():
        dones[t, j] = True
        alive[t + 1:, j] = False
    status = np.zeros((ticks, n), np.uint8)
    for j, t in done_at.items():
        status[t:, j] = 1 + j % 4
    raw = rng.random((ticks, n, 2), dtype=np.float32)
    lp, val, saf = (rng.normal(size=(ticks, n)).astype(np.float32) for _ in range(3))
    for arr in (lp, val, saf):
        arr[~alive] = 0.0  # done vehicles act no more: their action fields read back as zero
    raw[~alive] = 0.0
    rewards = rng.normal(size=(ticks, n)).astype(np.float32)
    extra: dict[str, np.ndarray] = {
        "yaw_rad": rng.uniform(-3, 3, (ticks, n)),
        "pairwise_risk": rng.random((ticks, n, n), dtype=np.float32),
    }
    if features_dim:
        feats = rng.normal(size=(ticks, n, features_dim)).astype(np.float32)
        feats[~alive] = 0.0
        extra["features"] = feats
    return EpisodeData(
        episode=episode, seed=seed + episode, scenario="S1" if episode % 2 == 0 else "S2",
        vehicle_ids=np.arange(1, n + 1), images=rng.integers(0, 256, (ticks, n, 80, 160, 3),
                                                             dtype=np.uint8),
        numeric=rng.normal(size=(ticks, n, 5)).astype(np.float32),
        positions=rng.normal(scale=30, size=(ticks, n, 2)).astype(np.float32),
        raw_actions=raw, log_probs=lp, values=val, safety=saf, rewards=rewards, dones=dones,
        alive=alive, p_tot=rng.random((ticks, n), dtype=np.float32),
        credit=rng.normal(size=(ticks, n)).astype(np.float32),
        p_tot_system=rng.random(ticks, dtype=np.float32), status=status,
        adv_images=(rng.integers(0, 256, (ticks, n, 80, 160, 3), dtype=np.uint8)
                    if adversarial else None),
        truncated=not bool((dones | ~alive)[-1].all()), extra=extra)


def assert_same(a: EpisodeData, b: EpisodeData, extras: tuple[str, ...] = ()) -> None:
    """Every schema array (and the named extras) equal, bit for bit."""
    assert (a.episode, a.seed, a.scenario, a.truncated) == (b.episode, b.seed, b.scenario,
                                                            b.truncated)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    if a.adv_images is None:
        assert b.adv_images is None
    else:
        np.testing.assert_array_equal(a.adv_images, b.adv_images)
    for name in extras:
        np.testing.assert_array_equal(a.extra[name], b.extra[name], err_msg=name)


def test_typestore_has_standard_and_custom_types() -> None:
    store = bagio.typestore()
    for name in ("sensor_msgs/msg/Image", "rosgraph_msgs/msg/Clock", bagio.T_STEP_INFO,
                 bagio.T_STATE, bagio.T_CONTROL, bagio.T_FEATURES, bagio.T_ATTACK_REPORT):
        assert name in store.types
        assert store.hash_rihs01(name).startswith("RIHS01_")


def test_typestore_from_source_tree_equals_installed() -> None:
    src = Path(__file__).resolve().parents[2] / "rccmarl_msgs" / "msg"
    a, b = bagio.make_typestore(src), bagio.typestore()
    assert a.hash_rihs01(bagio.T_CONTROL) == b.hash_rihs01(bagio.T_CONTROL)


def test_msg_dir_falls_back_to_the_checkout(monkeypatch: pytest.MonkeyPatch) -> None:
    # no installed rccmarl_msgs in AMENT_PREFIX_PATH: the checkout's own .msg folder is used
    monkeypatch.setenv("AMENT_PREFIX_PATH", "")
    assert bagio.find_msg_dir() == Path(__file__).resolve().parents[2] / "rccmarl_msgs" / "msg"


def test_round_trip_every_field(tmp_path: Path) -> None:
    eps = [make_episode(0, ticks=6, done_at={1: 3}, features_dim=4),
           make_episode(1, ticks=4, done_at={0: 3, 1: 3, 2: 3}, features_dim=4)]
    summary = write_episodes(tmp_path / "bag", eps, start_time_ns=5_000_000_000)
    # 2 episodes: 7 + 5 ticks of clock; sim time monotonic across episodes
    assert summary.message_counts["/clock"] == 12
    assert summary.next_time_ns == 5_000_000_000 + 12 * bagio.DT_NS
    res = load_episodes(tmp_path / "bag")
    assert res.report.clean, res.report.summary()
    assert len(res.episodes) == 2
    for a, b in zip(eps, res.episodes):
        assert_same(a, b, extras=("yaw_rad", "pairwise_risk", "features"))
    assert not res.episodes[1].truncated and res.episodes[0].truncated
    np.testing.assert_array_equal(res.episodes[0].extra["ticks"], np.arange(6))
    stamps = np.concatenate([e.extra["stamps_ns"] for e in res.episodes])
    assert np.all(np.diff(stamps) > 0)


def test_round_trip_adversarial_and_require(tmp_path: Path) -> None:
    write_episodes(tmp_path / "adv", [make_episode(0, ticks=3, adversarial=True)])
    res = load_episodes(tmp_path / "adv", require_adversarial=True)
    assert_same(make_episode(0, ticks=3, adversarial=True), res.episodes[0])
    write_episodes(tmp_path / "clean", [make_episode(0, ticks=3)])
    with pytest.raises(BagError, match=r"clean.*lacks required topics.*image_adversarial"):
        load_episodes(tmp_path / "clean", require_adversarial=True)


def test_bytes_are_the_live_wire_format(tmp_path: Path) -> None:
    """Bag bytes decode to the field values the live system publishes (steer from raw)."""
    ep = make_episode(0, ticks=2)
    write_episodes(tmp_path / "bag", [ep])
    store = bagio.typestore()
    seen = set()
    for raw in open_bag(tmp_path / "bag").messages():
        msg = store.deserialize_cdr(raw.data, raw.msgtype)
        seen.add(raw.topic)
        if raw.topic == "/vehicle_2/control" and msg.tick == 1:
            assert msg.steer == pytest.approx(2 * ep.raw_actions[1, 1, 0] - 1)
            assert msg.throttle == ep.raw_actions[1, 1, 1]
        if raw.topic == "/vehicle_1/camera/image_raw":
            assert (msg.encoding, msg.height, msg.width, msg.step) == ("rgb8", 80, 160, 480)
        if raw.topic == "/sim/step_info" and msg.tick == 2:
            assert msg.episode_done
            np.testing.assert_array_equal(msg.reward, ep.rewards[1])
    assert seen == {"/clock", "/sim/step_info"} | {
        f"/vehicle_{k}/{leaf}" for k in (1, 2, 3)
        for leaf in ("camera/image_raw", "state", "features", "control")}


def test_missing_control_is_counted_and_cuts(tmp_path: Path) -> None:
    """Drop one control message: the episode is cut at that tick and the report counts it."""
    ep = make_episode(0, ticks=6)
    write_episodes(tmp_path / "full", [ep])
    store = bagio.typestore()
    with BagWriter(tmp_path / "gap") as out:
        for raw in open_bag(tmp_path / "full").messages():
            if raw.topic == "/vehicle_2/control":
                if store.deserialize_cdr(raw.data, raw.msgtype).tick == 3:
                    continue
            out.write_raw(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)
    res = load_episodes(tmp_path / "gap")
    rep = res.report
    assert rep.missing["ticks with state but no control (/vehicle_2/control)"] == 1
    assert res.episodes[0].num_ticks == 3 and res.episodes[0].truncated
    assert rep.episodes_cut == 1 and rep.ticks_dropped == 3
    assert "no control" in rep.summary()


def test_truncated_bag_without_metadata_is_recovered(tmp_path: Path) -> None:
    eps = [make_episode(0, ticks=8), make_episode(1, ticks=8)]
    write_episodes(tmp_path / "bag", eps, chunk_size_bytes=64 * 1024)
    mcap = tmp_path / "bag" / "bag.mcap"
    (tmp_path / "bag" / "metadata.yaml").unlink()
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * 0.7)])  # cut mid-chunk, no summary, no footer
    res = load_episodes(tmp_path / "bag")
    assert res.report.recovered == [str(tmp_path / "bag")]
    assert any("truncated" in n for n in res.report.notes)
    assert len(res.episodes) >= 1
    assert_same(eps[0], res.episodes[0])


def test_stale_metadata_falls_back_to_stream(tmp_path: Path) -> None:
    """metadata.yaml present (e.g. from an earlier split) but the MCAP has no summary."""
    write_episodes(tmp_path / "bag", [make_episode(0, ticks=5)], chunk_size_bytes=32 * 1024)
    mcap = tmp_path / "bag" / "bag.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) - 2000])
    res = load_episodes(tmp_path / "bag")
    assert res.report.recovered and res.episodes


def test_bad_inputs_name_file_and_problem(tmp_path: Path) -> None:
    with pytest.raises(BagError, match=r"nope.*does not exist"):
        load_episodes(tmp_path / "nope")
    (tmp_path / "emptydir").mkdir()
    with pytest.raises(BagError, match=r"emptydir.*empty"):
        load_episodes(tmp_path / "emptydir")
    with BagWriter(tmp_path / "nomsgs") as bag:
        bag.add_topic("/sim/step_info", bagio.T_STEP_INFO)
    with pytest.raises(BagError, match=r"nomsgs.*empty \(no messages\)"):
        load_episodes(tmp_path / "nomsgs")
    (tmp_path / "garbage").mkdir()
    (tmp_path / "garbage" / "garbage.mcap").write_bytes(b"this is not an mcap file at all")
    with pytest.raises(BagError, match=r"garbage.*(damaged|bad magic)"):
        load_episodes(tmp_path / "garbage")
    write_episodes(tmp_path / "cut", [make_episode(0, ticks=2)])
    (tmp_path / "cut" / "metadata.yaml").unlink()
    mcap = tmp_path / "cut" / "cut.mcap"
    mcap.write_bytes(mcap.read_bytes()[:300])  # not even one chunk survived
    with pytest.raises(BagError, match=r"cut.*empty.*nothing could be recovered"):
        load_episodes(tmp_path / "cut")
    store = bagio.typestore()
    with BagWriter(tmp_path / "foreign") as bag:
        clock = bagio.make_clock(store, 1)
        bag.write("/clock", clock, 1)
        bag.write("/chatter", store.types["std_msgs/msg/String"](data="hi"), 1)
    with pytest.raises(BagError, match=r"foreign.*not an rccmarl bag.*/chatter"):
        load_episodes(tmp_path / "foreign")


def test_missing_required_topics_are_named(tmp_path: Path) -> None:
    write_episodes(tmp_path / "full", [make_episode(0, ticks=2)])
    for drop, name in (({"/sim/step_info"}, "nostep"),
                       ({"/vehicle_3/control", "/vehicle_1/state"}, "noctl")):
        with BagWriter(tmp_path / name) as out:
            for raw in open_bag(tmp_path / "full").messages():
                if raw.topic not in drop:
                    out.write_raw(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)
        with pytest.raises(BagError) as err:
            load_episodes(tmp_path / name)
        assert name in str(err.value) and "lacks required topics" in str(err.value)
        for topic in drop:
            assert topic in str(err.value)


def test_writer_refuses_existing_output(tmp_path: Path) -> None:
    (tmp_path / "exists").mkdir()
    with pytest.raises(BagError, match="exists already"):
        write_episodes(tmp_path / "exists", [make_episode(0, ticks=1)])
    shutil.rmtree(tmp_path / "exists")


def test_sqlite3_bag_of_another_writer_reads_the_same(tmp_path: Path) -> None:
    """A rosbag2 sqlite3 bag (as `ros2 bag record -s sqlite3` writes) reads like the mcap one."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ep = make_episode(0, ticks=3, done_at={2: 1})
    write_episodes(tmp_path / "mcap", [ep])
    writer = Writer(tmp_path / "sqlite", version=8, storage_plugin=StoragePlugin.SQLITE3)
    writer.open()
    conns: dict[str, object] = {}
    for raw in open_bag(tmp_path / "mcap").messages():
        if raw.topic not in conns:
            conns[raw.topic] = writer.add_connection(raw.topic, raw.msgtype,
                                                     typestore=bagio.typestore())
        writer.write(conns[raw.topic], raw.log_time_ns, raw.data)
    writer.close()
    assert list((tmp_path / "sqlite").glob("*.db3"))
    assert_same(ep, load_episodes(tmp_path / "sqlite").episodes[0])


def test_convert_repairs_a_truncated_bag(tmp_path: Path) -> None:
    from trainer.bags.repair import convert_bag, main

    ep = make_episode(0, ticks=4)
    write_episodes(tmp_path / "bag", [ep], chunk_size_bytes=32 * 1024)
    (tmp_path / "bag" / "metadata.yaml").unlink()
    summary = convert_bag(tmp_path / "bag", tmp_path / "fixed")
    assert (tmp_path / "fixed" / "metadata.yaml").exists()
    res = load_episodes(tmp_path / "fixed")
    assert not res.report.recovered
    assert_same(ep, res.episodes[0])
    assert summary.num_messages == sum(res.report.message_counts.values())
    assert main([str(tmp_path / "fixed"), str(tmp_path / "clock"), "--topics", "/clock"]) == 0
    assert set(load_counts(tmp_path / "clock")) == {"/clock"}
    assert main([str(tmp_path / "missing"), str(tmp_path / "x")]) == 2


def load_counts(path: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for raw in open_bag(path).messages():
        counts[raw.topic] = counts.get(raw.topic, 0) + 1
    return counts
