"""The wire contract of rccmarl: the one place that says what goes over DDS and into bags.

Every node (sim, driver, agent, attacker), the recorder, the player, the in-process collector
and the bag writer take these names and values from here, so a bag written without ROS carries
exactly what the live system publishes (docs/architecture.md, "Wire contract"):

- topic names and message types (:func:`vehicle_topic`, :data:`VEHICLE_LEAF_TYPES`,
  :data:`GLOBAL_TOPIC_TYPES`, :func:`expected_type`), services, the recorder's graph markers;
- QoS as plain data (:data:`QOS`, :data:`READER_QOS`, :data:`RELAY_QOS`) and
  :func:`rclpy_qos`, which builds the rclpy profile inside a ROS shell;
- the header ``frame_id`` of every message (:data:`FRAME_ID`);
- the camera image codec (:func:`encode_image`, :func:`decode_image`);
- vehicle status values (:class:`Status`, equal to ``VehicleState.STATUS_*``);
- the policy's raw action <-> vehicle command mapping (:func:`raw_to_command`,
  :func:`command_to_raw`).

Pure: no rclpy or message modules at import time (numpy only), so the trainer's bag code and
the cores use it on a machine without ROS.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, TypeVar, cast

import numpy as np
import numpy.typing as npt

__all__ = [
    "FRAME_ID", "IMAGE_ENCODING", "IMAGE_HEIGHT_PX", "IMAGE_WIDTH_PX", "ImageError",
    "ImageFields", "QOS", "QosSpec", "READER_QOS", "RELAY_QOS", "Status", "command_to_raw",
    "decode_image", "encode_image", "expected_type", "is_rccmarl_topic", "parse_vehicle_topic",
    "raw_to_command", "rclpy_qos", "vehicle_namespace", "vehicle_topic", "vehicle_topic_glob",
]

# --- message types ------------------------------------------------------------------------------

T_CLOCK = "rosgraph_msgs/msg/Clock"
T_IMAGE = "sensor_msgs/msg/Image"
T_STEP_INFO = "rccmarl_msgs/msg/StepInfo"
T_STATE = "rccmarl_msgs/msg/VehicleState"
T_FEATURES = "rccmarl_msgs/msg/EncodedFeatures"
T_CONTROL = "rccmarl_msgs/msg/VehicleControl"
T_ATTACK_REPORT = "rccmarl_msgs/msg/AttackReport"
T_TRAFFIC = "rccmarl_msgs/msg/TrafficState"

# --- topics and services ------------------------------------------------------------------------

TOPIC_CLOCK = "/clock"
TOPIC_STEP_INFO = "/sim/step_info"
TOPIC_TRAFFIC = "/sim/traffic"
TOPIC_ATTACK_REPORT = "/attacker/report"
SERVICE_RESET_EPISODE = "/sim/reset_episode"

#: Topics below a vehicle's namespace ``/vehicle_k/`` (agents publish and subscribe them
#: relative to it).
LEAF_IMAGE = "camera/image_raw"
LEAF_ADV_IMAGE = "camera/image_adversarial"  # the attacker's shadow frames (not acted on)
LEAF_ATTACKED_IMAGE = "camera/image_attacked"  # the attacker's output the agents act on
LEAF_STATE = "state"
LEAF_FEATURES = "features"
#: the attacker's V2V output (channel:=features) the agents read with peer_features:=
LEAF_ATTACKED_FEATURES = "features_attacked"
LEAF_CONTROL = "control"
SERVICE_RELOAD_CHECKPOINT = "reload_checkpoint"  # an agent's, in its namespace

#: Type of every per-vehicle topic, by its name below ``/vehicle_k/``.
VEHICLE_LEAF_TYPES: dict[str, str] = {
    LEAF_IMAGE: T_IMAGE,
    LEAF_ADV_IMAGE: T_IMAGE,
    LEAF_ATTACKED_IMAGE: T_IMAGE,
    LEAF_STATE: T_STATE,
    LEAF_FEATURES: T_FEATURES,
    LEAF_ATTACKED_FEATURES: T_FEATURES,
    LEAF_CONTROL: T_CONTROL,
}
#: Type of every system-wide topic.
GLOBAL_TOPIC_TYPES: dict[str, str] = {
    TOPIC_CLOCK: T_CLOCK,
    TOPIC_STEP_INFO: T_STEP_INFO,
    TOPIC_ATTACK_REPORT: T_ATTACK_REPORT,
    TOPIC_TRAFFIC: T_TRAFFIC,
}

#: Graph markers: a recorder subscribes to PENDING until it matched every publisher it
#: records, then to READY; the sim does not step tick 0 while any recorder is pending.
GRAPH_MARKER_PREFIX = "/rccmarl/"  # markers only, never data
RECORDER_PENDING = GRAPH_MARKER_PREFIX + "recorder/pending"
RECORDER_READY = GRAPH_MARKER_PREFIX + "recorder/ready"

_VEHICLE_TOPIC = re.compile(r"^/vehicle_(\d+)/(.+)$")


def vehicle_namespace(vehicle_id: int) -> str:
    """ROS namespace of one vehicle: ``vehicle_namespace(2) == "/vehicle_2"``."""
    return f"/vehicle_{int(vehicle_id)}"


def vehicle_topic(vehicle_id: int, leaf: str) -> str:
    """Absolute topic of one vehicle, e.g. ``vehicle_topic(2, "state") == "/vehicle_2/state"``."""
    return f"{vehicle_namespace(vehicle_id)}/{leaf}"


def vehicle_topic_glob(leaf: str) -> str:
    """A topic filter for one leaf of every vehicle: ``"/vehicle_*/state"``."""
    return f"/vehicle_*/{leaf}"


def parse_vehicle_topic(topic: str) -> tuple[int, str] | None:
    """``"/vehicle_2/state"`` -> ``(2, "state")``; None for a topic outside any vehicle."""
    m = _VEHICLE_TOPIC.match(topic)
    if m is None:
        return None
    return int(m.group(1)), m.group(2)


def expected_type(topic: str) -> str | None:
    """The message type the project publishes on ``topic``, or None for a foreign topic."""
    if topic in GLOBAL_TOPIC_TYPES:
        return GLOBAL_TOPIC_TYPES[topic]
    parsed = parse_vehicle_topic(topic)
    if parsed is not None:
        return VEHICLE_LEAF_TYPES.get(parsed[1])
    return None


def is_rccmarl_topic(topic: str) -> bool:
    """True for ``/sim/...``, ``/vehicle_k/...`` and ``/attacker/...`` topics (not ``/clock``,
    which every ROS system has)."""
    return (topic.startswith("/sim/") or topic.startswith("/attacker/")
            or _VEHICLE_TOPIC.match(topic) is not None)


# --- QoS ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class QosSpec:
    """A QoS profile as plain data (history keep-last of ``depth``, or keep-all)."""

    depth: int
    reliable: bool = True
    transient_local: bool = False
    keep_all: bool = False


#: Every publisher and subscription of the lockstep system: reliable, volatile, keep last 50.
#: Lockstep keeps one tick in flight; the depth only absorbs bursts (no loss at 300 Hz).
QOS = QosSpec(depth=50)
#: Default queue depth of the recorder's subscriptions and the player's publishers (their
#: ``qos_depth`` parameter): a reader may keep more than the writers offer, and the recorder
#: needs the headroom while it writes large frames (docs/bags.md); QoS otherwise as :data:`QOS`.
RECORDER_DEPTH = 100
#: The attacker's relayed camera frames: a deeper queue, so frames passed on while an attack
#: runs are never overwritten before the agent took them.
RELAY_QOS = QosSpec(depth=500)
#: Every subscription of the sim, the agents, the attacker and the driver: as :data:`QOS`, but
#: keep-all. A keep-last reader queue is shared by all writers of its topic, so a flood of
#: junk from a foreign writer (or a burst while the node is busy) would evict the genuine
#: samples still waiting; keep-all never drops, and reliable delivery holds back the writers
#: instead (docs/security.md). History is not part of QoS matching: every writer still matches.
READER_QOS = QosSpec(depth=QOS.depth, keep_all=True)


def rclpy_qos(spec: QosSpec = QOS, *, depth: int | None = None, keep_all: bool = False,
              best_effort: bool = False) -> Any:
    """The ``rclpy.qos.QoSProfile`` of ``spec`` (rclpy is imported here, in the ROS shells
    only); ``depth``, ``keep_all`` and ``best_effort`` override the spec's values."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    reliable = spec.reliable and not best_effort
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if keep_all or spec.keep_all else HistoryPolicy.KEEP_LAST,
        depth=spec.depth if depth is None else int(depth),
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if spec.transient_local
                    else DurabilityPolicy.VOLATILE))


# --- header -------------------------------------------------------------------------------------

#: ``header.frame_id`` of every message the system publishes (the sim's world frame; the
#: agents' features and controls and the attacker's frames copy the header they answer).
FRAME_ID = "map"

# --- camera image codec -------------------------------------------------------------------------

IMAGE_ENCODING = "rgb8"
IMAGE_HEIGHT_PX = 80
IMAGE_WIDTH_PX = 160


class ImageError(ValueError):
    """An image message is not a usable rgb8 frame (encoding, size, step or data length)."""


@dataclass(frozen=True)
class ImageFields:
    """The fields of a ``sensor_msgs/Image`` apart from its header."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: bytes


def encode_image(image: npt.NDArray[np.uint8]) -> ImageFields:
    """A uint8 ``(H, W, 3)`` RGB array as ``sensor_msgs/Image`` rgb8 fields (step = 3 W)."""
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ImageError(f"image must be (H, W, 3) uint8, got {arr.shape} {arr.dtype}")
    h, w = int(arr.shape[0]), int(arr.shape[1])
    return ImageFields(height=h, width=w, encoding=IMAGE_ENCODING, is_bigendian=0, step=3 * w,
                       data=np.ascontiguousarray(arr).tobytes())


def decode_image(msg: Any, height: int = IMAGE_HEIGHT_PX, width: int = IMAGE_WIDTH_PX
                 ) -> npt.NDArray[np.uint8]:
    """An rgb8 ``sensor_msgs/Image`` (rclpy or rosbags object, or :class:`ImageFields`) of
    ``height`` x ``width`` -> uint8 ``(H, W, 3)`` array (a copy); :class:`ImageError` says
    what is wrong otherwise."""
    enc = msg.encoding
    if enc != IMAGE_ENCODING:
        raise ImageError(f"image encoding is {enc!r}, expected {IMAGE_ENCODING!r}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if (h, w) != (height, width):
        raise ImageError(f"image is {w}x{h}, expected {width}x{height} (width x height)")
    if step < w * 3:
        raise ImageError(f"image step {step} is shorter than a row ({w * 3} bytes)")
    data = msg.data
    if len(data) != step * h:
        raise ImageError(f"image has {len(data)} data bytes, expected step*height = "
                         f"{step * h}")
    buf = data if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    rows = np.asarray(buf, dtype=np.uint8).reshape(h, step)
    return np.ascontiguousarray(rows[:, : w * 3].reshape(h, w, 3))


# --- vehicle status -----------------------------------------------------------------------------

class Status(IntEnum):
    """Vehicle status; the numbers equal ``VehicleState.STATUS_*`` on the wire."""

    ACTIVE = 0
    GOAL = 1
    COLLISION_VEHICLE = 2
    COLLISION_OTHER = 3
    OFF_ROUTE = 4
    TIME_LIMIT = 5


# --- actions ------------------------------------------------------------------------------------

A = TypeVar("A")


def raw_to_command(raw_steer: A, raw_throttle: A) -> tuple[A, A]:
    """The policy's raw action in ``[0, 1]^2`` -> ``(steer [-1, 1] (+ left), throttle [0, 1])``:
    ``steer = 2 raw_steer - 1``, ``throttle = raw_throttle``. Works elementwise on floats,
    numpy arrays and torch tensors alike."""
    steer: Any = raw_steer
    return cast(A, 2.0 * steer - 1.0), raw_throttle


def command_to_raw(steer: A, throttle: A) -> tuple[A, A]:
    """Inverse of :func:`raw_to_command`: ``raw_steer = (steer + 1) / 2``,
    ``raw_throttle = throttle``."""
    value: Any = steer
    return cast(A, (value + 1.0) * 0.5), throttle
