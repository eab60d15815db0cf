"""Junction layouts: arms, lanes, routes, spawn areas and the static obstacles beside the road.

The junction centre is the world origin. An arm is a straight two-lane road leaving the centre at
angle ``angle_rad`` (counter-clockwise from +x). Traffic drives on the right: the lane towards
the centre (incoming) lies on the left of the arm's outward direction, the outgoing lane on its
right. Each arm's stop line sits at ``entry_m`` from the centre, where the corner kerbs end, so
stopped vehicles never block the junction box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim_node.core.errors import SimError

#: Route sampling step (m): fine enough for smooth pure pursuit and exact-enough offsets.
ROUTE_STEP_M = 0.5
KERB_WIDTH_M = 0.4
KERB_HEIGHT_M = 0.25
KERB_SEGMENT_M = 8.0
SHOULDER_M = 1.0
CORNER_MARGIN_M = 2.5


@dataclass(frozen=True)
class JunctionGeometry:
    """Shape of one junction: arm angles (rad, ccw from +x), lane width and arm length (m)."""

    name: str
    arm_names: tuple[str, ...]
    arm_angles_rad: tuple[float, ...]
    lane_width_m: float
    arm_length_m: float


#: S1 uses two T-junctions (paper: "two different intersections"): a square one and a skewed,
#: narrower, shorter one. S2 is a square four-way junction.
GEOMETRIES: dict[str, tuple[JunctionGeometry, ...]] = {
    "S1": (
        JunctionGeometry("T-square", ("E", "W", "S"), (0.0, math.pi, -math.pi / 2), 3.5, 50.0),
        JunctionGeometry("T-skewed", ("E", "W", "S"),
                         (0.0, math.pi, math.radians(-60.0)), 3.2, 42.0),
    ),
    "S2": (
        JunctionGeometry("X-square", ("E", "N", "W", "S"),
                         (0.0, math.pi / 2, math.pi, -math.pi / 2), 3.5, 50.0),
    ),
}


@dataclass(frozen=True)
class Box:
    """A static box obstacle: centre (m), yaw (rad), half extents (m), RGB colour, kind."""

    center: tuple[float, float, float]
    yaw_rad: float
    half_extents: tuple[float, float, float]
    color: tuple[int, int, int]
    kind: str  # "kerb" or "building"


@dataclass
class Route:
    """A lane-centre polyline sampled every ROUTE_STEP_M, with arc length and tangents.

    ``entry_s_m``/``exit_s_m`` are the arc lengths of the stop line and of the junction exit.
    """

    name: str
    from_arm: str
    to_arm: str
    points: np.ndarray  # (M, 2)
    s_m: np.ndarray  # (M,)
    tangent_rad: np.ndarray  # (M,) direction of travel at each point
    curvature_per_m: np.ndarray  # (M,) |curvature|
    entry_s_m: float
    exit_s_m: float

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])

    def point_at(self, s_m: float) -> np.ndarray:
        """Interpolated point at arc length s (clamped to the route)."""
        s = min(max(s_m, 0.0), self.length_m)
        return np.array([np.interp(s, self.s_m, self.points[:, 0]),
                         np.interp(s, self.s_m, self.points[:, 1])])

    def pose_at(self, s_m: float) -> tuple[float, float, float]:
        """(x, y, tangent yaw) at arc length s."""
        p = self.point_at(s_m)
        k = int(np.clip(np.searchsorted(self.s_m, s_m), 0, len(self.s_m) - 1))
        return float(p[0]), float(p[1]), float(self.tangent_rad[k])

    def project(self, xy: np.ndarray, hint_index: int, window: int = 60
                ) -> tuple[int, float, float, float]:
        """Project a point onto the route near ``hint_index``.

        Returns (segment index, arc length s, signed lateral offset (+ left), tangent yaw).
        Searching a window around the last index keeps tracking monotonic and cheap, and stops a
        vehicle from jumping onto another part of the route.
        """
        lo = max(0, hint_index - 10)
        hi = min(len(self.points) - 1, hint_index + window)
        a = self.points[lo:hi]
        b = self.points[lo + 1:hi + 1]
        ab = b - a
        ab2 = np.maximum((ab * ab).sum(axis=1), 1e-12)
        t = np.clip(((xy - a) * ab).sum(axis=1) / ab2, 0.0, 1.0)
        foot = a + ab * t[:, None]
        d2 = ((xy - foot) ** 2).sum(axis=1)
        k = int(np.argmin(d2))
        seg = lo + k
        seg_len = math.sqrt(ab2[k])
        s = float(self.s_m[seg] + t[k] * seg_len)
        ex, ey = ab[k] / seg_len
        rx, ry = xy - a[k]
        lateral = float(ex * ry - ey * rx)  # cross(tangent, rel): + on the left
        return seg, s, lateral, math.atan2(ey, ex)


@dataclass
class Layout:
    """Everything static about one episode's junction."""

    scenario: str
    geometry_index: int
    geometry: JunctionGeometry
    entry_m: dict[str, float]
    boxes: list[Box]
    routes: dict[str, Route] = field(default_factory=dict)

    def arm(self, name: str) -> tuple[np.ndarray, np.ndarray, float]:
        """(outward unit vector, left normal, stop-line distance) of an arm."""
        i = self.geometry.arm_names.index(name)
        ang = self.geometry.arm_angles_rad[i]
        u = np.array([math.cos(ang), math.sin(ang)])
        return u, np.array([-u[1], u[0]]), self.entry_m[name]

    @property
    def half_road_m(self) -> float:
        """Half width of a road including its shoulders (kerbs start here)."""
        return self.geometry.lane_width_m + SHOULDER_M

    def bounds_m(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) that contains the whole map."""
        r = self.geometry.arm_length_m + 15.0
        return -r, r, -r, r

    def build_route(self, from_arm: str, to_arm: str) -> Route:
        """Route from the outer end of from_arm's incoming lane to the end of to_arm's outgoing
        lane, through the junction on a cubic Bezier curve (cached by name)."""
        name = f"{from_arm}->{to_arm}"
        if name in self.routes:
            return self.routes[name]
        w = self.geometry.lane_width_m
        length = self.geometry.arm_length_m
        u_in, n_in, e_in = self.arm(from_arm)
        u_out, n_out, e_out = self.arm(to_arm)
        lane_in = n_in * (w / 2)      # incoming lane: left of the outward direction
        lane_out = -n_out * (w / 2)   # outgoing lane: right of the outward direction
        start = u_in * (length - 1.0) + lane_in
        p0 = u_in * e_in + lane_in
        p3 = u_out * e_out + lane_out
        end = u_out * (length - 1.0) + lane_out
        chord = float(np.hypot(*(p3 - p0)))
        d0, d3 = -u_in, u_out
        # Control arms of ~0.4 chord give a near-circular arc for 90-degree turns.
        k = 0.4 * chord
        p1, p2 = p0 + d0 * k, p3 - d3 * k
        tt = np.linspace(0.0, 1.0, 200)[:, None]
        curve = ((1 - tt) ** 3 * p0 + 3 * (1 - tt) ** 2 * tt * p1 + 3 * (1 - tt) * tt ** 2 * p2
                 + tt ** 3 * p3)
        dense = np.vstack([_line(start, p0, 200)[:-1], curve, _line(p3, end, 200)[1:]])
        pts, s = _resample(dense, ROUTE_STEP_M)
        seg = np.diff(pts, axis=0)
        tang = np.arctan2(seg[:, 1], seg[:, 0])
        tang = np.append(tang, tang[-1])
        dyaw = np.abs(_wrap(np.diff(tang)))
        curv = np.append(dyaw / ROUTE_STEP_M, 0.0)
        entry_s = float(np.hypot(*(p0 - start)))
        exit_s = float(s[np.argmin(((pts - p3) ** 2).sum(axis=1))])
        route = Route(name, from_arm, to_arm, pts, s, tang, curv, entry_s, exit_s)
        self.routes[name] = route
        return route

    def on_road(self, xy: np.ndarray, margin_m: float = 0.0) -> bool:
        """True if a point lies on an arm's paved area (widened by margin) or the junction box."""
        for name in self.geometry.arm_names:
            u, n, _ = self.arm(name)
            along, across = float(xy @ u), float(xy @ n)
            if along > -1.0 and abs(across) < self.half_road_m + margin_m:
                return True
        return bool(np.hypot(*xy) < max(self.entry_m.values()) + margin_m)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _line(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return a + (b - a) * t


def _resample(dense: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    seg = np.hypot(*np.diff(dense, axis=0).T)
    s_dense = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, s_dense[-1], step)
    s = np.append(s, s_dense[-1]) if s_dense[-1] - s[-1] > 1e-6 else s
    pts = np.column_stack([np.interp(s, s_dense, dense[:, 0]),
                           np.interp(s, s_dense, dense[:, 1])])
    return pts, s


def _segment_box(a: np.ndarray, b: np.ndarray, width: float, height: float,
                 color: tuple[int, int, int], kind: str) -> Box:
    mid = (a + b) / 2
    d = b - a
    return Box((float(mid[0]), float(mid[1]), height / 2), math.atan2(d[1], d[0]),
               (float(np.hypot(*d)) / 2, width / 2, height / 2), color, kind)


def strip_quad(a: np.ndarray, b: np.ndarray, width: float) -> np.ndarray:
    """Corners (4, 2) of a strip of ``width`` metres centred on the segment a -> b."""
    d = (b - a) / max(float(np.hypot(*(b - a))), 1e-9)
    n = np.array([-d[1], d[0]]) * width / 2
    return np.array([a + n, b + n, b - n, a - n])


@dataclass(frozen=True)
class MarkingWidths:
    """Widths (m) of the painted lines of :func:`ground_polygons`; a top view draws them wider
    than the cameras see them, so that they survive its coarser pixels."""

    edge_m: float
    centre_m: float
    stop_m: float


#: An RGB colour (0-255 per channel).
RGB = tuple[int, int, int]


@dataclass(frozen=True)
class GroundStyle:
    """How one view paints :func:`ground_polygons`: the grass around the road, the shoulder and
    asphalt, the white (edge, stop) and yellow (centre) lines, and the lines' widths. The
    cameras and the top view each have their own; which part takes which colour is said once,
    in :meth:`part_colors`."""

    grass: RGB
    shoulder: RGB
    asphalt: RGB
    white: RGB
    yellow: RGB
    widths: MarkingWidths

    def part_colors(self) -> dict[str, RGB]:
        """The fill colour of every part :func:`ground_polygons` returns."""
        return {"kerb": KERB_COLOR, "shoulder": self.shoulder, "asphalt": self.asphalt,
                "junction": self.asphalt, "edge": self.white, "centre": self.yellow,
                "stop": self.white}


def ground_polygons(layout: Layout, widths: MarkingWidths, kerb: bool
                    ) -> list[tuple[str, np.ndarray]]:
    """The road surface of a layout as world polygons in painting order, each with its part:
    ``kerb`` (only when asked), ``shoulder`` and ``asphalt`` strips along every arm, the
    ``junction`` box (paved over the arm ends), then per arm the ``edge`` lines (solid white),
    the dashed ``centre`` line and the ``stop`` line of the incoming lane. The camera renderer
    and the top view each fill them with their own colours and pixel mapping."""
    g = layout.geometry
    lane, half, far = g.lane_width_m, layout.half_road_m, g.arm_length_m + 15
    # junction box: the polygon through the corner kerb ends of all arms, ordered by angle
    corner_pts = []
    for name in g.arm_names:
        u, n, e = layout.arm(name)
        corner_pts += [u * e + n * half, u * e - n * half]
    corner = np.array(corner_pts)
    junction = corner[np.argsort(np.arctan2(corner[:, 1], corner[:, 0]))]
    out: list[tuple[str, np.ndarray]] = []
    for name in g.arm_names:
        u, n, e = layout.arm(name)
        a0, a1 = u * (e - 0.5), u * far
        if kerb:
            out.append(("kerb", strip_quad(a0, a1, 2 * half + 2 * KERB_WIDTH_M)))
        out.append(("shoulder", strip_quad(a0, a1, 2 * half)))
        out.append(("asphalt", strip_quad(a0, a1, 2 * lane)))
    out.append(("junction", junction))
    for name in g.arm_names:
        u, n, e = layout.arm(name)
        for side in (1, -1):
            out.append(("edge", strip_quad(u * e + side * n * (lane - 0.1),
                                           u * far + side * n * (lane - 0.1), widths.edge_m)))
        r = e + 1.0
        while r < far:
            out.append(("centre", strip_quad(u * r, u * min(r + 3.0, far), widths.centre_m)))
            r += 6.0
        out.append(("stop", strip_quad(u * (e + 0.2) + n * 0.1,
                                       u * (e + 0.2) + n * (lane - 0.1), widths.stop_m)))
    return out


KERB_COLOR: RGB = (200, 200, 190)
BUILDING_COLORS = ((150, 110, 80), (120, 120, 135), (170, 150, 120), (110, 90, 90))


def build_layout(scenario: str, geometry_index: int) -> Layout:
    """Compute stop lines, kerbs (along both road edges and across each corner) and buildings
    (off-road blocks set back from the kerbs) of one junction geometry."""
    try:
        geom = GEOMETRIES[scenario][geometry_index]
    except (KeyError, IndexError):
        raise SimError(
            f"no junction geometry {geometry_index} for scenario {scenario!r}") from None
    n_arms = len(geom.arm_names)
    half = geom.lane_width_m + SHOULDER_M
    kerb_off = half + KERB_WIDTH_M / 2
    order = sorted(range(n_arms), key=lambda i: geom.arm_angles_rad[i] % (2 * math.pi))
    angles = [geom.arm_angles_rad[i] % (2 * math.pi) for i in order]
    # Where each arm's kerbs start: far enough that the kerbs of neighbouring arms do not meet.
    start = {geom.arm_names[i]: CORNER_MARGIN_M for i in range(n_arms)}
    for k in range(n_arms):
        gap = (angles[(k + 1) % n_arms] - angles[k]) % (2 * math.pi)
        if gap > math.pi + 1e-6:
            raise SimError(f"geometry {geom.name}: arms more than 180 degrees apart")
        need = kerb_off / math.tan(gap / 2) + CORNER_MARGIN_M if gap < math.pi - 1e-6 \
            else CORNER_MARGIN_M
        for i in (order[k], order[(k + 1) % n_arms]):
            start[geom.arm_names[i]] = max(start[geom.arm_names[i]], need)
    layout = Layout(scenario, geometry_index, geom, dict(start), [])
    boxes: list[Box] = []
    for name in geom.arm_names:
        u, n, e = layout.arm(name)
        for side in (1.0, -1.0):
            r = e
            while r < geom.arm_length_m - 1e-6:
                r2 = min(r + KERB_SEGMENT_M, geom.arm_length_m)
                a = u * r + side * n * kerb_off
                b = u * r2 + side * n * kerb_off
                boxes.append(_segment_box(a, b, KERB_WIDTH_M, KERB_HEIGHT_M, KERB_COLOR, "kerb"))
                r = r2
    # Corner kerbs: join the left kerb start of one arm to the right kerb start of the next.
    for k in range(n_arms):
        a_name, b_name = geom.arm_names[order[k]], geom.arm_names[order[(k + 1) % n_arms]]
        ua, na, ea = layout.arm(a_name)
        ub, nb, eb = layout.arm(b_name)
        pa = ua * ea + na * kerb_off
        pb = ub * eb - nb * kerb_off
        boxes.append(_segment_box(pa, pb, KERB_WIDTH_M, KERB_HEIGHT_M, KERB_COLOR, "kerb"))
    # Buildings: blocks behind the kerbs along each arm, dropped where they would touch a road.
    idx = 0
    for name in geom.arm_names:
        u, n, e = layout.arm(name)
        for side in (1.0, -1.0):
            r = e + 6.0
            while r + 8.0 < geom.arm_length_m + 6.0:
                depth, length, height = 6.0, 9.0, 4.0 + 2.0 * (idx % 3)
                centre = u * (r + length / 2) + side * n * (kerb_off + 2.5 + depth / 2)
                yaw = math.atan2(u[1], u[0])
                corners = [centre + u * dx + n * dy for dx in (-length / 2, length / 2)
                           for dy in (-depth / 2, depth / 2)]
                if not any(layout.on_road(c, margin_m=1.5) for c in corners + [centre]):
                    boxes.append(Box((float(centre[0]), float(centre[1]), height / 2), yaw,
                                     (length / 2, depth / 2, height / 2),
                                     BUILDING_COLORS[idx % len(BUILDING_COLORS)], "building"))
                idx += 1
                r += length + 4.0
    layout.boxes = boxes
    return layout
