"""The ROS side of the attacker's features channel (``-p channel:=features``).

    ros2 run attacker_node attacker --ros-args -p channel:=features -p targets:=[2] \\
        -p spread_file:=spread.json [-p v2v_eps:=0.5] [-p v2v_iterations:=10] [-p loss:=intent]

For every vehicle k it reads ``/vehicle_k/features`` and publishes
``/vehicle_k/features_attacked``, which agents read with ``-p peer_features:=features_attacked``.
Untargeted vehicles' messages are republished unchanged (the same message); a targeted
sender's features are replaced by the PGD result of :func:`attacker_node.feature_channel.
attack_tick` once the tick's messages of every vehicle are in, and signed again with the run's
key (an insider: authentication does not stop it). The attack runs in the executor (about
0.05 s for three senders), so in lockstep the tick waits for it. Pure decisions live in
:mod:`attacker_node.feature_channel`; this class only moves messages.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from agent_node.convert import stamp_key
from attacker_node.errors import AttackError
from attacker_node.feature_channel import FeatureGate, Heard, attack_tick
from attacker_node.runner import AttackerConfig
from attacker_node.v2v import FeatureSpread, V2VAttackConfig
from rccmarl_common import contract as wire
from rccmarl_common.auth import Authenticator, AuthError
from rccmarl_common.ros_qos import QOS, READER_QOS
from rccmarl_msgs.msg import EncodedFeatures

__all__ = ["FeatureRelay"]

#: how often overdue ticks are relayed as they came (gather_s is checked on this period)
POLL_PERIOD_S = 0.01


class FeatureRelay:
    """The features man in the middle, living in the attacker node ``node``."""

    def __init__(self, node: Any, cfg: AttackerConfig, model: Any, checkpoint_id: str) -> None:
        self.node, self.cfg, self.model = node, cfg, model
        self.checkpoint_id = checkpoint_id
        self.attack = V2VAttackConfig(
            eps=cfg.v2v_eps, iterations=cfg.v2v_iterations, loss=cfg.loss, seed=cfg.seed,
            random_start=cfg.random_start if cfg.random_start >= 0 else None)
        self.spread: FeatureSpread | None = None
        if cfg.targets:
            try:
                self.spread = FeatureSpread.load(cfg.spread_file)
            except AttackError as exc:
                raise AttackError(f"spread_file: {exc}") from None
            if self.spread.checkpoint_id != checkpoint_id:
                raise AttackError(
                    f"spread_file: {cfg.spread_file} was measured on checkpoint "
                    f"{self.spread.checkpoint_id}, the attacker runs {checkpoint_id}; measure "
                    "it on this one (ros2 run trainer feature_spread)")
            if len(self.spread.spread) != model.config.feature_dim:
                raise AttackError(f"spread_file: {cfg.spread_file} has {len(self.spread.spread)}"
                                  f" values, the model shares {model.config.feature_dim}")
        try:
            self.auth = Authenticator.from_parameters(cfg.authenticate, cfg.auth_key_file)
        except AuthError as exc:
            raise AttackError(f"auth_key_file: {exc}") from None
        self.gate = FeatureGate(cfg.num_agents, cfg.gather_s)
        self.counters = {"attacked": 0, "relayed": 0, "unusable": 0, "unauthentic": 0}
        self.pubs = {k: node.create_publisher(
            EncodedFeatures, wire.vehicle_topic(k, wire.LEAF_ATTACKED_FEATURES), QOS)
            for k in cfg.vehicle_ids}
        for k in cfg.vehicle_ids:
            node.create_subscription(
                EncodedFeatures, wire.vehicle_topic(k, wire.LEAF_FEATURES),
                lambda msg, k=k: self.on_features(k, msg), READER_QOS)
        node.create_timer(POLL_PERIOD_S, self.poll)
        node.get_logger().info(
            f"features channel: targets {list(cfg.targets) or 'none'} of vehicles "
            f"1..{cfg.num_agents}: PGD {self.attack.iterations} steps, loss {self.attack.loss}, "
            f"eps {self.attack.eps:g} spread units"
            + (f" (spread of {self.spread.episodes} clean episodes from seed "
               f"{self.spread.seed})" if self.spread else "")
            + f"; checkpoint {checkpoint_id}; out: /vehicle_k/{wire.LEAF_ATTACKED_FEATURES}; "
            f"gather {cfg.gather_s:g} s; changed messages "
            + ("signed with the run's key" if self.auth.enabled else "unsigned"))

    def on_features(self, vehicle_id: int, msg: EncodedFeatures) -> None:
        """A sender's message: relay at once (no targets), else hold it for its tick."""
        if not self.cfg.targets:
            self._publish(vehicle_id, msg)
            return
        tick, duplicate = self.gate.add(vehicle_id, stamp_key(msg.header.stamp), msg,
                                        time.monotonic())
        if duplicate:
            self._publish(vehicle_id, msg)
        elif tick is not None:
            self._attack_and_publish(tick)

    def poll(self) -> None:
        """Timer: relay the ticks still incomplete after ``gather_s``, as they came."""
        for tick in self.gate.overdue(time.monotonic()):
            self._relay(tick)

    def _heard(self, vehicle_id: int, msg: EncodedFeatures) -> Heard:
        feats = np.asarray(msg.features, np.float32)
        usable = (str(msg.checkpoint_id) == self.checkpoint_id
                  and feats.shape == (self.model.config.feature_dim,)
                  and bool(np.isfinite(feats).all()))
        if not usable:
            self.counters["unusable"] += 1
        return Heard(vehicle_id, (float(msg.x_m), float(msg.y_m)), bool(msg.done),
                     feats if usable else None)

    def _attack_and_publish(self, tick: list[tuple[int, EncodedFeatures]]) -> None:
        # an insider re-signs only what the system itself sent: a message without a valid tag
        # is neither attacked nor heard (its receivers reject it), only relayed
        forged = {k for k, msg in tick if self.auth.enabled and self.auth.check("features", msg)}
        self.counters["unauthentic"] += len(forged)
        heard = [Heard(k, (float(m.x_m), float(m.y_m)), bool(m.done), None) if k in forged
                 else self._heard(k, m) for k, m in tick]
        assert self.spread is not None
        try:
            changed = attack_tick(self.model, heard, self.cfg.targets, self.spread, self.attack)
        except Exception as exc:  # a bug must not stop the relay: pass the tick on as it came
            self.node.get_logger().error(f"features attack failed ({type(exc).__name__}: "
                                         f"{exc}); relaying the tick unchanged")
            changed = {}
        for k, msg in tick:
            if k in changed:
                out = EncodedFeatures()
                for name in ("header", "vehicle_id", "episode", "tick", "checkpoint_id", "x_m",
                             "y_m", "done"):
                    setattr(out, name, getattr(msg, name))
                out.features = changed[k].tolist()
                self.auth.sign("features", out)
                self.counters["attacked"] += 1
                self.pubs[k].publish(out)
            else:
                self._publish(k, msg)

    def _relay(self, tick: list[tuple[int, EncodedFeatures]]) -> None:
        for k, msg in tick:
            self._publish(k, msg)

    def _publish(self, vehicle_id: int, msg: EncodedFeatures) -> None:
        self.counters["relayed"] += 1
        self.pubs[vehicle_id].publish(msg)  # unchanged: the same message

    def messages(self) -> int:
        """Messages taken in so far (the drain's progress)."""
        return self.gate.counters["messages"] + self.counters["relayed"]

    def close(self) -> str:
        """Relay what is still held; the stop line's counters."""
        try:
            for tick in self.gate.flush():
                self._relay(tick)
        except Exception as exc:  # the context may be gone already at shutdown
            self.node.get_logger().warning(f"could not relay pending features: {exc}")
        c, g = self.counters, self.gate.counters
        return (f"features {g['messages'] if self.cfg.targets else c['relayed']}: attacked "
                f"{c['attacked']}, relayed unchanged {c['relayed']}; {g['ticks']} complete "
                f"ticks, {g['incomplete']} relayed without every vehicle's message after "
                f"gather_s, {g['duplicates']} duplicates, {c['unusable']} unusable, "
                f"{c['unauthentic']} unauthentic")
