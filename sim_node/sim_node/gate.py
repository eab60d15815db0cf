"""Pure bookkeeping of the sim node: the lockstep control gate and the episode summary.

No rclpy here. :class:`ControlGate` collects the controls of the current tick and says when
the simulator may step (every awaited vehicle answered, or the timeout passed: the missing ones
brake), and tracks vehicles that stopped answering (unresponsive: braked, no longer
awaited). :class:`EpisodeSummary` accumulates per-agent return and risk for the end-of-episode
report, with the sign convention of docs/architecture.md (risk = -sum of P_tot over the
agent's live ticks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from rccmarl_common.writers import DEFAULT_TRUSTED
from sim_node.core.config import SimConfig
from sim_node.core.env import StepInfoData, VehicleCommand
from sim_node.core.errors import SimError

#: the command a vehicle gets when its control did not come in time: straight, full brake
BRAKE = VehicleCommand(steer=0.0, throttle=0.0)
MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class SimNodeConfig:
    """Parameters of ``ros2 run sim_node sim`` (declared as ROS parameters).

    The world's own fields (scenario, geometry, max_ticks, traffic_count, render_images) take
    their defaults from the core's :class:`SimConfig`, and :meth:`sim_config` hands them on.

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
            (the agent, or the attacker in front of it; a recorder does not count); false
            for camera-less controllers such as ``sim_node driver``.
        step_info_subscribers: before tick 0 also wait until ``/sim/step_info`` has this
            many subscribers (e.g. 1 for a recorder), so they see the whole episode.
        recorders: before tick 0 also wait until this many recorders are ready (their graph
            marker on ``/rccmarl/recorder/ready``). The sim always waits for every recorder it
            has discovered, but a recorder started before the sim can be discovered after the
            agents (discovery is per process); a run that records names its recorders here,
            so tick 0 waits for them whatever the discovery order.
        settle_s: once every agent is up, wait this long before tick 0, so late endpoints
            (a recorder subscribing to the agents' new topics) are matched; every start
            condition is checked again at its end (a recorder discovered meanwhile that is
            still pending holds tick 0 back).
        max_ticks: time limit of an episode in ticks (dt 0.1 s).
        traffic_count: S2 surrounding vehicles (0..7).
        render_images: render the cameras (off only for headless speed tests).
        control_miss_limit: lockstep: a vehicle whose control missed this many ticks in a
            row is unresponsive: braked, flagged in StepInfo, no longer waited for (until it
            is heard from again).
        authenticate: accept only controls with a valid HMAC tag (docs/security.md); false
            lets unsigned foreign tools drive (then strangers are only detected and logged).
        auth_key_file: the run's key file ("" = $RCCMARL_AUTH_KEY_FILE).
        trusted_writers: node names (globs, {k} = the topic's vehicle) allowed to publish the
            vehicles' control, features and camera topics; any other writer is reported.
    """

    scenario: str = SimConfig.scenario
    seed: int = 0
    geometry: int = SimConfig.geometry
    mode: str = "lockstep"
    control_timeout_s: float = 2.0
    rate_hz: float = 10.0
    episodes: int = 1
    exit_when_done: bool = True
    start_timeout_s: float = 30.0
    wait_for_cameras: bool = True
    step_info_subscribers: int = 0
    recorders: int = 0
    settle_s: float = 0.3
    max_ticks: int = SimConfig.max_ticks
    traffic_count: int = SimConfig.traffic_count
    render_images: bool = SimConfig.render_images
    control_miss_limit: int = 3
    authenticate: bool = True
    auth_key_file: str = ""
    trusted_writers: tuple[str, ...] = DEFAULT_TRUSTED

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
        if self.recorders < 0:
            raise SimError(f"recorders={self.recorders} must be >= 0 (0 = none named)")
        if self.episodes < 0:
            raise SimError(f"episodes={self.episodes} must be >= 0 (0 = until stopped)")
        if self.seed < 0:
            raise SimError(f"seed={self.seed} must be >= 0")
        if self.control_miss_limit < 1:
            raise SimError(f"control_miss_limit={self.control_miss_limit} must be >= 1")

    def sim_config(self) -> SimConfig:
        """The simulator core's config: this node's world fields, the core's defaults for the
        rest (raises SimError for a bad scenario, geometry or traffic count)."""
        return SimConfig(scenario=self.scenario, geometry=self.geometry,
                         max_ticks=self.max_ticks, traffic_count=self.traffic_count,
                         render_images=self.render_images)


@dataclass(frozen=True)
class TickOutcome:
    """What the gate decided for one tick when it was closed (:meth:`ControlGate.take`).

    Fields:
        commands: the command of every live vehicle (received, or BRAKE).
        timed_out: vehicles waited for whose control did not come (they brake).
        unresponsive: vehicles not waited for this tick (braked unless they answered).
        lost: vehicles that became unresponsive with this tick (log them).
    """

    commands: dict[int, VehicleCommand]
    timed_out: list[int]
    unresponsive: list[int]
    lost: list[int]


@dataclass
class ControlGate:
    """Controls of the tick being waited on (lockstep), and who is still answering.

    A live vehicle whose control of ``miss_limit`` ticks in a row did not come in time is
    *unresponsive*: it brakes and the gate stops waiting for it, so the others go on at full
    pace; any control from it afterwards (even a late one) makes it responsive again from the
    next tick. The first accepted control of a vehicle for a tick is the one applied: a later,
    different one for the same tick is rejected (it cannot overwrite the agent's).
    """

    agent_ids: tuple[int, ...]
    miss_limit: int = 3
    commands: dict[int, VehicleCommand] = field(default_factory=dict)
    episode: int = -1
    tick: int = -1
    live: frozenset[int] = frozenset()
    waiting_for: frozenset[int] = frozenset()
    deadline_s: float = math.inf
    misses: dict[int, int] = field(default_factory=dict)
    unresponsive: set[int] = field(default_factory=set)
    recovered: list[int] = field(default_factory=list)  # heard again; drained by the node

    def open(self, episode: int, tick: int, live: set[int], now_s: float, timeout_s: float
             ) -> None:
        """Start waiting for the controls of ``(episode, tick)`` from the live, responsive
        vehicles."""
        self.episode, self.tick = episode, tick
        self.live = frozenset(live)
        self.waiting_for = frozenset(live - self.unresponsive)
        self.commands = {}
        self.deadline_s = now_s + timeout_s

    def heard(self, vehicle_id: int) -> None:
        """An authentic control of ``vehicle_id`` arrived (for any tick): it is alive."""
        self.misses[vehicle_id] = 0
        if vehicle_id in self.unresponsive:
            self.unresponsive.discard(vehicle_id)
            self.recovered.append(vehicle_id)

    def offer(self, vehicle_id: int, episode: int, tick: int, command: VehicleCommand) -> str:
        """An authentic control arrived; returns "" if taken, else why it was not."""
        if vehicle_id not in self.agent_ids:
            return f"unknown vehicle id {vehicle_id}; agents are {list(self.agent_ids)}"
        self.heard(vehicle_id)
        if (episode, tick) != (self.episode, self.tick):
            return (f"control of vehicle {vehicle_id} is for episode {episode} tick {tick}, "
                    f"waiting for episode {self.episode} tick {self.tick}")
        previous = self.commands.get(vehicle_id)
        if previous is not None:
            if previous == command:
                return ""  # the same command again (a DDS resend): harmless
            return (f"second, different control of vehicle {vehicle_id} for tick {tick}: the "
                    "first one stays (another writer on the topic?)")
        self.commands[vehicle_id] = command
        return ""

    @property
    def is_open(self) -> bool:
        """A tick is being waited on (between :meth:`open` and :meth:`take`)."""
        return self.deadline_s < math.inf

    def complete(self) -> bool:
        """Every awaited vehicle of the tick has answered."""
        return self.waiting_for.issubset(self.commands)

    def expired(self, now_s: float) -> bool:
        """The wait for this tick is over."""
        return now_s >= self.deadline_s

    def missing(self) -> list[int]:
        """Awaited vehicles without a control for the tick."""
        return sorted(self.waiting_for - set(self.commands))

    def take(self) -> TickOutcome:
        """Close the tick: the commands to apply (missing ones brake) and who was missing."""
        timed_out = self.missing()
        commands = dict(self.commands)
        for vid in self.live - set(commands):
            commands[vid] = BRAKE
        lost = []
        for vid in timed_out:
            self.misses[vid] = self.misses.get(vid, 0) + 1
            if self.misses[vid] >= self.miss_limit and vid not in self.unresponsive:
                self.unresponsive.add(vid)
                lost.append(vid)
        unresponsive = sorted((self.live - self.waiting_for) - set(self.commands))
        self.waiting_for = frozenset()
        self.live = frozenset()
        self.deadline_s = math.inf
        return TickOutcome(commands, timed_out, unresponsive, lost)

    def reset(self) -> None:
        """A new episode: everybody is awaited again (a restarted agent gets its chance)."""
        self.misses.clear()
        self.unresponsive.clear()
        self.recovered.clear()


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
