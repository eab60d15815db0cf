"""IntersectionEnv: the pure simulation core behind sim_node (API in docs/architecture.md).

One tick (``dt_s``) of ``step``: validate the agents' commands, let the autopilot drive the
surrounding traffic, integrate every live vehicle's bicycle model, spawn scheduled traffic,
move the pybullet boxes and query contacts, track each vehicle on its route, decide statuses
and rewards (eq. 36-39), take done vehicles out of the world, compute the risk terms (eq. 8,
9, 15) among live agents, and render each live agent's camera.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from sim_node.core import risk as risk_mod
from sim_node.core.api import (
    AgentObservation,
    Status,
    StepInfoData,
    StepResult,
    TrafficData,
    VehicleCommand,
)
from sim_node.core.autopilot import Autopilot, DriverView
from sim_node.core.config import GEOMETRY_COUNT, SCENARIOS, SimConfig
from sim_node.core.errors import SimError
from sim_node.core.layout import Layout, Route, build_layout
from sim_node.core.render import Renderer, vehicle_boxes
from sim_node.core.reward import step_reward
from sim_node.core.vehicle import VehicleState, step_vehicle, wrap_angle
from sim_node.core.world import CollisionWorld

__all__ = ["IntersectionEnv", "VehicleCommand", "AgentObservation", "StepResult",
           "StepInfoData", "Status", "TrafficData", "drawn_geometry"]

_log = logging.getLogger(__name__)

AGENT_IDS = (1, 2, 3)
#: Agent routes (paper 4.1): agent 1 straight, agents 2 and 3 turn left across its path.
AGENT_ROUTES = {1: ("W", "E"), 2: ("E", "S"), 3: ("S", "W")}
#: Spawn areas: distance of the vehicle's front from its stop line (m), lateral and yaw jitter.
AGENT_SPAWN_FRONT_M = {1: (14.0, 24.0), 2: (14.0, 24.0), 3: (10.0, 20.0)}
SPAWN_LATERAL_M = 0.3
SPAWN_YAW_RAD = 0.05
#: S2 surrounding traffic routes, vehicles 101..107.
TRAFFIC_ROUTES = (("N", "S"), ("N", "E"), ("E", "W"), ("W", "N"), ("S", "E"), ("N", "W"),
                  ("W", "S"))
TRAFFIC_INITIAL_COUNT = 4
TRAFFIC_SAME_LANE_GAP_M = 10.0
TRAFFIC_SPAWN_CLEARANCE_M = 10.0
AGENT_COLORS = {1: (220, 40, 40), 2: (40, 90, 230), 3: (250, 140, 20)}
TRAFFIC_COLORS = ((230, 230, 230), (40, 160, 80), (30, 190, 200), (120, 60, 170),
                  (25, 25, 25), (160, 160, 40), (240, 120, 180))


def _draw_geometry(rng: np.random.Generator, scenario: str) -> int:
    """The episode's first draw: its junction geometry (when the config does not fix it)."""
    return int(rng.integers(GEOMETRY_COUNT[scenario]))


def drawn_geometry(seed: int, scenario: str) -> int:
    """The junction geometry ``reset(seed, scenario)`` draws with the default ``geometry=-1``."""
    if scenario not in SCENARIOS:
        raise SimError(f"unknown scenario {scenario!r}, use one of {SCENARIOS}")
    return _draw_geometry(np.random.default_rng(int(seed)), scenario)


def agent_goal_s(route: Route, cfg: SimConfig) -> float:
    """Arc length of an agent's goal on its route: ``goal_after_junction_m`` past the exit."""
    return min(route.exit_s_m + cfg.goal_after_junction_m, route.length_m - 2.0)


@dataclass
class _Vehicle:
    vehicle_id: int
    is_agent: bool
    route: Route
    color: tuple[int, int, int]
    state: VehicleState = field(default_factory=lambda: VehicleState(0.0, 0.0, 0.0))
    route_index: int = 0
    s_m: float = 0.0
    offset_m: float = 0.0
    heading_error_rad: float = 0.0
    start_s_m: float = 0.0
    goal_s_m: float = 0.0
    status: Status = Status.ACTIVE
    spawned: bool = False
    spawn_tick: int = 0
    image: np.ndarray | None = None

    @property
    def done(self) -> bool:
        return self.status != Status.ACTIVE

    @property
    def live(self) -> bool:
        """In the world and moving: spawned and not done."""
        return self.spawned and not self.done


class IntersectionEnv:
    """Multi-agent intersection simulator (S1 T-junction, S2 four-way junction with traffic)."""

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config if config is not None else SimConfig()
        if not isinstance(self.config, SimConfig):
            raise SimError(f"IntersectionEnv needs a SimConfig, got {type(self.config)!r}")
        self._world = CollisionWorld()
        self._renderer = Renderer(self.config)
        self._layouts: dict[tuple[str, int], Layout] = {}
        self._vehicles: dict[int, _Vehicle] = {}
        self._layout: Layout | None = None
        self._autopilot = Autopilot(self.config)
        self._rng = np.random.default_rng(0)
        self._episode = -1
        self._tick = 0
        self._seed = 0
        self._scenario = self.config.scenario
        self._geometry = 0
        self._episode_done = True
        self._time_s = 0.0
        self._blank = np.zeros((self.config.image_height_px, self.config.image_width_px, 3),
                               np.uint8)
        self._blank.setflags(write=False)
        self._last_info: StepInfoData | None = None

    # ------------------------------------------------------------------ properties
    @property
    def episode(self) -> int:
        """Episode counter (0-based, -1 before the first reset)."""
        return self._episode

    @property
    def tick(self) -> int:
        """Tick inside the episode (0 right after reset)."""
        return self._tick

    @property
    def sim_time_s(self) -> float:
        """Simulation time; monotonic across episodes (reset advances it by one tick)."""
        return self._time_s

    @property
    def layout(self) -> Layout:
        """The junction layout of the current episode."""
        if self._layout is None:
            raise SimError("no episode yet: call reset(seed) first")
        return self._layout

    @property
    def agent_ids(self) -> tuple[int, ...]:
        return AGENT_IDS

    @property
    def episode_done(self) -> bool:
        return self._episode_done

    @property
    def last_info(self) -> StepInfoData | None:
        """Step info of the latest tick (also after reset)."""
        return self._last_info

    def route(self, vehicle_id: int) -> Route:
        """Route (lane-centre polyline) of a vehicle in the current episode."""
        return self._vehicle(vehicle_id).route

    def traffic(self) -> TrafficData:
        """The surrounding traffic in the world now (S2's autopilot vehicles; S1: empty)."""
        live = [v for v in self._vehicles.values() if not v.is_agent and v.live]
        live.sort(key=lambda v: v.vehicle_id)
        return TrafficData(
            vehicle_ids=np.array([v.vehicle_id for v in live], dtype=np.int64),
            xy_m=np.array([[v.state.x_m, v.state.y_m] for v in live],
                          dtype=np.float64).reshape(-1, 2),
            yaw_rad=np.array([v.state.yaw_rad for v in live], dtype=np.float64),
            speed_mps=np.array([v.state.speed_mps for v in live], dtype=np.float64),
            length_m=self.config.vehicle_length_m, width_m=self.config.vehicle_width_m)

    def vehicle_ids(self) -> list[int]:
        """All vehicle ids of the episode (agents then traffic)."""
        return sorted(self._vehicles)

    def is_live(self, vehicle_id: int) -> bool:
        """True if the vehicle is in the world (spawned, not done)."""
        return self._vehicle(vehicle_id).live

    def _vehicle(self, vehicle_id: int) -> _Vehicle:
        try:
            return self._vehicles[vehicle_id]
        except KeyError:
            raise SimError(f"unknown vehicle id {vehicle_id}; this episode has "
                           f"{sorted(self._vehicles)}") from None

    def close(self) -> None:
        """Release the pybullet client."""
        self._world.close()

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int, scenario: str | None = None) -> dict[int, AgentObservation]:
        """Start an episode; the same (seed, scenario, config) gives the same episode bit for bit.

        The seed drives one numpy Generator that draws the geometry (S1, unless the config
        fixes it), the spawn poses and the traffic schedule.
        """
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise SimError(f"reset(seed={seed!r}): seed must be a non-negative integer")
        scenario = self.config.scenario if scenario is None else scenario
        if scenario not in SCENARIOS:
            raise SimError(f"reset(scenario={scenario!r}): unknown scenario, use one of "
                           f"{SCENARIOS}")
        cfg = self.config
        rng = np.random.default_rng(int(seed))
        if cfg.geometry >= 0 and scenario == cfg.scenario:
            geometry = cfg.geometry
        else:
            geometry = _draw_geometry(rng, scenario)
        key = (scenario, geometry)
        if key not in self._layouts:
            self._layouts[key] = build_layout(scenario, geometry)
        layout = self._layouts[key]
        if self._layout is not layout:
            self._autopilot = Autopilot(cfg)
            if cfg.render_images:
                self._renderer.build(layout)
        self._layout = layout
        self._world.build(layout.boxes)
        self._rng, self._seed, self._scenario, self._geometry = rng, int(seed), scenario, geometry
        self._episode += 1
        self._tick = 0
        self._time_s += cfg.dt_s
        self._episode_done = False
        self._vehicles = {}
        for vid in AGENT_IDS:
            v = _Vehicle(vid, True, layout.build_route(*AGENT_ROUTES[vid]), AGENT_COLORS[vid])
            lo, hi = AGENT_SPAWN_FRONT_M[vid]
            self._place_on_route(v, float(rng.uniform(lo, hi)), rng)
            self._vehicles[vid] = v
        if scenario == "S2":
            self._schedule_traffic(rng)
        for v in self._vehicles.values():
            self._world.add_vehicle(v.vehicle_id, cfg.vehicle_length_m, cfg.vehicle_width_m,
                                    cfg.vehicle_height_m)
            if v.spawned:
                self._world.place(v.vehicle_id, v.state.x_m, v.state.y_m, v.state.yaw_rad)
        _log.debug("episode %d: %s geometry %d seed %d", self._episode, scenario, geometry, seed)
        zeros = {vid: 0.0 for vid in AGENT_IDS}
        self._render_agents()
        self._last_info = self._info(zeros)
        return self._observations()

    def _place_on_route(self, v: _Vehicle, front_m: float, rng: np.random.Generator | None
                        ) -> None:
        """Put a vehicle on its incoming lane with its front ``front_m`` before the stop line."""
        cfg = self.config
        s = v.route.entry_s_m - front_m - cfg.vehicle_length_m / 2
        x, y, yaw = v.route.pose_at(s)
        if rng is not None:
            lat = float(rng.uniform(-SPAWN_LATERAL_M, SPAWN_LATERAL_M))
            yaw += float(rng.uniform(-SPAWN_YAW_RAD, SPAWN_YAW_RAD))
            tangent = v.route.pose_at(s)[2]
            x, y = x - lat * math.sin(tangent), y + lat * math.cos(tangent)
        v.state = VehicleState(x, y, wrap_angle(yaw), cfg.initial_speed_mps)
        v.spawned = True
        v.route_index = int(np.searchsorted(v.route.s_m, s))
        self._track(v, global_search=True)
        v.start_s_m = v.s_m
        if v.is_agent:
            v.goal_s_m = agent_goal_s(v.route, cfg)
        else:
            v.goal_s_m = v.route.length_m - 3.0

    def _schedule_traffic(self, rng: np.random.Generator) -> None:
        """S2 traffic: some vehicles start placed on their approach lanes, the rest enter at the
        far ends of their arms at random ticks inside the spawn window."""
        cfg, layout = self.config, self.layout
        order = rng.permutation(cfg.traffic_count)
        window_ticks = max(int(round(cfg.traffic_spawn_window_s / cfg.dt_s)), 10)
        occupied: dict[str, list[float]] = {}
        for vid, v in self._vehicles.items():
            occupied.setdefault(v.route.from_arm, []).append(
                v.route.entry_s_m - v.s_m - cfg.vehicle_length_m / 2)
        for rank, k in enumerate(order):
            vid = 101 + int(k)
            route = layout.build_route(*TRAFFIC_ROUTES[int(k)])
            v = _Vehicle(vid, False, route, TRAFFIC_COLORS[int(k)])
            placed = False
            if rank < TRAFFIC_INITIAL_COUNT:
                taken = occupied.setdefault(route.from_arm, [])
                for _ in range(20):
                    front = float(rng.uniform(6.0, 35.0))
                    if all(abs(front - o) >= TRAFFIC_SAME_LANE_GAP_M for o in taken):
                        self._place_on_route(v, front, None)
                        taken.append(front)
                        placed = True
                        break
            if not placed:
                v.spawn_tick = int(rng.integers(10, window_ticks + 1))
                v.state = VehicleState(*route.pose_at(cfg.vehicle_length_m / 2 + 1.0))
            self._vehicles[vid] = v

    def _spawn_due_traffic(self) -> None:
        cfg = self.config
        for v in self._vehicles.values():
            if v.is_agent or v.spawned or v.done or self._tick < v.spawn_tick:
                continue
            s = cfg.vehicle_length_m / 2 + 1.0
            x, y, _ = v.route.pose_at(s)
            clear = all(math.hypot(o.state.x_m - x, o.state.y_m - y) >= TRAFFIC_SPAWN_CLEARANCE_M
                        for o in self._vehicles.values() if o.live)
            if clear:  # otherwise try again next tick
                front = v.route.entry_s_m - s - cfg.vehicle_length_m / 2
                self._place_on_route(v, front, None)
                v.state.speed_mps = min(cfg.autopilot_cruise_speed_mps, 5.0)
                self._world.place(v.vehicle_id, v.state.x_m, v.state.y_m, v.state.yaw_rad)

    def _track(self, v: _Vehicle, global_search: bool = False) -> None:
        xy = np.array([v.state.x_m, v.state.y_m])
        window = len(v.route.points) if global_search else 60
        hint = 0 if global_search else v.route_index
        idx, s, lateral, tangent = v.route.project(xy, hint, window)
        v.route_index, v.s_m, v.offset_m = idx, s, lateral
        v.heading_error_rad = wrap_angle(v.state.yaw_rad - tangent)

    # ------------------------------------------------------------------ scripted control
    def driver_views(self) -> list[DriverView]:
        """Views of all live vehicles, for the autopilot."""
        cfg = self.config
        return [DriverView(v.vehicle_id, v.state.x_m, v.state.y_m, v.state.yaw_rad,
                           v.state.speed_mps, cfg.vehicle_length_m, cfg.vehicle_width_m,
                           v.route, v.s_m, v.route_index)
                for v in self._vehicles.values() if v.live]

    def autopilot_commands(self, vehicle_ids: Sequence[int] | None = None,
                           cruise_speed_mps: float | None = None) -> dict[int, VehicleCommand]:
        """Rule-based commands (route following, car following, yielding) for live vehicles.

        Defaults to all live agents; traffic ids are accepted too.
        """
        views = self.driver_views()
        by_id = {dv.vehicle_id: dv for dv in views}
        ids = [i for i in AGENT_IDS if i in by_id] if vehicle_ids is None else list(vehicle_ids)
        out = {}
        for vid in ids:
            self._vehicle(vid)
            if vid in by_id:
                out[vid] = self._autopilot.command(by_id[vid], views, cruise_speed_mps)
        return out

    def place_vehicle(self, vehicle_id: int, x_m: float, y_m: float, yaw_rad: float,
                      speed_mps: float | None = None) -> None:
        """Teleport a live vehicle (scripted tests and scenarios); physics sees it next step."""
        v = self._vehicle(vehicle_id)
        if not v.live:
            raise SimError(f"vehicle {vehicle_id} is not in the world (done or not spawned)")
        v.state.x_m, v.state.y_m, v.state.yaw_rad = float(x_m), float(y_m), wrap_angle(yaw_rad)
        if speed_mps is not None:
            v.state.speed_mps = float(speed_mps)
        self._track(v, global_search=True)
        self._world.place(vehicle_id, v.state.x_m, v.state.y_m, v.state.yaw_rad)

    # ------------------------------------------------------------------ step
    def _validate(self, actions: Mapping[int, VehicleCommand]) -> None:
        if not isinstance(actions, Mapping):
            raise SimError(f"step(actions) needs a dict vehicle_id -> VehicleCommand, got "
                           f"{type(actions).__name__}")
        for vid, cmd in actions.items():
            if vid not in AGENT_IDS:
                raise SimError(f"action for unknown vehicle id {vid!r}; agents are {AGENT_IDS}")
            if not isinstance(cmd, VehicleCommand):
                raise SimError(f"action for vehicle {vid} must be a VehicleCommand, got "
                               f"{type(cmd).__name__}")
            for name, lo, hi in (("steer", -1.0, 1.0), ("throttle", 0.0, 1.0)):
                value = getattr(cmd, name)
                try:
                    value = float(value)
                except (TypeError, ValueError):
                    raise SimError(f"vehicle {vid}: {name}={value!r} is not a number") from None
                if not math.isfinite(value):
                    raise SimError(f"vehicle {vid}: {name}={value} is not finite")
                if not lo - 1e-6 <= value <= hi + 1e-6:
                    raise SimError(f"vehicle {vid}: {name}={value} is outside [{lo}, {hi}]")

    def step(self, actions: Mapping[int, VehicleCommand]) -> StepResult:
        """Apply one command per live agent, advance one tick, return the new observations.

        Commands for done agents are ignored; a live agent without a command brakes fully.
        Raises SimError for a bad action (nothing is advanced then) or a finished episode.
        """
        if self._layout is None:
            raise SimError("step() before reset(): call reset(seed) first")
        if self._episode_done:
            raise SimError("the episode is over (all agents done); call reset(seed)")
        self._validate(actions)
        cfg = self.config
        for v in self._vehicles.values():
            if v.done:
                v.state.speed_mps = 0.0
        traffic_cmds = self.autopilot_commands(
            [v.vehicle_id for v in self._vehicles.values() if not v.is_agent and v.live])
        for v in self._vehicles.values():
            if not v.live:
                continue
            if v.is_agent:
                cmd = actions.get(v.vehicle_id, VehicleCommand(steer=0.0, throttle=0.0))
            else:
                cmd = traffic_cmds[v.vehicle_id]
            steer = min(max(float(cmd.steer), -1.0), 1.0)
            throttle = min(max(float(cmd.throttle), 0.0), 1.0)
            step_vehicle(v.state, steer, throttle, cfg)
        self._tick += 1
        self._time_s += cfg.dt_s
        live = [v for v in self._vehicles.values() if v.live]
        for v in live:
            self._world.place(v.vehicle_id, v.state.x_m, v.state.y_m, v.state.yaw_rad)
            self._track(v)
        hit_vehicle, hit_other = self._world.contacts(
            {v.vehicle_id: (v.state.x_m, v.state.y_m) for v in live})
        rewards = {vid: 0.0 for vid in AGENT_IDS}
        for v in live:
            if hit_vehicle[v.vehicle_id]:
                v.status = Status.COLLISION_VEHICLE
            elif v.vehicle_id in hit_other:
                v.status = Status.COLLISION_OTHER
            elif v.is_agent and (abs(v.offset_m) > cfg.deviation_max_m
                                 or abs(v.heading_error_rad) > cfg.angle_max_rad):
                v.status = Status.OFF_ROUTE
            elif v.goal_s_m - v.s_m <= (cfg.goal_tolerance_m if v.is_agent else 0.0):
                v.status = Status.GOAL
            elif v.is_agent and self._tick >= cfg.max_ticks:
                v.status = Status.TIME_LIMIT
            if v.is_agent:
                rewards[v.vehicle_id] = step_reward(v.state.speed_mps, v.offset_m,
                                                    v.heading_error_rad, v.status, cfg)
            if v.done:
                # Done vehicles leave the world so they never block anyone. This tick's
                # observation still shows the state the reward was computed from; the speed
                # drops to 0 from the next tick on (the vehicle has stopped).
                self._world.park(v.vehicle_id)
                if v.status in (Status.COLLISION_VEHICLE, Status.COLLISION_OTHER):
                    _log.debug("tick %d: vehicle %d %s", self._tick, v.vehicle_id,
                               v.status.name)
        if self._tick >= cfg.max_ticks:
            for v in self._vehicles.values():
                if not v.is_agent and not v.done:
                    v.status = Status.TIME_LIMIT
        self._spawn_due_traffic()
        self._episode_done = all(self._vehicles[i].done for i in AGENT_IDS)
        self._render_agents()
        info = self._info(rewards)
        self._last_info = info
        # the one place an end is classified: the time limit truncates, the rest terminates
        truncations = {i: self._vehicles[i].status == Status.TIME_LIMIT for i in AGENT_IDS}
        terminations = {i: self._vehicles[i].done and not truncations[i] for i in AGENT_IDS}
        return StepResult(self._observations(), rewards,
                          {i: self._vehicles[i].done for i in AGENT_IDS}, info,
                          terminations, truncations)

    # ------------------------------------------------------------------ outputs
    def _render_agents(self) -> None:
        cfg = self.config
        if not cfg.render_images:
            return
        live = [v for v in self._vehicles.values() if v.live]
        if not live:
            return
        xy = np.array([[v.state.x_m, v.state.y_m] for v in live])
        yaw = np.array([v.state.yaw_rad for v in live])
        colors = np.array([v.color for v in live], np.uint8)
        boxes = vehicle_boxes(xy, yaw, cfg.vehicle_length_m, cfg.vehicle_width_m,
                              cfg.vehicle_height_m, colors)
        boxes.derived(cache=True)  # corners etc. once per tick, shared by the cameras
        for k, v in enumerate(live):
            if not v.is_agent:
                continue
            others = boxes.without(k)
            v.image = self._renderer.render((v.state.x_m, v.state.y_m), v.state.yaw_rad, others)

    def _observations(self) -> dict[int, AgentObservation]:
        cfg = self.config
        out = {}
        for vid in AGENT_IDS:
            v = self._vehicles[vid]
            st = v.state
            features = np.array([st.throttle_cmd, st.speed_mps, st.steer_cmd, v.offset_m,
                                 v.heading_error_rad], dtype=np.float32)
            gx, gy = v.route.point_at(v.goal_s_m)
            span = max(v.goal_s_m - v.start_s_m, 1e-6)
            out[vid] = AgentObservation(
                vehicle_id=vid,
                image=v.image if (v.image is not None and cfg.render_images) else self._blank,
                features=features, x_m=st.x_m, y_m=st.y_m, yaw_rad=st.yaw_rad,
                length_m=cfg.vehicle_length_m, width_m=cfg.vehicle_width_m,
                speed_mps=st.speed_mps, goal_x_m=float(gx), goal_y_m=float(gy),
                distance_to_goal_m=max(v.goal_s_m - v.s_m, 0.0),
                route_progress=min(max(float((v.s_m - v.start_s_m) / span), 0.0), 1.0),
                status=int(v.status), done=v.done)
        return out

    def _info(self, rewards: Mapping[int, float]) -> StepInfoData:
        cfg = self.config
        agents = [self._vehicles[i] for i in AGENT_IDS]
        diag = math.hypot(cfg.vehicle_length_m, cfg.vehicle_width_m)
        p = risk_mod.risk_matrix(
            np.array([[a.state.x_m, a.state.y_m] for a in agents]),
            np.array([a.state.yaw_rad for a in agents]),
            np.array([a.state.speed_mps for a in agents]),
            np.full(len(agents), diag), np.array([a.live for a in agents]),
            cfg.risk_horizon_s)
        return StepInfoData(
            episode=self._episode, tick=self._tick, scenario=self._scenario,
            geometry=self._geometry, seed=self._seed,
            vehicle_ids=np.array(AGENT_IDS, dtype=np.int64), pairwise_risk=p,
            p_tot=risk_mod.agent_total_risk(p), p_tot_system=risk_mod.system_risk(p),
            credit=risk_mod.credit(p),
            statuses=np.array([int(a.status) for a in agents], dtype=np.int64),
            rewards=np.array([rewards[i] for i in AGENT_IDS], dtype=np.float64),
            dones=np.array([a.done for a in agents], dtype=bool),
            episode_done=self._episode_done)
