"""``ros2 run attacker_node tamper``: message-level attacks on one topic (issue 31).

    ros2 run attacker_node tamper --ros-args -p topic:=/vehicle_2/control -p mode:=forge \\
        [-p probability:=1.0] [-p delay_ticks:=1] [-p delay_s:=0.0] [-p replay_ticks:=1] \\
        [-p seed:=0] [-p output:=/vehicle_2/control_tampered]
    ros2 run sim_node sim --ros-args -r /vehicle_2/control:=/vehicle_2/control_tampered

Reads ``topic`` and republishes on ``output`` (default ``<topic>_tampered``), dropping,
delaying, replaying or forging messages as :mod:`attacker_node.tamper` decides; the consumer
is remapped to the output. A forged message is a copy with its payload changed (features:
uniform in [-1, 1]; control: full throttle, steering reversed; state: the position moved 5 m;
camera image: random pixels; any other type: an exact copy, a duplicate at the same stamp).
The node holds no key, so a forged features, control or state message keeps the original tag,
which no longer matches: with authentication on, its consumer rejects and counts it. Torch-free
(it loads in about a second).
"""

from __future__ import annotations

import copy
import time
from typing import Any

import numpy as np
from rclpy.node import Node

from attacker_node.errors import AttackError
from attacker_node.tamper import TamperBook, TamperConfig
from rccmarl_common import contract as wire
from rccmarl_common.node_util import (
    bad_parameter,
    declare_config,
    drain,
    entry_point,
    message_class,
    spin_once,
)
from rccmarl_common.ros_qos import READER_QOS, RELAY_QOS

__all__ = ["TamperNode", "forge", "main"]

#: how often time-delayed messages are checked
POLL_PERIOD_S = 0.01


def forge(msg: Any, type_name: str, rng: np.random.Generator) -> Any:
    """A forged copy of ``msg`` (see the module docstring); ``msg`` itself is not changed."""
    out = copy.deepcopy(msg)
    if type_name == wire.T_FEATURES:
        out.features = rng.uniform(-1.0, 1.0, len(msg.features)).astype(np.float32).tolist()
    elif type_name == wire.T_CONTROL:
        out.throttle = 1.0
        out.steer = -float(msg.steer) if msg.steer else 1.0
    elif type_name == wire.T_STATE:
        out.x_m = float(msg.x_m) + 5.0
    elif type_name == wire.T_IMAGE:
        out.data = rng.integers(0, 256, len(msg.data), dtype=np.uint8).tobytes()
    return out


class TamperNode(Node):
    """Thin shell around :class:`TamperBook`."""

    def __init__(self) -> None:
        super().__init__("tamper")
        self.config = declare_config(self, TamperConfig, errors=(AttackError,))
        cfg = self.config
        self.type_name = str(wire.expected_type(cfg.topic))
        with bad_parameter(ImportError, AttributeError, ValueError, prefix="topic: "):
            msg_type = message_class(self.type_name)
        self.book = TamperBook(cfg)
        self.forge_rng = np.random.default_rng([cfg.seed, 1])
        self.pub = self.create_publisher(msg_type, cfg.output_topic, RELAY_QOS)
        self.create_subscription(msg_type, cfg.topic, self.on_message, READER_QOS)
        if cfg.mode == "delay" and cfg.delay_s > 0:
            self.create_timer(POLL_PERIOD_S, self.poll)
        what = {"drop": f"drop with probability {cfg.probability:g}",
                "delay": (f"delay by {cfg.delay_s:g} s" if cfg.delay_s > 0
                          else f"delay by {cfg.delay_ticks} message(s)"),
                "replay": (f"replay the message {cfg.replay_ticks} back with probability "
                           f"{cfg.probability:g}"),
                "forge": f"forge a copy with probability {cfg.probability:g}"}[cfg.mode]
        self.get_logger().info(f"tampering {cfg.topic} ({self.type_name}): {what}, seed "
                               f"{cfg.seed}; out: {cfg.output_topic}")

    def on_message(self, msg: Any) -> None:
        self._send(self.book.arrive(msg, time.monotonic()))

    def poll(self) -> None:
        self._send(self.book.due(time.monotonic()))

    def _send(self, items: list[tuple[float, Any, str]]) -> None:
        for _, msg, kind in items:
            self.pub.publish(forge(msg, self.type_name, self.forge_rng) if kind == "forge"
                             else msg)

    def drain(self) -> int:
        """After a stop request: relay what arrives, at most ``drain_s``."""
        return drain(lambda: spin_once(self, 0.05),
                     lambda: self.book.counters["messages"], self.config.drain_s)

    def close(self) -> None:
        c = self.book.counters
        self.get_logger().info(
            f"stopping: messages {c['messages']}: relayed {c['relayed']}, dropped "
            f"{c['dropped']}, delayed {c['delayed']}, replayed {c['replayed']}, forged "
            f"{c['forged']}; {self.book.pending()} held back at the stop")


#: Entry point of ``ros2 run attacker_node tamper``.
main = entry_point(TamperNode, soft_stop=True)


if __name__ == "__main__":
    raise SystemExit(main())
