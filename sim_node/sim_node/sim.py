"""``ros2 run sim_node sim``: the pybullet intersection simulator as a ROS 2 node.

    ros2 run sim_node sim --ros-args -p scenario:=S1 -p seed:=0 -p mode:=lockstep \\
        [-p episodes:=1] [-p control_timeout_s:=2.0] [-p max_ticks:=300]

Per tick it publishes ``/clock``, then for each agent vehicle k ``/vehicle_k/camera/image_raw``
(sensor_msgs/Image rgb8 160x80) and ``/vehicle_k/state``, then ``/sim/traffic`` (S2's autopilot
vehicles: ids, poses, speeds) and ``/sim/step_info``. In lockstep
mode it then waits for ``/vehicle_k/control`` of that tick from every live vehicle; after
``control_timeout_s`` a vehicle without one brakes, the wait is logged and flagged in the next
step info, so a crashed agent never deadlocks the simulator. In realtime mode it steps at
``rate_hz`` with the latest command of each vehicle. A control with NaN or out-of-range values
or of an unknown vehicle is rejected with a log line. ``/sim/reset_episode`` starts a new
episode (scenario, seed). At the end of each episode it logs each agent's outcome, return and
risk. A vehicle silent for ``control_miss_limit`` ticks is braked and no longer waited for
(unresponsive, in StepInfo) until heard from again; controls without a valid HMAC tag are
rejected, and writers that are not the system's own on the vehicles' topics are reported
(docs/security.md). Before tick 0 it waits for any recorder to be ready. All simulation is done
by :mod:`sim_node.core`; this file only moves messages.
"""

from __future__ import annotations

import time
from typing import Any

from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image

from rccmarl_common import contract as wire
from rccmarl_common.auth import Authenticator, AuthError
from rccmarl_common.graph import controller_nodes, node_keys
from rccmarl_common.node_util import (
    Deadline,
    Throttle,
    bad_parameter,
    declare_config,
    entry_point,
    spin_once,
)
from rccmarl_common.ros_qos import QOS, READER_QOS
from rccmarl_common.writers import WriterWatch, new_strangers
from rccmarl_msgs.msg import StepInfo, TrafficState, VehicleControl, VehicleState
from rccmarl_msgs.srv import ResetEpisode
from sim_node.convert import (
    command_from_msg,
    image_msg,
    stamp_of,
    state_msg,
    step_info_msg,
    traffic_msg,
)
from sim_node.core.config import SCENARIOS
from sim_node.core.env import IntersectionEnv, Status
from sim_node.core.errors import SimError
from sim_node.gate import ControlGate, EpisodeSummary, SimNodeConfig, TickOutcome

#: ticks between camera frames of a vehicle the sim marked unresponsive (see publish_tick)
UNRESPONSIVE_FRAME_EVERY = 20


#: lockstep: period of the timer that polls, before tick 0 only, whether every agent, reader
#: and recorder is there (the graph has no event rclpy could wait on); once the episodes run it
#: is cancelled: a control's arrival steps the sim, and the tick's time limit is a Deadline
LOCKSTEP_POLL_PERIOD_S = 0.1


class SimNode(Node):
    """Thin shell around :class:`IntersectionEnv` and :class:`ControlGate`."""

    def __init__(self) -> None:
        super().__init__("sim")
        self.config = declare_config(self, SimNodeConfig)
        cfg = self.config
        # the key first: a missing key file is refused before the world is built
        with bad_parameter(AuthError):
            self.auth = Authenticator.from_parameters(cfg.authenticate, cfg.auth_key_file)
        with bad_parameter(SimError):
            self.env = IntersectionEnv(cfg.sim_config())
        self.agent_ids = tuple(self.env.agent_ids)
        self.gate = ControlGate(self.agent_ids, cfg.control_miss_limit)
        self.watch = WriterWatch(cfg.trusted_writers)
        # guarded topics per vehicle: nobody but the system's own nodes may write them
        self.guarded = {k: [wire.vehicle_topic(k, leaf) for leaf in
                            (wire.LEAF_CONTROL, wire.LEAF_FEATURES, wire.LEAF_IMAGE,
                             wire.LEAF_ATTACKED_IMAGE)]
                        for k in self.agent_ids}
        self.rejected_by: dict[int, int] = {k: 0 for k in self.agent_ids}
        self.neigh_flags: dict[int, bool] = {}  # neighbours_timed_out of the tick's controls
        self.unresponsive_last: list[bool] = [False] * len(self.agent_ids)
        self.neigh_last: list[bool] = [False] * len(self.agent_ids)
        self.latest: dict[int, Any] = {}  # realtime: latest command per vehicle
        self.image_pubs = {k: self.create_publisher(Image, wire.vehicle_topic(k, wire.LEAF_IMAGE),
                                                    QOS)
                           for k in self.agent_ids}
        self.state_pubs = {k: self.create_publisher(VehicleState,
                                                    wire.vehicle_topic(k, wire.LEAF_STATE), QOS)
                           for k in self.agent_ids}
        for k in self.agent_ids:
            self.create_subscription(VehicleControl, wire.vehicle_topic(k, wire.LEAF_CONTROL),
                                     lambda msg, k=k: self.on_control(k, msg), READER_QOS)
        self.info_pub = self.create_publisher(StepInfo, wire.TOPIC_STEP_INFO, QOS)
        self.traffic_pub = self.create_publisher(TrafficState, wire.TOPIC_TRAFFIC, QOS)
        self.clock_pub = self.create_publisher(Clock, wire.TOPIC_CLOCK, QOS)
        self.create_service(ResetEpisode, wire.SERVICE_RESET_EPISODE, self.on_reset)

        self.episodes_done = 0
        self.next_seed = cfg.seed
        self.next_scenario = cfg.scenario
        self.summary: EpisodeSummary | None = None
        self.rejected = 0
        self.log_throttle = Throttle(1.0)
        self.timed_out_last: list[bool] = [False] * len(self.agent_ids)
        self.started = False
        self.finished = False
        self.exit_requested = False
        self.ready_at: float | None = None
        self._obs: dict[int, Any] = {}
        self.start_deadline = time.monotonic() + cfg.start_timeout_s
        self.tick_wall: list[float] = []
        # lockstep steps when the last control arrives (on_control), or when the tick's time
        # limit fires (tick_deadline); the timer polls the start only (LOCKSTEP_POLL_PERIOD_S)
        period = 1.0 / cfg.rate_hz if cfg.mode == "realtime" else LOCKSTEP_POLL_PERIOD_S
        self.poll_timer = self.create_timer(period, self.on_timer)
        self.tick_deadline = Deadline(self, self.on_tick_deadline)
        self.get_logger().info(
            f"{cfg.scenario} {cfg.mode}, seed {cfg.seed}, "
            f"{cfg.episodes or 'unlimited'} episode(s); waiting for agents' controls")

    # --- episodes --------------------------------------------------------------------------
    def start_episode(self) -> None:
        """Reset the core with the next seed/scenario and publish tick 0."""
        seed, scenario = self.next_seed, self.next_scenario
        self.next_seed += 1
        self._obs = self.env.reset(seed=seed, scenario=scenario)
        self.latest.clear()  # realtime: a command of the last episode must not drive this one
        self.summary = EpisodeSummary(self.agent_ids)
        self.timed_out_last = [False] * len(self.agent_ids)
        self.unresponsive_last = [False] * len(self.agent_ids)
        self.neigh_last = [False] * len(self.agent_ids)
        self.rejected_by = {k: 0 for k in self.agent_ids}
        self.gate.reset()
        info = self.env.last_info
        assert info is not None
        self.summary.add(info)
        self.get_logger().info(
            f"episode {self.env.episode}: {scenario} geometry {info.geometry} seed {seed}")
        self.publish_tick()

    def end_episode(self) -> None:
        """Log the summary; start the next episode or finish."""
        assert self.summary is not None
        s = self.summary
        lines = [f"episode {self.env.episode} finished after {s.ticks} ticks "
                 f"(team return {sum(s.returns.values()):.2f}, team risk {s.team_risk:.2f}, "
                 f"{s.timeouts} control timeouts)"]
        for vid in self.agent_ids:
            lines.append(f"  vehicle {vid}: outcome {Status(s.statuses[vid]).name:<17} "
                         f"return {s.returns[vid]:8.2f}  risk {s.risks[vid]:7.2f}")
        self.get_logger().info("\n".join(lines))
        self.episodes_done += 1
        if self.config.episodes and self.episodes_done >= self.config.episodes:
            self.finished = True
            ticks = len(self.tick_wall)
            if ticks > 1:
                rate = (ticks - 1) / (self.tick_wall[-1] - self.tick_wall[0])
                self.get_logger().info(f"ran {ticks} ticks at {rate:.1f} ticks/s wall time")
            if self.config.exit_when_done:
                self.get_logger().info("all episodes done, exiting")
                self.exit_requested = True
            return
        self.start_episode()

    # --- ticks -----------------------------------------------------------------------------
    def publish_tick(self) -> None:
        """Publish the current tick's clock, frames, states and step info; open the gate."""
        env = self.env
        sec, nsec = stamp_of(env.sim_time_s)
        clock = Clock()
        clock.clock.sec, clock.clock.nanosec = sec, nsec
        self.clock_pub.publish(clock)
        obs = self._obs
        for i, vid in enumerate(self.agent_ids):
            o = obs[vid]
            # An unresponsive vehicle's camera goes out only every UNRESPONSIVE_FRAME_EVERY
            # ticks (enough for a restarted agent to act and be heard again): Fast DDS keeps a
            # sample in the sim's 512 KiB shared-memory segment until every reader took it, and
            # a hung or killed agent's reader never does, so ~14 of its frames filled the
            # segment and then no agent got any camera frame (docs/architecture.md).
            # (lockstep only: in realtime mode the sim does not wait for answers anyway)
            thin = self.config.mode == "lockstep" and self.unresponsive_last[i]
            if not thin or env.tick % UNRESPONSIVE_FRAME_EVERY == 0:
                self.image_pubs[vid].publish(image_msg(o, sec, nsec))
            state = state_msg(o, env.episode, env.tick, sec, nsec)
            self.auth.sign("state", state)
            self.state_pubs[vid].publish(state)
        self.traffic_pub.publish(traffic_msg(env.traffic(), env.episode, env.tick, sec, nsec))
        info = env.last_info
        assert info is not None
        foreign = self.check_writers()
        self.info_pub.publish(step_info_msg(
            info, self.timed_out_last, sec, nsec, unresponsive=self.unresponsive_last,
            neighbours_timed_out=self.neigh_last, foreign_writers=foreign,
            rejected_controls=[self.rejected_by[k] for k in self.agent_ids]))
        self.tick_wall.append(time.monotonic())
        live = {vid for vid in self.agent_ids if not obs[vid].done}
        self.neigh_flags = {}
        self.gate.open(env.episode, env.tick, live, time.monotonic(),
                       self.config.control_timeout_s)
        if self.config.mode == "lockstep" and self.gate.is_open:
            self.tick_deadline.arm(self.gate.deadline_s)

    def check_writers(self) -> list[int]:
        """Strangers on each vehicle's guarded topics, from the graph (checked every tick)."""
        counts = []
        for vid in self.agent_ids:
            for topic in self.guarded[vid]:
                for w in new_strangers(self, self.watch, topic, vid):
                    self.get_logger().error(
                        f"foreign writer on {topic}: node {w.node} (gid {w.gid[:24]}) is not "
                        f"one of {list(self.config.trusted_writers)}; "
                        + ("its unsigned or forged messages are rejected"
                           if self.auth.enabled else
                           "authentication is off: it may drive the vehicle"))
            counts.append(self.watch.count(self.guarded[vid]))
        return counts

    def close_tick(self) -> None:
        """Lockstep: the tick is complete or expired; log who was lost or back, then step."""
        self.tick_deadline.disarm()
        outcome: TickOutcome = self.gate.take()
        for vid in self.gate.recovered:
            self.get_logger().info(f"vehicle {vid} answers again: it is waited for again")
        self.gate.recovered.clear()
        if outcome.timed_out:
            self.get_logger().warning(
                f"tick {self.gate.tick}: no control from vehicle(s) {outcome.timed_out} "
                f"within {self.config.control_timeout_s:.2f} s; they brake")
        for vid in outcome.lost:
            self.get_logger().error(
                f"vehicle {vid} is unresponsive: no control for {self.config.control_miss_limit}"
                " ticks in a row; it brakes and is not waited for until it is heard from again")
        self.unresponsive_last = [vid in self.gate.unresponsive or vid in outcome.unresponsive
                                  for vid in self.agent_ids]
        self.neigh_last = [self.neigh_flags.get(vid, False) for vid in self.agent_ids]
        self.advance(outcome.commands, outcome.timed_out)

    def advance(self, commands: dict[int, Any], timed_out: list[int]) -> None:
        """Step the core with the commands, then publish the new tick (or end the episode)."""
        result = self.env.step(commands)
        self._obs = result.observations
        self.timed_out_last = [vid in timed_out for vid in self.agent_ids]
        assert self.summary is not None
        self.summary.add(result.info, len(timed_out))
        if result.info.episode_done:
            # publish the final tick too: recorders and agents see every outcome
            self.publish_tick()
            self.gate.take()
            self.gate.recovered.clear()
            self.end_episode()
        else:
            self.publish_tick()

    def on_control(self, topic_vehicle: int, msg: VehicleControl) -> None:
        """A vehicle's control: check it, hand it to the gate; step when the tick is complete."""
        reason = ""
        if msg.vehicle_id != topic_vehicle:
            topic = wire.vehicle_topic(topic_vehicle, wire.LEAF_CONTROL)
            reason = f"control on {topic} names unknown vehicle id {msg.vehicle_id}"
        else:
            try:
                command = command_from_msg(msg)
            except SimError as exc:
                reason = f"control of vehicle {topic_vehicle} rejected: {exc}"
        if not reason:
            why = self.auth.check("control", msg)
            if why:
                reason = (f"control on {wire.vehicle_topic(topic_vehicle, wire.LEAF_CONTROL)} "
                          f"rejected: {why}")
        if not reason:
            if self.config.mode == "realtime":
                self.latest[topic_vehicle] = command
                return
            reason = self.gate.offer(topic_vehicle, msg.episode, msg.tick, command)
            if not reason and (msg.episode, msg.tick) == (self.gate.episode, self.gate.tick):
                self.neigh_flags[topic_vehicle] = bool(msg.neighbours_timed_out)
        if reason:
            self.rejected += 1
            if topic_vehicle in self.rejected_by:
                self.rejected_by[topic_vehicle] += 1
            if self.log_throttle.allow(reason, time.monotonic()):
                self.get_logger().warning(f"{reason} (rejected so far: {self.rejected})")
            return
        if self.started and self.gate.is_open and self.gate.complete():
            self.close_tick()

    def on_timer(self) -> None:
        """Start when the agents are there; realtime stepping."""
        if self.finished:
            return
        if not self.started:
            now = time.monotonic()
            if self.ready_at is None:
                if self.may_start():
                    self.ready_at = now + self.config.settle_s
                elif now >= self.start_deadline:
                    self.get_logger().warning(
                        f"not every agent (or reader, recorder) is ready after "
                        f"{self.config.start_timeout_s:.0f} s; starting anyway (missing "
                        "vehicles brake)")
                    self._start()
                    return
                else:
                    return
            if now < self.ready_at:
                return
            # checked again after settle_s: an endpoint discovered meanwhile (a recorder
            # started before the sim but discovered after the agents) must be ready too
            if not self.may_start():
                self.get_logger().info("a reader or recorder discovered while settling is not "
                                       "ready yet: waiting again")
                self.ready_at = None
                return
            self._start()
            return
        if self.config.mode == "realtime":
            commands = {vid: c for vid, c in self.latest.items() if self.env.is_live(vid)}
            missing = [vid for vid in self.gate.waiting_for if vid not in self.latest]
            self.gate.take()
            self.advance(commands, missing)

    def _start(self) -> None:
        """Tick 0. In lockstep the start poll ends here: arrivals and deadlines drive the rest."""
        self.started = True
        if self.config.mode == "lockstep":
            self.poll_timer.cancel()
        self.start_episode()

    def on_tick_deadline(self) -> None:
        """Lockstep: the tick's time limit: step without the missing controls."""
        if self.finished or not self.gate.is_open:
            return
        if self.gate.complete() or self.gate.expired(time.monotonic()):
            self.close_tick()
        else:  # the timer fired a little early: wait out the rest
            self.tick_deadline.arm(self.gate.deadline_s)

    def may_start(self) -> bool:
        """Every agent is up and every reader and recorder of tick 0 is ready.

        Every agent is up: a node that publishes the vehicle's control reads its state,
        matched with our writer, and (unless told otherwise) a camera subscription, the
        agent's or the attacker's, is matched (else tick 0 is lost). Any other reader of the
        state does not count: a recorder started first reads every state topic, and tick 0
        went out before the agents subscribed (under load the recorder's marker can be seen
        after its readers)."""
        cams = self.config.wait_for_cameras
        recorders = self.recorder_nodes() if cams else set()
        ready = all(self.controller_reads_state(k)
                    and (not cams or self.camera_readers(k, recorders) > 0)
                    for k in self.agent_ids)
        ready = ready and (self.info_pub.get_subscription_count()
                           >= self.config.step_info_subscribers)
        return ready and self.recorders_ready() and self.own_publishers_matched()

    def recorders_ready(self) -> bool:
        """No recorder in the graph is still matching the publishers it must record, and at
        least ``recorders`` of them are ready."""
        pending = self.count_subscribers(wire.RECORDER_PENDING)
        ready = self.count_subscribers(wire.RECORDER_READY)
        if pending:
            self.get_logger().info(
                f"waiting for {pending} recorder(s) to match every publisher ({ready} ready)",
                throttle_duration_sec=2.0)
        elif ready < self.config.recorders:
            self.get_logger().info(
                f"waiting for recorders: {ready} ready, {self.config.recorders} expected "
                "(recorders parameter)", throttle_duration_sec=2.0)
        return not pending and ready >= self.config.recorders

    def recorder_nodes(self) -> set[tuple[str, str]]:
        """(namespace, name) of every recorder in the graph (by its marker subscription)."""
        return {key for topic in (wire.RECORDER_PENDING, wire.RECORDER_READY)
                for key in node_keys(self.get_subscriptions_info_by_topic(topic))}

    def controller_reads_state(self, vid: int) -> bool:
        """A node publishing vehicle ``vid``'s control (its agent, a driver) subscribes to its
        state, and our state writer has matched a reader."""
        return (bool(controller_nodes(self, vid))
                and self.state_pubs[vid].get_subscription_count() > 0)

    def camera_readers(self, vid: int, recorders: set[tuple[str, str]]) -> int:
        """Matched readers of vehicle ``vid``'s camera that are not recorders: a recorder's
        subscription must not start the episode before the attacker that relays the camera
        to the agent has subscribed (the attacker subscribes late, see its output_wait_s)."""
        topic = self.image_pubs[vid].topic_name
        others = [i for i in self.get_subscriptions_info_by_topic(topic)
                  if (i.node_namespace, i.node_name) not in recorders]
        return min(len(others), self.image_pubs[vid].get_subscription_count())

    def own_publishers_matched(self) -> bool:
        """Every subscription the graph shows on the sim's topics is matched with its writer
        (a writer sends nothing to a reader it has not matched yet)."""
        pubs = [*self.image_pubs.values(), *self.state_pubs.values(), self.info_pub,
                self.clock_pub]
        return all(p.get_subscription_count() >= self.count_subscribers(p.topic_name)
                   for p in pubs)

    def on_reset(self, request: Any, response: Any) -> Any:
        """Service: start a new episode now with the given scenario / seed."""
        scenario = request.scenario or self.next_scenario
        if scenario not in SCENARIOS:
            response.success = False
            response.message = f"unknown scenario {scenario!r}; use one of {SCENARIOS}"
            return response
        self.next_scenario = scenario
        if request.seed >= 0:
            self.next_seed = int(request.seed)
        response.seed = self.next_seed
        self.gate.take()
        self.tick_deadline.disarm()
        self.finished = False
        self._start()
        response.success = True
        response.episode = self.env.episode
        response.message = f"episode {self.env.episode}: {scenario} seed {response.seed}"
        return response

    def close(self) -> None:
        """Log counters (``node_util.run`` then delivers what is in flight: the final tick)."""
        self.get_logger().info(
            f"stopping after {self.episodes_done} episode(s); {self.rejected} controls rejected")
        self.env.close()


def _spin(node: SimNode, stop: Any) -> None:
    import rclpy

    while rclpy.ok() and not node.exit_requested and not stop.is_set():
        spin_once(node, 0.1)


#: Entry point of ``ros2 run sim_node sim``.
main = entry_point(SimNode, spin=_spin)


if __name__ == "__main__":
    raise SystemExit(main())
