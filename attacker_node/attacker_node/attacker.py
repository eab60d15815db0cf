"""``ros2 run attacker_node attacker``: white-box BIM on the agents' camera frames (paper 3.3).

    ros2 run attacker_node attacker --ros-args -p targets:=[2] -p eps:=0.1 -p iterations:=20 \\
        [-p variant:=paper|projected] [-p loss:=intent|eq7|kl] [-p checkpoint:=PATH] \\
        [-p expect_checkpoint_id:=ID] [-p num_agents:=3] [-p shadow:=false] \\
        [-p deadline_s:=0.08] [-p late_policy:=delay|pass]

A man in the middle at the topic level (docs/attacks.md): for every vehicle k in
1..num_agents it reads ``/vehicle_k/camera/image_raw`` and ``/vehicle_k/state`` and publishes
``/vehicle_k/camera/image_attacked``, which agents read when started with
``-r camera/image_raw:=camera/image_attacked``. Untargeted vehicles' frames are republished
unchanged (the same message: byte-identical), so the five paper conditions differ only in
``targets``. Targeted frames of one tick are attacked in one batched
:func:`attacker_node.bim.bim_attack` call, on a worker thread, so the executor keeps relaying
and can pass a frame on clean at its deadline (``late_policy:=pass``). With ``shadow:=true``
adversarial frames go to ``/vehicle_k/camera/image_adversarial`` only (for training: agents
keep the clean topic). One ``rccmarl_msgs/AttackReport`` per targeted frame goes to
``/attacker/report``. The decisions are made by :class:`attacker_node.runner.AttackBook`;
this file only moves messages and runs the worker. With ``-p channel:=features`` the node
sits in the middle of the agents' V2V features instead (:mod:`attacker_node.feature_relay`).
"""

from __future__ import annotations

import math
import queue
import threading
import time
import traceback
from typing import Any

from rclpy.node import Node
from sensor_msgs.msg import Image

from agent_node.checkpoint import CheckpointError
from agent_node.convert import (
    ConversionError,
    fill_image_msg,
    image_from_msg,
    numeric_from_state,
    stamp_key,
)
from attacker_node.errors import AttackError
from attacker_node.feature_relay import FeatureRelay
from attacker_node.runner import (
    AttackBook,
    AttackEngine,
    AttackerConfig,
    AttackJob,
    Emit,
    StateInfo,
)
from rccmarl_common import contract as wire
from rccmarl_common.node_util import (
    bad_parameter,
    declare_config,
    drain,
    entry_point,
    spin_once,
)
from rccmarl_common.ros_qos import QOS, READER_QOS, RELAY_QOS  # the sim's and agents' QoS
from rccmarl_common.throttle import KindThrottle
from rccmarl_msgs.msg import AttackReport, EncodedFeatures, VehicleState

NAN = math.nan


#: period of the pump timer (deadlines, launches); every arrival pumps too. 10 ms is an
#: eighth of the default 80 ms deadline, and leaves the CPU (and the GIL) to the BIM worker
PUMP_PERIOD_S = 0.01


class AttackerNode(Node):
    """Thin shell around :class:`AttackEngine` (worker thread) and :class:`AttackBook`."""

    def __init__(self) -> None:
        super().__init__("attacker")
        self.config = declare_config(self, AttackerConfig, errors=(AttackError,))
        self._warn_throttle = KindThrottle(period_s=1.0)  # each kind of problem told, repeats 1/s
        cfg = self.config
        with bad_parameter(AttackError), bad_parameter(CheckpointError, prefix="checkpoint: "):
            self.engine = AttackEngine(cfg)
        self.book = AttackBook(cfg)
        self.features: FeatureRelay | None = None
        self.worker: threading.Thread | None = None
        self.reports = 0
        if cfg.channel == "features":  # the V2V channel: attacker_node.feature_relay
            with bad_parameter(AttackError):
                self.features = FeatureRelay(self, cfg, self.engine.model,
                                             self.engine.checkpoint_id)
            return
        self.attack_cfg = cfg.attack_config()
        self.height, self.width = self.engine.image_shape
        self.foreign_ids: set[tuple[int, str]] = set()

        # the checkpoint is loaded and the attack warmed up before any output publisher exists:
        # the graph showing them means ready (rccmarl_common.processes, "Readiness")
        warm = "no attack: pure relay"
        if cfg.targets:
            warm = f"warm-up attack {self.engine.warm_up():.1f} ms"
        out_topic = wire.LEAF_ADV_IMAGE if cfg.shadow else wire.LEAF_ATTACKED_IMAGE
        # the relay passes on whatever comes in, junk included: a deep writer history keeps a
        # slow reader (a recorder writing a 4K junk frame) from losing genuine frames to a flood
        self.image_pubs = {k: self.create_publisher(Image, wire.vehicle_topic(k, out_topic),
                                                    RELAY_QOS)
                           for k in cfg.vehicle_ids}
        self.report_pub = self.create_publisher(AttackReport, wire.TOPIC_ATTACK_REPORT, QOS)
        # camera subscriptions come later (see AttackerConfig.output_wait_s)
        self.cameras_subscribed = False
        self.output_deadline = time.monotonic() + cfg.output_wait_s
        self.camera_timer = self.create_timer(0.02, self.subscribe_cameras)
        for k in cfg.vehicle_ids:
            if cfg.targets:
                self.create_subscription(VehicleState, wire.vehicle_topic(k, wire.LEAF_STATE),
                                         lambda msg, k=k: self.on_state(k, msg), READER_QOS)
            self.create_subscription(EncodedFeatures, wire.vehicle_topic(k, wire.LEAF_FEATURES),
                                     lambda msg, k=k: self.on_features(k, msg), READER_QOS)

        # attacks run on one worker thread; results come back through a guard condition, so
        # publishing and the book are only touched by the executor thread
        self.jobs: queue.Queue[AttackJob | None] = queue.Queue()
        self.results: queue.Queue[tuple[int, list[Any], float, str]] = queue.Queue()
        self.result_guard = self.create_guard_condition(self.on_results)
        if cfg.targets:
            self.worker = threading.Thread(target=self._work, name="bim", daemon=True)
            self.worker.start()
            self.create_timer(PUMP_PERIOD_S, self.pump)
        where = "adversarial (shadow)" if cfg.shadow else "attacked"
        self.get_logger().info(
            f"targets {list(cfg.targets) or 'none'} of vehicles 1..{cfg.num_agents}: "
            f"{cfg.variant} BIM, loss {cfg.loss}, eps {cfg.eps:g}, iterations "
            f"{cfg.iterations}, step {self.attack_cfg.resolved_step_size():g}; checkpoint "
            f"{self.engine.checkpoint_id} ({self.engine.loaded.method}); out: "
            f"/vehicle_k/{out_topic} [{where}]; deadline {cfg.deadline_s:g} s, late policy "
            f"{cfg.late_policy}; {warm}")

    def subscribe_cameras(self) -> None:
        """Subscribe to the raw cameras once every output topic has its reader (or timeout)."""
        if self.cameras_subscribed:
            return
        waiting = [k for k, pub in self.image_pubs.items() if pub.get_subscription_count() < 1]
        if waiting and not self.config.shadow and time.monotonic() < self.output_deadline:
            return
        if waiting and not self.config.shadow:
            self.get_logger().warning(
                f"no reader on the output topic of vehicle(s) {waiting} after "
                f"{self.config.output_wait_s:g} s; relaying anyway")
        for k in self.config.vehicle_ids:
            self.create_subscription(Image, wire.vehicle_topic(k, wire.LEAF_IMAGE),
                                     lambda msg, k=k: self.on_image(k, msg), READER_QOS)
        self.cameras_subscribed = True
        self.camera_timer.cancel()
        self.get_logger().info("relaying the camera topics")

    # --- inputs --------------------------------------------------------------------------
    def on_image(self, vehicle_id: int, msg: Image) -> None:
        """A clean frame: relay it (untargeted) or keep it for the tick's attack."""
        now = time.monotonic()
        key = stamp_key(msg.header.stamp)
        image, error = None, ""
        if self.config.targets:  # without targets nothing is decoded: a pure relay
            try:
                image = image_from_msg(msg, self.height, self.width)
            except ConversionError as exc:
                error = str(exc)
        self.execute(self.book.add_frame(vehicle_id, key, msg, image, error, now))
        self.pump()

    def on_state(self, vehicle_id: int, msg: VehicleState) -> None:
        """A state: the numeric features (and position, done) of its tick."""
        now = time.monotonic()
        if int(msg.vehicle_id) != vehicle_id:
            self.book.counters["bad_states"] += 1
            self.get_logger().warning(
                f"state on {wire.vehicle_topic(vehicle_id, wire.LEAF_STATE)} names vehicle "
                f"{msg.vehicle_id}; ignored ({self.book.counters['bad_states']} bad states so "
                "far)",
                throttle_duration_sec=1.0)
            return
        try:
            numeric, error = numeric_from_state(msg), ""
        except ConversionError as exc:
            numeric, error = None, str(exc)
        info = StateInfo(numeric, (float(msg.x_m), float(msg.y_m)), bool(msg.done),
                         int(msg.episode), int(msg.tick), error)
        self.execute(self.book.add_state(vehicle_id, stamp_key(msg.header.stamp), info, now))
        self.pump()

    def on_features(self, vehicle_id: int, msg: EncodedFeatures) -> None:
        """Agents' features: only checked for the checkpoint the agents run."""
        cid = str(msg.checkpoint_id)
        if cid and cid != self.engine.checkpoint_id and (vehicle_id, cid) not in self.foreign_ids:
            self.foreign_ids.add((vehicle_id, cid))
            self.get_logger().error(
                f"vehicle {vehicle_id} runs checkpoint {cid}, the attacker attacks "
                f"{self.engine.checkpoint_id}: the white-box gradient is wrong for it; start "
                "the attacker with the agents' checkpoint (logged once per vehicle and id)")

    # --- the book and the worker ---------------------------------------------------------
    def pump(self) -> None:
        """Deadlines, supersession and launches (after every arrival, and on a timer)."""
        jobs, emits = self.book.poll(time.monotonic())
        self.execute(emits)
        for job in jobs:
            if job.missing:
                text = (f"attacking vehicle(s) {list(job.targets)} without the input of "
                        f"vehicle(s) {list(job.missing)} after gather_s={self.config.gather_s:g}"
                        " s (masked as neighbours): not the lockstep attack")
                if self._warn_throttle.allow(text, time.monotonic()):
                    self.get_logger().warning(
                        f"{text} ({self.book.counters['incomplete']} such attacks so far)")
            self.jobs.put(job)

    def _work(self) -> None:
        while True:
            job = self.jobs.get()
            if job is None:
                return
            start = time.perf_counter()
            try:
                results = self.engine.attack_tick(list(job.targets), job.vehicles, job.key)
                error = ""
            except Exception as exc:  # a bug must not stop the relay: pass the frames clean
                results, error = [], f"{type(exc).__name__}: {exc}"
                self.get_logger().error(f"attack of job {job.job_id} failed:\n"
                                        + traceback.format_exc())
            self.results.put((job.job_id, results, (time.perf_counter() - start) * 1e3, error))
            self.result_guard.trigger()

    def on_results(self) -> None:
        """Guard condition: publish finished attacks (executor thread)."""
        self._drain_results()
        self.pump()

    def _drain_results(self) -> None:
        while True:
            try:
                job_id, results, duration_ms, error = self.results.get_nowait()
            except queue.Empty:
                break
            now = time.monotonic()
            if error:
                self.execute(self.book.failed(job_id, error, now))
            else:
                self.execute(self.book.complete(job_id, results, duration_ms, now))

    # --- outputs -------------------------------------------------------------------------
    def execute(self, emits: list[Emit]) -> None:
        """Publish what the book decided, in order, and log its warnings."""
        for e in emits:
            if e.warning and self._warn_throttle.allow(e.warning, time.monotonic()):
                self.get_logger().warning(f"{e.warning} ({self._counts()})")
            if e.publish:
                if e.image is None:
                    self.image_pubs[e.vehicle_id].publish(e.msg)  # unchanged, same bytes
                else:
                    out = Image()
                    out.header = e.msg.header
                    fill_image_msg(out, e.image)
                    self.image_pubs[e.vehicle_id].publish(out)
            if e.report is not None:
                self.report_pub.publish(self._report(e))

    def _report(self, e: Emit) -> AttackReport:
        cfg, r = self.config, e.report
        assert r is not None
        msg = AttackReport()
        msg.header = e.msg.header
        msg.vehicle_id, msg.episode, msg.tick = r.vehicle_id, r.episode, r.tick
        msg.variant, msg.loss, msg.eps = cfg.variant, cfg.loss, float(cfg.eps)
        msg.step_size = float(self.attack_cfg.resolved_step_size())
        msg.iterations = int(cfg.iterations)
        a = r.attack
        if a is None:  # passed on clean: nothing was added, nothing was evaluated
            msg.linf = msg.l2 = 0.0
            msg.loss_before = msg.loss_after = NAN
            msg.steer_clean = msg.steer_attacked = NAN
            msg.throttle_clean = msg.throttle_attacked = NAN
        else:
            msg.linf, msg.l2 = a.linf, a.l2
            msg.loss_before, msg.loss_after = a.loss_before, a.loss_after
            msg.steer_clean, msg.steer_attacked = a.steer_clean, a.steer_attacked
            msg.throttle_clean, msg.throttle_attacked = a.throttle_clean, a.throttle_attacked
            msg.iterations, msg.step_size = a.iterations, a.step_size
        msg.duration_ms = float(r.duration_ms)
        msg.outcome = int(r.outcome)
        msg.shadow = bool(cfg.shadow)
        self.reports += 1
        return msg

    def _counts(self) -> str:
        c = self.book.counters
        return (f"frames {c['frames']}: attacked {c['attacked']}, delayed {c['delayed']}, "
                f"passed late {c['passed_late']}, malformed {c['passed_malformed']}, "
                f"done {c['passed_done']}, untargeted {c['passed_untargeted']}")

    def drain(self) -> int:
        """After a stop request: relay and attack what already arrived (``drain_s``)."""
        features = self.features
        progress = ((lambda: self.book.counters["frames"] + self.reports) if features is None
                    else features.messages)
        handled = drain(lambda: spin_once(self, 0.05), progress,
                        self.config.drain_s)
        if handled:
            self.get_logger().info(f"handled {handled} frames and results that had arrived "
                                   "before the stop")
        return handled

    def close(self) -> None:
        """Stop the worker, pass on what is still pending, log the counters."""
        if self.features is not None:
            self.get_logger().info(f"stopping: {self.features.close()}")
            return
        if self.worker is not None:
            self.jobs.put(None)
            self.worker.join(timeout=5.0)
        try:
            self._drain_results()  # attacks that finished before the worker stopped
            self.execute(self.book.flush(time.monotonic()))
        except Exception as exc:  # the context may be gone already at shutdown
            self.get_logger().warning(f"could not pass on pending frames: {exc}")
        c = self.book.counters
        self.get_logger().info(
            f"stopping: {self._counts()}; {c['late']} past the deadline, "
            f"{c['discarded_results']} attack results discarded, {c['duplicates']} duplicate "
            f"frames or states, {c['bad_states']} bad states, {c['attack_errors']} failed "
            f"attacks, {c['incomplete']} attacked without every input of the tick, "
            f"{self.reports} reports, "
            f"{len(self.foreign_ids)} foreign checkpoint ids seen")


#: Entry point of ``ros2 run attacker_node attacker`` (soft stop: run() then calls drain()).
main = entry_point(AttackerNode, soft_stop=True)


if __name__ == "__main__":
    raise SystemExit(main())
