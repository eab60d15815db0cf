"""Every custom message crosses DDS between two processes intact; the reset service works."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from msg_samples import samples

pytestmark = pytest.mark.system


def _fields(msg):
    """Message as nested plain values, for exact comparison."""
    out = {}
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        if hasattr(value, "get_fields_and_field_types"):
            value = _fields(value)
        elif hasattr(value, "tolist"):
            value = value.tolist()
        elif isinstance(value, (list, tuple)):
            value = list(value)
        out[name] = value
    return out


def test_every_message_round_trips_between_processes(ros_system):
    expected = samples()
    collectors = {
        name: ros_system.collect(f"/samples/{name}", type(msg)) for name, msg in expected.items()
    }
    script = Path(__file__).with_name("msg_samples.py")
    pub = ros_system.start_command([sys.executable, str(script)], name="sample_publisher")
    pub.wait_for_log("publishing samples")
    for name, msg in expected.items():
        got = collectors[name].wait_for(1, timeout_s=30)[0]
        assert _fields(got) == _fields(msg), name
    ros_system.stop(pub)


def test_reset_service_across_processes(ros_system):
    from rccmarl_msgs.srv import ResetEpisode

    script = Path(__file__).with_name("msg_samples.py")
    pub = ros_system.start_command([sys.executable, str(script)], name="sample_publisher")
    pub.wait_for_log("publishing samples")
    resp = ros_system.call(ResetEpisode, "/samples/reset",
                           ResetEpisode.Request(scenario="S2", seed=42))
    assert resp.success and resp.episode == 9 and resp.seed == 42
    assert resp.message == "reset to S2 seed 42"
