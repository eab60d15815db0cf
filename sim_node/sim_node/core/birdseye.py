"""Bird's-eye view of an episode: the junction from above with routes, vehicles and risk.

Pure numpy + OpenCV (no pybullet, no ROS). It draws what a person needs to follow an episode:
the road layout of the episode's scenario and geometry (roads, lane markings, stop lines, kerbs,
buildings), each agent's route and goal, every vehicle as an oriented box in its body colour
with its id and a heading arrow, done vehicles faded with their outcome, the pairwise conflict
risk P_risk (eq. 8) as lines between agents, a legend and a scale bar. North (+y) is up.

:class:`BirdseyeRenderer` serves both the PettingZoo environment's ``render()`` and the episode
videos of :mod:`trainer.reporting.render_episode`; its inputs are plain marks, so it draws from a
live :class:`~sim_node.core.env.IntersectionEnv` as well as from a recorded bag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import cv2
import numpy as np

from sim_node.core.api import AgentObservation, Status, TrafficData

# Body colours are the ones the cameras show.
from sim_node.core.env import AGENT_COLORS, TRAFFIC_COLORS
from sim_node.core.errors import SimError
from sim_node.core.layout import (
    KERB_COLOR,
    GroundStyle,
    Layout,
    MarkingWidths,
    Route,
    ground_polygons,
)

__all__ = ["BirdseyeConfig", "BirdseyeRenderer", "VehicleMark", "agent_marks",
           "traffic_marks", "draw_text", "AGENT_COLORS", "TRAFFIC_COLORS", "STATUS_LABELS"]

#: Short outcome labels drawn beside a done vehicle.
STATUS_LABELS = {Status.ACTIVE: "", Status.GOAL: "GOAL", Status.COLLISION_VEHICLE: "CRASH",
                 Status.COLLISION_OTHER: "HIT KERB", Status.OFF_ROUTE: "OFF ROUTE",
                 Status.TIME_LIMIT: "TIME UP"}
STATUS_COLORS = {Status.GOAL: (60, 200, 80), Status.COLLISION_VEHICLE: (240, 50, 50),
                 Status.COLLISION_OTHER: (240, 50, 50), Status.OFF_ROUTE: (250, 170, 40),
                 Status.TIME_LIMIT: (200, 200, 200)}

_WHITE = (240, 240, 240)
#: The ground from above; its lines wider than the cameras see them, to survive coarser pixels.
_GROUND = GroundStyle(grass=(86, 125, 70), shoulder=(100, 100, 100), asphalt=(70, 70, 74),
                      white=_WHITE, yellow=(225, 195, 40),
                      widths=MarkingWidths(edge_m=0.2, centre_m=0.25, stop_m=0.5))
_BUILDING = (150, 135, 120)
_BUILDING_EDGE = (90, 80, 70)
_LEGEND_BG = (30, 30, 30)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_SHIFT = 3  # fixed-point bits for sub-pixel drawing


@dataclass(frozen=True)
class BirdseyeConfig:
    """Size of the bird's-eye panel: ``size_px`` square, showing +-``view_half_m`` metres."""

    size_px: int = 600
    view_half_m: float = 45.0
    legend: bool = True

    def __post_init__(self) -> None:
        if not 200 <= self.size_px <= 4000:
            raise SimError(f"BirdseyeConfig.size_px={self.size_px} must be in [200, 4000]")
        if not self.view_half_m > 5.0:
            raise SimError(f"BirdseyeConfig.view_half_m={self.view_half_m} must be > 5")

    @property
    def px_per_m(self) -> float:
        """Drawing scale."""
        return self.size_px / (2.0 * self.view_half_m)


@dataclass(frozen=True)
class VehicleMark:
    """One vehicle to draw: pose (m, rad), body size (m), colour, id, whether it is an agent,
    and its status (a done vehicle is drawn faded with its outcome)."""

    vehicle_id: int
    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float = 4.5
    width_m: float = 1.8
    color: tuple[int, int, int] = (200, 200, 200)
    is_agent: bool = False
    status: int = int(Status.ACTIVE)
    speed_mps: float | None = None


def agent_marks(observations: Mapping[int, AgentObservation]) -> list[VehicleMark]:
    """Marks of the agents from their observations (one tick of IntersectionEnv)."""
    return [VehicleMark(vid, o.x_m, o.y_m, o.yaw_rad, o.length_m, o.width_m,
                        AGENT_COLORS.get(vid, (220, 220, 220)), True, int(o.status),
                        o.speed_mps)
            for vid, o in sorted(observations.items())]


def traffic_marks(traffic: TrafficData) -> list[VehicleMark]:
    """Marks of the surrounding traffic (colours as the cameras show them)."""
    out = []
    for k, vid in enumerate(traffic.vehicle_ids.tolist()):
        color = TRAFFIC_COLORS[(int(vid) - 101) % len(TRAFFIC_COLORS)]
        out.append(VehicleMark(int(vid), float(traffic.xy_m[k, 0]), float(traffic.xy_m[k, 1]),
                               float(traffic.yaw_rad[k]), traffic.length_m, traffic.width_m,
                               color, False, int(Status.ACTIVE),
                               float(traffic.speed_mps[k])))
    return out


@dataclass
class BirdseyeRenderer:
    """Draws bird's-eye frames; the static background is drawn once per layout."""

    config: BirdseyeConfig = field(default_factory=BirdseyeConfig)

    def __post_init__(self) -> None:
        self._backgrounds: dict[tuple[str, int], np.ndarray] = {}

    # ------------------------------------------------------------------ geometry
    def _px(self, xy: np.ndarray) -> np.ndarray:
        """World points (K, 2) -> fixed-point pixel coordinates (K, 2) int32."""
        cfg = self.config
        s, c = cfg.px_per_m, cfg.size_px / 2.0
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        px = np.column_stack([c + pts[:, 0] * s, c - pts[:, 1] * s])
        return np.round(px * (1 << _SHIFT)).astype(np.int32)

    def _pt(self, x: float, y: float) -> tuple[int, int]:
        """One world point -> integer pixel (for text placement)."""
        cfg = self.config
        return (int(round(cfg.size_px / 2 + x * cfg.px_per_m)),
                int(round(cfg.size_px / 2 - y * cfg.px_per_m)))

    def _fill(self, img: np.ndarray, pts: np.ndarray, color: tuple[int, int, int]) -> None:
        cv2.fillPoly(img, [self._px(pts)], color, lineType=cv2.LINE_AA, shift=_SHIFT)

    @staticmethod
    def _box(x: float, y: float, yaw: float, half_l: float, half_w: float) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)
        local = np.array([[half_l, half_w], [half_l, -half_w], [-half_l, -half_w],
                          [-half_l, half_w]])
        return np.column_stack([x + c * local[:, 0] - s * local[:, 1],
                                y + s * local[:, 0] + c * local[:, 1]])

    # ------------------------------------------------------------------ background
    def background(self, layout: Layout) -> np.ndarray:
        """The static map of one layout (RGB), drawn once and cached."""
        key = (layout.scenario, layout.geometry_index)
        if key not in self._backgrounds:
            self._backgrounds[key] = self._draw_background(layout)
        return self._backgrounds[key]

    def _draw_background(self, layout: Layout) -> np.ndarray:
        size = self.config.size_px
        img = np.zeros((size, size, 3), np.uint8)
        img[:] = _GROUND.grass
        colors = _GROUND.part_colors()
        for part, quad in ground_polygons(layout, _GROUND.widths, kerb=False):
            self._fill(img, quad, colors[part])
        for box in layout.boxes:
            hx, hy, _ = box.half_extents
            quad = self._box(box.center[0], box.center[1], box.yaw_rad, hx, hy)
            if box.kind == "building":
                self._fill(img, quad, _BUILDING)
                cv2.polylines(img, [self._px(quad)], True, _BUILDING_EDGE, 1, cv2.LINE_AA,
                              _SHIFT)
            else:
                self._fill(img, quad, KERB_COLOR)
        img.setflags(write=False)
        return img

    # ------------------------------------------------------------------ frame
    def render(self, layout: Layout, vehicles: Sequence[VehicleMark],
               routes: Mapping[int, Route] | None = None,
               goals: Mapping[int, tuple[float, float]] | None = None,
               pairwise_risk: np.ndarray | None = None,
               risk_ids: Sequence[int] = (1, 2, 3)) -> np.ndarray:
        """One frame (size_px, size_px, 3) uint8 RGB.

        ``routes`` and ``goals`` are per agent id; ``pairwise_risk`` is the (N, N) P_risk matrix
        of the agents ``risk_ids`` (the step info's order), drawn between live agents.
        """
        img = self.background(layout).copy()
        scale = self.config.px_per_m
        overlay = img.copy()
        for vid, route in sorted((routes or {}).items()):
            color = AGENT_COLORS.get(vid, (220, 220, 220))
            cv2.polylines(overlay, [self._px(route.points)], False, color,
                          max(2, int(round(0.5 * scale))), cv2.LINE_AA, _SHIFT)
        img = cv2.addWeighted(overlay, 0.55, img, 0.45, 0.0)
        for vid, (gx, gy) in sorted((goals or {}).items()):
            color = AGENT_COLORS.get(vid, (220, 220, 220))
            c = self._pt(gx, gy)
            r = max(5, int(round(1.2 * scale)))
            cv2.circle(img, c, r, color, -1, cv2.LINE_AA)
            cv2.circle(img, c, r, _WHITE, 2, cv2.LINE_AA)
            _text(img, f"G{vid}", (c[0] + r + 2, c[1] + 5), 0.45, _WHITE)
        by_id = {m.vehicle_id: m for m in vehicles}
        labels: list[tuple[str, tuple[int, int], tuple[int, int, int]]] = []
        if pairwise_risk is not None:
            labels = self._draw_risk(img, by_id, np.asarray(pairwise_risk, float),
                                     list(risk_ids))
        # Traffic first, agents on top; done vehicles under live ones.
        order = sorted(vehicles, key=lambda m: (m.is_agent, m.status == Status.ACTIVE))
        for m in order:
            self._draw_vehicle(img, m)
        for text, org, color in labels:  # risk values stay readable over the vehicles
            _text(img, text, org, 0.5, color, bold=True, style="box")
        if self.config.legend:
            self._draw_legend(img, any(not m.is_agent for m in vehicles))
        return img

    def _draw_vehicle(self, img: np.ndarray, m: VehicleMark) -> None:
        scale = self.config.px_per_m
        done = m.status != Status.ACTIVE
        color = tuple(int(c) for c in m.color)
        if done:  # faded towards grey: it has left the world
            color = tuple(int(0.45 * c + 0.55 * 128) for c in color)
        body = self._box(m.x_m, m.y_m, m.yaw_rad, m.length_m / 2, m.width_m / 2)
        self._fill(img, body, color)  # type: ignore[arg-type]
        cv2.polylines(img, [self._px(body)], True, (15, 15, 15), 1, cv2.LINE_AA, _SHIFT)
        # Heading: a small triangle at the front of the body.
        c, s = math.cos(m.yaw_rad), math.sin(m.yaw_rad)
        tip = np.array([m.x_m + c * m.length_m * 0.48, m.y_m + s * m.length_m * 0.48])
        base = np.array([m.x_m + c * m.length_m * 0.15, m.y_m + s * m.length_m * 0.15])
        nrm = np.array([-s, c]) * m.width_m * 0.3
        arrow = (20, 20, 20) if sum(color) > 450 else (245, 245, 245)
        self._fill(img, np.array([tip, base + nrm, base - nrm]), arrow)
        # Label: the id (agents larger), beside the body, away from its heading.
        x, y = self._pt(m.x_m, m.y_m)
        off = int(round((m.width_m + 1.5) * scale))
        label = str(m.vehicle_id)
        size = 0.7 if m.is_agent else 0.42
        (tw, th), _ = cv2.getTextSize(label, _FONT, size, 2)
        lx, ly = x - tw // 2 + int(round(s * off)), y + th // 2 + int(round(c * off))
        _text(img, label, (lx, ly), size, _WHITE, bold=m.is_agent)
        if done and m.is_agent:
            tag = STATUS_LABELS.get(Status(m.status), "")
            tag_color = STATUS_COLORS.get(Status(m.status), _WHITE)
            _text(img, tag, (lx + tw + 4, ly), 0.5, tag_color, bold=True)

    def _draw_risk(self, img: np.ndarray, by_id: Mapping[int, VehicleMark], p: np.ndarray,
                   ids: list[int]) -> list[tuple[str, tuple[int, int], tuple[int, int, int]]]:
        """Draw the risk lines between live agents; return their labels (drawn last)."""
        labels: list[tuple[str, tuple[int, int], tuple[int, int, int]]] = []
        n = len(ids)
        if p.shape != (n, n):
            return labels
        for i in range(n):
            for j in range(i + 1, n):
                a, b = by_id.get(ids[i]), by_id.get(ids[j])
                risk = float(max(p[i, j], p[j, i]))
                if a is None or b is None or risk < 0.005:
                    continue
                if a.status != Status.ACTIVE or b.status != Status.ACTIVE:
                    continue
                color = _risk_color(risk)
                pa, pb = self._pt(a.x_m, a.y_m), self._pt(b.x_m, b.y_m)
                cv2.line(img, pa, pb, (0, 0, 0), 3 + int(round(6 * risk)), cv2.LINE_AA)
                cv2.line(img, pa, pb, color, 1 + int(round(6 * risk)), cv2.LINE_AA)
                # Label beside the middle of the line, pushed off it along its normal.
                dx, dy = pb[0] - pa[0], pb[1] - pa[1]
                norm = max(math.hypot(dx, dy), 1.0)
                mx = (pa[0] + pb[0]) // 2 + int(round(-dy / norm * 16)) - 20
                my = (pa[1] + pb[1]) // 2 + int(round(dx / norm * 16)) + 5
                labels.append((f"{risk:.2f}", (mx, my), color))
        return labels

    def _draw_legend(self, img: np.ndarray, with_traffic: bool) -> None:
        size = self.config.size_px
        h = 30
        y0 = size - h
        img[y0:] = (0.2 * img[y0:] + 0.8 * np.array(_LEGEND_BG)).astype(np.uint8)
        x = 8
        for vid, color in AGENT_COLORS.items():
            cv2.rectangle(img, (x, y0 + 9), (x + 18, y0 + 21), color, -1)
            cv2.rectangle(img, (x, y0 + 9), (x + 18, y0 + 21), _WHITE, 1)
            x += 22
            x = _text(img, f"agent {vid}", (x, y0 + 20), 0.45, _WHITE, style="plain") + 10
        if with_traffic:
            cv2.rectangle(img, (x, y0 + 9), (x + 18, y0 + 21), TRAFFIC_COLORS[1], -1)
            cv2.rectangle(img, (x, y0 + 9), (x + 18, y0 + 21), (20, 20, 20), 1)
            x = _text(img, "traffic", (x + 22, y0 + 20), 0.45, _WHITE, style="plain") + 10
        cv2.line(img, (x, y0 + 15), (x + 24, y0 + 15), _risk_color(0.6), 4, cv2.LINE_AA)
        x = _text(img, "pairwise risk", (x + 28, y0 + 20), 0.45, _WHITE, style="plain") + 10
        # Scale bar: 10 m.
        bar = int(round(10 * self.config.px_per_m))
        xe = size - 10
        if xe - bar > x + 40:
            cv2.line(img, (xe - bar, y0 + 15), (xe, y0 + 15), _WHITE, 2)
            for xx in (xe - bar, xe):
                cv2.line(img, (xx, y0 + 10), (xx, y0 + 20), _WHITE, 2)
            _text(img, "10 m", (xe - bar - 44, y0 + 20), 0.45, _WHITE, style="plain")
        _text(img, "N", (size - 22, 22), 0.6, _WHITE, bold=True)
        cv2.arrowedLine(img, (size - 16, 48), (size - 16, 28), _WHITE, 2, cv2.LINE_AA,
                        tipLength=0.4)


def _risk_color(risk: float) -> tuple[int, int, int]:
    """Yellow (low) to red (high)."""
    r = min(max(risk, 0.0), 1.0)
    return (255, int(round(230 * (1.0 - r))), 30)


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float,
          color: tuple[int, int, int], bold: bool = False, style: str = "outline") -> int:
    """Text at baseline ``org``; returns its right end (px).

    ``style``: "outline" (a dark rim, readable on the map), "box" (on a dark translucent
    box, for labels over busy pictures) or "plain" (on the dark panels around the views).
    """
    if not text:
        return org[0]
    thick = 2 if bold else 1
    (w, h), base = cv2.getTextSize(text, _FONT, scale, thick)
    if style == "box":
        x0, y0 = max(org[0] - 3, 0), max(org[1] - h - 4, 0)
        x1, y1 = min(org[0] + w + 3, img.shape[1]), min(org[1] + base + 2, img.shape[0])
        if x1 > x0 and y1 > y0:
            img[y0:y1, x0:x1] = (img[y0:y1, x0:x1] * 0.3).astype(np.uint8)
    elif style == "outline":
        cv2.putText(img, text, org, _FONT, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, _FONT, scale, color, thick, cv2.LINE_AA)
    return org[0] + w


def draw_text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.5,
              color: tuple[int, int, int] = _WHITE, bold: bool = False,
              style: str = "plain") -> int:
    """Text on an RGB image for the panels around the view (styles as ``_text``); returns its
    right end (px)."""
    return _text(img, text, org, scale, color, bold, style)
