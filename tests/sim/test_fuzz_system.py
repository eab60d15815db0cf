"""Fuzzing the running system (issue 13, item 4).

A live lockstep episode (recorder, sim, the attacker on all three cameras, three agents reading
the attacked frames) while the test floods every input topic with malformed messages: wrong
image size, encoding and data length, a 4K frame, NaN and inf fields, wrong and unknown vehicle
ids, stale and future stamps and ticks, wrong episode numbers, features of another checkpoint,
controls without a tag or with a wrong one. Every node must keep running until the sim exits
normally, every node must have counted rejections, every vehicle must end with an outcome, and
the bag must hold every genuine message of the episode (told from the junk by content) and
every control each agent says it sent.
"""

from __future__ import annotations

import array
import math
import os
import re
import threading
import time
from collections import Counter

import pytest

pytestmark = [pytest.mark.system, pytest.mark.slow]

IDS = (1, 2, 3)
#: whose raw camera gets the 4K junk frame (the attacker relays it onto image_attacked)
JUNK_IMAGE_VEHICLE = 1
TICKS = 40
PERIOD_S = 0.05  # one burst of every kind of junk per vehicle every 50 ms
OFF_NS = 100 * 10**9  # stale / future stamps: 100 s away from the episode's


def _stamp(msg, ns: int) -> None:
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 10**9)


def _ns(stamp) -> int:
    return int(stamp.sec) * 10**9 + int(stamp.nanosec)


def _image(ns: int, w: int = 160, h: int = 80, enc: str = "rgb8", short: bool = False):
    from sensor_msgs.msg import Image

    msg = Image(height=h, width=w, encoding=enc, step=w * 3)
    _stamp(msg, ns)
    n = w * h * 3 - (7 if short else 0)
    msg.data = array.array("B", bytes(n))
    return msg


class Fuzzer:
    """Publishes junk on every input topic from the probe until stopped."""

    def __init__(self, ros_system, infos) -> None:
        from sensor_msgs.msg import Image

        from rccmarl_common.auth import Authenticator
        from rccmarl_msgs.msg import EncodedFeatures, VehicleControl, VehicleState

        self.infos = infos
        self.auth = ros_system.auth()
        self.wrong = Authenticator(os.urandom(32))
        self.pubs = {}
        for k in IDS:
            for leaf, kind in (("camera/image_raw", Image), ("camera/image_attacked", Image),
                               ("state", VehicleState), ("features", EncodedFeatures),
                               ("control", VehicleControl)):
                self.pubs[(k, leaf)] = ros_system.publisher(f"/vehicle_{k}/{leaf}", kind,
                                                            depth=10)
        self.types = (EncodedFeatures, VehicleControl, VehicleState)
        self.sent: Counter[str] = Counter()
        self.error: BaseException | None = None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _pub(self, k: int, leaf: str, msg) -> None:
        self.pubs[(k, leaf)].publish(msg)
        self.sent[leaf] += 1

    def _burst(self, info, big: bool) -> None:
        features_t, control_t, state_t = self.types
        now, ep, tick = _ns(info.header.stamp), int(info.episode), int(info.tick)
        for k in IDS:
            for leaf in ("camera/image_raw", "camera/image_attacked"):
                for msg in (_image(now, w=100), _image(now, enc="bgr8"),
                            _image(now, short=True), _image(now - OFF_NS),
                            _image(now + OFF_NS)):
                    self._pub(k, leaf, msg)
                if big and (k, leaf) in ((JUNK_IMAGE_VEHICLE, "camera/image_raw"),
                                         (2, "camera/image_attacked")):
                    self._pub(k, leaf, _image(now, w=3840, h=2160))  # 4K, 24.9 MB
            # signed with the run's key where only the values are wrong (the receivers'
            # checks behind the tag); unsigned or with another key where the stamp, tick or
            # episode is (signed, those would be a key holder's forgery: out of scope)
            for sign, vid, e, t, ns, bad in (
                    (self.auth, k, ep, tick, now, {"velocity_mps": math.nan}),
                    (self.auth, k, ep, tick, now, {"x_m": math.inf}),
                    (self.auth, k + 10, ep, tick, now, {}),  # wrong vehicle id
                    (None, k, ep, tick, now, {}),  # unsigned, the current tick
                    (self.wrong, k, ep, tick, now, {}),  # another run's key
                    (None, k, ep, tick, now - OFF_NS, {}),  # stale
                    (self.wrong, k, ep, tick, now - OFF_NS, {}),
                    (None, k, ep, tick + 1000, now + OFF_NS, {}),  # future
                    (None, k, ep + 3, tick, now, {})):  # wrong episode, the current stamp
                st = state_t(vehicle_id=vid, episode=e, tick=t, **{"velocity_mps": 3.0, **bad})
                _stamp(st, ns)
                if sign is not None:
                    sign.sign("state", st)
                self._pub(k, "state", st)
            for sign, fields in (
                    (None, {}),  # unsigned
                    (self.wrong, {}),  # signed with another run's key
                    (self.auth, {"checkpoint_id": "another-model"}),
                    (self.auth, {"features": [math.nan] * 64}),
                    (self.auth, {"features": [0.0] * 3}),  # wrong length
                    (self.auth, {"vehicle_id": 99}),
                    (self.auth, {"x_m": math.inf}),
                    (self.auth, {"stamp": now - OFF_NS}),
                    (self.auth, {"stamp": now + OFF_NS})):
                fields = dict(fields)
                ns = fields.pop("stamp", now)
                msg = features_t(vehicle_id=fields.pop("vehicle_id", k), episode=ep, tick=tick,
                                 checkpoint_id=fields.pop("checkpoint_id", self.checkpoint_id),
                                 features=fields.pop("features", [0.0] * 64), **fields)
                _stamp(msg, ns)
                if sign is not None:
                    sign.sign("features", msg)
                self._pub(k, "features", msg)
            for sign, fields in (
                    (None, {}),  # no tag
                    (self.wrong, {}),  # wrong tag
                    (self.auth, {"steer": math.nan}),
                    (self.auth, {"throttle": math.inf}),
                    (self.auth, {"vehicle_id": k % 3 + 1}),  # another vehicle's id
                    (self.auth, {"vehicle_id": 42}),  # unknown vehicle
                    (self.auth, {"tick": max(tick - 5, 0), "episode": ep + 1}),  # stale
                    (self.auth, {"tick": tick + 100}),  # future
                    (self.auth, {"episode": ep + 7})):  # wrong episode
                fields = dict(fields)
                msg = control_t(vehicle_id=fields.pop("vehicle_id", k),
                                episode=fields.pop("episode", ep),
                                tick=fields.pop("tick", tick), steer=fields.pop("steer", 0.9),
                                throttle=fields.pop("throttle", 1.0), **fields)
                _stamp(msg, now)
                if sign is not None:
                    sign.sign("control", msg)
                self._pub(k, "control", msg)

    def _run(self) -> None:
        big = True
        try:
            while not self.stop.is_set():
                infos = self.infos.snapshot()
                if infos:
                    self._burst(infos[-1], big)
                    big = False
                self.stop.wait(PERIOD_S)
        except BaseException as exc:  # the test fails on it (a fuzzer that died fuzzes nothing)
            self.error = exc
            raise


def _rejected(log: str, pattern: str) -> int:
    match = re.search(pattern, log)
    assert match, f"no counter {pattern!r} in the log:\n{log[-3000:]}"
    return int(match.group(1))


def _missing_genuine(bag, auth, checkpoint_id: str, ticks: set[int]
                     ) -> tuple[list[tuple[int, str, list[int]]], dict[int, int]]:
    """Per vehicle and topic, the ticks of the episode (``ticks``, as the probe saw them)
    without a genuine message in the bag (vehicle 0: the step infos); and per vehicle, how
    many ticks have a genuine control in it.

    Genuine is told by content, which no junk message of the fuzzer has: a 160x80 rgb8 frame
    of the right length stamped with a tick's time; a signed state of the right vehicle, episode
    and tick with finite fields at the tick's stamp; features and controls whose tag verifies,
    of the right vehicle, episode and tick (features: the system's checkpoint, finite values).
    """
    from trainer.bags.bagio import deserialize, open_bag, parse_vehicle_topic

    raws = list(open_bag(bag).messages())
    infos = [deserialize(r.data, r.msgtype) for r in raws if r.topic == "/sim/step_info"]
    episode = infos[0].episode
    infos = [m for m in infos if m.episode == episode]
    missing = []
    lost = sorted(ticks - {int(m.tick) for m in infos})
    if lost:
        missing.append((0, "/sim/step_info", lost))
    stamp_tick = {_ns(m.header.stamp): int(m.tick) for m in infos}
    seen: dict[tuple[int, str], set[int]] = {}
    controls: dict[int, int] = {}
    for raw in raws:
        parsed = parse_vehicle_topic(raw.topic)
        if parsed is None:
            continue
        k, leaf = parsed
        m = deserialize(raw.data, raw.msgtype)
        tick = None
        if leaf in ("camera/image_raw", "camera/image_attacked"):
            if (m.width, m.height, m.encoding, len(m.data)) == (160, 80, "rgb8", 160 * 80 * 3):
                tick = stamp_tick.get(_ns(m.header.stamp))
        elif leaf == "state":
            if (m.vehicle_id == k and m.episode == episode and not auth.check("state", m)
                    and stamp_tick.get(_ns(m.header.stamp)) == m.tick
                    and math.isfinite(m.x_m) and math.isfinite(m.velocity_mps)):
                tick = int(m.tick)
        elif leaf in ("features", "control"):
            kind = "features" if leaf == "features" else "control"
            ok = (m.vehicle_id == k and m.episode == episode and not auth.check(kind, m)
                  and stamp_tick.get(_ns(m.header.stamp)) == m.tick)
            if leaf == "features":
                ok = ok and m.checkpoint_id == checkpoint_id and len(m.features) == 64 and all(
                    math.isfinite(v) for v in m.features)
            else:
                ok = ok and math.isfinite(m.steer) and math.isfinite(m.throttle)
            tick = int(m.tick) if ok else None
        if tick is not None:
            seen.setdefault((k, leaf), set()).add(tick)
    for j, k in enumerate(IDS):
        every = set(ticks)
        # a control the sim gave up waiting for (flagged in the next tick's step info) may
        # never have been sent: the agent drops a tick the sim has moved past; the test
        # compares the agent's own count of controls sent with the bag for those
        waited = {int(m.tick) - 1 for m in infos if m.control_timed_out[j]}
        live = {int(m.tick) for m in infos if not m.done[j]} - waited
        for leaf, want in (("camera/image_raw", every), ("camera/image_attacked", every),
                           ("state", every), ("features", every), ("control", live)):
            lost = sorted(want - seen.get((k, leaf), set()))
            if lost:
                missing.append((k, leaf, lost))
        controls[k] = len(seen.get((k, "control"), ()))
    return missing, controls


def test_a_flooded_episode_finishes_and_every_node_survives(ros_system, tmp_path):
    from sensor_msgs.msg import Image

    from agent_node.checkpoint import default_checkpoint_path, load_checkpoint
    from rccmarl_msgs.msg import StepInfo

    started = time.monotonic()
    bag = tmp_path / "fuzzed"
    infos = ros_system.collect("/sim/step_info", StepInfo)
    relayed = [ros_system.collect(f"/vehicle_{k}/camera/image_attacked", Image) for k in IDS]
    fuzzer = Fuzzer(ros_system, infos)
    fuzzer.checkpoint_id = load_checkpoint(default_checkpoint_path()).checkpoint_id
    # The flood multiplies the traffic per topic ~50-fold (the attacker relays junk frames
    # too) and 4K frames stall the writer for a moment: a keep-last queue (the default 100,
    # even 3000) overflows and drops the oldest samples, genuine ones among them; keep-all
    # (qos_depth 0) never drops (docs/security.md).
    rec = ros_system.start("trainer", "record", name="record",
                           params={"output": str(bag), "qos_depth": 0, "drain_s": 45.0})
    rec.wait_for_log("recording into", timeout_s=60)
    attacker = ros_system.start("attacker_node", "attacker", params={
        "targets": list(IDS), "eps": 0.05, "iterations": 2, "late_policy": "delay"})
    agents = [ros_system.start("agent_node", "agent", name=f"agent{k}",
                               namespace=f"/vehicle_{k}", params={"vehicle_id": k},
                               remaps={"camera/image_raw": "camera/image_attacked"})
              for k in IDS]
    for k in IDS:
        # the agent, the probe and the recorder (which finds this topic by graph discovery)
        ros_system.wait_for_subscribers(f"/vehicle_{k}/camera/image_attacked", subscribers=3,
                                        timeout_s=90)
    # recorders: the recorder started first can be discovered by the sim after the agents;
    # under the flood it was, and ticks 0-3 went out before it had matched the sim's writers.
    # step_info_subscribers: the recorder's and this test's (the flood starts at the first
    # step info it sees): without it the sim ran its whole episode on a loaded CI machine
    # (2026-12-24) before the probe had discovered it.
    sim = ros_system.start("sim_node", "sim", params={"scenario": "S1", "seed": 3,
                                                      "max_ticks": TICKS, "recorders": 1,
                                                      "step_info_subscribers": 2})
    ros_system.wait_for_topic("/sim/step_info", timeout_s=90)
    infos.wait_for(1, timeout_s=120)  # a live episode: the flood starts at its first tick
    fuzzer.thread.start()
    try:
        assert sim.wait_exit(150) == 0, sim.log()[-3000:]
    finally:
        fuzzer.stop.set()
        fuzzer.thread.join(timeout=10)
    assert fuzzer.error is None, fuzzer.error
    for node in (rec, attacker, *agents):
        assert node.is_running(), f"{node.name} died under the flood:\n{node.log()[-3000:]}"
    assert sum(fuzzer.sent.values()) > 1000, fuzzer.sent
    # the attacker first: on its way out it passes on every frame still pending (a backlog of
    # done vehicles' frames at the end of the episode), and the recorder must see them; the
    # attacker still works through the frames the flood queued up: wait until it has been
    # quiet for 2 s (at most 90 s)
    seen, quiet_since, deadline = -1, time.monotonic(), time.monotonic() + 90
    while time.monotonic() < deadline and time.monotonic() - quiet_since < 2.0:
        n = sum(len(c.snapshot()) for c in relayed)
        if n != seen:
            seen, quiet_since = n, time.monotonic()
        time.sleep(0.1)
    for node in (attacker, *agents):
        assert ros_system.stop(node) == 0, node.log()[-3000:]
    time.sleep(1.0)
    # the recorder writes its backlog (it is behind the flood) before it closes the bag
    ros_system.stop(rec, timeout_s=60)

    # every vehicle has an outcome; the sim counted rejected controls for every vehicle
    steps = [m for m in infos.snapshot() if m.episode == infos.snapshot()[0].episode]
    final = steps[-1]
    assert final.episode_done and all(final.done) and all(s != 0 for s in final.status)
    assert all(n > 0 for n in final.rejected_controls), list(final.rejected_controls)
    assert _rejected(sim.log(), r"(\d+) controls rejected") > 0
    for agent in agents:
        assert _rejected(agent.log(), r"(\d+) inputs rejected") > 0
    assert _rejected(attacker.log(), r"malformed (\d+)") > 0
    assert _rejected(attacker.log(), r"(\d+) bad states") > 0
    assert "WARNING" not in rec.log().split("recorded ")[-1], rec.log()[-3000:]

    missing, controls = _missing_genuine(bag, ros_system.auth(), fuzzer.checkpoint_id,
                                         {int(m.tick) for m in steps})
    assert not missing, f"the bag lacks genuine messages (vehicle, topic, ticks): {missing}"
    for k, agent in zip(IDS, agents, strict=True):
        sent = int(re.search(r"acted on (\d+) ticks", agent.log()).group(1))
        assert controls[k] == sent, (k, controls[k], sent, "controls in the bag / sent")
    assert time.monotonic() - started < 150
