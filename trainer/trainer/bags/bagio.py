"""rosbag2 (MCAP, CDR) input and output without ROS: typestore, writer, crash-tolerant reader.

Everything here is pure Python on top of ``rosbags`` and ``mcap``; nothing imports rclpy or the
generated message modules, so the trainer reads and writes bags on a machine without ROS.

- :func:`typestore` is the ROS 2 Jazzy standard types plus ``rccmarl_msgs`` registered from the
  ``.msg`` text (found through the ament index, else in the source tree). Its CDR bytes and
  RIHS01 type hashes equal rclpy's, so bags written here open in ``ros2 bag``, Foxglove and the
  ``mcap`` CLI, and bags recorded from the live system deserialise here.
- :class:`BagWriter` writes a rosbag2 MCAP bag with small chunks that are flushed to the file as
  they close, so a writer killed by SIGKILL loses at most the chunk it was filling.
- :func:`write_episodes` turns :class:`~trainer.bags.schema.EpisodeData` into exactly the topics,
  types, stamps and field values the live system publishes (docs/architecture.md, "Bags").
- :func:`open_bag` reads a bag directory or a single storage file (mcap or sqlite3, written by
  any rosbag2 writer); when ``metadata.yaml`` is missing or stale, or the MCAP file has no
  summary because its writer died, it streams the MCAP records directly and recovers every
  message up to the last complete chunk (:attr:`OpenedBag.recovered`).
"""

from __future__ import annotations

import functools
import logging
import os
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Channel as McapChannel
from mcap.records import Footer as McapFooter
from mcap.records import Message as McapMessage
from mcap.records import Schema as McapSchema
from mcap.stream_reader import StreamReader
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.errors import ReaderError, WriterError
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from rccmarl_common import contract as wire
from rccmarl_common.contract import (
    GLOBAL_TOPIC_TYPES,
    LEAF_ADV_IMAGE,
    LEAF_ATTACKED_IMAGE,
    LEAF_CONTROL,
    LEAF_FEATURES,
    LEAF_IMAGE,
    LEAF_STATE,
    T_ATTACK_REPORT,
    T_CLOCK,
    T_CONTROL,
    T_FEATURES,
    T_IMAGE,
    T_STATE,
    T_STEP_INFO,
    T_TRAFFIC,
    TOPIC_ATTACK_REPORT,
    TOPIC_CLOCK,
    TOPIC_STEP_INFO,
    TOPIC_TRAFFIC,
    VEHICLE_LEAF_TYPES,
    expected_type,
    is_rccmarl_topic,
    parse_vehicle_topic,
    vehicle_topic,
)
from trainer.bags.schema import IMAGE_SHAPE, EpisodeData, pre_action_risk
from trainer.errors import TrainerError

__all__ = [
    # the wire contract's names, re-exported for the bag readers
    "GLOBAL_TOPIC_TYPES", "LEAF_ADV_IMAGE", "LEAF_ATTACKED_IMAGE", "LEAF_CONTROL",
    "LEAF_FEATURES", "LEAF_IMAGE", "LEAF_STATE", "T_ATTACK_REPORT", "T_CLOCK", "T_CONTROL",
    "T_FEATURES", "T_IMAGE", "T_STATE", "T_STEP_INFO", "T_TRAFFIC", "TOPIC_ATTACK_REPORT",
    "TOPIC_CLOCK", "TOPIC_STEP_INFO", "TOPIC_TRAFFIC", "VEHICLE_LEAF_TYPES", "expected_type",
    "is_rccmarl_topic",
    "BagError",
    "BagWriter",
    "deserialize",
    "OpenedBag",
    "RawMessage",
    "WriteSummary",
    "find_msg_dir",
    "make_typestore",
    "open_bag",
    "parse_vehicle_topic",
    "typestore",
    "vehicle_topic",
    "write_episodes",
]

_LOG = logging.getLogger(__name__)


class BagError(TrainerError):
    """A bag is missing, empty, damaged, foreign, or lacks the topics the reader needs."""


# --- names: topics and types, QoS (the wire contract, rccmarl_common.contract) ------------------

#: The custom message types of the project, registered from their .msg files.
RCCMARL_MSG_NAMES = ("AttackReport", "EncodedFeatures", "StepInfo", "TrafficState",
                     "VehicleControl", "VehicleState")

#: Offered QoS written into the bag's topic metadata: what the live system uses
#: (:data:`rccmarl_common.contract.QOS`), so ``ros2 bag play`` republishes with the same contract.
LIVE_QOS = Qos(
    history=QosHistory.KEEP_LAST,
    depth=wire.QOS.depth,
    reliability=QosReliability.RELIABLE if wire.QOS.reliable else QosReliability.BEST_EFFORT,
    durability=(QosDurability.TRANSIENT_LOCAL if wire.QOS.transient_local
                else QosDurability.VOLATILE),
    deadline=QosTime(sec=0, nsec=0),
    lifespan=QosTime(sec=0, nsec=0),
    liveliness=QosLiveliness.AUTOMATIC,
    liveliness_lease_duration=QosTime(sec=0, nsec=0),
    avoid_ros_namespace_conventions=False,
)

#: Nanoseconds per tick at the project's fixed 10 Hz.
DT_NS = 100_000_000


# --- typestore --------------------------------------------------------------------------------

def find_msg_dir() -> Path:
    """Directory holding the ``rccmarl_msgs`` .msg files.

    The installed package (first prefix in ``AMENT_PREFIX_PATH`` that has it in its ament
    index) wins, because that is what rclpy's message modules were generated from; the source
    tree (``<repo>/rccmarl_msgs/msg``) is the fallback for a machine without the build.
    """
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if not prefix:
            continue
        marker = Path(prefix, "share", "ament_index", "resource_index", "packages",
                      "rccmarl_msgs")
        msg_dir = Path(prefix, "share", "rccmarl_msgs", "msg")
        if marker.is_file() and msg_dir.is_dir():
            return msg_dir
    # trainer/trainer/bags/bagio.py: parents[3] is the repository root
    repo_dir = Path(__file__).resolve().parents[3] / "rccmarl_msgs" / "msg"
    if repo_dir.is_dir():
        return repo_dir
    raise BagError(
        "cannot find the rccmarl_msgs .msg files: neither an installed rccmarl_msgs in "
        f"AMENT_PREFIX_PATH nor the source tree {repo_dir}; source the workspace's setup.bash "
        "or run from a checkout"
    )


def make_typestore(msg_dir: Path | None = None) -> Typestore:
    """A new typestore: ROS 2 Jazzy standard types plus rccmarl_msgs from ``msg_dir``."""
    store = get_typestore(Stores.ROS2_JAZZY)
    directory = find_msg_dir() if msg_dir is None else Path(msg_dir)
    types: dict[str, Any] = {}
    for name in RCCMARL_MSG_NAMES:
        path = directory / f"{name}.msg"
        if not path.is_file():
            raise BagError(f"message definition {path} is missing; rccmarl_msgs is incomplete")
        types.update(get_types_from_msg(path.read_text(encoding="utf8"),
                                        f"rccmarl_msgs/msg/{name}"))
    store.register(types)
    return store


@functools.cache
def typestore() -> Typestore:
    """The process-wide typestore (built once; see :func:`make_typestore`)."""
    return make_typestore()


#: Fields appended in schema v2 (fault and intruder bookkeeping, message tags). Bags written
#: before them hold the v1 layout, which :func:`deserialize` still reads (the new fields then
#: read as empty).
V2_FIELDS = {
    "StepInfo": ("unresponsive", "neighbours_timed_out", "foreign_writers",
                 "rejected_controls"),
    "VehicleControl": ("auth_tag",),
    "EncodedFeatures": ("auth_tag",),
    "VehicleState": ("auth_tag",),  # v3 (signed states); read the same way
}


@functools.cache
def legacy_typestore() -> Typestore:
    """The v1 types (the .msg files without :data:`V2_FIELDS`), for bags recorded before."""
    store = get_typestore(Stores.ROS2_JAZZY)
    directory = find_msg_dir()
    types: dict[str, Any] = {}
    for name in RCCMARL_MSG_NAMES:
        lines = (directory / f"{name}.msg").read_text(encoding="utf8").splitlines()
        drop = V2_FIELDS.get(name, ())
        kept = [ln for ln in lines if not (len(ln.split()) > 1 and ln.split()[1] in drop)]
        types.update(get_types_from_msg("\n".join(kept) + "\n", f"rccmarl_msgs/msg/{name}"))
    store.register(types)
    return store


def deserialize(data: bytes | memoryview, msgtype: str) -> Any:
    """Decode CDR bytes of ``msgtype``, in the current layout or, failing that, in v1 (a bag
    recorded before schema v2); the v2 fields of a v1 message are filled with empty arrays.
    Raises the decoder's error when neither layout fits."""
    try:
        return typestore().deserialize_cdr(data, msgtype)
    except Exception:
        name = msgtype.rsplit("/", 1)[-1]
        if name not in V2_FIELDS:
            raise
    msg = legacy_typestore().deserialize_cdr(data, msgtype)
    for fname in V2_FIELDS[name]:
        setattr(msg, fname, np.zeros(0, dtype=np.uint8))
    return msg


# --- writing ------------------------------------------------------------------------------------

class _FlushingMcapStorage(McapWriter):
    """rosbags' MCAP storage with a configurable chunk size and chunks pushed to the OS at once.

    Stock rosbags buffers a 1 MiB chunk in memory and then leaves it in the file object's
    buffer; a SIGKILL loses both. Here every closed chunk is flushed (so it survives the death
    of the process; ``fsync`` additionally survives a power loss), and :meth:`flush_now` closes
    a partly filled chunk on demand (the recorder calls it on a timer).
    """

    chunk_size_bytes: int = 256 * 1024
    fsync: bool = False

    def write(self, connection: Any, timestamp: int, data: bytes | memoryview) -> None:
        """Append one message; close and flush the chunk once it exceeds the chunk size."""
        super().write(connection, timestamp, data)
        if self.chunk.bio.tell() >= self.chunk_size_bytes:
            self.flush_now()

    def flush_now(self) -> None:
        """Close the pending chunk (if it holds anything) and push the file to the OS."""
        if self.chunk.bio.tell():
            self.close_chunk()
        self.bio.flush()
        if self.fsync:
            os.fsync(self.bio.fileno())


class _Rosbag2Writer(Writer):
    """rosbags' rosbag2 writer using :class:`_FlushingMcapStorage` for MCAP."""

    STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: _FlushingMcapStorage}


@dataclass(frozen=True)
class WriteSummary:
    """What a writer put into a bag."""

    path: Path
    message_counts: dict[str, int]
    start_time_ns: int
    end_time_ns: int  # log time of the last message
    next_time_ns: int  # sim time of the tick after the last one (to continue monotonic time)
    size_bytes: int

    @property
    def num_messages(self) -> int:
        """Total number of messages written."""
        return sum(self.message_counts.values())


class BagWriter:
    """Write a rosbag2 MCAP bag (CDR), one connection per topic, flushing small chunks.

    Use as a context manager. ``write_raw`` takes CDR bytes (the recorder's raw subscription
    data); ``write`` serialises a rosbags message object with the typestore.
    """

    def __init__(self, path: str | os.PathLike[str], *, chunk_size_bytes: int = 256 * 1024,
                 fsync: bool = False, custom_data: dict[str, str] | None = None,
                 store: Typestore | None = None) -> None:
        if chunk_size_bytes < 1024:
            raise BagError(f"chunk_size_bytes={chunk_size_bytes} is too small; use >= 1024")
        self.path = Path(path)
        self.store = typestore() if store is None else store
        self._chunk_size_bytes = int(chunk_size_bytes)
        self._fsync = bool(fsync)
        try:
            self._writer = _Rosbag2Writer(self.path, version=9,
                                          storage_plugin=StoragePlugin.MCAP)
        except WriterError as exc:
            raise BagError(f"cannot create bag {self.path}: {exc} (choose a new output path)"
                           ) from None
        for key, value in (custom_data or {}).items():
            self._writer.set_custom_data(key, value)
        self._connections: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.first_time_ns: int | None = None
        self.last_time_ns: int = 0
        self._open = False

    def open(self) -> BagWriter:
        """Create the bag directory (it must not exist) and the MCAP file."""
        try:
            self._writer.open()
        except WriterError as exc:
            raise BagError(f"cannot create bag {self.path}: {exc}") from None
        except OSError as exc:
            raise BagError(f"cannot create bag {self.path}: {exc}") from None
        storage = self._writer.storage
        assert isinstance(storage, _FlushingMcapStorage)
        storage.chunk_size_bytes = self._chunk_size_bytes
        storage.fsync = self._fsync
        self._open = True
        return self

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Register ``topic`` with ``msgtype`` (must be in the typestore); idempotent."""
        if topic in self._connections:
            known = self._connections[topic].msgtype
            if known != msgtype:
                raise BagError(f"{self.path}: topic {topic} already has type {known}, "
                               f"cannot also record it as {msgtype}")
            return
        if msgtype not in self.store.types:
            raise BagError(f"{self.path}: message type {msgtype} of {topic} is unknown to the "
                           "typestore (only ROS 2 Jazzy standard types and rccmarl_msgs are)")
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self.store, offered_qos_profiles=[LIVE_QOS])
        self.counts[topic] = 0

    def has_topic(self, topic: str) -> bool:
        """True once ``topic`` has a connection in the bag."""
        return topic in self._connections

    def write_raw(self, topic: str, timestamp_ns: int, data: bytes | memoryview,
                  msgtype: str | None = None) -> None:
        """Write CDR bytes on ``topic`` with log time ``timestamp_ns``."""
        if topic not in self._connections:
            if msgtype is None:
                raise BagError(f"{self.path}: write on unregistered topic {topic}")
            self.add_topic(topic, msgtype)
        self._writer.write(self._connections[topic], int(timestamp_ns), data)
        self.counts[topic] += 1
        if self.first_time_ns is None:
            self.first_time_ns = int(timestamp_ns)
        self.last_time_ns = max(self.last_time_ns, int(timestamp_ns))

    def write(self, topic: str, msg: Any, timestamp_ns: int) -> None:
        """Serialise a rosbags message object and write it on ``topic``."""
        msgtype = msg.__msgtype__
        self.write_raw(topic, timestamp_ns, self.store.serialize_cdr(msg, msgtype), msgtype)

    def flush(self) -> None:
        """Close the chunk being filled and hand it to the OS (a SIGKILL then loses nothing)."""
        storage = self._writer.storage
        if isinstance(storage, _FlushingMcapStorage):
            storage.flush_now()

    def close(self) -> None:
        """Write the MCAP summary and metadata.yaml; idempotent."""
        if self._open:
            self._open = False
            self._writer.close()

    def size_bytes(self) -> int:
        """Bytes on disk of the bag directory so far."""
        return sum(p.stat().st_size for p in self.path.glob("*") if p.is_file())


# --- message construction (rosbags objects, same field values as the live nodes) ---------------

def _header(store: Typestore, stamp_ns: int, frame_id: str = wire.FRAME_ID) -> Any:
    time_t = store.types["builtin_interfaces/msg/Time"]
    header_t = store.types["std_msgs/msg/Header"]
    return header_t(stamp=time_t(sec=int(stamp_ns // 1_000_000_000),
                                 nanosec=int(stamp_ns % 1_000_000_000)), frame_id=frame_id)


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def make_clock(store: Typestore, stamp_ns: int) -> Any:
    """``rosgraph_msgs/Clock`` at ``stamp_ns``."""
    time_t = store.types["builtin_interfaces/msg/Time"]
    return store.types[T_CLOCK](clock=time_t(sec=int(stamp_ns // 1_000_000_000),
                                              nanosec=int(stamp_ns % 1_000_000_000)))


def make_image(store: Typestore, stamp_ns: int, image: np.ndarray,
               frame_id: str = wire.FRAME_ID) -> Any:
    """``sensor_msgs/Image`` rgb8 from a ``(80, 160, 3)`` uint8 array (the contract's codec)."""
    fields = wire.encode_image(np.asarray(image, dtype=np.uint8))
    return store.types[T_IMAGE](
        header=_header(store, stamp_ns, frame_id), height=fields.height, width=fields.width,
        encoding=fields.encoding, is_bigendian=fields.is_bigendian, step=fields.step,
        data=np.frombuffer(fields.data, dtype=np.uint8).copy())


def image_to_array(msg: Any) -> np.ndarray | None:
    """``sensor_msgs/Image`` -> ``(80, 160, 3)`` uint8 copy, or None if it is not 160x80 rgb8."""
    h, w, _ = IMAGE_SHAPE
    try:
        return wire.decode_image(msg, h, w)
    except wire.ImageError:
        return None


# --- write_episodes --------------------------------------------------------------------------

def _extra(ep: EpisodeData, name: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    """``ep.extra[name]`` checked against ``shape`` (zeros of that shape when absent)."""
    if name not in ep.extra:
        return np.zeros(shape, dtype=dtype)
    arr = np.asarray(ep.extra[name], dtype=dtype)
    if arr.shape != shape:
        raise BagError(f"episode {ep.episode}: extra[{name!r}] has shape {arr.shape}, "
                       f"expected {shape}")
    return arr


def _traffic_extra(ep: EpisodeData) -> tuple[np.ndarray, np.ndarray] | None:
    """``(traffic_ids (T, M), traffic_pose (T, M, 4))`` of an episode, or None without."""
    if "traffic_ids" not in ep.extra:
        return None
    ids = np.asarray(ep.extra["traffic_ids"], dtype=np.int64)
    if ids.ndim != 2 or ids.shape[0] != ep.num_ticks:
        raise BagError(f"episode {ep.episode}: extra['traffic_ids'] has shape {ids.shape}, "
                       f"expected ({ep.num_ticks}, M)")
    pose = _extra(ep, "traffic_pose", (*ids.shape, 4), np.float64)
    return ids, pose


def make_traffic(store: Typestore, stamp_ns: int, episode: int, tick: int, ids: np.ndarray,
                 pose: np.ndarray, length_m: float = 4.5, width_m: float = 1.8) -> Any:
    """``rccmarl_msgs/TrafficState`` of one tick from padded rows (id 0 = empty slot); the body
    size defaults to SimConfig's."""
    keep = np.asarray(ids) > 0
    p = np.asarray(pose, dtype=np.float64)[keep]
    return store.types[T_TRAFFIC](
        header=_header(store, stamp_ns), episode=episode, tick=tick,
        vehicle_ids=np.asarray(ids, dtype=np.uint32)[keep], x_m=p[:, 0].copy(),
        y_m=p[:, 1].copy(), yaw_rad=p[:, 2].astype(np.float32),
        speed_mps=p[:, 3].astype(np.float32), length_m=length_m, width_m=width_m)


def write_episodes(path: str | os.PathLike[str], episodes: Sequence[EpisodeData], *,
                   start_time_ns: int = 0, checkpoint_id: str = "",
                   chunk_size_bytes: int = 1024 * 1024, writer_name: str = "collector",
                   ) -> WriteSummary:
    """Write episodes as the live system would have published them (one new bag at ``path``).

    Per episode of ``T`` rows, ticks ``0..T`` are written at sim times ``start + i * 0.1 s``,
    monotonic across episodes (the episode after one ending at tick ``T`` starts one tick
    later). Tick ``t < T``: ``/clock``, then per vehicle ``camera/image_raw`` (+
    ``camera/image_adversarial`` if ``adv_images``) and ``state``, then ``/sim/step_info``, then
    per *alive* vehicle ``features`` and ``control`` (done vehicles act no more, as live).
    Tick ``T`` (terminal, ``episode_done``) has ``/clock`` and ``/sim/step_info`` only: it
    carries the reward, done and status of the last row (the reward of the action at tick
    ``t`` is in the step info of tick ``t + 1``).

    Field values: ``state`` from ``numeric``, ``positions``, status ``status[t-1]`` (ACTIVE at
    tick 0), ``done = not alive[t]``; ``control`` from ``raw_actions`` (steer = 2 raw0 - 1,
    throttle = raw1), ``log_probs``, ``values``, ``safety``; ``step_info`` from
    ``rewards``/``dones``/``status`` and the post-action ``p_tot``, ``credit``,
    ``p_tot_system`` of row ``t - 1`` (tick 0: the episode's initial-risk extras), so each
    step info carries the risk of the state at its own tick, as the live sim's does. Action
    fields of rows with ``alive = False`` are not written (they read back as zeros).
    Optional extras written when present in ``episode.extra``: ``features`` (T, N, F) float32
    (else the EncodedFeatures carry an empty vector, and the bag's custom data says
    ``rccmarl.features: empty``), ``yaw_rad`` (T, N), ``pairwise_risk`` (T, N, N),
    ``geometry`` (scalar), and the surrounding traffic ``traffic_ids`` (T, M) int (0 = empty
    slot) with ``traffic_pose`` (T, M, 4) x_m, y_m, yaw_rad, speed_mps, written as
    ``/sim/traffic`` at ticks ``t < T`` (before the step info, as the sim publishes it). Fields the
    schema does not hold (goal, length, route progress) are written as zeros.
    Log time of every message = its header stamp (sim time); the live recorder uses receive
    time instead, which the dataset does not rely on.
    """
    store = typestore()
    has_features = any("features" in ep.extra for ep in episodes)
    custom = {"rccmarl.writer": writer_name,
              "rccmarl.features": "kept" if has_features else "empty"}
    with BagWriter(path, chunk_size_bytes=chunk_size_bytes, custom_data=custom) as bag:
        now_ns = int(start_time_ns)
        first_ns = now_ns
        for ep in episodes:
            ep.validate()
            now_ns = _write_episode(bag, store, ep, now_ns, checkpoint_id)
        bag.flush()
        counts = dict(bag.counts)
        end_ns = bag.last_time_ns
    return WriteSummary(path=Path(path), message_counts=counts, start_time_ns=first_ns,
                        end_time_ns=end_ns, next_time_ns=now_ns,
                        size_bytes=sum(p.stat().st_size for p in Path(path).glob("*")))


def _write_episode(bag: BagWriter, store: Typestore, ep: EpisodeData, t0_ns: int,
                   checkpoint_id: str) -> int:
    """Write one episode starting at sim time ``t0_ns``; return the sim time after its end."""
    t_rows, n = ep.num_ticks, ep.num_agents
    vids = [int(v) for v in ep.vehicle_ids]
    feats = ep.extra.get("features")
    feat_arr = None if feats is None else np.asarray(feats, dtype=np.float32)
    if feat_arr is not None and feat_arr.shape[:2] != (t_rows, n):
        raise BagError(f"episode {ep.episode}: extra['features'] has shape {feat_arr.shape}, "
                       f"expected ({t_rows}, {n}, F)")
    yaw = _extra(ep, "yaw_rad", (t_rows, n), np.float64)
    # Risk of the state at each tick 0..T: the initial extras, then each row's post-action risk.
    pre_p, pre_credit, pre_sys = pre_action_risk(ep)
    risk_p = np.concatenate([pre_p, ep.p_tot[-1:]], axis=0) if t_rows else pre_p
    risk_credit = np.concatenate([pre_credit, ep.credit[-1:]], axis=0) if t_rows else pre_credit
    risk_sys = np.concatenate([pre_sys, ep.p_tot_system[-1:]]) if t_rows else pre_sys
    pairwise = _extra(ep, "pairwise_risk", (t_rows, n, n), np.float32)
    traffic = _traffic_extra(ep)
    types = store.types
    # done[t] per vehicle as the sim reports it at tick t (it stays done until the episode ends)
    done_at = np.zeros((t_rows + 1, n), dtype=bool)
    done_at[:t_rows] = ~ep.alive
    done_at[t_rows] = ~ep.alive[-1] | ep.dones[-1] if t_rows else False
    for tick in range(t_rows + 1):
        stamp = t0_ns + tick * DT_NS
        bag.write(TOPIC_CLOCK, make_clock(store, stamp), stamp)
        last = tick == t_rows
        if not last:
            for j, vid in enumerate(vids):
                _write_sensors(bag, store, ep, tick, j, vid, stamp, float(yaw[tick, j]),
                               bool(done_at[tick, j]))
            if traffic is not None:
                bag.write(TOPIC_TRAFFIC, make_traffic(store, stamp, int(ep.episode), tick,
                                                      traffic[0][tick], traffic[1][tick]),
                          stamp)
        prev = tick - 1
        info = types[T_STEP_INFO](
            header=_header(store, stamp), episode=int(ep.episode), tick=tick,
            scenario=str(ep.scenario), geometry=int(ep.extra.get("geometry", 0)),
            seed=int(ep.seed), vehicle_ids=np.asarray(vids, dtype=np.uint32),
            reward=(ep.rewards[prev] if tick else np.zeros(n)).astype(np.float32),
            done=done_at[tick].copy(),
            status=(ep.status[prev] if tick else np.zeros(n)).astype(np.uint8),
            p_tot=risk_p[tick].astype(np.float32),
            credit=risk_credit[tick].astype(np.float32),
            pairwise_risk=(np.zeros((n, n)) if last else pairwise[tick]).astype(
                np.float32).reshape(-1),
            p_tot_system=float(risk_sys[tick]),
            control_timed_out=np.zeros(n, dtype=bool), episode_done=last,
            unresponsive=np.zeros(n, dtype=bool), neighbours_timed_out=np.zeros(n, dtype=bool),
            foreign_writers=np.zeros(n, dtype=np.uint32),
            rejected_controls=np.zeros(n, dtype=np.uint32))
        bag.write(TOPIC_STEP_INFO, info, stamp)
        if last:
            break
        for j, vid in enumerate(vids):
            if ep.alive[tick, j]:
                _write_agent(bag, store, ep, tick, j, vid, stamp,
                             np.zeros(0, np.float32) if feat_arr is None else feat_arr[tick, j],
                             checkpoint_id)
    return t0_ns + (t_rows + 1) * DT_NS


def _write_sensors(bag: BagWriter, store: Typestore, ep: EpisodeData, tick: int, j: int,
                   vid: int, stamp: int, yaw: float, done: bool) -> None:
    """Agent ``j``'s camera frame (and stored adversarial frame) and state at ``tick``."""
    bag.write(vehicle_topic(vid, LEAF_IMAGE), make_image(store, stamp, ep.images[tick, j]),
              stamp)
    if ep.adv_images is not None:
        bag.write(vehicle_topic(vid, LEAF_ADV_IMAGE),
                  make_image(store, stamp, ep.adv_images[tick, j]), stamp)
    num = ep.numeric[tick, j]
    state = store.types[T_STATE](
        header=_header(store, stamp), vehicle_id=vid, episode=int(ep.episode), tick=tick,
        throttle=float(num[0]), velocity_mps=float(num[1]), steer=float(num[2]),
        center_offset_m=float(num[3]), heading_error_rad=float(num[4]),
        x_m=float(ep.positions[tick, j, 0]), y_m=float(ep.positions[tick, j, 1]),
        yaw_rad=yaw, length_m=0.0, width_m=0.0,
        goal_x_m=0.0, goal_y_m=0.0, distance_to_goal_m=0.0, route_progress=0.0,
        status=int(ep.status[tick - 1, j]) if tick else int(wire.Status.ACTIVE),
        done=done, auth_tag=np.zeros(0, dtype=np.uint8))
    bag.write(vehicle_topic(vid, LEAF_STATE), state, stamp)


def _write_agent(bag: BagWriter, store: Typestore, ep: EpisodeData, tick: int, j: int,
                 vid: int, stamp: int, fvec: np.ndarray, checkpoint_id: str) -> None:
    """Live agent ``j``'s shared features and control at ``tick``."""
    types = store.types
    bag.write(vehicle_topic(vid, LEAF_FEATURES), types[T_FEATURES](
        header=_header(store, stamp), vehicle_id=vid, episode=int(ep.episode),
        tick=tick, checkpoint_id=checkpoint_id, x_m=float(ep.positions[tick, j, 0]),
        y_m=float(ep.positions[tick, j, 1]), done=False,
        features=np.ascontiguousarray(fvec, dtype=np.float32),
        auth_tag=np.zeros(0, dtype=np.uint8)), stamp)
    raw = np.asarray(ep.raw_actions[tick, j], dtype=np.float32)
    steer, throttle = wire.raw_to_command(raw[0], raw[1])
    bag.write(vehicle_topic(vid, LEAF_CONTROL), types[T_CONTROL](
        header=_header(store, stamp), vehicle_id=vid, episode=int(ep.episode),
        tick=tick, steer=float(steer), throttle=float(throttle),
        raw_action=raw.copy(), log_prob=float(ep.log_probs[tick, j]),
        value=float(ep.values[tick, j]), safety=float(ep.safety[tick, j]),
        deterministic=False, neighbours_used=0, neighbours_timed_out=False,
        checkpoint_id=checkpoint_id, auth_tag=np.zeros(0, dtype=np.uint8)), stamp)


# --- reading ------------------------------------------------------------------------------------

#: what a damaged-bag error tells the user to do
REPAIR = ("repair it with `ros2 run trainer bag_repair BAG NEW_BAG` (copies every readable "
          "chunk into a fresh bag), or `ros2 bag reindex BAG` on a ROS 2 install")

@dataclass(frozen=True)
class RawMessage:
    """One serialised message from a bag: topic, type name, log time and CDR bytes."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes | memoryview


@dataclass
class OpenedBag:
    """A bag opened for one pass over its messages (see :func:`open_bag`)."""

    path: Path
    files: list[Path]
    recovered: bool = False  # read by streaming the MCAP, not through metadata/summary
    notes: list[str] = field(default_factory=list)
    topics: dict[str, str] = field(default_factory=dict)  # known up front (empty if recovered)
    _reader: Reader | None = None

    def messages(self) -> Iterator[RawMessage]:
        """Yield every message once, in log-time order (file order when recovered).

        When recovering, :attr:`topics` and :attr:`notes` fill in as the stream is read.
        """
        if self._reader is not None:
            try:
                with self._reader as reader:
                    for conn, ts, data in reader.messages():
                        yield RawMessage(conn.topic, conn.msgtype, int(ts), data)
            except (ReaderError, McapError, struct.error, ValueError, EOFError) as exc:
                raise BagError(f"{self.path}: bag is damaged, reading failed: {exc}; {REPAIR}"
                               ) from None
            return
        for path in self.files:
            yield from self._stream_mcap(path)

    def _stream_mcap(self, path: Path) -> Iterator[RawMessage]:
        """Stream one MCAP file record by record up to its last complete record."""
        channels: dict[int, tuple[str, str]] = {}
        schemas: dict[int, str] = {}
        count = 0
        with path.open("rb") as fh:
            reader = StreamReader(fh, record_size_limit=1 << 30)
            complete = False
            try:
                for rec in reader.records:
                    if isinstance(rec, McapSchema):
                        schemas[rec.id] = rec.name
                    elif isinstance(rec, McapChannel):
                        channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                        self.topics.setdefault(rec.topic, channels[rec.id][1])
                    elif isinstance(rec, McapMessage):
                        chan = channels.get(rec.channel_id)
                        if chan is None:
                            continue
                        count += 1
                        yield RawMessage(chan[0], chan[1], int(rec.log_time), rec.data)
                    elif isinstance(rec, McapFooter):
                        complete = True
            except InvalidMagic:
                raise BagError(f"{path}: not an MCAP file (bad magic bytes); the bag is "
                               "damaged or of another format") from None
            except (EndOfFile, McapError, struct.error, ValueError, EOFError) as exc:
                # Expected for a writer killed mid-chunk: everything before is intact.
                _LOG.debug("stream of %s ended: %r", path, exc)
        if not complete:
            self.notes.append(f"{path.name}: truncated (writer did not close it); recovered "
                              f"{count} messages up to the last complete chunk")
        elif count:
            self.notes.append(f"{path.name}: read without metadata.yaml ({count} messages)")


def open_bag(path: str | os.PathLike[str]) -> OpenedBag:
    """Open a rosbag2 bag directory, or a single ``.mcap`` / ``.db3`` file, for reading.

    Raises :class:`BagError` (naming the path) when it does not exist or holds no storage file.
    A bag whose metadata.yaml is missing or unreadable, or whose MCAP summary is missing, is
    read by streaming its MCAP files and marked ``recovered``.
    """
    p = Path(path)
    if not p.exists():
        raise BagError(f"{p}: no such bag (the path does not exist)")
    if p.is_dir():
        files = sorted([*p.glob("*.mcap"), *p.glob("*.db3")])
        if not files:
            what = ("has a metadata.yaml but no storage file" if (p / "metadata.yaml").exists()
                    else "is not a rosbag2 bag: no metadata.yaml and no .mcap/.db3 file")
            raise BagError(f"{p}: bag is empty or incomplete: the directory {what}")
    else:
        if p.suffix not in (".mcap", ".db3"):
            raise BagError(f"{p}: not a bag (expected a rosbag2 directory, .mcap or .db3)")
        files = [p]
    mcaps = [f for f in files if f.suffix == ".mcap"]
    for f in files:
        if f.stat().st_size == 0:
            raise BagError(f"{p}: bag is empty: {f.name} has 0 bytes (the writer died before "
                           "writing anything)")
    if p.is_dir() and not (p / "metadata.yaml").exists():
        if not mcaps:
            raise BagError(f"{p}: no metadata.yaml, and only sqlite3 storage, which cannot be "
                           "recovered without it; reindex it with `ros2 bag reindex`")
        return OpenedBag(p, mcaps, recovered=True,
                         notes=[f"{p.name}: no metadata.yaml (the recorder did not close the "
                                "bag); reading the MCAP files directly"])
    reader = Reader(p)
    try:
        reader.open()
    except (ReaderError, McapError, struct.error, ValueError, EOFError, OSError) as exc:
        if mcaps:
            return OpenedBag(p, mcaps, recovered=True,
                             notes=[f"{p.name}: metadata or MCAP summary unusable ({exc}); "
                                    "reading the MCAP files directly"])
        raise BagError(f"{p}: bag is damaged: {exc}; {REPAIR}") from None
    topics = {c.topic: c.msgtype for c in reader.connections}
    reader.close()
    return OpenedBag(p, files, topics=topics, _reader=Reader(p))
