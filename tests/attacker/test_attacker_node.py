"""The attacker node as a user runs it, fed synthetic frames and states by the harness probe."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

pytestmark = [pytest.mark.system]

IDS = (1, 2, 3)
FAST = {"eps": 0.05, "iterations": 3, "variant": "projected"}  # short attacks: shared CPU


def _image(vid: int, sec: int, w: int = 160, enc: str = "rgb8"):
    from sensor_msgs.msg import Image
    msg = Image(height=80, width=w, encoding=enc, step=w * 3)
    rng = np.random.default_rng(100 * sec + vid)
    msg.data = rng.integers(0, 256, 80 * w * 3, dtype=np.uint8).tobytes()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, 500_000_000
    msg.header.frame_id = f"vehicle_{vid}/camera"
    return msg


def _state(vid: int, sec: int, **kw):
    from rccmarl_msgs.msg import VehicleState
    msg = VehicleState(vehicle_id=vid, episode=1, tick=sec, throttle=0.5, velocity_mps=4.0,
                       x_m=5.0 * vid, y_m=-2.0, **kw)
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, 500_000_000
    return msg


def _key(msg) -> tuple[int, int]:
    return msg.header.stamp.sec, msg.header.stamp.nanosec


def _bytes(msg) -> tuple:
    """Every field of an Image, the pixel bytes as bytes. (Not serialize_message: rclpy leaves
    CDR alignment padding uninitialised, so two equal messages can serialise differently.)"""
    h = msg.header
    return (h.stamp.sec, h.stamp.nanosec, h.frame_id, msg.height, msg.width, msg.encoding,
            msg.is_bigendian, msg.step, bytes(msg.data))


def start_attacker(ros_system, **params):
    node = ros_system.start("attacker_node", "attacker", params=params)
    node.wait_for_log("attacker.*targets", timeout_s=60)
    return node


def publishers(ros_system):
    from sensor_msgs.msg import Image

    from rccmarl_msgs.msg import VehicleState
    imgs = {k: ros_system.publisher(f"/vehicle_{k}/camera/image_raw", Image, wait_for=1)
            for k in IDS}
    states = {k: ros_system.publisher(f"/vehicle_{k}/state", VehicleState, wait_for=1)
              for k in IDS}
    return imgs, states


def collect(ros_system, topic: str):
    from sensor_msgs.msg import Image

    from rccmarl_msgs.msg import AttackReport
    out = {k: ros_system.collect(f"/vehicle_{k}/camera/{topic}", Image) for k in IDS}
    return out, ros_system.collect("/attacker/report", AttackReport)


def publish_tick(imgs, states, sec: int, skip_state: tuple[int, ...] = ()):
    sent = {}
    for k in IDS:
        sent[k] = _image(k, sec)
        imgs[k].publish(sent[k])
    for k in IDS:
        if k not in skip_state:
            states[k].publish(_state(k, sec))
    return sent


# Throwaway ticks have stamps 1..99, the tests' own ticks 100 and up: stamps only grow, as
# sim time does (a newer frame of a vehicle tells the attacker an older one's state is lost).
FIRST_SEC = 100


def prime(imgs, states, collectors, timeout_s: float = 30.0) -> None:
    """Publish throwaway ticks until each collector got one: every endpoint is matched."""
    from harness import HarnessError

    deadline = time.monotonic() + timeout_s
    sec = 1
    while True:
        publish_tick(imgs, states, sec)
        try:
            for c in collectors:
                c.wait_for(1, timeout_s=1.0, where=lambda m: m.header.stamp.sec < FIRST_SEC)
            return
        except HarnessError:
            if time.monotonic() > deadline:
                raise
            sec += 1
            assert sec < FIRST_SEC, "no output after 99 priming ticks"


def relaying_attacker(ros_system):
    """The attacker on vehicle 2 (short attacks), every output collected, the probe's inputs
    matched end to end: (node, outputs by vehicle, reports, image and state publishers)."""
    node = start_attacker(ros_system, targets=[2], **FAST)
    out, reports = collect(ros_system, "image_attacked")
    for k in IDS:
        ros_system.wait_for_topic(f"/vehicle_{k}/camera/image_attacked")
    imgs, states = publishers(ros_system)
    prime(imgs, states, [out[k] for k in IDS] + [reports])
    return node, out, reports, imgs, states


def test_targeted_frames_perturbed_untargeted_byte_identical(ros_system):
    from rccmarl_msgs.msg import AttackReport, EncodedFeatures

    node, out, reports, imgs, states = relaying_attacker(ros_system)
    sent = {}
    for sec in range(110, 115):
        sent[sec] = publish_tick(imgs, states, sec)
        time.sleep(0.1)  # lockstep-like: one tick at a time
    bad = _image(2, 120, w=100)  # wrong size: passed on as is
    imgs[2].publish(bad)
    feats = ros_system.publisher("/vehicle_1/features", EncodedFeatures, wait_for=1)
    feats.publish(EncodedFeatures(vehicle_id=1, checkpoint_id="another-model",
                                  features=[0.0] * 64))

    mine = lambda m: m.header.stamp.sec >= FIRST_SEC  # noqa: E731
    got = {k: out[k].wait_for(5 + (k == 2), timeout_s=20, where=mine) for k in IDS}
    reps = reports.wait_for(6, timeout_s=20, where=mine)
    for k in (1, 3):
        assert [_bytes(m) for m in got[k]] == [_bytes(sent[s][k]) for s in range(110, 115)]
    by_key = {_key(m): m for m in got[2]}
    assert _bytes(by_key[(120, 500_000_000)]) == _bytes(bad)
    rep_by_key = {_key(r): r for r in reps}
    malformed = rep_by_key.pop((120, 500_000_000))
    assert malformed.outcome == AttackReport.OUTCOME_PASSED_MALFORMED and malformed.linf == 0
    assert len(rep_by_key) == 5
    for sec in range(110, 115):
        clean, adv = sent[sec][2], by_key[(sec, 500_000_000)]
        assert (adv.header.frame_id, adv.encoding, adv.width, adv.height, adv.step) == (
            clean.header.frame_id, "rgb8", 160, 80, 480)
        delta = np.abs(np.frombuffer(bytes(adv.data), np.uint8).astype(int)
                       - np.frombuffer(bytes(clean.data), np.uint8).astype(int))
        r = rep_by_key[(sec, 500_000_000)]
        assert r.outcome in (AttackReport.OUTCOME_ATTACKED, AttackReport.OUTCOME_DELAYED)
        assert (r.vehicle_id, r.episode, r.tick) == (2, 1, sec)
        assert 0 < delta.max() <= math.floor(0.05 * 255)
        assert r.linf == pytest.approx(delta.max() / 255, abs=1e-6) and r.linf <= 0.05 + 1e-6
        assert r.l2 == pytest.approx(np.linalg.norm(delta / 255), rel=1e-4)
        assert r.loss_after >= r.loss_before
        assert (r.variant, r.loss, r.iterations, r.shadow) == ("projected", "intent", 3, False)
        assert r.eps == pytest.approx(0.05) and r.step_size == pytest.approx(2.5 * 0.05 / 3)
        assert all(math.isfinite(v) for v in (r.steer_clean, r.steer_attacked,
                                                r.throttle_clean, r.throttle_attacked))
        assert r.duration_ms > 0
    node.wait_for_log("vehicle 1 runs checkpoint another-model")
    node.wait_for_log("malformed frame passed on unattacked: image is 100x80")
    ros_system.stop(node)
    assert "malformed 1" in node.log()


def test_frames_queued_before_a_stop_are_still_attacked_and_relayed(ros_system):
    """SIGINT right after a burst: the attacker works off its readers (drain_s) before it
    closes, so every frame its readers hold at the stop reaches the agents' topic."""
    from rclpy.duration import Duration

    node, out, reports, imgs, states = relaying_attacker(ros_system)
    burst = range(FIRST_SEC, FIRST_SEC + 20)
    for sec in burst:
        publish_tick(imgs, states, sec)
    # in the attacker's readers, not still on the way (under load a frame published just
    # before the signal came in after the drain had found its readers quiet and stopped)
    for pub in (*imgs.values(), *states.values()):
        assert pub.wait_for_all_acked(Duration(seconds=20)), pub.topic_name
    assert ros_system.stop(node) == 0
    mine = lambda m: m.header.stamp.sec >= FIRST_SEC  # noqa: E731
    for k in IDS:
        got = out[k].wait_for(len(burst), timeout_s=20, where=mine)
        assert sorted(m.header.stamp.sec for m in got) == list(burst), k


def test_shadow_mode_publishes_adversarial_only(ros_system):
    node = start_attacker(ros_system, targets=[2], shadow=True, **FAST)
    adv, reports = collect(ros_system, "image_adversarial")
    attacked, _ = collect(ros_system, "image_attacked")
    ros_system.wait_for_topic("/vehicle_2/camera/image_adversarial")
    imgs, states = publishers(ros_system)
    prime(imgs, states, [adv[2], reports])
    sent = [publish_tick(imgs, states, sec) for sec in (130, 131, 132)]
    mine = lambda m: m.header.stamp.sec >= FIRST_SEC  # noqa: E731
    got = sorted(adv[2].wait_for(3, timeout_s=20, where=mine), key=_key)
    reps = reports.wait_for(3, timeout_s=20, where=mine)
    time.sleep(0.5)
    assert ros_system.probe.node.count_publishers("/vehicle_2/camera/image_attacked") == 0
    assert not any(attacked[k].snapshot() for k in IDS)
    assert not adv[1].snapshot() and not adv[3].snapshot()
    assert all(r.shadow for r in reps)
    for s, m in zip(sent, got):
        assert _key(m) == _key(s[2]) and bytes(m.data) != bytes(s[2].data)
    ros_system.stop(node)


def test_late_pass_policy_passes_clean_frames(ros_system):
    from rccmarl_msgs.msg import AttackReport

    node = start_attacker(ros_system, targets=[2], late_policy="pass", deadline_s=0.05, **FAST)
    out, reports = collect(ros_system, "image_attacked")
    ros_system.wait_for_topic("/vehicle_2/camera/image_attacked")
    imgs, states = publishers(ros_system)
    prime(imgs, states, [out[2], reports])
    sent = publish_tick(imgs, states, 140, skip_state=(2,))  # no state: cannot be attacked
    mine = lambda m: m.header.stamp.sec >= FIRST_SEC  # noqa: E731
    (m,) = out[2].wait_for(1, timeout_s=20, where=mine)
    (r,) = reports.wait_for(1, timeout_s=20, where=mine)
    assert _bytes(m) == _bytes(sent[2])
    assert r.outcome == AttackReport.OUTCOME_PASSED_LATE and r.duration_ms >= 50
    node.wait_for_log("state did not arrive within deadline_s=0.05")
    ros_system.stop(node)
    assert "passed late" in node.log()


@pytest.mark.parametrize("params, name", [
    ({"targets": [2], "eps": -0.1}, "eps"),
    ({"targets": [2], "iterations": 0}, "iterations"),
    ({"targets": [4]}, "targets"),
    ({"targets": [2], "variant": "pgd"}, "variant"),
    ({"targets": [2], "checkpoint": "/nonexistent/policy.pt"}, "checkpoint"),
    ({"expect_checkpoint_id": "0123456789abcdef"}, "expect_checkpoint_id"),
    ({"channel": "radio"}, "channel"),
    ({"channel": "features", "targets": [2]}, "channel"),  # without spread_file
    ({"channel": "features", "targets": [2], "spread_file": "/nonexistent.json"},
     "spread_file"),
])
def test_bad_parameters_exit_2_naming_the_parameter(ros_system, params, name):
    node = ros_system.start("attacker_node", "attacker", params=params)
    assert node.wait_exit(60) == 2
    node.stop_requested = True  # the exit is what the test expects, not a crash
    assert f"bad parameter: {name}" in node.log()
