"""``ros2 run agent_node agent``: one vehicle's universal policy, sharing features over DDS.

    ros2 run agent_node agent --ros-args -r __ns:=/vehicle_2 -p vehicle_id:=2 \\
        [-p checkpoint:=path.pt] [-p deterministic:=false -p seed:=7] \\
        [-r camera/image_raw:=camera/image_attacked]     # put the attacker in the path

Per tick (docs/architecture.md, "Lockstep protocol"): when the camera frame and the state of a
tick have both arrived it encodes them and publishes ``features`` at once; then, when every
live neighbour's features for that tick have arrived (or ``neighbour_timeout_s`` passed: it
then acts without them and says so in the control message and the log) it publishes
``control``. Malformed input (wrong image size/encoding, NaN state, features of another
checkpoint) is rejected with a log line and the node keeps running. The checkpoint is
reloaded by the ``reload_checkpoint`` service or by setting the ``checkpoint`` parameter.
"""

from __future__ import annotations

import math
import time
from typing import Any

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from agent_node.checkpoint import CheckpointError
from agent_node.convert import (
    ConversionError,
    features_from_msg,
    image_from_msg,
    numeric_from_state,
    stamp_key,
)
from agent_node.errors import AgentError
from agent_node.runner import (
    AgentConfig,
    CameraWatch,
    PolicyRunner,
    TickExchange,
    peers_not_linked,
)
from rccmarl_common import contract as wire
from rccmarl_common.auth import Authenticator, AuthError
from rccmarl_common.node_util import (
    Deadline,
    Throttle,
    bad_parameter,
    declare_config,
    entry_point,
)
from rccmarl_common.ros_qos import QOS, READER_QOS
from rccmarl_common.throttle import KindThrottle
from rccmarl_common.writers import WriterWatch, new_strangers
from rccmarl_msgs.msg import EncodedFeatures, VehicleControl, VehicleState
from rccmarl_msgs.srv import ReloadCheckpoint


class AgentNode(Node):
    """Thin shell around :class:`PolicyRunner` and :class:`TickExchange`."""

    def __init__(self) -> None:
        super().__init__("agent")
        self.config = declare_config(self, AgentConfig, errors=(AgentError,))
        with bad_parameter(CheckpointError, prefix="checkpoint: "):
            self.runner = PolicyRunner(self.config)
        with bad_parameter(AuthError):
            self.auth = Authenticator.from_parameters(self.config.authenticate,
                                                      self.config.auth_key_file)
        self.exchange = TickExchange(self.config.peers, self.config.neighbour_timeout_s)
        self.camera = CameraWatch(self.config.camera_silence_s)
        self.watch = WriterWatch(self.config.trusted_writers)
        self.camera_topic = ""
        self.last_checked_key: int | None = None
        self.episode: int | None = None
        self.rejected = 0
        self.log_throttle = Throttle(1.0)
        self.mismatch = KindThrottle(10.0)  # neighbours on another checkpoint, counted
        self.ticks_acted = 0
        self.ticks_timed_out = 0
        self.missing_throttle = KindThrottle(2.0)  # "acted without vehicle(s) [...]" lines

        self.features_pub = self.create_publisher(EncodedFeatures, wire.LEAF_FEATURES, QOS)
        self.control_pub = self.create_publisher(VehicleControl, wire.LEAF_CONTROL, QOS)
        self.image_sub = self.create_subscription(Image, wire.LEAF_IMAGE, self.on_image,
                                                  READER_QOS)
        # the state subscription is what the sim waits for before tick 0: it is made only
        # once this agent's publishers have matched every reader the graph shows (a recorder,
        # a probe), so nobody misses the first ticks' features and controls (see
        # publishers_matched)
        self.state_sub: Any = None
        self.matched_since: float | None = None
        self.start_wall = time.monotonic()
        self.match_timer = self.create_timer(0.05, self.publishers_matched)
        self.peer_subs = {
            peer: self.create_subscription(
                EncodedFeatures, wire.vehicle_topic(peer, self.config.peer_features),
                lambda msg, peer=peer: self.on_neighbour(peer, msg), READER_QOS)
            for peer in self.config.peers}
        self.create_service(ReloadCheckpoint, wire.SERVICE_RELOAD_CHECKPOINT, self.on_reload)
        # the parameter names the file in use (`ros2 param get ... checkpoint`), also when it
        # was left "" for the shipped default; set before the callback, so nothing reloads
        self._own_update = False
        self._show_checkpoint()
        self.add_on_set_parameters_callback(self.on_parameters)
        # arrivals are handled in their callbacks; the time limits (a neighbour's features,
        # a camera frame) fire a one-shot Deadline armed at the earliest of them (_rearm), so
        # an agent waits without polling
        self.wake = Deadline(self, self.check_timeouts)
        self.camera_topic = self.resolve_topic_name(wire.LEAF_IMAGE)
        self.get_logger().info(
            f"vehicle {self.config.vehicle_id}: checkpoint {self.runner.checkpoint_id} "
            f"({self.runner.loaded.method}), peers {list(self.config.peers)}, "
            f"{'deterministic' if self.config.deterministic else 'stochastic'}, "
            f"camera topic {self.camera_topic}")

    # --- inputs --------------------------------------------------------------------------
    def _reject(self, what: str, exc: Exception) -> None:
        self.rejected += 1
        text = f"rejected {what}: {exc}"
        if self.log_throttle.allow(text, time.monotonic()):
            self.get_logger().warning(f"{text} (rejected so far: {self.rejected})")

    def _reject_other_checkpoint(self, peer: int, their_id: str) -> None:
        """A neighbour on another checkpoint is rejected every tick: told once, then counted."""
        self.rejected += 1
        text = (f"rejected features of vehicle {peer}: checkpoint {their_id!r} is not this "
                f"agent's {self.runner.checkpoint_id!r}")
        held = self.mismatch.let_through(text, time.monotonic())
        if held == 0:
            self.get_logger().warning(
                f"{text}; agents share features only on one checkpoint (reload every agent "
                "together: ros2 run agent_node reload_all PATH); repeats are counted")
        elif held is not None:
            self.get_logger().warning(
                f"{text}: {held} more since the last such line (rejected so far: "
                f"{self.rejected})")

    def on_image(self, msg: Image) -> None:
        """Camera frame of a tick: check it, keep it until the state of the tick arrives."""
        cfg = self.runner.loaded.config
        try:
            image = image_from_msg(msg, cfg.image_height_px, cfg.image_width_px)
        except ConversionError as exc:
            self._reject("camera image", exc)
            return
        key = stamp_key(msg.header.stamp)
        why = self.exchange.admit(key)
        if why:
            self._reject("camera image", ConversionError(why))
            return
        notice = self.camera.frame(key)
        if notice:
            self.get_logger().info(notice)
        if not self.exchange.add_image(key, image):
            self._reject("camera image", ConversionError(
                f"a second frame for stamp {key} ns (the first one is used)"))
            return
        self.try_encode(key)
        self._rearm()

    def on_state(self, msg: VehicleState) -> None:
        """State of a tick: check it, start a new episode's bookkeeping if needed."""
        if msg.vehicle_id != self.config.vehicle_id:
            self._reject("state", ConversionError(
                f"state is for vehicle {msg.vehicle_id}, this agent drives "
                f"{self.config.vehicle_id}"))
            return
        why = self.auth.check("state", msg) if self.config.verify_states else ""
        if why:
            self._reject("state", ConversionError(why))
            return
        try:
            numeric_from_state(msg)
        except ConversionError as exc:
            self._reject("state", exc)
            return
        key = stamp_key(msg.header.stamp)
        # only a state that is the next tick may start an episode or move the agent on
        why = self.exchange.accept_state(key, time.monotonic(), int(msg.tick))
        if why:
            self._reject("state", ConversionError(why))
            return
        if self.episode != msg.episode:
            if self.episode is not None:
                self.get_logger().info(f"episode {msg.episode} started")
            self.episode = msg.episode
            self.exchange.reset(before=key)
        if not msg.done:
            self.camera.state(key, time.monotonic())
        self.check_writers(key)
        self.exchange.add_state(key, msg)
        self.try_encode(key)
        self._rearm()

    def on_neighbour(self, peer: int, msg: EncodedFeatures) -> None:
        """A neighbour's features: usable if authentic, same model, right length, finite."""
        where = f"features on {wire.vehicle_topic(peer, self.config.peer_features)}"
        if msg.vehicle_id != peer:
            self._reject(where, ConversionError(f"they name vehicle {msg.vehicle_id}"))
            return
        why = self.auth.check("features", msg)
        if why:
            self._reject(where, ConversionError(why))
            return
        key = stamp_key(msg.header.stamp)
        why = self.exchange.admit(key)
        if why:
            self._reject(where, ConversionError(why))
            return
        xy = (float(msg.x_m), float(msg.y_m))
        if not (math.isfinite(xy[0]) and math.isfinite(xy[1])):
            self._reject(where, ConversionError("their position is not finite"))
            return
        features = None
        if msg.done:
            pass  # a done neighbour is masked, never waited for
        elif msg.checkpoint_id != self.runner.checkpoint_id:
            # not used, and not taken as a sign of life: the agent waits for (or times out
            # on) this neighbour as if nothing came, and its control says so
            self._reject_other_checkpoint(peer, msg.checkpoint_id)
            return
        else:
            try:
                features = features_from_msg(msg, self.runner.feature_dim)
            except ConversionError as exc:
                self._reject(where, exc)
                return
        self.exchange.add_neighbour(key, peer, xy, features, bool(msg.done))
        self.try_act(key)
        self._rearm()

    # --- the tick ------------------------------------------------------------------------
    def try_encode(self, key: int) -> None:
        """Once image and state of a tick are in: encode, publish features, maybe act."""
        obs = self.exchange.observation(key)
        if obs is None:
            return
        image, state = obs
        numeric = numeric_from_state(state)
        features = self.runner.encode(image, numeric)
        out = EncodedFeatures()
        out.header = state.header
        out.vehicle_id = self.config.vehicle_id
        out.episode, out.tick = state.episode, state.tick
        out.checkpoint_id = self.runner.checkpoint_id
        out.x_m, out.y_m = state.x_m, state.y_m
        out.done = bool(state.done)
        out.features = features.tolist()
        self.auth.sign("features", out)
        self.features_pub.publish(out)
        self.exchange.set_features(key, features, time.monotonic())
        if state.done:
            self.exchange.take(key)  # a done vehicle needs no control
            return
        self.try_act(key)

    def try_act(self, key: int) -> None:
        """Act on the tick if every awaited neighbour was heard (or it timed out)."""
        may_act, timed_out = self.exchange.ready(key, time.monotonic())
        if not may_act:
            return
        tick, neighbours = self.exchange.take(key)
        state: Any = tick.state
        decision = self.runner.act(tick.features, (state.x_m, state.y_m), neighbours)
        msg = VehicleControl()
        msg.header = state.header
        msg.vehicle_id = self.config.vehicle_id
        msg.episode, msg.tick = state.episode, state.tick
        msg.steer, msg.throttle = decision.steer, decision.throttle
        msg.raw_action = list(decision.raw_action)
        msg.log_prob, msg.value, msg.safety = decision.log_prob, decision.value, decision.safety
        msg.deterministic = self.config.deterministic
        msg.neighbours_used = decision.neighbours_used
        # flagged whenever a neighbour that is not done was left out (timed out now, or not
        # waited for because it missed a tick before): the decision is not the lockstep one
        msg.neighbours_timed_out = timed_out or self.exchange.missing_peers(key) != []
        msg.checkpoint_id = self.runner.checkpoint_id
        self.auth.sign("control", msg)
        self.control_pub.publish(msg)
        self.ticks_acted += 1
        if timed_out:
            self.ticks_timed_out += 1
            missing = sorted(self.exchange.absent)
            text = (f"tick {state.tick}: acted without features of vehicle(s) {missing} "
                    f"(no message within {self.config.neighbour_timeout_s:.2f} s)")
            # a new set of absent neighbours is a new kind, always told; repeats every 2 s
            if self.missing_throttle.allow(text, time.monotonic()):
                self.get_logger().warning(text)

    def publishers_matched(self) -> None:
        """Timer until ready: subscribe to the state when ``features`` and ``control`` have
        matched every subscription in the graph, the camera reader has matched its writer and
        the features link with every peer is up both ways, for ``match_settle_s`` in a row
        (or after ``match_timeout_s``: then go on, saying which readers, camera and peers may
        miss the first ticks). The state reader comes last: the sim starts once it sees it."""
        now = time.monotonic()
        short = [p.topic_name for p in (self.features_pub, self.control_pub)
                 if p.get_subscription_count() < self.count_subscribers(p.topic_name)]
        # the camera reader must have matched its writer (the sim's, or the attacker's in
        # front of it), else the first frames can be lost
        no_camera = self.image_sub.get_publisher_count() < 1
        # the peers read this agent's features where they are carried to them: its own topic,
        # or the attacker's features_attacked in front of it
        carried = wire.vehicle_topic(self.config.vehicle_id, self.config.peer_features)
        readers = {info.node_namespace for info in
                   self.get_subscriptions_info_by_topic(carried)}
        unlinked = peers_not_linked(
            self.config.peers, readers,
            {peer: sub.get_publisher_count() for peer, sub in self.peer_subs.items()})
        if short or unlinked or no_camera:
            self.matched_since = None
        elif self.matched_since is None:
            self.matched_since = now
        settled = self.matched_since is not None and (
            now - self.matched_since >= self.config.match_settle_s)
        timed_out = now - self.start_wall >= self.config.match_timeout_s
        if not (settled or timed_out):
            return
        if short:
            self.get_logger().warning(
                f"readers of {short} not matched after {self.config.match_timeout_s:g} s; "
                "starting anyway (they may miss the first ticks)")
        if no_camera:
            self.get_logger().warning(
                f"no writer on {self.camera_topic} after {self.config.match_timeout_s:g} s; "
                "starting anyway (the first frames may be lost)")
        if unlinked:
            self.get_logger().warning(
                f"features link with vehicle(s) {unlinked} not up after "
                f"{self.config.match_timeout_s:g} s; starting anyway (their first ticks may "
                "wait out neighbour_timeout_s)")
        self.match_timer.cancel()
        self.state_sub = self.create_subscription(VehicleState, wire.LEAF_STATE, self.on_state,
                                                  READER_QOS)

    def check_timeouts(self) -> None:
        """Deadline: act on ticks whose neighbour wait has run out; notice a silent camera."""
        for key in self.exchange.pending_keys():
            self.try_act(key)
        warning = self.camera.poll(time.monotonic())
        if warning:
            self.get_logger().warning(f"{warning} ({self.camera_topic})")
        self._rearm()

    def _rearm(self) -> None:
        """Arm the Deadline at the earliest time limit now pending (none: disarm)."""
        times = [t for t in (self.exchange.next_deadline(), self.camera.next_deadline())
                 if t is not None]
        if not times:
            self.wake.disarm()
        elif self.wake.at_s != min(times):
            self.wake.arm(min(times))

    def check_writers(self, key: int) -> None:
        """Once per tick: strangers on the camera topic or the neighbours' features topics."""
        if key == self.last_checked_key:
            return
        self.last_checked_key = key
        topics = [(self.camera_topic, self.config.vehicle_id)]
        topics += [(wire.vehicle_topic(p, self.config.peer_features), p)
                   for p in self.config.peers]
        for topic, vid in topics:
            for w in new_strangers(self, self.watch, topic, vid):
                self.get_logger().error(
                    f"foreign writer on {topic}: node {w.node} (gid {w.gid[:24]}) is not one of "
                    f"{list(self.config.trusted_writers)}"
                    + ("; its unsigned features are rejected" if topic.endswith("features")
                       and self.auth.enabled else ""))

    # --- reload --------------------------------------------------------------------------
    def _show_checkpoint(self) -> None:
        """Make the ``checkpoint`` parameter name the file the weights were loaded from."""
        if self.get_parameter("checkpoint").value == self.runner.path:
            return
        self._own_update = True
        try:
            self.set_parameters([Parameter("checkpoint", value=self.runner.path)])
        finally:
            self._own_update = False

    def _reload(self, path: str) -> tuple[bool, str]:
        try:
            new_id = self.runner.reload(path or self.runner.path)
        except CheckpointError as exc:
            self.get_logger().error(f"reload failed, keeping {self.runner.checkpoint_id}: {exc}")
            return False, str(exc)
        self.get_logger().info(f"loaded checkpoint {new_id} from {self.runner.path}")
        return True, f"loaded {new_id}"

    def on_reload(self, request: Any, response: Any) -> Any:
        """Service ``reload_checkpoint``: load ``request.path`` ("" = the file in use again).
        The ``checkpoint`` parameter then names the file loaded."""
        response.success, response.message = self._reload(request.path)
        response.checkpoint_id = self.runner.checkpoint_id
        if response.success:
            self._show_checkpoint()
        return response

    def on_parameters(self, params: list[Any]) -> SetParametersResult:
        """Setting ``checkpoint`` at run time reloads it; other parameters are fixed."""
        if self._own_update:
            return SetParametersResult(successful=True)
        for p in params:
            if p.name != "checkpoint":
                return SetParametersResult(
                    successful=False, reason=f"{p.name} can only be set at start")
        for p in params:
            ok, message = self._reload(str(p.value))
            if not ok:
                return SetParametersResult(successful=False, reason=message)
        return SetParametersResult(successful=True)

    def close(self) -> None:
        """Final log line with the node's counters."""
        self.get_logger().info(
            f"stopping: acted on {self.ticks_acted} ticks, {self.ticks_timed_out} without all "
            f"neighbours, {self.rejected} inputs rejected, {self.watch.total_seen} foreign "
            f"writers seen, {self.camera.silent_ticks} ticks without a camera frame")


#: Entry point of ``ros2 run agent_node agent``.
main = entry_point(AgentNode)


if __name__ == "__main__":
    raise SystemExit(main())
