"""Message tags (rccmarl_common.auth) and the graph's writer check (rccmarl_common.writers)."""

from __future__ import annotations

import math
import os
import stat
from types import SimpleNamespace

import pytest

from rccmarl_common.auth import Authenticator, AuthError, create_key_file, load_key, payload
from rccmarl_common.writers import Writer, WriterWatch, is_trusted, writers_from_infos


def control(**over):
    base = dict(header=SimpleNamespace(stamp=SimpleNamespace(sec=3, nanosec=100_000_000),
                                       frame_id="map"),
                vehicle_id=2, episode=1, tick=31, steer=0.1, throttle=0.7,
                raw_action=[0.55, 0.7], log_prob=-1.5, value=2.0, safety=0.9,
                deterministic=True, neighbours_used=2, neighbours_timed_out=False,
                checkpoint_id="abc", auth_tag=b"")
    base.update(over)
    return SimpleNamespace(**base)


@pytest.fixture
def key_file(tmp_path):
    return create_key_file(tmp_path / "k" / "run.key")


def test_key_file_is_private_and_never_overwritten_silently(key_file):
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    key = load_key(key_file)
    assert len(key) == 32
    with pytest.raises(AuthError, match="exists already; pass --overwrite"):
        create_key_file(key_file)
    create_key_file(key_file, overwrite=True)
    assert load_key(key_file) != key


def test_bad_key_files_are_named(tmp_path, key_file, monkeypatch):
    with pytest.raises(AuthError, match="does not exist; create it with"):
        load_key(tmp_path / "none.key")
    os.chmod(key_file, 0o644)
    with pytest.raises(AuthError, match="readable by others .mode 0644.; run `chmod 600"):
        load_key(key_file)
    bad = tmp_path / "bad.key"
    bad.write_text("zz\n")
    os.chmod(bad, 0o600)
    with pytest.raises(AuthError, match="is not a key made by"):
        load_key(bad)
    monkeypatch.delenv("RCCMARL_AUTH_KEY_FILE", raising=False)
    with pytest.raises(AuthError, match="no key file is given"):
        Authenticator.from_parameters(True, "")
    monkeypatch.setenv("RCCMARL_AUTH_KEY_FILE", str(bad))
    with pytest.raises(AuthError, match="is not a key made by"):
        Authenticator.from_parameters(True, "")


def test_a_signed_message_verifies_and_any_change_or_other_key_fails(key_file, tmp_path):
    auth = Authenticator(load_key(key_file))
    msg = control()
    assert "no auth tag" in auth.check("control", msg)
    auth.sign("control", msg)
    assert len(bytes(msg.auth_tag)) == 32 and auth.check("control", msg) == ""
    for field, value in [("tick", 32), ("throttle", 0.9), ("vehicle_id", 3),
                         ("raw_action", [0.55, 0.71]), ("checkpoint_id", "abd")]:
        altered = control(**{field: value}, auth_tag=msg.auth_tag)
        assert "auth tag is wrong" in auth.check("control", altered), field
    other = Authenticator(load_key(create_key_file(tmp_path / "other.key")))
    assert "auth tag is wrong" in other.check("control", msg)
    # a float32 field decoded on the receiver is the same float the tag covered
    f32 = control(steer=0.1 + 1e-12, auth_tag=b"")
    auth.sign("control", f32)
    assert auth.check("control", control(auth_tag=f32.auth_tag)) == ""


def test_unpackable_values_are_rejected_not_raised(key_file):
    auth = Authenticator(load_key(key_file))
    msg = control(steer=1e300, auth_tag=bytes(32))
    assert "cannot be packed" in auth.check("control", msg)
    nan = control(steer=math.nan)
    auth.sign("control", nan)
    assert auth.check("control", nan) == ""  # tags do not judge values; the sim does
    with pytest.raises(AuthError, match="unknown message kind"):
        payload("image", msg)


def test_opt_out_signs_nothing_and_accepts_everything():
    off = Authenticator.from_parameters(False, "")
    msg = control()
    off.sign("control", msg)
    assert msg.auth_tag == b"" and off.check("control", msg) == "" and not off.enabled


def test_writer_watch_tells_strangers_from_the_systems_own_nodes():
    infos = [SimpleNamespace(node_name="agent", node_namespace="/vehicle_2",
                             endpoint_gid=[1, 2, 3]),
             SimpleNamespace(node_name="intruder", node_namespace="/", endpoint_gid=[9, 9])]
    writers = writers_from_infos(infos)
    assert writers[0] == Writer("/vehicle_2/agent", "010203")
    assert writers[1].node == "/intruder"
    watch = WriterWatch()
    assert watch.update("/vehicle_2/control", 2, writers) == [writers[1]]
    assert watch.update("/vehicle_2/control", 2, writers) == []  # reported once
    assert watch.count(["/vehicle_2/control"]) == 1
    # vehicle 1's agent is a stranger on vehicle 2's topic
    assert not is_trusted("/vehicle_1/agent", 2, watch.trusted)
    assert is_trusted("/vehicle_2/agent", 2, watch.trusted) and is_trusted("/sim", 2,
                                                                          watch.trusted)
    watch.update("/vehicle_2/control", 2, writers[:1])
    assert watch.count(["/vehicle_2/control"]) == 0 and watch.total_seen == 1


def test_a_writer_announced_before_its_name_is_judged_once_named_or_after_a_grace() -> None:
    # DDS can list an endpoint before its node's name: the agents saw the sim's camera writer
    # and the sim the probe as _NODE_NAMESPACE_UNKNOWN_/_NODE_NAME_UNKNOWN_ first in CI runs
    watch = WriterWatch(unknown_grace_s=2.0)
    unknown = Writer("_NODE_NAMESPACE_UNKNOWN_/_NODE_NAME_UNKNOWN_", "0a0b")
    named = Writer("/harness_probe", "0a0b")
    assert watch.update("/vehicle_2/control", 2, [unknown], now_s=10.0) == []
    assert watch.update("/vehicle_2/control", 2, [named], now_s=10.5) == [named]
    assert watch.update("/vehicle_2/control", 2, [named], now_s=11.0) == []
    assert watch.count(["/vehicle_2/control"]) == 1
    # the system's own node, nameless for a moment, is never reported
    sim = Writer("/sim", "0c0d")
    nameless_sim = Writer("_NODE_NAMESPACE_UNKNOWN_/_NODE_NAME_UNKNOWN_", "0c0d")
    assert watch.update("/vehicle_1/camera/image_raw", 1, [nameless_sim], now_s=10.0) == []
    assert watch.update("/vehicle_1/camera/image_raw", 1, [sim], now_s=10.2) == []
    # a writer that never gets a name is a stranger once the grace is over
    bare = Writer("_NODE_NAMESPACE_UNKNOWN_/_NODE_NAME_UNKNOWN_", "0e0f")
    assert watch.update("/vehicle_3/control", 3, [bare], now_s=20.0) == []
    assert watch.update("/vehicle_3/control", 3, [bare], now_s=21.9) == []
    assert watch.update("/vehicle_3/control", 3, [bare], now_s=22.0) == [bare]
    assert watch.update("/vehicle_3/control", 3, [bare], now_s=23.0) == []


@pytest.mark.parametrize("kind, msg_name", [
    ("control", "VehicleControl"), ("features", "EncodedFeatures"), ("state", "VehicleState")])
def test_a_tag_covers_every_field_of_its_message(kind, msg_name):
    """Each signed message's tag packs every field of its .msg but the tag itself, so a field
    added later cannot travel unsigned (a forged state once steered agents: issue 13)."""
    from pathlib import Path

    from rccmarl_common import auth

    root = Path(__file__).resolve().parents[2]
    lines = (root / "rccmarl_msgs" / "msg" / f"{msg_name}.msg").read_text().splitlines()
    fields = {ln.split()[1] for ln in lines
              if ln.strip() and not ln.startswith("#") and "=" not in ln.split("#")[0]}
    packed = {name.split(".")[0] for name, _code in auth._SPECS[kind]}
    assert packed == fields - {"auth_tag"}


def test_a_state_tag_changes_with_any_value():
    from rccmarl_msgs.msg import VehicleState

    signer = Authenticator(os.urandom(32))
    msg = VehicleState(vehicle_id=2, episode=1, tick=4, velocity_mps=3.5, x_m=1.0)
    msg.header.stamp.sec = 3
    assert "no auth tag" in signer.check("state", msg)
    signer.sign("state", msg)
    assert signer.check("state", msg) == ""
    msg.x_m = 1.5  # moved by a stranger
    assert "auth tag is wrong" in signer.check("state", msg)


def test_writers_are_read_again_only_when_their_number_changes_or_each_second() -> None:
    from types import SimpleNamespace

    from rccmarl_common.writers import new_strangers

    class Graph:
        """A node's graph queries, counted."""

        def __init__(self) -> None:
            self.infos = [SimpleNamespace(node_name="sim", node_namespace="/",
                                          endpoint_gid=[1])]
            self.reads = 0

        def count_publishers(self, topic: str) -> int:
            return len(self.infos)

        def get_publishers_info_by_topic(self, topic: str) -> list[object]:
            self.reads += 1
            return list(self.infos)

    graph = Graph()
    watch = WriterWatch(full_every_s=3600.0)
    topic = "/vehicle_1/control"
    assert new_strangers(graph, watch, topic, 1) == [] and graph.reads == 1
    assert new_strangers(graph, watch, topic, 1) == [] and graph.reads == 1  # counted only
    graph.infos.append(SimpleNamespace(node_name="intruder", node_namespace="/",
                                       endpoint_gid=[2]))
    assert [w.node for w in new_strangers(graph, watch, topic, 1)] == ["/intruder"]
    assert graph.reads == 2 and watch.count([topic]) == 1
    # the same number of writers, but the stranger replaced the sim: found at the next full
    # reading (full_every_s)
    graph.infos = [SimpleNamespace(node_name="other", node_namespace="/", endpoint_gid=[3]),
                   graph.infos[1]]
    assert new_strangers(graph, watch, topic, 1) == []
    watch.full_every_s = 0.0
    assert [w.node for w in new_strangers(graph, watch, topic, 1)] == ["/other"]
    # a nameless writer is read every time until it has a name, then no more
    watch = WriterWatch(full_every_s=3600.0)
    graph.infos = [SimpleNamespace(node_name="_NODE_NAME_UNKNOWN_",
                                   node_namespace="_NODE_NAMESPACE_UNKNOWN_", endpoint_gid=[1])]
    graph.reads = 0
    new_strangers(graph, watch, topic, 1)
    new_strangers(graph, watch, topic, 1)
    assert graph.reads == 2
    graph.infos = [SimpleNamespace(node_name="sim", node_namespace="/", endpoint_gid=[1])]
    new_strangers(graph, watch, topic, 1)
    new_strangers(graph, watch, topic, 1)
    assert graph.reads == 3
