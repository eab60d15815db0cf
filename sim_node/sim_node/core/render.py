"""Camera renderer: numpy + OpenCV, deterministic, about a millisecond per 160x80 frame.

Why not pybullet's getCameraImage: with ER_TINY_RENDERER it costs several milliseconds per
frame for this scene (measured in benchmarks/bench_sim.py), three cameras a tick would dominate
the step. Instead:

- the ground (asphalt, lane markings, stop lines, kerb tops, grass) is drawn once per episode
  into a top-down texture, and warped into each camera view with the ground-plane homography
  ``H = K [r1 r2 t]`` (cv2.warpPerspective); rows above the horizon are sky;
- vehicles, kerbs and buildings are boxes: their corners are projected, faces facing away are
  culled, faces crossing the near plane are clipped, and visible faces are filled with
  cv2.fillPoly in painter's order (farthest box first), shaded by face orientation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from sim_node.core.config import SimConfig
from sim_node.core.layout import GroundStyle, Layout, MarkingWidths, ground_polygons

SKY = (135, 180, 230)
#: The ground as the cameras see it (its grass also fills what lies beyond the texture).
CAMERA_GROUND = GroundStyle(grass=(70, 120, 60), shoulder=(95, 95, 95), asphalt=(75, 75, 78),
                            white=(235, 235, 235), yellow=(230, 200, 40),
                            widths=MarkingWidths(edge_m=0.15, centre_m=0.15, stop_m=0.4))

# Corner order: (+-x, +-y, +-z) half extents; faces as corner indices with outward normals.
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                  dtype=np.float64)
_FACES = np.array([[4, 5, 7, 6], [0, 2, 3, 1], [2, 6, 7, 3], [0, 1, 5, 4], [1, 3, 7, 5]])
_FACE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], float)
_FACE_SHADE = np.array([0.85, 0.7, 0.95, 0.6, 1.0])
_NEAR_M = 0.15
_NEXT_CORNER = [1, 2, 3, 0]
_SUBPIX = 4  # fillPoly fixed-point bits: sub-pixel accurate edges


@dataclass
class BoxSet:
    """Boxes as arrays: centres (M,3), yaws (M,), half extents (M,3), colours (M,3) uint8."""

    centers: np.ndarray
    yaws: np.ndarray
    half_extents: np.ndarray
    colors: np.ndarray

    def corners(self) -> np.ndarray:
        """World corners (M, 8, 3)."""
        local = self.half_extents[:, None, :] * _SIGNS[None]
        c, s = np.cos(self.yaws)[:, None], np.sin(self.yaws)[:, None]
        out = np.empty_like(local)
        out[..., 0] = c * local[..., 0] - s * local[..., 1] + self.centers[:, None, 0]
        out[..., 1] = s * local[..., 0] + c * local[..., 1] + self.centers[:, None, 1]
        out[..., 2] = local[..., 2] + self.centers[:, None, 2]
        return out

    def normals(self) -> np.ndarray:
        """World face normals (M, 5, 3), in _FACES order."""
        c, s = np.cos(self.yaws)[:, None], np.sin(self.yaws)[:, None]
        n = np.broadcast_to(_FACE_NORMALS, (len(self.yaws), 5, 3)).copy()
        nx, ny = n[..., 0].copy(), n[..., 1].copy()
        n[..., 0] = c * nx - s * ny
        n[..., 1] = s * nx + c * ny
        return n


    def derived(self, cache: bool = False) -> tuple[Any, ...]:
        """Per-box arrays the renderer needs: corners (M,8,3), normals (M,5,3), face centres
        (M,5,3), centres (M,3), reach (M,), height (M,), and the per-face shades (M lists of 5
        RGB tuples). With ``cache`` they are kept (and passed on by ``take``): only for a set
        whose arrays are not modified afterwards."""
        cached = self.__dict__.get("_derived")
        if cached is None:
            corners = self.corners()
            centres = corners.mean(axis=1)
            cached = (corners, self.normals(), corners[:, _FACES].mean(axis=2), centres,
                      np.linalg.norm(corners[:, 0, :2] - centres[:, :2], axis=1),
                      corners[:, :, 2].max(axis=1) - corners[:, :, 2].min(axis=1),
                      _shades(self.colors))
            if cache:
                self.__dict__["_derived"] = cached
        return cached

    def take(self, index: np.ndarray) -> "BoxSet":
        """The boxes at ``index`` (integer array). If this set's derived arrays are cached and
        ``index`` is increasing, the subset shares them: the renderer then draws it from this
        set's arrays, leaving the other rows out."""
        index = np.asarray(index, dtype=np.intp)
        out = BoxSet(self.centers[index], self.yaws[index], self.half_extents[index],
                     self.colors[index])
        increasing = len(index) < 2 or bool((index[1:] > index[:-1]).all())
        if "_derived" in self.__dict__ and increasing:
            left_out = np.ones(len(self.yaws), bool)
            left_out[index] = False
            out.__dict__["_source"] = (self, index, np.nonzero(left_out)[0])
        return out

    def without(self, k: int) -> "BoxSet":
        """All boxes but box ``k`` (what ``take`` gives for the other indices, in order)."""
        index = np.arange(len(self.yaws))
        index = index[index != k]
        out = BoxSet(self.centers[index], self.yaws[index], self.half_extents[index],
                     self.colors[index])
        if "_derived" in self.__dict__:
            left_out = np.array([k], dtype=np.intp) if 0 <= k < len(self.yaws) else index[:0]
            out.__dict__["_source"] = (self, index, left_out)
        return out


def _empty_boxes() -> BoxSet:
    return BoxSet(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3), np.uint8))


class Renderer:
    """Renders the per-agent camera images of one episode."""

    def __init__(self, cfg: SimConfig) -> None:
        self._cfg = cfg
        w, h = cfg.image_width_px, cfg.image_height_px
        self._w, self._h = w, h
        self._f = (w / 2) / math.tan(math.radians(cfg.camera_hfov_deg) / 2)
        self._k = np.array([[self._f, 0, w / 2], [0, self._f, h / 2], [0, 0, 1.0]])
        pitch = math.radians(cfg.camera_pitch_deg)
        # A row is sky when its ray does not point below the horizon (flat ground, no roll).
        rows = (np.arange(h) + 0.5 - h / 2) / self._f
        self._sky_rows = int(np.sum(np.sin(pitch) * 1.0 + rows * np.cos(pitch) <= 1e-3))
        self._sky = np.zeros((h, w, 3), np.uint8)
        self._sky[:] = SKY
        self._texture = np.zeros((1, 1, 3), np.uint8)
        self._world_to_tex = np.eye(3)
        self._static = _empty_boxes()
        self._static_corners = np.zeros((0, 8, 3))
        self._static_normals = np.zeros((0, 5, 3))
        self._static_shades: list[list[tuple[int, int, int]]] = []
        self._static_face_centres = np.zeros((0, 5, 3))
        self._static_centres = np.zeros((0, 3))
        self._static_reach = np.zeros(0)
        self._static_height = np.zeros(0)
        self._built: dict[int, tuple[Layout, tuple[Any, ...], tuple[Any, ...]]] = {}

    # ----------------------------------------------------------------- episode set-up
    def build(self, layout: Layout) -> None:
        """Draw the ground texture and store the static boxes of a new episode.

        What is built is kept per layout object (layouts are not modified once built), so
        switching back to a layout seen before costs nothing.
        """
        key = tuple(layout.boxes)
        cached = self._built.get(id(layout))
        if cached is not None and cached[0] is layout and cached[1] == key:
            self._set_state(cached[2])
            return
        self._build(layout)
        self._built[id(layout)] = (layout, key, self._get_state())

    _STATE = ("_texture", "_world_to_tex", "_static", "_static_corners", "_static_normals",
              "_static_face_centres", "_static_centres", "_static_reach", "_static_height",
              "_static_shades")

    def _get_state(self) -> tuple[Any, ...]:
        return tuple(getattr(self, name) for name in self._STATE)

    def _set_state(self, state: tuple[Any, ...]) -> None:
        for name, value in zip(self._STATE, state):
            setattr(self, name, value)

    def _build(self, layout: Layout) -> None:
        res = self._cfg.ground_resolution_m_per_px
        xmin, xmax, ymin, ymax = layout.bounds_m()
        cols, rows = int(math.ceil((xmax - xmin) / res)), int(math.ceil((ymax - ymin) / res))
        # world (x, y, 1) -> texture pixel (col, row, 1); rows grow towards -y
        self._world_to_tex = np.array([[1 / res, 0, -xmin / res], [0, -1 / res, ymax / res],
                                       [0, 0, 1.0]])
        tex = np.zeros((rows, cols, 3), np.uint8)
        tex[:] = CAMERA_GROUND.grass
        self._draw_ground(tex, layout)
        self._texture = tex
        boxes = layout.boxes
        self._static = BoxSet(
            np.array([b.center for b in boxes], float).reshape(-1, 3),
            np.array([b.yaw_rad for b in boxes], float),
            np.array([b.half_extents for b in boxes], float).reshape(-1, 3),
            np.array([b.color for b in boxes], np.uint8).reshape(-1, 3))
        (self._static_corners, self._static_normals, self._static_face_centres,
         self._static_centres, self._static_reach, self._static_height,
         self._static_shades) = self._static.derived(cache=True)

    def _px(self, pts: np.ndarray) -> np.ndarray:
        """World points (K, 2) -> fixed-point texture pixels for cv2 drawing."""
        h = np.column_stack([pts, np.ones(len(pts))]) @ self._world_to_tex.T
        return np.round(h[:, :2] * (1 << _SUBPIX)).astype(np.int32)

    def _poly(self, tex: np.ndarray, pts: np.ndarray, color: tuple[int, int, int]) -> None:
        cv2.fillPoly(tex, [self._px(pts)], color, lineType=cv2.LINE_AA, shift=_SUBPIX)

    def _draw_ground(self, tex: np.ndarray, layout: Layout) -> None:
        colors = CAMERA_GROUND.part_colors()
        for part, quad in ground_polygons(layout, CAMERA_GROUND.widths, kerb=True):
            self._poly(tex, quad, colors[part])

    # ----------------------------------------------------------------- per frame
    def render(self, cam_xy: tuple[float, float], cam_yaw_rad: float, vehicles: BoxSet
               ) -> np.ndarray:
        """Image (h, w, 3) uint8 RGB of a camera at the given vehicle pose.

        ``vehicles`` are the boxes of all other vehicles in the world (never the camera's own).
        """
        cfg = self._cfg
        cy, sy = math.cos(cam_yaw_rad), math.sin(cam_yaw_rad)
        pitch = math.radians(cfg.camera_pitch_deg)
        cp, sp = math.cos(pitch), math.sin(pitch)
        pos = np.array([cam_xy[0] + cfg.camera_forward_m * cy,
                        cam_xy[1] + cfg.camera_forward_m * sy, cfg.camera_height_m])
        f0, f1, f2 = cy * cp, sy * cp, -sp
        r0, r1, r2 = sy, -cy, 0.0
        # down = fwd x right, in the same operations as np.cross
        rot = np.array([[r0, r1, r2],
                        [f1 * r2 - f2 * r1, f2 * r0 - f0 * r2, f0 * r1 - f1 * r0],
                        [f0, f1, f2]])  # world -> camera (x right, y down, z forward)
        t = -rot @ pos
        h_ground = self._k @ np.column_stack([rot[:, 0], rot[:, 1], t])
        # Destination pixel -> texture pixel, so OpenCV need not invert anything.
        m = self._world_to_tex @ np.linalg.inv(h_ground)
        img = cv2.warpPerspective(self._texture, m, (self._w, self._h),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=CAMERA_GROUND.grass)
        img[: self._sky_rows] = self._sky[: self._sky_rows]
        self._draw_boxes(img, pos, rot, t, vehicles)
        return img

    def _draw_boxes(self, img: np.ndarray, pos: np.ndarray, rot: np.ndarray, t: np.ndarray,
                    vehicles: BoxSet) -> None:
        cfg = self._cfg
        left_out = None
        src = vehicles.__dict__.get("_source")
        if src is not None:
            # Taken from a larger set: draw from the static + whole set arrays (built once for
            # all cameras), leaving the rows not in ``vehicles`` out.
            parent = src[0]
            scene = parent.__dict__.get("_scene")
            if scene is None or scene[0] is not self._static:
                pd = parent.__dict__["_derived"]
                arrays = tuple(np.concatenate([a, b]) for a, b in zip(
                    (self._static_corners, self._static_normals, self._static_face_centres,
                     self._static_centres, self._static_reach, self._static_height), pd[:6]))
                scene = (self._static, arrays + (self._static_shades + pd[6],))
                parent.__dict__["_scene"] = scene
            corners, normals, face_centres, centres, reach, height, shades = scene[1]
            left_out = src[2] + len(self._static_centres)
        elif len(vehicles.yaws):
            v_corners, v_normals, v_fc, v_centres, v_reach, v_height, v_shades = (
                vehicles.derived())
            corners = np.concatenate([self._static_corners, v_corners])
            normals = np.concatenate([self._static_normals, v_normals])
            face_centres = np.concatenate([self._static_face_centres, v_fc])
            centres = np.concatenate([self._static_centres, v_centres])
            reach = np.concatenate([self._static_reach, v_reach])
            height = np.concatenate([self._static_height, v_height])
            shades = self._static_shades + v_shades
        else:
            corners, normals, face_centres = (self._static_corners, self._static_normals,
                                              self._static_face_centres)
            centres, reach, height = self._static_centres, self._static_reach, self._static_height
            shades = self._static_shades
        if not len(corners):
            return
        # (M, 8, 3) camera coordinates, as one (8M, 3) product
        cam = (corners.reshape(-1, 3) @ rot.T).reshape(corners.shape) + t
        z = cam[..., 2]
        lim = (self._w / 2) / self._f + 0.05
        zmax, zmin = z.max(axis=1), z.min(axis=1)
        visible = (zmax > _NEAR_M) & (zmin < cfg.camera_view_distance_m)
        # Level of detail: a box whose height spans under a pixel at its nearest possible
        # distance is left out (far kerbs: the ground texture already shows them).
        dist = np.linalg.norm(centres - pos, axis=1)
        nearest = np.maximum(dist - reach, _NEAR_M)
        visible &= height * self._f / nearest >= 1.0
        if left_out is not None:
            visible[left_out] = False
        # Frustum side culling: every corner in front and outside the same side of the view.
        in_front = zmin > 0
        zp = np.maximum(z, 1e-6)
        x = cam[..., 0]
        outside = ((x < -lim * zp).all(axis=1) | (x > lim * zp).all(axis=1)) & in_front
        idx = np.nonzero(visible & ~outside)[0]
        if not len(idx):
            return
        order = idx[np.argsort(-dist[idx], kind="stable")]
        facing = np.einsum("vfk,vfk->vf", normals[order], face_centres[order] - pos) < 0
        polys = cam[order][:, _FACES]  # (V, 5, 4, 3)
        pz = polys[..., 2]
        needs_clip = pz.min(axis=-1) < _NEAR_M
        # Project every face at once; faces crossing the near plane are redone below.
        zc = np.maximum(pz, _NEAR_M)
        scale = self._f * float(1 << _SUBPIX)
        cu, cv = (self._w / 2) * (1 << _SUBPIX), (self._h / 2) * (1 << _SUBPIX)
        uv = np.empty(polys.shape[:-1] + (2,))
        uv[..., 0] = cu + scale * polys[..., 0] / zc
        uv[..., 1] = cv + scale * polys[..., 1] / zc
        pts = np.clip(uv, -1e6, 1e6).astype(np.int32)
        # Faces entirely behind the near plane clip to nothing: leave them out at once.
        draw = facing & ~(needs_clip & (pz.max(axis=-1) < _NEAR_M))
        rows, faces = np.nonzero(draw)  # row-major keeps painter's order
        face_list: list[np.ndarray | None] = list(pts[rows, faces])
        clip_at = np.nonzero(needs_clip[rows, faces])[0]
        if len(clip_at):
            for k, face in zip(clip_at.tolist(),
                               _clip_project(polys[rows[clip_at], faces[clip_at]], scale, cu,
                                             cv)):
                face_list[k] = face
        colours = [shades[o][fi] for o, fi in zip(order[rows].tolist(), faces.tolist())]
        fill = cv2.fillPoly
        for face, colour in zip(face_list, colours):
            if face is not None:
                fill(img, [face], colour, cv2.LINE_8, _SUBPIX)


_SHADE_CACHE: dict[tuple[int, ...], list[tuple[int, int, int]]] = {}


def _shades(colors: np.ndarray) -> list[list[tuple[int, int, int]]]:
    """Per box, the 5 per-face RGB tuples: the base colour shaded per orientation."""
    out = []
    for rgb in np.asarray(colors).reshape(-1, 3).tolist():
        key = tuple(rgb)
        faces = _SHADE_CACHE.get(key)
        if faces is None:
            shaded = np.clip(np.array(rgb, np.uint8).astype(np.float64)[None, :]
                             * _FACE_SHADE[:, None], 0, 255)
            faces = [tuple(face) for face in shaded.astype(int).tolist()]
            _SHADE_CACHE[key] = faces
        out.append(faces)
    return out


def _clip_project(quads: np.ndarray, scale: float, cu: float, cv: float
                  ) -> list[np.ndarray | None]:
    """Sutherland-Hodgman clip of camera-space quads (F, 4, 3) against z >= near, projected to
    fixed-point pixels; None where less than a triangle is left."""
    a = quads
    b = quads[:, _NEXT_CORNER]
    az, bz = a[..., 2], b[..., 2]
    ina = az >= _NEAR_M
    cross = ina != (bz >= _NEAR_M)
    s = (_NEAR_M - az) / np.where(cross, bz - az, 1.0)
    inter = a + s[..., None] * (b - a)
    # Candidates per edge i: the edge's start corner (if inside), then the crossing point.
    n = len(quads)
    cand = np.stack([a, inter], axis=2).reshape(n, 8, 3)
    keep = np.stack([ina, cross], axis=2).reshape(n, 8)
    cz = np.where(keep, cand[..., 2], 1.0)  # dropped candidates: any non-zero depth
    q = np.empty((n, 8, 2))
    q[..., 0] = cu + scale * cand[..., 0] / cz
    q[..., 1] = cv + scale * cand[..., 1] / cz
    flat = np.clip(q, -1e6, 1e6).astype(np.int32)[keep]  # kept corners, face after face
    out: list[np.ndarray | None] = []
    start = 0
    for count in keep.sum(axis=1).tolist():
        out.append(flat[start:start + count] if count >= 3 else None)
        start += count
    return out


def vehicle_boxes(xy: np.ndarray, yaw: np.ndarray, length_m: float, width_m: float,
                  height_m: float, colors: np.ndarray) -> BoxSet:
    """BoxSet of vehicles with equal dimensions standing on the ground."""
    n = len(yaw)
    centers = np.column_stack([xy.reshape(-1, 2), np.full(n, height_m / 2)])
    half = np.tile([length_m / 2, width_m / 2, height_m / 2], (n, 1))
    return BoxSet(centers, np.asarray(yaw, float), half, np.asarray(colors, np.uint8))
