"""Pure bookkeeping of the sim node: the lockstep control gate and the episode summary.

No rclpy here. :class:`ControlGate` collects the controls of the current tick and says when
the simulator may step (every live vehicle answered, or the timeout passed: the missing ones
brake). :class:`EpisodeSummary` accumulates per-agent return and risk for the end-of-episode
report, with the sign convention of docs/architecture.md (risk = -sum of P_tot over the
agent's live ticks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sim_node.core.env import StepInfoData, VehicleCommand
from sim_node.core.errors import SimError

#: the command a vehicle gets when its control did not come in time: straight, full brake
BRAKE = VehicleCommand(steer=0.0, throttle=0.0)
MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class SimNodeConfig:
    """Parameters of ``ros2 run sim_node sim`` (declared as ROS parameters).

    Fields:
        scenario: "S1" or "S2".
        seed: seed of the first episode; episode i uses seed + i.
        geometry: junction geometry index, -1 = drawn from each episode's seed.
        mode: "lockstep" (wait for every live vehicle's control of the tick, as CARLA's
            synchronous mode) or "realtime" (fixed wall-clock rate, latest command wins).
        control_timeout_s: lockstep: wall time to wait for a tick's controls; a vehicle whose
            control has not arrived then brakes, and the wait is logged.
        rate_hz: realtime: ticks per wall-clock second (10 = real time).
        episodes: episodes to run, one after the other; 0 = until stopped.
        exit_when_done: exit (status 0) after the last episode instead of idling.
        start_timeout_s: before the first tick, wait this long for every agent's control
            publisher (0 = start at once).
        wait_for_cameras: before tick 0 also wait until every camera topic has a subscriber
            (the agent, or the attacker in front of it); false for camera-less controllers
            such as ``sim_node driver``.
        step_info_subscribers: before tick 0 also wait until ``/sim/step_info`` has this
            many subscribers (e.g. 1 for a recorder), so they see the whole episode.
        settle_s: once every agent is up, wait this long before tick 0, so late endpoints
            (a recorder subscribing to the agents' new topics) are matched.
        max_ticks: time limit of an episode in ticks (dt 0.1 s).
        traffic_count: S2 surrounding vehicles (0..7).
        render_images: render the cameras (off only for headless speed tests).
    """

    scenario: str = "S1"
    seed: int = 0
    geometry: int = -1
    mode: str = "lockstep"
    control_timeout_s: float = 2.0
    rate_hz: float = 10.0
    episodes: int = 1
    exit_when_done: bool = True
    start_timeout_s: float = 30.0
    wait_for_cameras: bool = True
    step_info_subscribers: int = 0
    settle_s: float = 0.3
    max_ticks: int = 300
    traffic_count: int = 7
    render_images: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise SimError(f"mode={self.mode!r} is unknown; use one of {MODES}")
        for name in ("control_timeout_s", "rate_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise SimError(f"{name}={value} must be a finite number > 0")
        for name in ("start_timeout_s", "settle_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise SimError(f"{name}={value} must be a finite number >= 0")
        if self.step_info_subscribers < 0:
            raise SimError(f"step_info_subscribers={self.step_info_subscribers} must be >= 0")
        if self.episodes < 0:
            raise SimError(f"episodes={self.episodes} must be >= 0 (0 = until stopped)")
        if self.seed < 0:
            raise SimError(f"seed={self.seed} must be >= 0")


@dataclass
class ControlGate:
    """Controls received for the tick being waited on (lockstep) or the latest (realtime)."""

    agent_ids: tuple[int, ...]
    commands: dict[int, VehicleCommand] = field(default_factory=dict)
    episode: int = -1
    tick: int = -1
    waiting_for: frozenset[int] = frozenset()
    deadline_s: float = math.inf

    def open(self, episode: int, tick: int, live: set[int], now_s: float, timeout_s: float
             ) -> None:
        """Start waiting for the controls of ``(episode, tick)`` from the live vehicles."""
        self.episode, self.tick = episode, tick
        self.waiting_for = frozenset(live)
        self.commands = {}
        self.deadline_s = now_s + timeout_s

    def offer(self, vehicle_id: int, episode: int, tick: int, command: VehicleCommand) -> str:
        """A control arrived; returns "" if taken, else why it was not."""
        if vehicle_id not in self.agent_ids:
            return f"unknown vehicle id {vehicle_id}; agents are {list(self.agent_ids)}"
        if (episode, tick) != (self.episode, self.tick):
            return (f"control of vehicle {vehicle_id} is for episode {episode} tick {tick}, "
                    f"waiting for episode {self.episode} tick {self.tick}")
        self.commands[vehicle_id] = command
        return ""

    def complete(self) -> bool:
        """Every live vehicle of the tick has answered."""
        return self.waiting_for.issubset(self.commands)

    def expired(self, now_s: float) -> bool:
        """The wait for this tick is over."""
        return now_s >= self.deadline_s

    def missing(self) -> list[int]:
        """Live vehicles without a control for the tick."""
        return sorted(self.waiting_for - set(self.commands))

    def take(self) -> tuple[dict[int, VehicleCommand], list[int]]:
        """The commands to apply (missing ones brake) and the ids that timed out."""
        missing = self.missing()
        commands = dict(self.commands)
        for vid in missing:
            commands[vid] = BRAKE
        self.waiting_for = frozenset()
        self.deadline_s = math.inf
        return commands, missing


@dataclass
class EpisodeSummary:
    """Per-agent return, risk and outcome of one episode."""

    agent_ids: tuple[int, ...]
    returns: dict[int, float] = field(default_factory=dict)
    risks: dict[int, float] = field(default_factory=dict)
    team_risk: float = 0.0
    statuses: dict[int, int] = field(default_factory=dict)
    ticks: int = 0
    timeouts: int = 0

    def __post_init__(self) -> None:
        self.returns = {i: 0.0 for i in self.agent_ids}
        self.risks = {i: 0.0 for i in self.agent_ids}

    def add(self, info: StepInfoData, timeouts: int = 0) -> None:
        """Account one tick: rewards of the transition into it, the risk at it.

        Done vehicles have P_tot = 0 (the core counts live vehicles only), so summing over
        every tick is summing over each agent's live ticks.
        """
        for index, vid in enumerate(int(v) for v in info.vehicle_ids):
            self.returns[vid] += float(info.rewards[index])
            self.risks[vid] -= float(info.p_tot[index])
            self.statuses[vid] = int(info.statuses[index])
        self.team_risk -= float(info.p_tot_system)
        self.ticks = int(info.tick)
        self.timeouts += timeouts
