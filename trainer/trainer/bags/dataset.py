"""Read rosbag2 bags of the live system (or of the collector) into :class:`EpisodeData`.

Pure: no rclpy, no message modules (messages are decoded with
:func:`trainer.bags.bagio.typestore`).

Join. Per file, messages are indexed by ``(episode, tick)`` (step info), ``(vehicle, episode,
tick)`` (state, control, features) and ``(vehicle, header stamp)`` (images: a camera frame
carries no tick, its stamp equals the state's). Row ``t`` of an episode needs the step info of
ticks ``t`` and ``t + 1`` (the reward, done and status of the action at ``t`` arrive with tick
``t + 1``) and, per vehicle, the state; per *alive* vehicle also the clean image, the control
and (when the episode has any) the adversarial image. Done vehicles' rows are kept with
``alive = False`` and zero action fields; the loss masks them.

Nothing is padded silently: the first tick whose row is incomplete cuts the episode there (the
rows before it are kept, ``truncated = True``), and every problem is counted per topic in the
:class:`DatasetReport` (``"ticks with state but no control (/vehicle_2/control)": 3``). Ticks
are counted over the whole bag, also after a cut, so the report shows how much is wrong.
"""

from __future__ import annotations

import logging
import os
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rccmarl_common import contract as wire
from trainer.bags.bagio import BagError, deserialize, image_to_array, open_bag, stamp_to_ns
from trainer.bags.schema import IMAGE_SHAPE, NUM_NUMERIC, EpisodeData, initial_risk_extra

__all__ = ["DatasetReport", "DatasetResult", "load_episodes"]

_LOG = logging.getLogger(__name__)


@dataclass
class DatasetReport:
    """What was read, what was recovered, and what was missing or misaligned (with counts)."""

    files: list[str] = field(default_factory=list)
    recovered: list[str] = field(default_factory=list)  # bags read from a truncated stream
    notes: list[str] = field(default_factory=list)
    message_counts: Counter[str] = field(default_factory=Counter)  # per topic, all files
    missing: Counter[str] = field(default_factory=Counter)  # "ticks with X but no Y (topic)"
    undecodable: Counter[str] = field(default_factory=Counter)  # per topic
    duplicates: Counter[str] = field(default_factory=Counter)  # per topic (same tick twice)
    episodes_loaded: int = 0
    episodes_dropped: int = 0  # no complete row at all
    episodes_cut: int = 0  # ended early at an incomplete row
    ticks_loaded: int = 0
    ticks_dropped: int = 0  # ticks after a cut or in a dropped episode

    @property
    def clean(self) -> bool:
        """True when nothing was missing, undecodable, duplicated, cut or recovered."""
        return not (self.missing or self.undecodable or self.duplicates or self.recovered
                    or self.episodes_cut or self.episodes_dropped)

    def summary(self) -> str:
        """Multi-line human-readable report."""
        lines = [f"files: {len(self.files)} ({', '.join(self.files)})",
                 f"episodes: {self.episodes_loaded} loaded, {self.episodes_cut} cut short, "
                 f"{self.episodes_dropped} dropped; ticks: {self.ticks_loaded} loaded, "
                 f"{self.ticks_dropped} dropped"]
        lines += [f"recovered truncated bag: {r}" for r in self.recovered]
        lines += [f"{k}: {v}" for k, v in sorted(self.missing.items())]
        lines += [f"undecodable messages on {k}: {v}" for k, v in sorted(self.undecodable.items())]
        lines += [f"duplicate messages on {k}: {v}" for k, v in sorted(self.duplicates.items())]
        lines += self.notes
        return "\n".join(lines)


@dataclass
class DatasetResult:
    """Episodes read from the bags, and the report of how reading went."""

    episodes: list[EpisodeData]
    report: DatasetReport


@dataclass
class _Tables:
    """One bag's messages indexed for the join."""

    step: dict[tuple[int, int], Any] = field(default_factory=dict)
    state: dict[tuple[int, int, int], Any] = field(default_factory=dict)
    control: dict[tuple[int, int, int], Any] = field(default_factory=dict)
    features: dict[tuple[int, int, int], Any] = field(default_factory=dict)
    image: dict[tuple[int, int], np.ndarray | None] = field(default_factory=dict)
    adv: dict[tuple[int, int], np.ndarray | None] = field(default_factory=dict)
    attacked: dict[tuple[int, int], np.ndarray | None] = field(default_factory=dict)
    traffic: dict[tuple[int, int], Any] = field(default_factory=dict)
    want_attacked: bool = False  # decode camera/image_attacked (for videos), else skip it
    counts: Counter[str] = field(default_factory=Counter)
    topics: set[str] = field(default_factory=set)


def load_episodes(paths: str | os.PathLike[str] | Sequence[str | os.PathLike[str]], *,
                  require_adversarial: bool = False, attacked_frames: bool = False
                  ) -> DatasetResult:
    """Read one or more bags (directories or .mcap/.db3 files) into episodes.

    With ``require_adversarial`` every bag must carry ``camera/image_adversarial`` for each
    vehicle, and every alive row needs its adversarial frame. With ``attacked_frames`` the
    frames the agents acted on under a live attack (``camera/image_attacked``) are kept too,
    in ``extra["attacked_images"]`` (T, N, 80, 160, 3) with ``extra["attacked_valid"]``
    (T, N); they are not needed for training, so they are skipped otherwise. The surrounding
    traffic (``/sim/traffic``), when recorded, is in ``extra["traffic_ids"]`` (T, M; 0 = empty
    slot) and ``extra["traffic_pose"]`` (T, M, 4: x_m, y_m, yaw_rad, speed_mps). Raises
    :class:`BagError` naming the file for a missing path, an empty, damaged or foreign bag, or
    missing required topics.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    report = DatasetReport()
    episodes: list[EpisodeData] = []
    for path in paths:
        report.files.append(str(path))
        tables = _read_tables(Path(path), report, attacked_frames)
        vids = _check_topics(Path(path), tables, require_adversarial)
        episodes += _build_episodes(Path(path), tables, vids, require_adversarial, report)
    for line in report.summary().splitlines()[1:]:
        _LOG.info("%s", line)
    return DatasetResult(episodes=episodes, report=report)


def _read_tables(path: Path, report: DatasetReport, attacked_frames: bool = False) -> _Tables:
    """One pass over the bag: decode the rccmarl topics and index them."""
    bag = open_bag(path)
    tables = _Tables(want_attacked=attacked_frames)
    tables.topics.update(bag.topics)
    for raw in bag.messages():
        tables.topics.add(raw.topic)
        tables.counts[raw.topic] += 1
        want = wire.expected_type(raw.topic)
        if want is None or raw.topic in (wire.TOPIC_CLOCK, wire.TOPIC_ATTACK_REPORT):
            continue  # foreign topic, or one the join does not need
        if not attacked_frames and raw.topic.endswith(wire.LEAF_ATTACKED_IMAGE):
            continue
        if raw.msgtype != want:
            report.undecodable[f"{raw.topic} (type {raw.msgtype}, expected {want})"] += 1
            continue
        try:
            msg = deserialize(raw.data, want)
        except Exception as exc:  # noqa: BLE001 - rosbags raises several kinds; count and go on
            _LOG.debug("cannot decode %s: %r", raw.topic, exc)
            report.undecodable[raw.topic] += 1
            continue
        _index(tables, raw.topic, msg, report)
    if bag.recovered:
        report.recovered.append(str(path))
    report.notes += bag.notes
    report.message_counts.update(tables.counts)
    if not tables.counts:
        raise BagError(f"{path}: bag is empty (no messages)"
                       + ("; nothing could be recovered from the truncated file"
                          if bag.recovered else ""))
    return tables


def _file_once(table: dict[Any, Any], key: Any, value: Any, topic: str,
               report: DatasetReport) -> None:
    """Keep the first message of a join key; count the others as duplicates of ``topic``."""
    if key in table:
        report.duplicates[topic] += 1
    else:
        table[key] = value


def _index(tables: _Tables, topic: str, msg: Any, report: DatasetReport) -> None:
    """File one decoded message under its join key; count duplicates."""
    if topic in (wire.TOPIC_STEP_INFO, wire.TOPIC_TRAFFIC):
        table = tables.step if topic == wire.TOPIC_STEP_INFO else tables.traffic
        _file_once(table, (int(msg.episode), int(msg.tick)), msg, topic, report)
        return
    parsed = wire.parse_vehicle_topic(topic)
    if parsed is None:
        return
    vid, leaf = parsed
    if leaf in (wire.LEAF_IMAGE, wire.LEAF_ADV_IMAGE, wire.LEAF_ATTACKED_IMAGE):
        table = {wire.LEAF_IMAGE: tables.image, wire.LEAF_ADV_IMAGE: tables.adv,
                 wire.LEAF_ATTACKED_IMAGE: tables.attacked}[leaf]
        key_img = (vid, stamp_to_ns(msg.header.stamp))
        if key_img in table:
            report.duplicates[topic] += 1
            return
        arr = image_to_array(msg)
        if arr is None:
            report.undecodable[f"{topic} (not {IMAGE_SHAPE[1]}x{IMAGE_SHAPE[0]} rgb8)"] += 1
        table[key_img] = arr
        return
    tbl = {wire.LEAF_STATE: tables.state, wire.LEAF_CONTROL: tables.control,
           wire.LEAF_FEATURES: tables.features}.get(leaf)
    if tbl is None:
        return
    if int(msg.vehicle_id) != vid:
        report.undecodable[f"{topic} (vehicle_id {msg.vehicle_id} on vehicle {vid}'s topic)"] += 1
        return
    _file_once(tbl, (vid, int(msg.episode), int(msg.tick)), msg, topic, report)


def _check_topics(path: Path, tables: _Tables, require_adversarial: bool) -> list[int]:
    """Raise BagError for a foreign bag or missing required topics; return all vehicle ids."""
    ours = sorted(t for t in tables.topics if wire.is_rccmarl_topic(t))
    if not ours:
        found = ", ".join(sorted(tables.topics)[:8]) or "none"
        raise BagError(f"{path}: not an rccmarl bag: it has no /sim, /vehicle_k or /attacker "
                       f"topics (found: {found})")
    if not tables.step:
        raise BagError(f"{path}: bag lacks required topics: {wire.TOPIC_STEP_INFO} (no step info, "
                       "so ticks, rewards and risks are unknown)")
    vids = sorted({int(v) for msg in tables.step.values() for v in msg.vehicle_ids})
    leaves = [wire.LEAF_IMAGE, wire.LEAF_STATE, wire.LEAF_CONTROL]
    if require_adversarial:
        leaves.append(wire.LEAF_ADV_IMAGE)
    missing = [wire.vehicle_topic(v, leaf) for v in vids for leaf in leaves
               if tables.counts[wire.vehicle_topic(v, leaf)] == 0]
    if missing:
        raise BagError(f"{path}: bag lacks required topics: {', '.join(missing)}")
    return vids


def _row_problems(t: _Tables, ep: int, tick: int, vids: Iterable[int], with_adv: bool
                  ) -> list[str]:
    """Why row ``(ep, tick)`` cannot be built (empty list: it can)."""
    problems: list[str] = []
    if (ep, tick + 1) not in t.step:
        problems.append(f"ticks without the next tick's step info, reward unknown "
                        f"({wire.TOPIC_STEP_INFO})")
    for vid in vids:
        st = t.state.get((vid, ep, tick))
        if st is None:
            problems.append(f"ticks with step info but no state "
                            f"({wire.vehicle_topic(vid, wire.LEAF_STATE)})")
            continue
        if bool(st.done):
            continue
        stamp = stamp_to_ns(st.header.stamp)
        image_topic = wire.vehicle_topic(vid, wire.LEAF_IMAGE)
        if (vid, stamp) not in t.image:
            problems.append(f"ticks with state but no image ({image_topic})")
        elif t.image[(vid, stamp)] is None:
            problems.append(f"ticks with a malformed image ({image_topic})")
        if with_adv and t.adv.get((vid, stamp)) is None:
            problems.append(f"ticks with state but no adversarial image "
                            f"({wire.vehicle_topic(vid, wire.LEAF_ADV_IMAGE)})")
        if (vid, ep, tick) not in t.control:
            problems.append(f"ticks with state but no control "
                            f"({wire.vehicle_topic(vid, wire.LEAF_CONTROL)})")
    return problems


def _build_episodes(path: Path, t: _Tables, all_vids: list[int], require_adversarial: bool,
                    report: DatasetReport) -> list[EpisodeData]:
    """Assemble every episode of one bag (see the module docstring for the rules)."""
    by_episode: dict[int, list[int]] = {}
    for ep, tick in t.step:
        by_episode.setdefault(ep, []).append(tick)
    # Orphans: control/state for ticks the step info never announced.
    for name, table in (("control", t.control), ("state", t.state)):
        for vid, ep, tick in table:
            if (ep, tick) not in t.step:
                report.missing[f"ticks with {name} but no step info "
                               f"({wire.vehicle_topic(vid, name)})"] += 1
    # Episodes with any adversarial frame need one in every alive row.
    adv_episodes = {e for (v, e, _), s in t.state.items()
                    if (v, stamp_to_ns(s.header.stamp)) in t.adv}
    out: list[EpisodeData] = []
    for ep in sorted(by_episode):
        ticks = sorted(by_episode[ep])
        first = t.step[(ep, ticks[0])]
        vids = [int(v) for v in first.vehicle_ids]
        with_adv = require_adversarial or ep in adv_episodes
        final = [k for k in ticks if bool(t.step[(ep, k)].episode_done)]
        last_tick = final[0] if final else ticks[-1]
        # Count every problem of the episode, then cut at the first one.
        cut_at: int | None = None
        for tick in range(ticks[0], last_tick):
            if (ep, tick) not in t.step:
                report.missing[f"ticks missing from the step info ({wire.TOPIC_STEP_INFO})"] += 1
                cut_at = tick if cut_at is None else cut_at
                continue
            problems = _row_problems(t, ep, tick, vids, with_adv)
            for p in problems:
                report.missing[p] += 1
            if problems and cut_at is None:
                cut_at = tick
        end = last_tick if cut_at is None else cut_at
        if not final:
            report.notes.append(f"{path.name}: episode {ep} has no episode_done step info "
                                f"(recording ended at tick {ticks[-1]})")
        if ticks[0] != 0:
            report.notes.append(f"{path.name}: episode {ep} starts at tick {ticks[0]} "
                                "(recording began mid-episode)")
        n_rows = end - ticks[0]
        if n_rows <= 0:
            report.episodes_dropped += 1
            report.ticks_dropped += max(0, last_tick - ticks[0])
            continue
        if cut_at is not None:
            report.episodes_cut += 1
            report.ticks_dropped += last_tick - cut_at
        data = _assemble(path, t, ep, vids, range(ticks[0], end), with_adv)
        end_info = t.step.get((ep, end))
        all_done = end_info is not None and bool(np.all(end_info.done))
        data.truncated = cut_at is not None or not final or not all_done
        out.append(data)
        report.episodes_loaded += 1
        report.ticks_loaded += n_rows
    return out


def _index_of(ids: np.ndarray, vids: list[int]) -> np.ndarray:
    """Positions of ``vids`` inside a step info's ``vehicle_ids`` array."""
    lookup = {int(v): i for i, v in enumerate(ids)}
    return np.array([lookup[v] for v in vids], dtype=np.int64)


def _assemble(path: Path, t: _Tables, ep: int, vids: list[int], ticks: range, with_adv: bool
              ) -> EpisodeData:
    """Build the arrays of one episode from complete rows ``ticks``."""
    n_t, n = len(ticks), len(vids)
    images = np.zeros((n_t, n, *IMAGE_SHAPE), np.uint8)
    adv = np.zeros((n_t, n, *IMAGE_SHAPE), np.uint8) if with_adv else None
    numeric = np.zeros((n_t, n, NUM_NUMERIC), np.float32)
    positions = np.zeros((n_t, n, 2), np.float32)
    raw_actions = np.zeros((n_t, n, 2), np.float32)
    log_probs, values, safety, rewards, p_tot, credit = (
        np.zeros((n_t, n), np.float32) for _ in range(6))
    dones, alive = np.zeros((n_t, n), bool), np.zeros((n_t, n), bool)
    status = np.zeros((n_t, n), np.uint8)
    p_tot_system = np.zeros(n_t, np.float32)
    yaw = np.zeros((n_t, n), np.float64)
    pairwise = np.zeros((n_t, n, n), np.float32)
    ctrl_timeout, neigh_timeout = np.zeros((n_t, n), bool), np.zeros((n_t, n), bool)
    stamps = np.zeros(n_t, np.int64)
    feat_rows: dict[tuple[int, int], np.ndarray] = {}
    for i, tick in enumerate(ticks):
        si, nxt = t.step[(ep, tick)], t.step[(ep, tick + 1)]
        idx, idx_next = _index_of(si.vehicle_ids, vids), _index_of(nxt.vehicle_ids, vids)
        stamps[i] = stamp_to_ns(si.header.stamp)
        # Risk of the state the action led to (schema: row t holds that of s_{t+1}).
        p_tot[i] = np.asarray(nxt.p_tot, np.float32)[idx_next]
        credit[i] = np.asarray(nxt.credit, np.float32)[idx_next]
        p_tot_system[i] = nxt.p_tot_system
        m = len(si.vehicle_ids)
        pr = np.asarray(si.pairwise_risk, np.float32)
        if pr.size == m * m:
            pairwise[i] = pr.reshape(m, m)[np.ix_(idx, idx)]
        rewards[i] = np.asarray(nxt.reward, np.float32)[idx_next]
        status[i] = np.asarray(nxt.status, np.uint8)[idx_next]
        next_done = np.asarray(nxt.done, bool)[idx_next]
        if len(nxt.control_timed_out) == len(nxt.vehicle_ids):
            ctrl_timeout[i] = np.asarray(nxt.control_timed_out, bool)[idx_next]
        for j, vid in enumerate(vids):
            st = t.state[(vid, ep, tick)]
            alive[i, j] = not bool(st.done)
            dones[i, j] = alive[i, j] and bool(next_done[j])
            numeric[i, j] = (st.throttle, st.velocity_mps, st.steer, st.center_offset_m,
                             st.heading_error_rad)
            positions[i, j] = (st.x_m, st.y_m)
            yaw[i, j] = st.yaw_rad
            stamp = stamp_to_ns(st.header.stamp)
            img = t.image.get((vid, stamp))
            if img is not None:
                images[i, j] = img
            adv_img = t.adv.get((vid, stamp))
            if adv is not None and adv_img is not None:
                adv[i, j] = adv_img
            fe = t.features.get((vid, ep, tick))
            if fe is not None and len(fe.features):
                feat_rows[(i, j)] = np.asarray(fe.features, np.float32)
            if not alive[i, j]:
                continue
            c = t.control[(vid, ep, tick)]
            raw_actions[i, j] = np.asarray(c.raw_action, np.float32)
            log_probs[i, j], values[i, j], safety[i, j] = c.log_prob, c.value, c.safety
            neigh_timeout[i, j] = bool(c.neighbours_timed_out)
    first = t.step[(ep, ticks[0])]
    extra: dict[str, np.ndarray] = {
        "ticks": np.asarray(list(ticks), np.int64), "stamps_ns": stamps, "yaw_rad": yaw,
        "pairwise_risk": pairwise, "control_timed_out": ctrl_timeout,
        "neighbours_timed_out": neigh_timeout, "geometry": np.asarray(int(first.geometry)),
        **initial_risk_extra(
            np.asarray(first.p_tot, np.float32)[_index_of(first.vehicle_ids, vids)],
            np.asarray(first.credit, np.float32)[_index_of(first.vehicle_ids, vids)],
            float(first.p_tot_system)),
    }
    extra.update(_traffic_rows(t, ep, ticks))
    extra.update(_attacked_rows(t, ep, vids, ticks))
    extra.update(_feature_rows(feat_rows, n_t, n))
    data = EpisodeData(
        episode=ep, seed=int(first.seed), scenario=str(first.scenario),
        vehicle_ids=np.asarray(vids, np.int64), images=images, numeric=numeric,
        positions=positions, raw_actions=raw_actions, log_probs=log_probs, values=values,
        safety=safety, rewards=rewards, dones=dones, alive=alive, p_tot=p_tot, credit=credit,
        p_tot_system=p_tot_system, status=status, adv_images=adv, source=str(path),
        extra=extra)
    data.validate()
    return data


def _attacked_rows(t: _Tables, ep: int, vids: list[int], ticks: range
                   ) -> dict[str, np.ndarray]:
    """``attacked_images`` (T, N, H, W, 3) and ``attacked_valid`` (T, N) of the frames the
    attacker published for each agent's state, where the bag has any."""
    if not t.attacked:
        return {}
    attacked = np.zeros((len(ticks), len(vids), *IMAGE_SHAPE), np.uint8)
    valid = np.zeros((len(ticks), len(vids)), bool)
    for i, tick in enumerate(ticks):
        for j, vid in enumerate(vids):
            st = t.state[(vid, ep, tick)]
            frame = t.attacked.get((vid, stamp_to_ns(st.header.stamp)))
            if frame is not None:
                attacked[i, j], valid[i, j] = frame, True
    return {"attacked_images": attacked, "attacked_valid": valid} if valid.any() else {}


def _feature_rows(feat_rows: dict[tuple[int, int], np.ndarray], n_t: int, n: int
                  ) -> dict[str, np.ndarray]:
    """``features`` (T, N, F) and ``features_valid`` (T, N) of the shared features found
    (rows of another width than the widest are left invalid)."""
    if not feat_rows:
        return {}
    dim = max(v.shape[0] for v in feat_rows.values())
    feats = np.zeros((n_t, n, dim), np.float32)
    valid = np.zeros((n_t, n), bool)
    for (i, j), vec in feat_rows.items():
        if vec.shape[0] == dim:
            feats[i, j], valid[i, j] = vec, True
    return {"features": feats, "features_valid": valid}


def _traffic_rows(t: _Tables, ep: int, ticks: range) -> dict[str, np.ndarray]:
    """``traffic_ids`` (T, M) and ``traffic_pose`` (T, M, 4) of one episode; {} unrecorded."""
    msgs = [t.traffic.get((ep, tick)) for tick in ticks]
    if all(m is None for m in msgs):
        return {}
    width = max(len(m.vehicle_ids) for m in msgs if m is not None)
    ids = np.zeros((len(msgs), width), np.int64)
    pose = np.zeros((len(msgs), width, 4), np.float64)
    for i, m in enumerate(msgs):
        if m is None:
            continue
        cols = [m.x_m, m.y_m, m.yaw_rad, m.speed_mps]
        k = min(len(m.vehicle_ids), *(len(c) for c in cols))  # a short array: keep what is whole
        ids[i, :k] = np.asarray(m.vehicle_ids, np.int64)[:k]
        pose[i, :k] = np.column_stack([np.asarray(c, np.float64)[:k] for c in cols])
    return {"traffic_ids": ids, "traffic_pose": pose}
