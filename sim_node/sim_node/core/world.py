"""Collision world: one pybullet client per environment (DIRECT mode, no global state).

Vehicles are kinematic boxes (mass 0) moved with resetBasePositionAndOrientation; kerbs and
buildings are static boxes. pybullet filters static-static pairs out of its own contact
pipeline, so after each tick we ask it directly: a cheap numpy bounding-circle test picks the
candidate pairs, and ``getClosestPoints(distance=0)`` decides whether the boxes touch.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
from collections.abc import Iterator

import numpy as np

from sim_node.core.layout import Box

_LIBC = ctypes.CDLL(None)


@contextlib.contextmanager
def _fd_silenced(fd: int) -> Iterator[None]:
    """Drop what C code writes to file descriptor ``fd`` meanwhile: pybullet's import prints
    its build time on stderr (it would be the first line of every one-line error of the sim),
    and its connect with an options string, as BulletClient calls it, prints ``argv[0]=`` on
    stdout."""
    (sys.stderr if fd == 2 else sys.stdout).flush()
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        _LIBC.fflush(None)  # C stdio buffers stdout: what it holds goes to /dev/null too
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


with _fd_silenced(2):
    import pybullet
    from pybullet_utils.bullet_client import BulletClient

#: Where removed vehicles go: far below and away from the map, spaced so they never touch.
_PARK_Z_M = -500.0


class CollisionWorld:
    """Static obstacles plus kinematic vehicle boxes, with pairwise contact queries."""

    def __init__(self) -> None:
        with _fd_silenced(1):
            self._client = BulletClient(connection_mode=pybullet.DIRECT)
        self._static_ids: list[int] = []
        self._static_xy = np.zeros((0, 2))
        self._static_radius = np.zeros(0)
        self._vehicle_body: dict[int, int] = {}
        self._vehicle_radius: dict[int, float] = {}
        self._vehicle_dims: dict[int, tuple[float, float, float]] = {}
        # Parked vehicle bodies kept from the previous episode, by (id, dimensions).
        self._pool: dict[tuple[int, tuple[float, float, float]], int] = {}
        self._built_key: tuple[Box, ...] | None = None

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if self._client is not None:
            try:
                self._client.disconnect()
            except pybullet.error:
                pass
            self._client = None  # type: ignore[assignment]

    def build(self, boxes: list[Box]) -> None:
        """Forget everything and create the static boxes of a new episode.

        When the boxes equal the previous build's, the pybullet bodies are kept (the static
        ones as they are, the vehicles' parked and reused by ``add_vehicle``): a reset then
        costs no body creation. The world is the same either way.
        """
        key = tuple(boxes)
        if key == self._built_key:
            for (vid, body), dims in zip(self._vehicle_body.items(),
                                         self._vehicle_dims.values()):
                self._client.resetBasePositionAndOrientation(
                    body, self._park_position(vid), (0, 0, 0, 1))
                self._pool[(vid, dims)] = body
            self._vehicle_body.clear()
            self._vehicle_radius.clear()
            self._vehicle_dims.clear()
            return
        c = self._client
        c.resetSimulation()
        self._built_key = key
        self._pool.clear()
        self._vehicle_body.clear()
        self._vehicle_radius.clear()
        self._vehicle_dims.clear()
        self._static_ids = []
        xy, radius = [], []
        for box in boxes:
            shape = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=box.half_extents)
            body = c.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape,
                                     basePosition=box.center,
                                     baseOrientation=c.getQuaternionFromEuler([0, 0, box.yaw_rad]))
            self._static_ids.append(body)
            xy.append(box.center[:2])
            radius.append(math.hypot(box.half_extents[0], box.half_extents[1]))
        self._static_xy = np.array(xy, dtype=np.float64).reshape(-1, 2)
        self._static_radius = np.array(radius, dtype=np.float64)

    def add_vehicle(self, vehicle_id: int, length_m: float, width_m: float,
                    height_m: float) -> None:
        """Create a vehicle's box (parked until placed)."""
        dims = (float(length_m), float(width_m), float(height_m))
        body = self._pool.pop((vehicle_id, dims), None)
        if body is None:
            c = self._client
            shape = c.createCollisionShape(pybullet.GEOM_BOX,
                                           halfExtents=(length_m / 2, width_m / 2, height_m / 2))
            body = c.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape,
                                     basePosition=self._park_position(vehicle_id))
        self._vehicle_body[vehicle_id] = body
        self._vehicle_dims[vehicle_id] = dims
        self._vehicle_radius[vehicle_id] = 0.5 * math.hypot(length_m, width_m)
        self._half_height = height_m / 2

    def _park_position(self, vehicle_id: int) -> tuple[float, float, float]:
        return (1000.0 + 20.0 * vehicle_id, 1000.0, _PARK_Z_M)

    def place(self, vehicle_id: int, x_m: float, y_m: float, yaw_rad: float) -> None:
        """Move a vehicle's box to a pose (kinematic: no dynamics are simulated)."""
        q = (0.0, 0.0, math.sin(yaw_rad / 2), math.cos(yaw_rad / 2))
        self._client.resetBasePositionAndOrientation(
            self._vehicle_body[vehicle_id], (x_m, y_m, self._half_height), q)

    def park(self, vehicle_id: int) -> None:
        """Take a vehicle out of the world (done vehicles stay out of the way)."""
        self._client.resetBasePositionAndOrientation(
            self._vehicle_body[vehicle_id], self._park_position(vehicle_id), (0, 0, 0, 1))

    def _touch(self, body_a: int, body_b: int) -> bool:
        return len(self._client.getClosestPoints(body_a, body_b, 0.0)) > 0

    def contacts(self, poses: dict[int, tuple[float, float]]
                 ) -> tuple[dict[int, set[int]], set[int]]:
        """Contacts of the given live vehicles (id -> (x, y)).

        Returns (vehicle id -> ids of vehicles it touches, ids of vehicles touching a static
        obstacle).
        """
        ids = sorted(poses)
        hit_vehicle: dict[int, set[int]] = {i: set() for i in ids}
        hit_other: set[int] = set()
        xy = np.array([poses[i] for i in ids], dtype=np.float64).reshape(-1, 2)
        radius = np.array([self._vehicle_radius[i] for i in ids], dtype=np.float64)
        bodies = [self._vehicle_body[i] for i in ids]
        # Bounding-circle candidates, all pairs at once (the same element-wise hypot).
        diff = xy[:, None, :] - xy[None, :, :]
        near_v = np.hypot(diff[..., 0], diff[..., 1]) < radius[:, None] + radius[None, :]
        for a_idx, b_idx in zip(*(k.tolist() for k in np.nonzero(np.triu(near_v, 1)))):
            if self._touch(bodies[a_idx], bodies[b_idx]):
                a, b = ids[a_idx], ids[b_idx]
                hit_vehicle[a].add(b)
                hit_vehicle[b].add(a)
        if len(self._static_ids) and len(ids):
            sd = self._static_xy[None, :, :] - xy[:, None, :]
            near_s = (np.hypot(sd[..., 0], sd[..., 1])
                      < radius[:, None] + self._static_radius[None, :])
            for a_idx in np.nonzero(near_s.any(axis=1))[0].tolist():
                for k in np.nonzero(near_s[a_idx])[0].tolist():
                    if self._touch(bodies[a_idx], self._static_ids[k]):
                        hit_other.add(ids[a_idx])
                        break
        return hit_vehicle, hit_other
