"""SimConfig: the one frozen, validated configuration of the simulation core."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from sim_node.core.errors import SimError

SCENARIOS = ("S1", "S2")
#: Junction geometries per scenario (index -> name); S1 has the paper's two T-junctions.
GEOMETRY_COUNT = {"S1": 2, "S2": 1}


@dataclass(frozen=True)
class SimConfig:
    """Configuration of IntersectionEnv. Every field carries its unit in its name.

    Vehicle limits (kinematic bicycle model, all agents and traffic alike):
    ``max_steer_rad`` is the front-wheel angle reached at steer command +-1,
    ``max_steer_rate_rad_s`` limits how fast the wheel angle follows the command,
    ``max_accel_mps2`` is the acceleration at full throttle (pedal 1.0), ``max_brake_mps2`` the
    deceleration at full brake (pedal 0.0); speed is clipped to ``[0, max_speed_mps]``.
    """

    scenario: str = "S1"
    #: Junction geometry index; -1 draws it from the episode seed (S1: 0 or 1, S2: 0).
    geometry: int = -1
    dt_s: float = 0.1
    max_ticks: int = 300
    render_images: bool = True

    # Camera (one per agent, looking ahead, mounted on the roof above the front axle)
    image_width_px: int = 160
    image_height_px: int = 80
    camera_hfov_deg: float = 90.0
    camera_height_m: float = 1.6
    camera_forward_m: float = 1.0
    camera_pitch_deg: float = 8.0
    camera_view_distance_m: float = 70.0
    ground_resolution_m_per_px: float = 0.1

    # Vehicle body and dynamics
    vehicle_length_m: float = 4.5
    vehicle_width_m: float = 1.8
    vehicle_height_m: float = 1.5
    wheelbase_m: float = 2.8
    max_steer_rad: float = 0.6
    max_steer_rate_rad_s: float = 1.5
    max_accel_mps2: float = 3.0
    max_brake_mps2: float = 6.0
    max_speed_mps: float = 15.0
    initial_speed_mps: float = 0.0

    # Reward (eq. 36-39) and termination
    v_min_mps: float = 4.0
    v_max_mps: float = 8.0
    deviation_max_m: float = 2.5
    angle_max_rad: float = math.pi / 3.0
    goal_tolerance_m: float = 2.0
    goal_after_junction_m: float = 20.0
    reward_goal: float = 20.0
    reward_collision_vehicle: float = -100.0
    reward_collision_other: float = -50.0
    reward_off_route: float = -50.0

    # Risk (eq. 8-9)
    risk_horizon_s: float = 5.0

    # Surrounding traffic (S2) and the autopilot that drives it
    traffic_count: int = 7
    traffic_spawn_window_s: float = 8.0
    autopilot_cruise_speed_mps: float = 7.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise SimError naming the first field that is wrong and what is allowed."""
        if self.scenario not in SCENARIOS:
            raise SimError(
                f"SimConfig.scenario={self.scenario!r} is unknown; use one of {SCENARIOS}"
            )
        n_geom = GEOMETRY_COUNT[self.scenario]
        if not (self.geometry == -1 or 0 <= self.geometry < n_geom):
            raise SimError(
                f"SimConfig.geometry={self.geometry} is invalid for {self.scenario}; use -1 "
                f"(drawn from the seed) or 0..{n_geom - 1}"
            )
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise SimError(f"SimConfig.{f.name}={value} must be a finite number")
        if self.image_width_px != 160 or self.image_height_px != 80:
            raise SimError(
                f"SimConfig image size {self.image_width_px}x{self.image_height_px} is not "
                "supported: the contract fixes the camera at 160x80 (width x height)"
            )
        positive = (
            "dt_s", "camera_hfov_deg", "camera_height_m", "camera_view_distance_m",
            "ground_resolution_m_per_px", "vehicle_length_m", "vehicle_width_m",
            "vehicle_height_m", "wheelbase_m", "max_steer_rad", "max_steer_rate_rad_s",
            "max_accel_mps2", "max_brake_mps2", "max_speed_mps", "v_min_mps", "v_max_mps",
            "deviation_max_m", "angle_max_rad", "goal_tolerance_m", "goal_after_junction_m",
            "risk_horizon_s", "autopilot_cruise_speed_mps",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise SimError(f"SimConfig.{name}={getattr(self, name)} must be > 0")
        if self.max_ticks < 1:
            raise SimError(f"SimConfig.max_ticks={self.max_ticks} must be >= 1")
        if self.camera_hfov_deg >= 170:
            raise SimError(f"SimConfig.camera_hfov_deg={self.camera_hfov_deg} must be < 170")
        if not 0 <= self.camera_pitch_deg < 60:
            raise SimError(
                f"SimConfig.camera_pitch_deg={self.camera_pitch_deg} must be in [0, 60)")
        if self.v_min_mps > self.v_max_mps:
            raise SimError(
                f"SimConfig.v_min_mps={self.v_min_mps} must be <= v_max_mps={self.v_max_mps}"
            )
        if self.wheelbase_m > self.vehicle_length_m:
            raise SimError("SimConfig.wheelbase_m must not exceed vehicle_length_m")
        if self.max_steer_rad >= math.pi / 2:
            raise SimError(f"SimConfig.max_steer_rad={self.max_steer_rad} must be < pi/2")
        if not 0 <= self.initial_speed_mps <= self.max_speed_mps:
            raise SimError("SimConfig.initial_speed_mps must be in [0, max_speed_mps]")
        if not 0 <= self.traffic_count <= 7:
            raise SimError(f"SimConfig.traffic_count={self.traffic_count} must be in 0..7")
        if self.traffic_spawn_window_s < 0:
            raise SimError("SimConfig.traffic_spawn_window_s must be >= 0")
