"""Episode videos and contact sheets from :class:`~trainer.bags.schema.EpisodeData` (no ROS).

One frame per tick (row of the episode), composed of

- a title bar: scenario, junction geometry, episode, seed, tick and time, team reward so far,
  team risk, and a label (the bag or the evaluation condition);
- the bird's-eye view (:mod:`sim_node.core.birdseye`) of the episode's layout with each agent's
  route and goal, every vehicle with its id, heading and outcome, the pairwise risk between the
  agents and, in S2, the autopilot traffic (``extra["traffic_ids"]`` / ``["traffic_pose"]``);
- per agent a row: its camera frame, the attacked frame beside it when the episode has one
  (``adv_images``: adversarial states, or ``extra["attacked_images"]``: what the agent acted
  on under a live attack), and as text the action taken at this tick (steer, throttle), its
  reward and the return so far, P_tot and credit, speed and lane offset, and its status.

Frames are RGB arrays; :func:`write_video` encodes them with OpenCV's ``VideoWriter`` (mp4v,
10 fps = real time) and :func:`write_sheet` tiles a few of them into a PNG. The same code
renders a recorded bag (:mod:`trainer.reporting.render_episode`) and an in-process evaluation
episode (:class:`EpisodeRecorder`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rccmarl_common.contract import raw_to_command
from sim_node.core.api import Status
from sim_node.core.birdseye import (
    AGENT_COLORS,
    STATUS_COLORS,
    STATUS_LABELS,
    BirdseyeConfig,
    BirdseyeRenderer,
    VehicleMark,
    draw_text,
)
from sim_node.core.config import GEOMETRY_COUNT, SimConfig
from sim_node.core.env import AGENT_ROUTES, TRAFFIC_COLORS, agent_goal_s
from sim_node.core.layout import GEOMETRIES, build_layout
from trainer.bags.schema import EpisodeData
from trainer.errors import TrainerError

__all__ = ["VideoConfig", "EpisodeFrames", "EpisodeRecorder", "VideoSummary", "write_video",
           "write_sheet"]

_BG = (24, 26, 30)
_PANEL = (40, 43, 50)
_TEXT = (235, 235, 235)
_DIM = (160, 165, 175)
_TITLE_H = 40
_LABEL_H = 24
_TEXT_W = 270
_GAP = 10


@dataclass(frozen=True)
class VideoConfig:
    """Video settings: frame rate, camera upscaling, bird's-eye size and contact sheet."""

    fps: float = 10.0  # the simulator's tick rate: real time
    camera_scale: int = 2  # 160x80 frames shown at 320x160
    birdseye_px: int = 600
    view_half_m: float = 45.0
    sheet_frames: int = 8
    sheet_columns: int = 2
    sheet_scale: float = 0.5

    def __post_init__(self) -> None:
        if not 0 < self.fps <= 120:
            raise TrainerError(f"VideoConfig.fps={self.fps} must be in (0, 120]")
        if self.camera_scale not in (1, 2, 3):
            raise TrainerError(f"VideoConfig.camera_scale={self.camera_scale} must be 1, 2 "
                               "or 3")
        if self.sheet_frames < 1 or self.sheet_columns < 1:
            raise TrainerError("VideoConfig.sheet_frames and sheet_columns must be >= 1")
        if not 0.1 <= self.sheet_scale <= 1.0:
            raise TrainerError(f"VideoConfig.sheet_scale={self.sheet_scale} must be in "
                               "[0.1, 1]")


@dataclass(frozen=True)
class VideoSummary:
    """What :func:`write_video` wrote."""

    path: Path
    frames: int
    width_px: int
    height_px: int


def _signed(x: float, digits: int = 2) -> str:
    """``+0.12`` / ``-0.12``; values that round to zero print as ``+0.00``, never ``-0.00``."""
    if abs(x) < 0.5 * 10.0 ** -digits:
        x = 0.0
    return f"{x:+.{digits}f}"


class EpisodeFrames:
    """Renders the frames of one episode (see the module docstring for what a frame shows)."""

    def __init__(self, ep: EpisodeData, config: VideoConfig | None = None, label: str = ""
                 ) -> None:
        self.ep = ep
        self.config = config or VideoConfig()
        self.label = label
        cfg = self.config
        scenario = str(ep.scenario)
        if scenario not in GEOMETRY_COUNT:
            raise TrainerError(f"episode {ep.episode}: unknown scenario {scenario!r}; cannot "
                               "draw its junction")
        geometry = int(np.asarray(ep.extra.get("geometry", 0)))
        if not 0 <= geometry < GEOMETRY_COUNT[scenario]:
            raise TrainerError(f"episode {ep.episode}: geometry {geometry} does not exist in "
                               f"{scenario}")
        self.geometry = geometry
        self.geometry_name = GEOMETRIES[scenario][geometry].name
        self.layout = build_layout(scenario, geometry)
        sim_cfg = SimConfig(scenario=scenario)
        self.vids = [int(v) for v in ep.vehicle_ids]
        self.routes = {v: self.layout.build_route(*AGENT_ROUTES[v]) for v in self.vids
                       if v in AGENT_ROUTES}
        self.goals = {}
        for v, route in self.routes.items():
            gx, gy = route.point_at(agent_goal_s(route, sim_cfg))
            self.goals[v] = (float(gx), float(gy))
        self.birdseye = BirdseyeRenderer(BirdseyeConfig(cfg.birdseye_px, cfg.view_half_m))
        n_t, n = ep.num_ticks, ep.num_agents
        self.yaw = np.asarray(ep.extra.get("yaw_rad", np.zeros((n_t, n))), np.float64)
        self.pairwise = np.asarray(ep.extra.get("pairwise_risk", np.zeros((n_t, n, n))),
                                   np.float64)
        self.traffic_ids = ep.extra.get("traffic_ids")
        self.traffic_pose = ep.extra.get("traffic_pose")
        self.attacked, self.attacked_valid, self.attacked_name = self._attacked_frames()
        alive = np.asarray(ep.alive, bool)
        self.returns = np.cumsum(np.where(alive, np.asarray(ep.rewards, np.float64), 0.0),
                                 axis=0)
        # What a tick shows as an agent's status: ACTIVE while it acts, its outcome from the
        # tick its last action led to it (the reward row t is the transition t -> t + 1).
        done_now = np.asarray(ep.dones, bool) | ~alive
        self.shown_status = np.where(done_now, np.asarray(ep.status, np.int64),
                                     int(Status.ACTIVE))
        cam_w = 160 * cfg.camera_scale
        self.cam_w, self.cam_h = cam_w, 80 * cfg.camera_scale
        cams = 2 if self.attacked is not None else 1
        self.row_h = _LABEL_H + self.cam_h + 16
        right_w = _GAP + cams * (cam_w + _GAP) + _TEXT_W
        body_h = max(cfg.birdseye_px, n * self.row_h)
        self.width = _even(cfg.birdseye_px + right_w)
        self.height = _even(_TITLE_H + body_h)

    # ------------------------------------------------------------------ sources
    def _attacked_frames(self) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        ep = self.ep
        if ep.adv_images is not None:
            return (np.asarray(ep.adv_images), np.asarray(ep.alive, bool),
                    "adversarial (not acted on)")
        if "attacked_images" in ep.extra:
            valid = np.asarray(ep.extra.get("attacked_valid",
                                            np.ones(ep.alive.shape, bool)), bool)
            return np.asarray(ep.extra["attacked_images"]), valid, "attacked (agent input)"
        return None, None, ""

    def _vehicle_marks(self, t: int) -> list[VehicleMark]:
        ep = self.ep
        marks = []
        for j, vid in enumerate(self.vids):
            x, y = (float(c) for c in ep.positions[t, j])
            marks.append(VehicleMark(vid, x, y, float(self.yaw[t, j]),
                                     color=AGENT_COLORS.get(vid, (220, 220, 220)),
                                     is_agent=True, status=int(self.shown_status[t, j]),
                                     speed_mps=float(ep.numeric[t, j, 1])))
        if self.traffic_ids is not None and self.traffic_pose is not None:
            ids, pose = np.asarray(self.traffic_ids)[t], np.asarray(self.traffic_pose)[t]
            for k, vid in enumerate(ids.tolist()):
                if vid <= 0:
                    continue
                color = TRAFFIC_COLORS[(int(vid) - 101) % len(TRAFFIC_COLORS)]
                marks.append(VehicleMark(int(vid), float(pose[k, 0]), float(pose[k, 1]),
                                         float(pose[k, 2]), color=color,
                                         speed_mps=float(pose[k, 3])))
        return marks

    # ------------------------------------------------------------------ frame
    def __len__(self) -> int:
        return self.ep.num_ticks

    def frame(self, t: int) -> np.ndarray:
        """Frame of tick row ``t`` as (height, width, 3) uint8 RGB."""
        ep, cfg = self.ep, self.config
        if not 0 <= t < ep.num_ticks:
            raise TrainerError(f"tick {t} is outside the episode (0..{ep.num_ticks - 1})")
        img = np.zeros((self.height, self.width, 3), np.uint8)
        img[:] = _BG
        self._title(img, t)
        bev = self.birdseye.render(self.layout, self._vehicle_marks(t), self.routes,
                                   self.goals, self.pairwise[t], self.vids)
        img[_TITLE_H:_TITLE_H + cfg.birdseye_px, :cfg.birdseye_px] = bev
        x0 = cfg.birdseye_px + _GAP
        for j, vid in enumerate(self.vids):
            self._agent_row(img, t, j, vid, x0, _TITLE_H + j * self.row_h)
        return img

    def _title(self, img: np.ndarray, t: int) -> None:
        ep = self.ep
        tick = int(np.asarray(ep.extra["ticks"])[t]) if "ticks" in ep.extra else t
        team = float(self.returns[t].sum())
        risk = float(np.asarray(ep.p_tot_system, np.float64)[t])
        text = (f"{ep.scenario} {self.geometry_name} (geometry {self.geometry})   episode "
                f"{ep.episode}   seed {ep.seed}   tick {tick} / {ep.num_ticks - 1}   "
                f"t = {tick * 0.1:.1f} s   team return {team:+.1f}   system risk {risk:.2f}")
        draw_text(img, text, (10, 26), 0.55, _TEXT, bold=True)
        if self.label:
            (w, _), _ = cv2.getTextSize(self.label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
            draw_text(img, self.label, (max(self.width - w - 10, 10), 26), 0.5, _DIM)

    def _agent_row(self, img: np.ndarray, t: int, j: int, vid: int, x0: int, y0: int) -> None:
        ep = self.ep
        color = AGENT_COLORS.get(vid, (220, 220, 220))
        alive = bool(ep.alive[t, j])
        cam_y = y0 + _LABEL_H
        panels: list[tuple[str, np.ndarray | None]] = [("camera (clean)", ep.images[t, j])]
        if self.attacked is not None and self.attacked_valid is not None:
            frame = self.attacked[t, j] if self.attacked_valid[t, j] else None
            panels.append((self.attacked_name, frame))
        x = x0
        for k, (name, frame) in enumerate(panels):
            cv2.rectangle(img, (x, y0 + 6), (x + 14, y0 + 18), color, -1)
            draw_text(img, f"agent {vid}  {name}", (x + 20, y0 + 18), 0.5, _TEXT)
            region = img[cam_y:cam_y + self.cam_h, x:x + self.cam_w]
            if frame is None:
                region[:] = _PANEL
                draw_text(region, "no frame this tick", (10, self.cam_h // 2), 0.5, _DIM,
                          style="box")
            else:
                big = cv2.resize(np.asarray(frame, np.uint8), (self.cam_w, self.cam_h),
                                 interpolation=cv2.INTER_NEAREST)
                region[:] = big if alive else (big * 0.4).astype(np.uint8)
                if k == 1:
                    diff = np.abs(frame.astype(np.int16) - ep.images[t, j].astype(np.int16))
                    linf = int(diff.max())
                    note = ("= clean frame (not attacked)" if linf == 0
                            else f"Linf {linf}/255 = {linf / 255:.3f}")
                    draw_text(region, note, (6, self.cam_h - 8), 0.45,
                              _TEXT if linf == 0 else (255, 130, 130), style="box")
            if not alive:
                status = Status(int(self.shown_status[t, j]))
                draw_text(region, f"done: {STATUS_LABELS.get(status, status.name)}",
                          (10, self.cam_h // 2 + 6), 0.7, STATUS_COLORS.get(status, _TEXT),
                          bold=True, style="box")
            x += self.cam_w + _GAP
        self._agent_text(img, t, j, x + 2, cam_y + 14)

    def _agent_text(self, img: np.ndarray, t: int, j: int, x: int, y: int) -> None:
        ep = self.ep
        alive = bool(ep.alive[t, j])
        raw = np.asarray(ep.raw_actions[t, j], np.float64)
        status = Status(int(self.shown_status[t, j]))
        if alive:
            steer, throttle = raw_to_command(raw[0], raw[1])
            lines = [(f"steer {_signed(steer)}  throttle {throttle:.2f}", _TEXT),
                     (f"reward {_signed(float(ep.rewards[t, j]))}  return "
                      f"{_signed(float(self.returns[t, j]), 1)}", _TEXT)]
        else:
            lines = [("no action (done)", _DIM),
                     (f"return {_signed(float(self.returns[t, j]), 1)}", _TEXT)]
        lines += [(f"risk P_tot {float(ep.p_tot[t, j]):.2f}  credit "
                   f"{float(ep.credit[t, j]):.2f}", _TEXT),
                  (f"speed {float(ep.numeric[t, j, 1]):.1f} m/s  offset "
                   f"{_signed(float(ep.numeric[t, j, 3]), 1)} m", _TEXT)]
        if status == Status.ACTIVE:
            lines.append(("status ACTIVE", _DIM))
        else:
            lines.append((f"status {status.name}", STATUS_COLORS.get(status, _TEXT)))
        for k, (text, color) in enumerate(lines):
            draw_text(img, text, (x, y + 24 * k), 0.5, color)

    def sheet(self) -> np.ndarray:
        """A contact sheet (RGB): ``sheet_frames`` frames evenly spread over the episode."""
        cfg = self.config
        n = min(cfg.sheet_frames, len(self))
        picks = sorted({int(round(v)) for v in np.linspace(0, len(self) - 1, n)})
        cols = min(cfg.sheet_columns, len(picks))
        rows = math.ceil(len(picks) / cols)
        w, h = (_even(int(self.width * cfg.sheet_scale)),
                _even(int(self.height * cfg.sheet_scale)))
        out = np.zeros((rows * h, cols * w, 3), np.uint8)
        for k, t in enumerate(picks):
            r, c = divmod(k, cols)
            out[r * h:(r + 1) * h, c * w:(c + 1) * w] = cv2.resize(
                self.frame(t), (w, h), interpolation=cv2.INTER_AREA)
        return out


def _even(x: int) -> int:
    """Encoders want even frame sizes."""
    return x + (x % 2)


def write_video(ep: EpisodeData, path: str | os.PathLike[str],
                config: VideoConfig | None = None, label: str = "") -> VideoSummary:
    """Encode one frame per tick of ``ep`` into an mp4 (mp4v) at ``path``."""
    frames = EpisodeFrames(ep, config, label)
    out = Path(path)
    if not out.parent.is_dir():
        raise TrainerError(f"cannot write {out}: the directory {out.parent} does not exist")
    fourcc = cv2.VideoWriter.fourcc(*"mp4v")
    writer = cv2.VideoWriter(str(out), fourcc, frames.config.fps,
                             (frames.width, frames.height))
    if not writer.isOpened():
        raise TrainerError(f"cannot write {out}: OpenCV's VideoWriter did not open it (use a "
                           ".mp4 name in a writable directory)")
    try:
        for t in range(len(frames)):
            writer.write(cv2.cvtColor(frames.frame(t), cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return VideoSummary(out, len(frames), frames.width, frames.height)


def write_sheet(ep: EpisodeData, path: str | os.PathLike[str],
                config: VideoConfig | None = None, label: str = "") -> Path:
    """Write the contact sheet of ``ep`` as a PNG at ``path``."""
    out = Path(path)
    sheet = EpisodeFrames(ep, config, label).sheet()
    if not out.parent.is_dir() or not cv2.imwrite(str(out), cv2.cvtColor(sheet,
                                                                          cv2.COLOR_RGB2BGR)):
        raise TrainerError(f"cannot write {out}: use a .png name in an existing, writable "
                           "directory")
    return out


class EpisodeRecorder:
    """Collects an in-process episode of IntersectionEnv as EpisodeData, for a video.

    Call :meth:`before_step` with the observations the agents act on and their raw actions
    (Beta space, (N, 2) in [0, 1]) plus the attacked frames if any, then :meth:`after_step`
    with the step's result; :meth:`episode` returns the rows.
    """

    def __init__(self, env: Any, episode: int = 0) -> None:
        info = env.last_info
        if info is None:
            raise TrainerError("EpisodeRecorder needs an env right after reset()")
        self.env = env
        self.episode_index = episode
        self.scenario, self.geometry, self.seed = info.scenario, info.geometry, info.seed
        self.vids = [int(v) for v in info.vehicle_ids]
        self.rows: dict[str, list[np.ndarray]] = {}
        self.attacked: list[np.ndarray] = []
        self.attacked_rows = 0

    def _add(self, name: str, value: Any) -> None:
        self.rows.setdefault(name, []).append(np.asarray(value))

    def before_step(self, obs: dict[int, Any], raw_actions: np.ndarray,
                    attacked_images: np.ndarray | None = None) -> None:
        """Record tick t: observations, raw actions, risk, traffic (and attacked frames)."""
        info = self.env.last_info
        vids = self.vids
        images = np.stack([obs[v].image for v in vids])
        self._add("images", images)
        self._add("numeric", np.stack([obs[v].features for v in vids]).astype(np.float32))
        self._add("positions", np.array([[obs[v].x_m, obs[v].y_m] for v in vids], np.float32))
        self._add("yaw_rad", np.array([obs[v].yaw_rad for v in vids], np.float64))
        alive = np.array([not obs[v].done for v in vids])
        self._add("alive", alive)
        self._add("raw_actions", np.where(alive[:, None], raw_actions, 0.0).astype(np.float32))
        self._add("p_tot", np.asarray(info.p_tot, np.float32))
        self._add("credit", np.asarray(info.credit, np.float32))
        self._add("p_tot_system", np.float32(info.p_tot_system))
        self._add("pairwise_risk", np.asarray(info.pairwise_risk, np.float32))
        tr = self.env.traffic()
        self._add("traffic_ids", tr.vehicle_ids)
        self._add("traffic_pose", np.column_stack([tr.xy_m.reshape(-1, 2), tr.yaw_rad,
                                                   tr.speed_mps]))
        if attacked_images is not None:
            self.attacked_rows += 1
        self.attacked.append(images if attacked_images is None else attacked_images)

    def after_step(self, result: Any) -> None:
        """Record the rewards, dones and statuses of the transition just taken."""
        alive = self.rows["alive"][-1]
        self._add("rewards", np.array([result.rewards.get(v, 0.0) if alive[i] else 0.0
                                       for i, v in enumerate(self.vids)], np.float32))
        self._add("dones", np.array([bool(result.dones.get(v, False)) and bool(alive[i])
                                     for i, v in enumerate(self.vids)]))
        self._add("status", np.array([int(result.observations[v].status) for v in self.vids],
                                     np.uint8))

    def episode(self) -> EpisodeData:
        """The recorded rows; the frames the agents acted on, when any tick was attacked, are in
        ``extra["attacked_images"]`` (as :func:`trainer.bags.dataset.load_episodes` reads them)."""
        r = self.rows
        n_t, n = len(r["images"]), len(self.vids)
        width = max(len(x) for x in r["traffic_ids"])
        zeros = np.zeros((n_t, n), np.float32)
        ep = EpisodeData(
            episode=self.episode_index, seed=int(self.seed), scenario=str(self.scenario),
            vehicle_ids=np.asarray(self.vids, np.int64), images=np.stack(r["images"]),
            numeric=np.stack(r["numeric"]), positions=np.stack(r["positions"]),
            raw_actions=np.stack(r["raw_actions"]), log_probs=zeros, values=zeros.copy(),
            safety=zeros.copy(), rewards=np.stack(r["rewards"]), dones=np.stack(r["dones"]),
            alive=np.stack(r["alive"]), p_tot=np.stack(r["p_tot"]),
            credit=np.stack(r["credit"]), p_tot_system=np.stack(r["p_tot_system"]),
            status=np.stack(r["status"]),
            source="in-process",
            extra={"geometry": np.asarray(int(self.geometry)),
                   "yaw_rad": np.stack(r["yaw_rad"]),
                   "pairwise_risk": np.stack(r["pairwise_risk"]),
                   "traffic_ids": np.stack([np.pad(x, (0, width - len(x)))
                                            for x in r["traffic_ids"]]),
                   "traffic_pose": np.stack([np.pad(x, ((0, width - len(x)), (0, 0)))
                                             for x in r["traffic_pose"]])})
        if self.attacked_rows:
            ep.extra["attacked_images"] = np.stack(self.attacked)
            ep.extra["attacked_valid"] = ep.alive.copy()
        ep.validate()
        return ep
