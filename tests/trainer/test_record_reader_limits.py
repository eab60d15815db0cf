"""The recorder's Fast DDS profile: a keep-all reader far behind keeps every sample.

Fast DDS caps a keep-all reader at 5000 samples by default and the samples it turns away then
are lost for good; the recorder (``trainer.nodes.record.reader_limits_profile``) raises the cap
for its own process. Each case is a fresh process: one writer, one keep-all reader that takes
nothing until the writer has sent more than the default cap.
"""

from __future__ import annotations

import re
import sys

import pytest

pytestmark = [pytest.mark.system]

SENT = 8000
SCRIPT = f"""
import sys, time
if sys.argv[1] == "recorder":
    from trainer.nodes.record import reader_limits_profile
    assert reader_limits_profile() is not None
import rclpy
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Int32
rclpy.init()
writer, reader = rclpy.create_node("limits_writer"), rclpy.create_node("limits_reader")
got = []
reader.create_subscription(Int32, "/limits", lambda m: got.append(m.data), QoSProfile(
    history=HistoryPolicy.KEEP_ALL, depth=1, reliability=ReliabilityPolicy.RELIABLE))
pub = writer.create_publisher(Int32, "/limits", QoSProfile(depth=1000))
deadline = time.monotonic() + 20
while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
    time.sleep(0.05)
time.sleep(0.5)
for i in range({SENT}):
    pub.publish(Int32(data=i))
    if i % 50 == 0:
        time.sleep(0.002)  # the reader's transport keeps up; only its queue is not read
time.sleep(1.0)
# one executor for the whole read (rclpy.spin_once(node) adds and removes the node on every
# call: thousands of them took most of a fixed 5 s window on a loaded machine, and 7695 of the
# 8000 samples that were there were taken in time); stop once nothing came for 3 s
from rclpy.executors import SingleThreadedExecutor
ex = SingleThreadedExecutor()
ex.add_node(reader)
last, quiet = len(got), time.monotonic()
while len(got) < {SENT} and time.monotonic() - quiet < 3.0:
    ex.spin_once(timeout_sec=0.05)
    if len(got) != last:
        last, quiet = len(got), time.monotonic()
print(f"received {{len(got)}}, in order: {{got == sorted(got)}}", flush=True)
"""


def _received(ros_system, variant: str) -> int:
    proc = ros_system.start_command([sys.executable, "-c", SCRIPT, variant], name=variant)
    assert proc.wait_exit(60) == 0, proc.log()[-2000:]
    match = re.search(r"received (\d+), in order: True", proc.log())
    assert match, proc.log()[-2000:]
    return int(match.group(1))


def test_the_recorders_profile_lifts_the_keep_all_cap(ros_system):
    assert _received(ros_system, "recorder") == SENT


def test_without_it_a_keep_all_reader_far_behind_loses_samples(ros_system):
    # the fact the profile is there for (if a Fast DDS release lifts the default, this says so)
    assert _received(ros_system, "default") < SENT
