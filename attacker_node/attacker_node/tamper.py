"""Message-level attacks on one topic of the wire contract: the pure core of
``ros2 run attacker_node tamper`` (issue 31; the node is :mod:`attacker_node.tamper_node`).

A man in the middle of one topic (``topic``) that republishes on ``output`` (default
``<topic>_tampered``; the consumer is remapped to it) and, per message, does what ``mode``
says:

``drop``
    each message is dropped with ``probability`` (else relayed).
``delay``
    in lockstep (``delay_s`` 0): each message goes out only once ``delay_ticks`` later
    messages of the topic arrived, so a consumer always gets a message that many ticks old;
    in realtime (``delay_s`` > 0): each message goes out ``delay_s`` seconds after it came.
``replay``
    each message is relayed, and with ``probability`` the message of ``replay_ticks``
    messages before it is sent again after it (a stale message replayed).
``forge``
    each message is relayed, and with ``probability`` a forged one follows it: the same
    header, ids and stamp with its payload changed (:mod:`attacker_node.tamper_node`), from a
    node outside the trust boundary, so its authentication tag no longer matches.

The random draws come from one generator seeded with ``seed``, in arrival order, so a
lockstep run is reproducible. Pure (no rclpy).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from attacker_node.errors import AttackError
from rccmarl_common import contract as wire

__all__ = ["MODES", "TamperBook", "TamperConfig"]

MODES: tuple[str, ...] = ("drop", "delay", "replay", "forge")


@dataclass(frozen=True)
class TamperConfig:
    """Parameters of ``ros2 run attacker_node tamper`` (see the module docstring).

    Fields:
        topic: the attacked topic, one of the contract's (``/vehicle_2/features``,
            ``/vehicle_1/control``, ``/sim/step_info`` ...).
        mode: ``drop``, ``delay``, ``replay`` or ``forge``.
        probability: share of the messages dropped, replayed after or forged after (1 = all).
        delay_ticks: ``delay`` in lockstep: how many messages late each one goes out.
        delay_s: ``delay`` in realtime: seconds late (> 0 switches to time).
        replay_ticks: ``replay``: how many messages back the replayed one is.
        seed: seed of the random draws.
        output: the topic republished on; "" = ``<topic>_tampered``.
        drain_s: after SIGINT / SIGTERM, go on relaying what arrives, at most this long.
    """

    topic: str = ""
    mode: str = "drop"
    probability: float = 1.0
    delay_ticks: int = 1
    delay_s: float = 0.0
    replay_ticks: int = 1
    seed: int = 0
    output: str = ""
    drain_s: float = 2.0

    def __post_init__(self) -> None:
        if not self.topic:
            raise AttackError("topic must name the attacked topic, e.g. -p "
                              "topic:=/vehicle_2/features")
        if wire.expected_type(self.topic) is None:
            raise AttackError(f"topic {self.topic!r} is not a topic of the wire contract "
                              "(rccmarl_common.contract: /vehicle_k/<leaf> or a system topic)")
        if self.mode not in MODES:
            raise AttackError(f"mode {self.mode!r} is unknown; use one of {list(MODES)}")
        if not (math.isfinite(self.probability) and 0 <= self.probability <= 1):
            raise AttackError(f"probability must be in [0, 1], got {self.probability}")
        if self.delay_ticks < 1 or self.replay_ticks < 1:
            raise AttackError(f"delay_ticks and replay_ticks must be >= 1, got "
                              f"{self.delay_ticks} and {self.replay_ticks}")
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0):
            raise AttackError(f"delay_s must be a finite number >= 0, got {self.delay_s}")
        if self.output_topic == self.topic:
            raise AttackError(f"output {self.output!r} is the attacked topic itself")
        if not (math.isfinite(self.drain_s) and self.drain_s >= 0):
            raise AttackError(f"drain_s must be a finite number >= 0, got {self.drain_s}")

    @property
    def output_topic(self) -> str:
        """Where the tampered stream goes."""
        return self.output or f"{self.topic}_tampered"


@dataclass
class TamperBook:
    """Decides, per arriving message, what goes out and when.

    :meth:`arrive` returns ``(publish_at, message, kind)`` items (``kind``: ``relay``,
    ``stale`` (a delayed or replayed old message) or ``forge``: the node forges a copy of the
    message); :meth:`due` those of the time-delayed messages whose time has come."""

    cfg: TamperConfig
    counters: dict[str, int] = field(default_factory=lambda: {
        "messages": 0, "relayed": 0, "dropped": 0, "delayed": 0, "replayed": 0, "forged": 0})
    _rng: np.random.Generator = field(init=False)
    _held: deque[Any] = field(default_factory=deque)  # lockstep delay / replay history
    _timed: list[tuple[float, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.cfg.seed)

    def _hit(self) -> bool:
        return bool(self._rng.random() < self.cfg.probability)

    def arrive(self, msg: Any, now_s: float) -> list[tuple[float, Any, str]]:
        """One message of the topic arrived at ``now_s``."""
        cfg, c = self.cfg, self.counters
        c["messages"] += 1
        if cfg.mode == "drop":
            if self._hit():
                c["dropped"] += 1
                return []
            c["relayed"] += 1
            return [(now_s, msg, "relay")]
        if cfg.mode == "delay":
            c["delayed"] += 1
            if cfg.delay_s > 0:
                self._timed.append((now_s + cfg.delay_s, msg))
                return []
            self._held.append(msg)
            if len(self._held) > cfg.delay_ticks:
                return [(now_s, self._held.popleft(), "stale")]
            return []
        out = [(now_s, msg, "relay")]
        c["relayed"] += 1
        if cfg.mode == "replay":
            self._held.append(msg)
            if len(self._held) > cfg.replay_ticks + 1:
                self._held.popleft()
            if len(self._held) == cfg.replay_ticks + 1 and self._hit():
                c["replayed"] += 1
                out.append((now_s, self._held[0], "stale"))
        elif self._hit():  # forge
            c["forged"] += 1
            out.append((now_s, msg, "forge"))
        return out

    def due(self, now_s: float) -> list[tuple[float, Any, str]]:
        """Time-delayed messages whose time has come, in arrival order."""
        ready = [item for item in self._timed if item[0] <= now_s]
        self._timed = [item for item in self._timed if item[0] > now_s]
        return [(t, m, "stale") for t, m in ready]

    def pending(self) -> int:
        """Messages held back (delayed) that have not gone out."""
        return len(self._timed) + (len(self._held) if self.cfg.mode == "delay" else 0)
