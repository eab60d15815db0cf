"""Rule-based driver: pure pursuit on the route, IDM speed control, yielding at the junction.

The same driver moves S2's surrounding traffic and lets tests (and ROS tests) drive agents
sensibly:

- steering: pure pursuit from the rear axle towards a route point a speed-dependent distance
  ahead;
- speed: the Intelligent Driver Model (IDM) towards a desired speed that respects a lateral
  acceleration limit on the curve ahead, behind the nearest vehicle on the route ahead (any
  vehicle whose body overlaps the route corridor, crossing ones included, so it is also the
  last line of defence);
- junction: before its stop line a vehicle yields to every vehicle on a conflicting route (the
  routes come closer than CONFLICT_DISTANCE_M inside the junction) that is already in or
  committed to the junction, or that will reach its stop line earlier (ties by lower id). The
  (ETA, id) order is total, so waiting vehicles cannot deadlock each other. A vehicle that can
  no longer stop comfortably before its stop line is committed and does not yield.

``feature_controller`` is a much simpler controller that needs only the 5 numeric features,
for nodes that see a VehicleState but not the route.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

from sim_node.core.api import VehicleCommand
from sim_node.core.config import SimConfig
from sim_node.core.layout import Route

CONFLICT_DISTANCE_M = 2.6
APPROACH_M = 30.0
LATERAL_ACCEL_MPS2 = 2.0
IDM_ACCEL_MPS2 = 2.5
IDM_BRAKE_MPS2 = 3.0
IDM_MIN_GAP_M = 1.5
IDM_HEADWAY_S = 1.2
COMMIT_BRAKE_MPS2 = 3.0
STOP_LINE_BACKOFF_M = 0.5
LOOK_AHEAD_M = 40.0


@dataclass(frozen=True)
class DriverView:
    """What the driver needs about one vehicle at one tick."""

    vehicle_id: int
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    length_m: float
    width_m: float
    route: Route
    s_m: float
    route_index: int


@dataclass(frozen=True)
class _Conflict:
    me_in_m: float
    me_out_m: float
    other_in_m: float
    other_out_m: float


class Autopilot:
    """Stateless rule-based driver (conflicts between routes are cached per route pair)."""

    def __init__(self, cfg: SimConfig) -> None:
        self._cfg = cfg
        self._conflicts: dict[tuple[str, str], _Conflict | None] = {}

    # ---------------------------------------------------------------- junction rules
    def _conflict(self, me: Route, other: Route) -> _Conflict | None:
        key = (me.name, other.name)
        if key not in self._conflicts:
            self._conflicts[key] = _route_conflict(me, other)
        return self._conflicts[key]

    def _committed(self, v: DriverView) -> bool:
        front = v.s_m + v.length_m / 2
        return front + v.speed_mps ** 2 / (2 * COMMIT_BRAKE_MPS2) >= v.route.entry_s_m - 0.3

    def must_yield(self, me: DriverView, other: DriverView) -> bool:
        """True if ``me`` has to wait at its stop line for ``other``."""
        c = self._conflict(me.route, other.route)
        if c is None or self._committed(me) or me.s_m - me.length_m / 2 > c.me_out_m:
            return False
        if other.s_m - other.length_m / 2 > c.other_out_m:
            return False  # other has cleared the conflict
        if self._committed(other) or other.s_m + other.length_m / 2 > c.other_in_m:
            return True
        if other.route.entry_s_m - (other.s_m + other.length_m / 2) > APPROACH_M:
            return False
        # First come, first served at the stop lines: a vehicle waiting at its line has an
        # ETA near 0 and goes before anyone still approaching.
        return (_eta_s(other), other.vehicle_id) < (_eta_s(me), me.vehicle_id)

    # ---------------------------------------------------------------- control
    def command(self, me: DriverView, others: Sequence[DriverView],
                cruise_speed_mps: float | None = None) -> VehicleCommand:
        """Command that follows ``me.route`` at the cruise speed, safely among ``others``."""
        cfg = self._cfg
        cruise = cfg.autopilot_cruise_speed_mps if cruise_speed_mps is None else cruise_speed_mps
        route = me.route
        v = me.speed_mps
        # Steering: pure pursuit from the rear axle.
        look = min(max(2.5 + 0.6 * v, 4.0), 12.0)
        tx, ty = route.point_at(me.s_m + look)
        rx = me.x_m - 0.5 * cfg.wheelbase_m * math.cos(me.yaw_rad)
        ry = me.y_m - 0.5 * cfg.wheelbase_m * math.sin(me.yaw_rad)
        alpha = math.atan2(ty - ry, tx - rx) - me.yaw_rad
        dist = max(math.hypot(tx - rx, ty - ry), 1e-3)
        wheel = math.atan2(2.0 * cfg.wheelbase_m * math.sin(alpha), dist)
        steer = min(max(float(wheel / cfg.max_steer_rad), -1.0), 1.0)
        # Desired speed: cruise, capped so the curve ahead is taken within the lateral limit.
        lo = me.route_index
        hi = min(len(route.s_m), lo + int(LOOK_AHEAD_M / 0.5))
        ds = np.maximum(route.s_m[lo:hi] - me.s_m, 0.0)
        kappa = np.maximum(route.curvature_per_m[lo:hi], 1e-6)
        v_curve = np.sqrt(LATERAL_ACCEL_MPS2 / kappa + 2 * IDM_BRAKE_MPS2 * ds)
        v0 = max(min(cruise, float(v_curve.min()) if len(v_curve) else cruise), 0.5)
        # Obstacles: leader on the route ahead and, when yielding, the stop line.
        obstacles: list[tuple[float, float]] = []  # (gap m, speed along my route m/s)
        pts = route.points[lo:hi]
        rivals = [o for o in others if o.vehicle_id != me.vehicle_id]
        if rivals and len(pts):
            oxy = np.array([(o.x_m, o.y_m) for o in rivals])
            dx = pts[None, :, 0] - oxy[:, 0, None]
            dy = pts[None, :, 1] - oxy[:, 1, None]
            d2 = dx ** 2 + dy ** 2
            ks = np.argmin(d2, axis=1)
            d2min = d2[np.arange(len(rivals)), ks].tolist()
            s_route = route.s_m
            for o, k, dk in zip(rivals, ks.tolist(), d2min):
                if dk < (0.5 * (me.width_m + o.width_m) + 0.4) ** 2 and s_route[lo + k] > me.s_m:
                    gap = s_route[lo + k] - me.s_m - 0.5 * (me.length_m + o.length_m)
                    v_along = o.speed_mps * math.cos(o.yaw_rad - route.tangent_rad[lo + k])
                    obstacles.append((gap, max(v_along, 0.0)))
        # must_yield is False for every other vehicle once ``me`` is committed.
        if not self._committed(me) and any(self.must_yield(me, o) for o in rivals):
            stop_gap = route.entry_s_m - STOP_LINE_BACKOFF_M - (me.s_m + me.length_m / 2)
            obstacles.append((stop_gap + IDM_MIN_GAP_M, 0.0))
        acc = IDM_ACCEL_MPS2 * (1.0 - (v / v0) ** 4)
        for gap, v_lead in obstacles:
            s_star = IDM_MIN_GAP_M + max(0.0, v * IDM_HEADWAY_S + v * (v - v_lead)
                                         / (2 * math.sqrt(IDM_ACCEL_MPS2 * IDM_BRAKE_MPS2)))
            acc -= IDM_ACCEL_MPS2 * (s_star / max(gap, 0.05)) ** 2
        return VehicleCommand(steer=steer, throttle=accel_to_pedal(acc, cfg))


def _eta_s(v: DriverView) -> float:
    """Time for a vehicle's front to reach its stop line at (at least) 1.5 m/s."""
    return max(v.route.entry_s_m - (v.s_m + v.length_m / 2), 0.0) / max(v.speed_mps, 1.5)


def accel_to_pedal(accel_mps2: float, cfg: SimConfig) -> float:
    """Inverse of the contract's pedal map: throttle in [0, 1] giving this acceleration."""
    u = accel_mps2 / cfg.max_accel_mps2 if accel_mps2 >= 0 else accel_mps2 / cfg.max_brake_mps2
    return min(max(float((u + 1.0) / 2.0), 0.0), 1.0)


def _route_conflict(me: Route, other: Route) -> _Conflict | None:
    """Arc-length ranges where two routes come closer than CONFLICT_DISTANCE_M in the junction.

    Routes from the same arm share their approach lane; car following orders them, so they do
    not count as conflicting here.
    """
    if me.from_arm == other.from_arm:
        return None
    ma = (me.s_m >= me.entry_s_m - 1.0) & (me.s_m <= me.exit_s_m + 3.0)
    oa = (other.s_m >= other.entry_s_m - 1.0) & (other.s_m <= other.exit_s_m + 3.0)
    pm, po = me.points[ma], other.points[oa]
    d = np.hypot(pm[:, None, 0] - po[None, :, 0], pm[:, None, 1] - po[None, :, 1])
    close = d < CONFLICT_DISTANCE_M
    if not close.any():
        return None
    mi, oi = np.nonzero(close)
    sm, so = me.s_m[ma][mi], other.s_m[oa][oi]
    return _Conflict(float(sm.min()), float(sm.max()), float(so.min()), float(so.max()))


class Drivable(Protocol):
    """What :func:`drive` needs of a world: its autopilot's commands. ``IntersectionEnv`` is
    one; a protocol, so that this module does not import ``env`` (which imports it)."""

    def autopilot_commands(self, vehicle_ids: Sequence[int] | None = None,
                           cruise_speed_mps: float | None = None
                           ) -> dict[int, VehicleCommand]: ...


def drive(env: Drivable, vehicle_ids: Sequence[int] | None = None,
          cruise_speed_mps: float | None = None) -> dict[int, VehicleCommand]:
    """Autopilot commands for the given live agents of ``env`` (all live agents by default)."""
    return env.autopilot_commands(vehicle_ids, cruise_speed_mps)


def feature_controller(features: Sequence[float], target_speed_mps: float = 6.0,
                       max_steer_rad: float = 0.6) -> VehicleCommand:
    """Lane keeping from the 5 numeric features alone (Stanley steering, P speed control).

    For nodes that only see a VehicleState; it tracks the lane but ignores other vehicles.
    """
    _, v, _, offset, heading_error = (float(f) for f in features)
    wheel = -(heading_error + math.atan2(1.0 * offset, v + 1.0))
    steer = float(np.clip(wheel / max_steer_rad, -1.0, 1.0))
    throttle = float(np.clip(0.5 + 0.3 * (target_speed_mps - v), 0.0, 1.0))
    return VehicleCommand(steer=steer, throttle=throttle)
