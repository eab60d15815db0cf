"""The agent's pure core: run the policy for one vehicle, and keep one tick's exchange in order.

No rclpy here. :class:`PolicyRunner` owns the model loaded from a checkpoint and turns one
observation into high-level features and then into a control decision. :class:`TickExchange`
is the bookkeeping of the lockstep protocol for one vehicle (docs/architecture.md): which
observation parts of a tick have arrived, which neighbours' features have, and when the agent
may act (all live neighbours heard from, or the timeout passed). The node (``agent.py``) only
moves messages in and out of these two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import torch

from agent_node.checkpoint import LoadedCheckpoint, default_checkpoint_path, load_checkpoint
from agent_node.errors import AgentError
from agent_node.model import images_to_tensor, order_neighbours, raw_to_command
from rccmarl_common import contract as wire
from rccmarl_common.writers import DEFAULT_TRUSTED


@dataclass(frozen=True)
class AgentConfig:
    """Parameters of one agent node (ROS parameters are declared from these fields).

    Fields:
        vehicle_id: the vehicle this agent drives (1-based).
        num_agents: agents in the system; neighbours are the other ids in 1..num_agents.
        checkpoint: policy checkpoint file; "" = the default checkpoint shipped with agent_node.
        deterministic: act with the Beta mean (inference, paper 3.5.2) instead of sampling.
        seed: seed of the sampling generator (stochastic mode).
        neighbour_timeout_s: how long to wait for a live neighbour's features of a tick
            before acting without them (wall-clock seconds). A neighbour that missed it once
            is not waited for again until it is heard from. Keep it well below the sim's
            ``control_timeout_s`` and above any lag the machine's load can cause: then a late
            neighbour is always waited for and lockstep runs are reproducible.
        torch_threads: intra-op threads of this process (several agents share the CPU).
        camera_silence_s: a state whose camera frame has not come after this long (while
            states keep coming) means the camera topic went silent (e.g. the attacker in front
            of it died): logged as such, once, until frames come back.
        match_settle_s: before subscribing to its state (which lets the sim start), the
            agent waits until its publishers have matched every reader in the graph and its
            features link with every peer is up both ways (the peer reads its features, it
            has matched the peer's writer) for this long in a row, so a recorder or monitor
            sees tick 0 and no neighbour's tick-0 features are lost; its camera reader must
            have matched its writer too (not the state's writer: a replayer such as
            ``trainer.live.action_deviation`` publishes only once the state reader exists).
        match_timeout_s: ... but never longer than this after start.
        authenticate: sign own features and controls, act only on states the sim signed, and
            accept only neighbours' features with a valid tag (docs/security.md); false =
            unsigned, accepts anything well formed.
        verify_states: with ``authenticate``, act only on states the sim signed; false for
            states replayed from a bag (``trainer.live.action_deviation``: they were signed with
            the recording run's key, or not at all by the collector).
        auth_key_file: the run's key file ("" = $RCCMARL_AUTH_KEY_FILE).
        trusted_writers: node names (globs, {k} = the topic's vehicle) allowed to publish the
            camera and neighbours' features topics; any other writer is logged.
        peer_features: the topic below ``/vehicle_j/`` this agent reads neighbour j's features
            from: ``features`` (the neighbour's own), or ``features_attacked`` (the output of
            the attacker's features channel, docs/attacks.md). Its own features always go to
            ``features``; the link check before tick 0 looks for the peers' readers on
            ``/vehicle_<own id>/<peer_features>``.
    """

    vehicle_id: int = 1
    num_agents: int = 3
    checkpoint: str = ""
    deterministic: bool = True
    seed: int = 0
    neighbour_timeout_s: float = 1.0
    torch_threads: int = 1
    camera_silence_s: float = 1.0
    match_settle_s: float = 0.5
    match_timeout_s: float = 10.0
    authenticate: bool = True
    verify_states: bool = True
    auth_key_file: str = ""
    trusted_writers: tuple[str, ...] = DEFAULT_TRUSTED
    peer_features: str = wire.LEAF_FEATURES

    def __post_init__(self) -> None:
        if self.num_agents < 1:
            raise AgentError(f"num_agents must be >= 1, got {self.num_agents}")
        if not 1 <= self.vehicle_id <= self.num_agents:
            raise AgentError(
                f"vehicle_id must be in 1..num_agents={self.num_agents}, got {self.vehicle_id}"
            )
        if not (math.isfinite(self.neighbour_timeout_s) and self.neighbour_timeout_s >= 0):
            raise AgentError(
                f"neighbour_timeout_s must be a finite number >= 0, got "
                f"{self.neighbour_timeout_s}"
            )
        if not (math.isfinite(self.camera_silence_s) and self.camera_silence_s > 0):
            raise AgentError(f"camera_silence_s must be a finite number > 0, got "
                             f"{self.camera_silence_s}")
        for name in ("match_settle_s", "match_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise AgentError(f"{name} must be a finite number >= 0, got {value}")
        if self.torch_threads < 1:
            raise AgentError(f"torch_threads must be >= 1, got {self.torch_threads}")
        channels = (wire.LEAF_FEATURES, wire.LEAF_ATTACKED_FEATURES)
        if self.peer_features not in channels:
            raise AgentError(f"peer_features {self.peer_features!r} is unknown; use one of "
                             f"{list(channels)}")

    @property
    def peers(self) -> tuple[int, ...]:
        """Ids of the neighbours whose features this agent fuses."""
        return tuple(i for i in range(1, self.num_agents + 1) if i != self.vehicle_id)


def peers_not_linked(peers: tuple[int, ...], reader_namespaces: set[str],
                     writers_heard: dict[int, int]) -> list[int]:
    """The peers whose features link with this agent is not up yet, in both directions.

    ``reader_namespaces``: namespaces of the nodes the graph shows reading this agent's
    ``features`` (a peer agent runs in its vehicle's namespace); ``writers_heard``: per peer,
    how many writers this agent's subscription to that peer's ``features`` has matched. A peer
    is linked when it reads this agent's features and this agent has matched its writer; before
    that, a tick-0 message on the link can be lost and lockstep waits out a timeout for it.
    """
    return [p for p in peers
            if wire.vehicle_namespace(p) not in reader_namespaces or writers_heard.get(p, 0) < 1]


@dataclass(frozen=True)
class Decision:
    """One control decision and what the policy computed for it."""

    raw_action: tuple[float, float]
    steer: float
    throttle: float
    log_prob: float
    value: float
    safety: float
    neighbours_used: int


class PolicyRunner:
    """The universal policy for one vehicle: encode an observation, then act on it."""

    def __init__(self, config: AgentConfig) -> None:
        self.config = config
        torch.set_num_threads(config.torch_threads)
        self._generator = torch.Generator().manual_seed(config.seed)
        #: the file the loaded weights came from ("" in the config: the shipped default)
        self.path = str(config.checkpoint or default_checkpoint_path())
        self.loaded: LoadedCheckpoint = load_checkpoint(self.path)

    @property
    def checkpoint_id(self) -> str:
        """Identity of the loaded weights (travels in EncodedFeatures / VehicleControl)."""
        return self.loaded.checkpoint_id

    @property
    def feature_dim(self) -> int:
        """Length F of the shared high-level feature vector."""
        return self.loaded.config.feature_dim

    def reload(self, path: str) -> str:
        """Load another checkpoint (same shape or not; "" = the shipped default); keeps the
        old one, and :attr:`path`, if loading fails."""
        target = str(path or default_checkpoint_path())
        self.loaded = load_checkpoint(target)
        self.path = target
        return self.checkpoint_id

    def check_image_shape(self, image: npt.NDArray[np.uint8]) -> None:
        """Raise AgentError unless ``image`` is (H, W, 3) uint8 of the model's size."""
        cfg = self.loaded.config
        want = (cfg.image_height_px, cfg.image_width_px, 3)
        if image.shape != want or image.dtype != np.uint8:
            raise AgentError(f"image must be {want} uint8, got {image.shape} {image.dtype}")

    @torch.inference_mode()
    def encode(self, image: npt.NDArray[np.uint8], numeric: npt.NDArray[np.float32]
               ) -> npt.NDArray[np.float32]:
        """High-level features (F,) of one observation."""
        self.check_image_shape(image)
        numeric_t = torch.as_tensor(np.asarray(numeric, dtype=np.float32)).reshape(1, -1)
        feats = self.loaded.model.encode(images_to_tensor(image), numeric_t)
        return feats[0].numpy().copy()

    @torch.inference_mode()
    def act(
        self,
        own_features: npt.NDArray[np.float32],
        own_xy: tuple[float, float],
        neighbours: list[tuple[tuple[float, float], npt.NDArray[np.float32], bool]],
    ) -> Decision:
        """Decide on own features and the neighbours' ``(xy, features, done)`` of this tick."""
        cfg = self.loaded.config
        neigh, mask = order_neighbours(own_xy, neighbours, cfg)
        out = self.loaded.model.heads(
            torch.as_tensor(own_features).reshape(1, -1),
            torch.as_tensor(neigh)[None],
            torch.as_tensor(mask)[None],
        )
        dist = out.distribution()
        if self.config.deterministic:
            raw = out.mean()
        else:
            # torch's Beta.sample draws from the global generator; draw from ours instead,
            # so an agent's samples depend only on its seed
            raw = _beta_sample(out.alpha, out.beta, self._generator)
        # keep the sample strictly inside (0, 1): the Beta density is 0 on the boundary
        raw = raw.clamp(1e-6, 1.0 - 1e-6)
        steer, throttle = raw_to_command(raw)
        return Decision(
            raw_action=(float(raw[0, 0]), float(raw[0, 1])),
            steer=float(steer[0]),
            throttle=float(throttle[0]),
            log_prob=float(dist.log_prob(raw)[0]),
            value=float(out.value[0]),
            safety=float(out.safety[0]),
            neighbours_used=int(mask.sum()),
        )


def _beta_sample(alpha: torch.Tensor, beta: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Beta(alpha, beta) samples from ``gen`` via two Gamma draws (X / (X + Y))."""
    x = torch._standard_gamma(alpha, generator=gen)
    y = torch._standard_gamma(beta, generator=gen)
    return x / (x + y)


@dataclass
class _Tick:
    image: npt.NDArray[np.uint8] | None = None
    state: object | None = None
    features: npt.NDArray[np.float32] | None = None  # own, once encoded
    started_s: float | None = None  # wall time own features were published
    acted: bool = False


@dataclass
class TickExchange:
    """Lockstep bookkeeping of one vehicle: observation parts, neighbours, when to act.

    Keys are the tick's header stamp in integer nanoseconds: simulation time never repeats
    across episodes, so a stamp names one tick of one episode. The node feeds arrivals in and
    asks what to do next; old ticks are forgotten so a long run keeps constant memory.

    The newest accepted state is the *current* tick (:meth:`accept_state`). Frames and
    neighbours' features are only admitted for the current tick or at most ``max_ahead_ns``
    after it (:meth:`admit`), so a flood of stale or future stamps can neither fill the store
    nor push the tick in progress out of it. A state older than the current one, a second
    state for it, or one more than ``max_ahead_ns`` ahead is refused, unless it is a tick-0
    state and no state was accepted for ``reanchor_s`` (a restarted sim starts its clock
    again).
    """

    peers: tuple[int, ...]
    timeout_s: float
    keep_ticks: int = 8
    max_ahead_ns: int = 1_000_000_000  # 10 ticks at 10 Hz
    reanchor_s: float = 3.0
    current: int | None = None
    _current_wall_s: float = -math.inf
    _ticks: dict[int, _Tick] = field(default_factory=dict)
    # neighbours' features: stamp -> vehicle_id -> (xy, features, done)
    _neigh: dict[int, dict[int, tuple[tuple[float, float], object, bool]]] = field(
        default_factory=dict
    )
    # peers that timed out and have not been heard from since: not waited for again
    absent: set[int] = field(default_factory=set)

    def _tick(self, key: int) -> _Tick:
        if key not in self._ticks:
            self._ticks[key] = _Tick()
            self._forget_old()
        return self._ticks[key]

    def _forget_old(self) -> None:
        for store in (self._ticks, self._neigh):
            while len(store) > self.keep_ticks:
                del store[min(store)]

    def accept_state(self, key: int, now_s: float, tick: int) -> str:
        """A well-formed state of tick ``tick`` stamped ``key`` arrived at wall time ``now_s``:
        "" if it is the new current tick (older ticks are forgotten), else why it is refused.

        Only a tick-0 state may re-anchor the clock: a restarted sim begins at tick 0, while
        a stranger's stale state of a later tick, arriving while the sim is slow (a flood, a
        long control wait), would otherwise be taken and acted on."""
        restart = tick == 0 and now_s - self._current_wall_s >= self.reanchor_s
        if self.current is not None and not restart:
            if key < self.current:
                return (f"stale: stamp {key} ns is older than the current tick's "
                        f"{self.current} ns")
            if key == self.current:
                return f"a second state for the current tick (stamp {key} ns)"
            if key > self.current + self.max_ahead_ns:
                return (f"from the future: stamp {key} ns is more than {self.max_ahead_ns} ns "
                        f"after the current tick's {self.current} ns")
        self.current = key
        self._current_wall_s = now_s
        for store in (self._ticks, self._neigh):
            for old in [k for k in store if k < key]:
                del store[old]
        return ""

    def admit(self, key: int) -> str:
        """"" if a frame or neighbour message stamped ``key`` may be kept, else why not."""
        if self.current is None:
            return ""  # nothing to compare with yet: the store's size bounds it
        if key < self.current:
            return f"stale: stamp {key} ns is older than the current tick's {self.current} ns"
        if key > self.current + self.max_ahead_ns:
            return (f"from the future: stamp {key} ns is more than {self.max_ahead_ns} ns "
                    f"after the current tick's {self.current} ns")
        return ""

    def add_image(self, key: int, image: npt.NDArray[np.uint8]) -> bool:
        """The camera frame of a tick arrived; False (ignored) if the tick has one already
        (the first frame of a tick is the one used, as the sim keeps the first control)."""
        t = self._tick(key)
        if t.image is not None:
            return False
        t.image = image
        return True

    def add_state(self, key: int, state: object) -> None:
        """The state message of a tick arrived."""
        self._tick(key).state = state

    def observation(self, key: int) -> tuple[npt.NDArray[np.uint8], object] | None:
        """Image and state of the tick, once both arrived and not yet encoded."""
        t = self._ticks.get(key)
        if t is None or t.image is None or t.state is None or t.features is not None:
            return None
        return t.image, t.state

    def set_features(self, key: int, features: npt.NDArray[np.float32],
                     now_s: float) -> None:
        """Own features of the tick were computed and published at ``now_s``."""
        t = self._tick(key)
        t.features = features
        t.started_s = now_s

    def add_neighbour(self, key: int, vehicle_id: int, xy: tuple[float, float],
                      features: object, done: bool) -> None:
        """A neighbour's usable features (or its done flag, ``features`` None) for a tick.

        Only messages that passed every check come here: a rejected one is not evidence that
        the neighbour is alive and must not replace what it really sent.
        """
        self.absent.discard(vehicle_id)
        heard = self._neigh.setdefault(key, {})
        if vehicle_id not in heard:  # the first authentic message of the tick is the one used
            heard[vehicle_id] = (xy, features, done)
        self._forget_old()

    def ready(self, key: int, now_s: float) -> tuple[bool, bool]:
        """``(may_act, timed_out)`` for the tick: all awaited peers heard, or timeout passed."""
        t = self._ticks.get(key)
        if t is None or t.features is None or t.acted or t.started_s is None:
            return False, False
        heard = self._neigh.get(key, {})
        waiting = [p for p in self.peers if p not in heard and p not in self.absent]
        if not waiting:
            return True, False
        if now_s - t.started_s >= self.timeout_s:
            self.absent.update(waiting)
            return True, True
        return False, False

    def take(self, key: int) -> tuple[_Tick, list[tuple[tuple[float, float],
                                                                     npt.NDArray[np.float32],
                                                                     bool]]]:
        """Mark the tick acted on; return it and the usable neighbours' data."""
        t = self._ticks[key]
        t.acted = True
        usable = [
            (xy, np.asarray(f, dtype=np.float32), done)
            for xy, f, done in self._neigh.get(key, {}).values()
            if f is not None
        ]
        return t, usable

    def missing_peers(self, key: int) -> list[int]:
        """Peers with no features message for the tick (neither usable nor done)."""
        heard = self._neigh.get(key, {})
        return [p for p in self.peers if p not in heard]

    def next_deadline(self) -> float | None:
        """The wall time (``started_s`` clock) at which the earliest neighbour wait of a tick
        still waiting runs out, or None when no tick waits."""
        times = [t.started_s + self.timeout_s for key, t in self._ticks.items()
                 if t.features is not None and not t.acted and t.started_s is not None
                 and any(p not in self._neigh.get(key, {}) and p not in self.absent
                         for p in self.peers)]
        return min(times) if times else None

    def pending_keys(self) -> list[int]:
        """Ticks encoded but not yet acted on, oldest first."""
        return sorted(k for k, t in self._ticks.items() if t.features is not None and not t.acted)

    def reset(self, before: int | None = None) -> None:
        """A new episode started: forget the ticks stamped before ``before`` (all if None).

        Parts of the new episode's first tick may already be in (the camera frame often
        arrives before the state that announces the episode), so those are kept.
        """
        for store in (self._ticks, self._neigh):
            for key in [k for k in store if before is None or k < before]:
                del store[key]
        self.absent.clear()


@dataclass
class CameraWatch:
    """Notices a camera topic that went silent while the states of the ticks keep coming.

    ``state(key, now)`` and ``frame(key)`` are fed on arrival; ``poll(now)`` returns a warning
    once the oldest state without its frame is older than ``silence_s``, and a notice once
    frames come back. Pure bookkeeping of wall times, no rclpy.
    """

    silence_s: float
    _waiting: dict[int, float] = field(default_factory=dict)  # state key -> arrival wall time
    _framed: set[int] = field(default_factory=set)
    silent: bool = False
    silent_ticks: int = 0

    def state(self, key: int, now_s: float) -> None:
        """A state of tick ``key`` arrived."""
        if key not in self._framed:
            self._waiting.setdefault(key, now_s)

    def frame(self, key: int) -> str:
        """A frame of tick ``key`` arrived; returns a notice if the camera was silent."""
        self._waiting.pop(key, None)
        self._framed.add(key)
        if len(self._framed) > 16:
            self._framed.discard(min(self._framed))
        if self.silent:
            self.silent = False
            return (f"camera frames are back after {self.silent_ticks} tick(s) without "
                    "(its publisher recovered or caught up)")
        return ""

    def next_deadline(self) -> float | None:
        """The wall time at which :meth:`poll` would next find a silent camera, or None."""
        return min(self._waiting.values()) + self.silence_s if self._waiting else None

    def poll(self, now_s: float) -> str:
        """A warning when the camera just went silent, else ""."""
        late = [k for k, t in self._waiting.items() if now_s - t >= self.silence_s]
        for k in late:
            del self._waiting[k]
        if not late:
            return ""
        self.silent_ticks += len(late)
        if self.silent:
            return ""
        self.silent = True
        return (f"no camera frame for {len(late)} tick(s) within {self.silence_s:g} s of their "
                "state: the camera topic is silent (its publisher, the sim or the attacker in "
                "front of it, died, hangs, or takes longer than that per frame, as a BIM attack "
                "can on a loaded machine: raise camera_silence_s for such runs); not acting "
                "until frames come")
