"""The Fast DDS profile rccmarl's processes run with: the defaults but for a few settings.

Fast DDS reads XML profiles from the file named by :data:`PROFILES_ENV` when the process makes
its first participant (``rclpy.init`` and the first node). :func:`use_profile` points it at
the project's profile (one file per user and profile text, shared by every process), unless
the user's environment names a profile file already (then theirs is used unchanged), with:

* every data writer's **heartbeat period** at :data:`HEARTBEAT_PERIOD_S` instead of 3 s. A
  Fast DDS reader acknowledges small samples only when the writer's heartbeat asks, so with
  the default a stopping node waited up to 3 s for its last state or control to be
  acknowledged (``node_util.flush_publishers``), and a sample lost on the way was resent only
  at the next heartbeat;
* every participant's **announcement period** at :data:`ANNOUNCEMENT_PERIOD_S` instead of
  3 s, and its UDP sockets' **receive buffer** at :data:`RECEIVE_BUFFER_BYTES` instead of the
  kernel's 208 KiB (the transports are the default pair, UDPv4 and shared memory, written out
  so that the buffer can be set). A participant that joins a running graph (a ``ros2 node
  list``, a recorder, the test harness) gets every other participant's discovery data at
  once, and with the default buffer the kernel dropped part of that burst (``RcvbufErrors``
  in /proc/net/snmp grew by about 30 per join): the lost part came again only with the
  sender's next announcement, so a node stayed unseen for up to 3.8 s (2026-12-24, lockstep
  graph of sim + recorder + 3 agents, twice, on 2 cores). With both settings no datagram was
  dropped and every node was seen within 1.3 s (8 joins, two CPU-bound processes beside);
  with the buffer alone, within 3.0 s; with the shorter period alone, within 3.1 s;
* optionally (the recorder), the data readers' resource limits (``reader_max_samples``).

Every other QoS, the shared-memory segment and the discovery range (the rmw's
``ROS_AUTOMATIC_DISCOVERY_RANGE``) stay the defaults.

Pure: no rclpy.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from collections.abc import Iterator

__all__ = ["ANNOUNCEMENT_PERIOD_S", "HEARTBEAT_PERIOD_S", "PROFILES_ENV", "RECEIVE_BUFFER_BYTES",
           "loaded", "profile_xml", "release", "use_profile"]

#: the environment variable Fast DDS 2.14 (Jazzy) reads its XML profiles from (not
#: FASTDDS_DEFAULT_PROFILES_FILE, which later releases read)
PROFILES_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"

#: writers' heartbeat period (the Fast DDS default is 3 s)
HEARTBEAT_PERIOD_S = 0.1
#: participants' announcement period (the Fast DDS default is 3 s)
ANNOUNCEMENT_PERIOD_S = 0.5
#: UDP sockets' receive buffer (the kernel gives at most net.core.rmem_max; 4 MiB here)
RECEIVE_BUFFER_BYTES = 2 * 1024 * 1024

_TRANSPORTS = """  <transport_descriptors>
    <transport_descriptor>
      <transport_id>rccmarl_udp</transport_id>
      <type>UDPv4</type>
      <receiveBufferSize>{receive}</receiveBufferSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>rccmarl_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
  </transport_descriptors>
"""

_PARTICIPANT = """  <participant profile_name="rccmarl_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>rccmarl_udp</transport_id>
        <transport_id>rccmarl_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <leaseAnnouncement>
            <sec>{sec}</sec>
            <nanosec>{nanosec}</nanosec>
          </leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
"""

_WRITER = """  <data_writer profile_name="rccmarl_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>{sec}</sec>
        <nanosec>{nanosec}</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
"""

_READER = """  <data_reader profile_name="rccmarl_reader" is_default_profile="true">
    <topic>
      <resourceLimitsQos>
        <max_samples>{n}</max_samples>
        <max_instances>1</max_instances>
        <max_samples_per_instance>{n}</max_samples_per_instance>
        <allocated_samples>100</allocated_samples>
      </resourceLimitsQos>
    </topic>
  </data_reader>
"""


def profile_xml(reader_max_samples: int | None = None,
                heartbeat_period_s: float = HEARTBEAT_PERIOD_S, discovery: bool = True) -> str:
    """The profile file's text (see the module docstring); without ``discovery``, the
    participants' settings are left out (the profile before 2026-12-24, for
    benchmarks/bench_discovery.py)."""
    if not heartbeat_period_s > 0:
        raise ValueError(f"heartbeat_period_s must be > 0, got {heartbeat_period_s!r}")
    parts = ['<?xml version="1.0" encoding="UTF-8" ?>\n',
             '<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">\n',
             _WRITER.format(**_duration(heartbeat_period_s))]
    if discovery:
        parts += [_TRANSPORTS.format(receive=RECEIVE_BUFFER_BYTES),
                  _PARTICIPANT.format(**_duration(ANNOUNCEMENT_PERIOD_S))]
    if reader_max_samples is not None:
        parts.append(_READER.format(n=int(reader_max_samples)))
    parts.append("</profiles>\n")
    return "".join(parts)


def _duration(seconds: float) -> dict[str, int]:
    ns = round(seconds * 1e9)
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def use_profile(reader_max_samples: int | None = None, directory: str | None = None
                ) -> str | None:
    """Point :data:`PROFILES_ENV` at the profile's file (call before ``rclpy.init``), writing
    it first if it is not there yet; returns its path, or None (nothing changed) when the
    environment names a profile file already.

    The file is named by its user and its text's digest (:func:`_profile_path`), so every
    process with the same profile shares one file and none deletes it: a node killed before
    its exit leaves nothing behind (with one file per process, every SIGKILL left one in
    /tmp). It is written to a private name and renamed into place, so a reader never sees a
    part of it."""
    if os.environ.get(PROFILES_ENV):
        return None
    text = profile_xml(reader_max_samples)
    path = _profile_path(text, directory)
    if not _holds(path, text):
        fd, partial = tempfile.mkstemp(prefix="rccmarl_fastdds_", suffix=".part",
                                       dir=os.path.dirname(path))
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            os.replace(partial, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(partial)
            raise
    os.environ[PROFILES_ENV] = path
    return path


def _profile_path(text: str, directory: str | None = None) -> str:
    """Where the profile ``text`` lives: ``<tmp>/rccmarl_fastdds_<uid>_<digest>.xml``."""
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    return os.path.join(directory or tempfile.gettempdir(),
                        f"rccmarl_fastdds_{os.getuid()}_{digest}.xml")


def _holds(path: str, text: str) -> bool:
    try:
        with open(path) as f:
            return f.read() == text
    except OSError:
        return False


def release(path: str | None) -> None:
    """Undo :func:`use_profile` for this process (its file is read once, when the participant
    was made; the file stays, shared by every process with the same profile)."""
    if path is not None and os.environ.get(PROFILES_ENV) == path:
        del os.environ[PROFILES_ENV]


@contextlib.contextmanager
def loaded(reader_max_samples: int | None = None) -> Iterator[None]:
    """:func:`use_profile` for the block that makes the process's participants (``rclpy.init``
    and the first node; Fast DDS reads the file once, then), :func:`release` after it."""
    path = use_profile(reader_max_samples)
    try:
        yield
    finally:
        release(path)
