"""rccmarl_common.fastdds: the nodes' Fast DDS profile file and its environment variable.

That Fast DDS loads the file is shown by tests/trainer/test_record_reader_limits.py (the
recorder's reader limits are in the same file: an invalid file would be rejected whole) and
measured by benchmarks/bench_node_stop.py (the heartbeat's effect on a node's stop).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET

import pytest

from rccmarl_common import fastdds

NS = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def _duration(element) -> tuple[str, str]:
    return element.find("p:sec", NS).text, element.find("p:nanosec", NS).text


def test_the_profile_sets_the_writer_heartbeat_and_optionally_the_reader_limits():
    root = ET.fromstring(fastdds.profile_xml())
    (writer,) = root.findall("p:data_writer", NS)
    assert writer.get("is_default_profile") == "true"
    assert _duration(writer.find("p:times/p:heartbeatPeriod", NS)) == ("0", "100000000")
    assert root.findall("p:data_reader", NS) == []
    root = ET.fromstring(fastdds.profile_xml(reader_max_samples=7, heartbeat_period_s=2.5))
    assert root.find("p:data_reader/p:topic/p:resourceLimitsQos/p:max_samples", NS).text == "7"
    assert _duration(root.find("p:data_writer/p:times/p:heartbeatPeriod", NS)) == (
        "2", "500000000")
    with pytest.raises(ValueError, match="heartbeat_period_s must be > 0"):
        fastdds.profile_xml(heartbeat_period_s=0)


@pytest.fixture
def no_profile_variable(monkeypatch):
    """The profile variable unset, and unset again after the test whatever it did (a bare
    ``monkeypatch.delenv(raising=False)`` of an unset variable records nothing to restore)."""
    monkeypatch.setenv(fastdds.PROFILES_ENV, "")
    del os.environ[fastdds.PROFILES_ENV]


def test_use_profile_points_the_variable_at_its_file_and_release_undoes_it(
        tmp_path, no_profile_variable):
    path = fastdds.use_profile(directory=str(tmp_path))
    assert path is not None and os.environ[fastdds.PROFILES_ENV] == path
    assert open(path).read() == fastdds.profile_xml()
    fastdds.release(path)
    assert fastdds.PROFILES_ENV not in os.environ


def test_processes_with_one_profile_share_one_file_and_a_killed_one_leaves_nothing(
        tmp_path, no_profile_variable):
    """The file is named by its text: a second use (another process, or a node that was
    killed and started again) finds it and adds no file; another profile gets its own; a
    damaged file is written again."""
    first = fastdds.use_profile(directory=str(tmp_path))
    del os.environ[fastdds.PROFILES_ENV]  # as if killed: release never ran
    assert fastdds.use_profile(directory=str(tmp_path)) == first
    del os.environ[fastdds.PROFILES_ENV]
    recorder = fastdds.use_profile(reader_max_samples=9, directory=str(tmp_path))
    assert recorder != first and "<max_samples>9</max_samples>" in open(recorder).read()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        os.path.basename(p) for p in (first, recorder))
    del os.environ[fastdds.PROFILES_ENV]
    with open(first, "w") as f:
        f.write("<profiles")
    assert fastdds.use_profile(directory=str(tmp_path)) == first
    assert open(first).read() == fastdds.profile_xml()
    assert len(list(tmp_path.iterdir())) == 2


def test_a_profile_named_by_the_user_is_left_alone(tmp_path, monkeypatch):
    theirs = tmp_path / "theirs.xml"
    theirs.write_text("<profiles/>")
    monkeypatch.setenv(fastdds.PROFILES_ENV, str(theirs))
    assert fastdds.use_profile(directory=str(tmp_path)) is None
    fastdds.release(None)
    assert os.environ[fastdds.PROFILES_ENV] == str(theirs) and theirs.exists()
    assert list(tmp_path.iterdir()) == [theirs]


def test_the_profile_sets_the_participants_announcements_and_receive_buffer():
    root = ET.fromstring(fastdds.profile_xml())
    (participant,) = root.findall("p:participant", NS)
    assert participant.get("is_default_profile") == "true"
    assert _duration(participant.find(
        "p:rtps/p:builtin/p:discovery_config/p:leaseAnnouncement", NS)) == ("0", "500000000")
    assert participant.find("p:rtps/p:useBuiltinTransports", NS).text == "false"
    used = [t.text for t in participant.findall("p:rtps/p:userTransports/p:transport_id", NS)]
    described = {d.find("p:transport_id", NS).text: d
                 for d in root.findall("p:transport_descriptors/p:transport_descriptor", NS)}
    assert sorted(used) == sorted(described)
    assert sorted(d.find("p:type", NS).text for d in described.values()) == ["SHM", "UDPv4"]
    (udp,) = [d for d in described.values() if d.find("p:type", NS).text == "UDPv4"]
    assert int(udp.find("p:receiveBufferSize", NS).text) == fastdds.RECEIVE_BUFFER_BYTES
    assert ET.fromstring(fastdds.profile_xml(discovery=False)).findall(
        "p:participant", NS) == []


#: a process that makes a participant with the project's profile and prints its UDP sockets'
#: receive buffers
_SOCKETS = """
import os, socket, rclpy
from rccmarl_common import fastdds
profile = fastdds.use_profile()
rclpy.init()
node = rclpy.create_node('_fastdds_probe')
sizes = []
for fd in os.listdir('/proc/self/fd'):
    try:
        s = socket.socket(fileno=os.dup(int(fd)))
    except OSError:
        continue
    if s.type == socket.SOCK_DGRAM:
        sizes.append(s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    s.detach()
print(*sorted(sizes))
fastdds.release(profile)
"""


@pytest.mark.system
def test_a_participant_made_with_the_profile_has_the_bigger_receive_buffer(ros_system):
    """Fast DDS takes the profile: the UDP sockets it opens get the buffer asked for (Linux
    doubles the request, capped at twice net.core.rmem_max)."""
    import subprocess
    import sys

    env = dict(ros_system.env)
    env.pop(fastdds.PROFILES_ENV, None)
    out = subprocess.run([sys.executable, "-c", _SOCKETS], env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    sizes = [int(v) for v in out.stdout.split()]
    with open("/proc/sys/net/core/rmem_max") as f:
        granted = 2 * min(fastdds.RECEIVE_BUFFER_BYTES, int(f.read()))
    assert granted in sizes, (sizes, granted)
