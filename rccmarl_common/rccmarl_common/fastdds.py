"""The Fast DDS profile rccmarl's nodes run with: the defaults but for two settings.

Fast DDS reads XML profiles from the file named by :data:`PROFILES_ENV` when the process makes
its first participant (``rclpy.init`` and the first node). :func:`use_profile` writes one for
this process, unless the user's environment names a profile file already (then theirs is
used unchanged), with:

* every data writer's **heartbeat period** at :data:`HEARTBEAT_PERIOD_S` instead of 3 s. A
  Fast DDS reader acknowledges small samples only when the writer's heartbeat asks, so with
  the default a stopping node waited up to 3 s for its last state or control to be
  acknowledged (``node_util.flush_publishers``), and a sample lost on the way was resent only
  at the next heartbeat. Transports, discovery and every other QoS stay the defaults;
* optionally (the recorder), the data readers' resource limits (``reader_max_samples``).

Pure: no rclpy.
"""

from __future__ import annotations

import contextlib
import os
import tempfile

__all__ = ["HEARTBEAT_PERIOD_S", "PROFILES_ENV", "profile_xml", "release", "use_profile"]

#: the environment variable Fast DDS 2.14 (Jazzy) reads its XML profiles from (not
#: FASTDDS_DEFAULT_PROFILES_FILE, which later releases read)
PROFILES_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"

#: writers' heartbeat period (the Fast DDS default is 3 s)
HEARTBEAT_PERIOD_S = 0.1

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
                heartbeat_period_s: float = HEARTBEAT_PERIOD_S) -> str:
    """The profile file's text (see the module docstring)."""
    if not heartbeat_period_s > 0:
        raise ValueError(f"heartbeat_period_s must be > 0, got {heartbeat_period_s!r}")
    ns = round(heartbeat_period_s * 1e9)
    parts = ['<?xml version="1.0" encoding="UTF-8" ?>\n',
             '<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">\n',
             _WRITER.format(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)]
    if reader_max_samples is not None:
        parts.append(_READER.format(n=int(reader_max_samples)))
    parts.append("</profiles>\n")
    return "".join(parts)


def use_profile(reader_max_samples: int | None = None, directory: str | None = None
                ) -> str | None:
    """Write this process's profile and point :data:`PROFILES_ENV` at it (call before
    ``rclpy.init``); returns its path for :func:`release`, or None (nothing changed) when the
    environment names a profile file already."""
    if os.environ.get(PROFILES_ENV):
        return None
    fd, path = tempfile.mkstemp(prefix="rccmarl_fastdds_", suffix=".xml", dir=directory)
    with os.fdopen(fd, "w") as f:
        f.write(profile_xml(reader_max_samples))
    os.environ[PROFILES_ENV] = path
    return path


def release(path: str | None) -> None:
    """Undo :func:`use_profile` (its file is read once, when the participant was made)."""
    if path is None:
        return
    if os.environ.get(PROFILES_ENV) == path:
        del os.environ[PROFILES_ENV]
    with contextlib.suppress(OSError):
        os.unlink(path)
