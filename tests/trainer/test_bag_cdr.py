"""CDR compatibility: rosbags' bytes and type hashes equal rclpy's for every rccmarl type."""

from __future__ import annotations

import importlib
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from trainer.bags import bagio
from trainer.bags.bagio import open_bag, write_episodes

rclpy = pytest.importorskip("rclpy")
serialization = importlib.import_module("rclpy.serialization")

from test_bagio import make_episode  # noqa: E402  (tests/trainer is on sys.path)


def _rclpy_class(type_name: str) -> Any:
    pkg, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def _same(rosbags_msg: Any, rclpy_msg: Any, path: str = "") -> None:
    """Field-by-field equality of a rosbags object and an rclpy object."""
    for name in rosbags_msg.__dataclass_fields__:
        if name == "__msgtype__":
            continue
        a, b = getattr(rosbags_msg, name), getattr(rclpy_msg, name)
        where = f"{path}.{name}"
        if hasattr(a, "__dataclass_fields__"):
            _same(a, b, where)
        elif isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, np.asarray(b, dtype=a.dtype), err_msg=where)
        elif isinstance(a, float):
            assert np.float32(a) == np.float32(b) or a == b, where
        else:
            assert a == b, where


def test_rosbags_bytes_deserialise_with_rclpy(tmp_path: Path) -> None:
    ep = make_episode(0, ticks=2, features_dim=3, adversarial=True, done_at={0: 0})
    ep.extra["traffic_ids"] = np.array([[101, 105], [105, 0]])  # 0: an empty slot
    ep.extra["traffic_pose"] = np.arange(16, dtype=np.float64).reshape(2, 2, 4) * 0.5
    write_episodes(tmp_path / "bag", [ep], checkpoint_id="ck-1")
    store = bagio.typestore()
    seen: set[str] = set()
    for raw in open_bag(tmp_path / "bag").messages():
        data = bytes(raw.data)
        ours = store.deserialize_cdr(data, raw.msgtype)
        theirs = serialization.deserialize_message(data, _rclpy_class(raw.msgtype))
        _same(ours, theirs, raw.topic)
        # and back: rclpy's bytes decode to the same values in rosbags. (Not byte-identical:
        # Fast CDR leaves alignment padding uninitialised, rosbags writes zeros.)
        back = serialization.serialize_message(theirs)
        assert len(back) == len(data), raw.topic
        _same(store.deserialize_cdr(back, raw.msgtype), theirs, raw.topic)
        seen.add(raw.msgtype)
    store_types = {bagio.T_STEP_INFO, bagio.T_STATE, bagio.T_FEATURES, bagio.T_CONTROL,
                   bagio.T_IMAGE, bagio.T_CLOCK, bagio.T_TRAFFIC}
    assert store_types <= seen
    # AttackReport is not in episodes: round-trip one built by hand
    report = store.types[bagio.T_ATTACK_REPORT](
        header=bagio._header(store, 123, "x"), vehicle_id=2, episode=1, tick=3,
        variant="projected", loss="intent", eps=0.1, step_size=0.01, iterations=20, linf=0.1,
        l2=3.5, loss_before=1.0, loss_after=2.0, steer_clean=0.1, steer_attacked=-0.2,
        throttle_clean=0.5, throttle_attacked=0.9, duration_ms=12.5, outcome=0, shadow=True)
    data = bytes(store.serialize_cdr(report, bagio.T_ATTACK_REPORT))
    theirs = serialization.deserialize_message(data, _rclpy_class(bagio.T_ATTACK_REPORT))
    _same(report, theirs)
    back = serialization.serialize_message(theirs)
    _same(store.deserialize_cdr(back, bagio.T_ATTACK_REPORT), theirs)


def test_type_hashes_equal_the_graphs() -> None:
    """The RIHS01 hash written into bags is the one rclpy announces in the graph."""
    from rccmarl_common.processes import claim_domain

    claim = claim_domain()  # a private domain, never the shell's
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=claim.domain_id)
    try:
        node = rclpy.create_node("hash_probe", context=ctx)
        names = [bagio.T_STEP_INFO, bagio.T_STATE, bagio.T_FEATURES, bagio.T_CONTROL,
                 bagio.T_ATTACK_REPORT, bagio.T_TRAFFIC, bagio.T_IMAGE, bagio.T_CLOCK]
        for i, name in enumerate(names):
            node.create_publisher(_rclpy_class(name), f"/hash_probe_{i}", 1)
        store = bagio.typestore()
        for i, name in enumerate(names):
            infos: list[Any] = []
            deadline = time.monotonic() + 5.0
            while not infos and time.monotonic() < deadline:
                infos = node.get_publishers_info_by_topic(f"/hash_probe_{i}")
                time.sleep(0.01)
            assert infos, name
            assert str(infos[0].topic_type_hash) == store.hash_rihs01(name), name
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
        claim.release()
