"""The attacker node's pure core: its config, the white-box attack of one tick, frame bookkeeping.

No rclpy and no message modules here (the node, ``attacker.py``, converts messages and holds
them as opaque objects). Three pieces:

:class:`AttackerConfig`
    the node's parameters, validated with messages that name the parameter.
:class:`AttackEngine`
    the white-box attacker: the agents' checkpoint, plus :func:`attacker_node.bim.bim_attack`
    run on every targeted frame of one tick in a single batched call. It computes the
    neighbours' high-level features itself, from the clean frames and states it reads (see
    "Neighbour features" below), quantises the adversarial images to uint8 and re-evaluates
    the policy on exactly the bytes that will be published.
:class:`AttackBook`
    the per-frame state machine that keeps the lockstep going: which frames pass through at
    once, when a tick's attack is launched, what happens at the deadline (``late_policy``),
    and what is published when an attack finishes. It returns :class:`Emit` actions; the node
    only executes them.

Neighbour features
    The attacked agent fuses its neighbours' features of the same tick. The attacker holds the
    same checkpoint, so it computes every neighbour's features from that neighbour's clean
    frame and state instead of waiting for ``/vehicle_j/features``. Waiting would deadlock
    attack-on-all: agent j publishes features only after its (attacked) frame arrived, which
    the attacker would only publish after hearing j's neighbours' features. For an
    untargeted neighbour the computed features equal the published ones; for a neighbour that
    is itself attacked (attack-on-all) the agent will fuse features of the attacked frame,
    which do not exist yet, so the clean ones are an approximation (exact while the
    checkpoint's ``gamma1`` is 0, e.g. the shipped initial checkpoint). Neighbours without a
    usable frame/state within ``gather_s`` are masked, as an agent masks a neighbour that
    timed out; done neighbours are left out, as agents drop them.

Reproducibility
    In lockstep the attacked frame depends only on the tick's frames and states, the
    checkpoint and the attack settings: a tick is attacked once every vehicle's input of the
    tick is there, and the bits do not depend on which targets share the batch or on the
    torch thread count (measured 2026-12-22: the same frame alone, in a batch of two or of
    three, and with 1 or 2 threads gave identical float results). ``gather_s`` is the one
    timing input: a guard for an input that never comes (a dead camera). An attack launched
    by it, with a neighbour masked, is counted (``incomplete``) and logged, since such an
    episode is not the lockstep one.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from agent_node.checkpoint import LoadedCheckpoint, default_checkpoint_path, load_checkpoint
from agent_node.model import images_to_tensor, order_neighbours
from attacker_node.bim import (
    DEFAULT_VARIANT,
    LOSSES,
    VARIANTS,
    AttackConfig,
    bim_attack,
    quantize_to_uint8,
)
from attacker_node.errors import AttackError

__all__ = [
    "LATE_POLICIES",
    "Outcome",
    "AttackerConfig",
    "VehicleInput",
    "FrameAttack",
    "AttackEngine",
    "StateInfo",
    "ReportData",
    "Emit",
    "AttackJob",
    "AttackBook",
]

#: what to do with a targeted frame that is not attacked by its deadline
LATE_POLICIES: tuple[str, ...] = ("pass", "delay")
#: what the attacker sits in the middle of: camera frames, or the V2V features
CHANNELS: tuple[str, ...] = ("camera", "features")


class Outcome(enum.IntEnum):
    """Per-frame outcome; the numbers are ``AttackReport.OUTCOME_*``."""

    ATTACKED = 0
    PASSED_LATE = 1
    DELAYED = 2
    PASSED_MALFORMED = 3


@dataclass(frozen=True)
class AttackerConfig:
    """Parameters of the attacker node (ROS parameters are declared from these fields).

    Fields:
        targets: vehicle ids whose camera frames are attacked; ``[]`` = no attack (every
            frame is republished unchanged), ``[1, 2, 3]`` = attack on all.
        num_agents: agent vehicles ``1..num_agents`` whose camera topics are relayed.
        eps: attack strength in [0, 1] pixel units (paper: 0.1); ``paper``: step per
            iteration, ``projected``: L-inf radius. 0 is a placebo: frames take the full
            attack path (timing, reports) but are published unperturbed.
        iterations: BIM iterations (paper: 20), >= 1 when targets are given (1 = FGSM).
        variant: ``paper`` (eq. 6: eps per step, no projection) or ``projected`` (step
            ``step_size``, projection onto the L-inf eps ball).
        loss: attack loss, one of ``intent`` (default), ``eq7``, ``kl`` (docs/model.md).
        step_size: per-iteration step in pixel units; 0 = the variant's default (``eps`` for
            ``paper``, ``2.5 * eps / iterations`` for ``projected``).
        random_start: half-width of a uniform random start in pixel units (clipped to the
            eps ball for ``projected``); < 0 = the loss's default (1e-3 for ``kl``, whose
            gradient vanishes at the clean image, else 0: the attack starts at the frame).
        checkpoint: the agents' policy checkpoint (white box); "" = agent_node's default.
        expect_checkpoint_id: when set, the loaded checkpoint must have this id.
        shadow: publish adversarial frames on ``camera/image_adversarial`` (for training)
            and nothing on ``camera/image_attacked``; agents keep reading the clean topic.
        deadline_s: wall-clock seconds after a targeted frame arrived by which it must be
            published; see ``late_policy``.
        late_policy: ``delay`` (default): a frame attacked after its deadline is published
            when done (outcome DELAYED); ``pass``: at the deadline the clean frame is passed
            on (PASSED_LATE) and a later attack result is discarded.
        gather_s: how long after a tick's first frame the attacker waits for the other
            vehicles' frames and states (neighbour features, batching) before it attacks
            with what it has (missing neighbours masked, counted as ``incomplete``). A guard
            for an input that never comes: keep it above the lag the machine's load can
            cause (then lockstep episodes are reproducible) and below the agents'
            ``neighbour_timeout_s``. Under 0.02 s, the default until 2026-12-22, a loaded
            machine split a tick's inputs.
        seed: seed of the random start of the ``kl`` loss.
        torch_threads: intra-op threads of this process (it shares the CPU with the agents).
        output_wait_s: the attacker subscribes to the raw camera topics only once each
            vehicle's output topic has a subscriber (the remapped agent), at most this long.
            The sim starts ticking when the camera topics have subscribers, so no frame is
            relayed before the agents can receive it. Not applied in shadow mode.
        drain_s: after SIGINT / SIGTERM, go on relaying and attacking what the readers already
            hold until nothing new came or finished for 0.3 s, at most this long (0: stop at
            once; what is still undecided then is passed on clean).
        channel: ``camera`` (the camera frames, above) or ``features``: the V2V channel, a
            man in the middle of ``/vehicle_k/features`` publishing
            ``/vehicle_k/features_attacked`` (attacker_node.feature_channel, docs/attacks.md);
            there ``eps``, ``variant`` and ``step_size`` are not used, ``loss``,
            ``gather_s`` and ``random_start`` (< 0: the loss's default, in spread units) are.
        v2v_eps: features channel: the L-inf budget in units of each feature dimension's
            clean spread (attacker_node.v2v).
        v2v_iterations: features channel: PGD steps.
        spread_file: features channel: the checkpoint's feature spread
            (``ros2 run trainer feature_spread``); needed when targets are given.
        auth_key_file: features channel: the run's key file ("" = $RCCMARL_AUTH_KEY_FILE),
            to sign the changed messages as an insider does; authenticate: sign them at all.
    """

    targets: tuple[int, ...] = ()
    num_agents: int = 3
    eps: float = 0.1
    iterations: int = 20
    variant: str = DEFAULT_VARIANT
    loss: str = "intent"
    step_size: float = 0.0
    random_start: float = -1.0
    checkpoint: str = ""
    expect_checkpoint_id: str = ""
    shadow: bool = False
    deadline_s: float = 0.08
    late_policy: str = "delay"
    gather_s: float = 0.5
    seed: int = 0
    torch_threads: int = 1
    output_wait_s: float = 30.0
    drain_s: float = 5.0
    channel: str = "camera"
    v2v_eps: float = 0.5
    v2v_iterations: int = 10
    spread_file: str = ""
    authenticate: bool = True
    auth_key_file: str = ""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`AttackError` naming the first invalid parameter and what is allowed."""
        if self.num_agents < 1:
            raise AttackError(f"num_agents must be >= 1, got {self.num_agents}")
        for t in self.targets:
            if not 1 <= t <= self.num_agents:
                raise AttackError(
                    f"targets: vehicle {t} is not an agent; ids are 1..num_agents="
                    f"{self.num_agents} (use targets:=[] for no attack)")
        if len(set(self.targets)) != len(self.targets):
            raise AttackError(f"targets: {list(self.targets)} lists a vehicle twice")
        if not (math.isfinite(self.eps) and 0 <= self.eps <= 1):
            raise AttackError(
                f"eps must be a finite number in [0, 1] (pixel units; 0 = placebo), "
                f"got {self.eps}")
        if self.iterations < 0 or (self.targets and self.iterations < 1):
            raise AttackError(
                f"iterations must be >= 1 when targets are given (1 = FGSM), got "
                f"{self.iterations}; for no attack use targets:=[], for a placebo eps:=0.0")
        if self.variant not in VARIANTS:
            raise AttackError(
                f"variant {self.variant!r} is unknown; use one of {list(VARIANTS)}")
        if self.loss not in LOSSES:
            raise AttackError(f"loss {self.loss!r} is unknown; use one of {sorted(LOSSES)}")
        if not (math.isfinite(self.step_size) and self.step_size >= 0):
            raise AttackError(
                f"step_size must be >= 0 (0 = the variant's default), got {self.step_size}")
        if not math.isfinite(self.random_start):
            raise AttackError(
                f"random_start must be a finite number (< 0 = the loss's default), got "
                f"{self.random_start}")
        if not (math.isfinite(self.deadline_s) and self.deadline_s > 0):
            raise AttackError(f"deadline_s must be a finite number > 0, got {self.deadline_s}")
        if self.channel not in CHANNELS:
            raise AttackError(f"channel {self.channel!r} is unknown; use one of {list(CHANNELS)}")
        if self.channel == "features" and self.targets and not self.spread_file:
            raise AttackError("channel features needs spread_file:=PATH (the checkpoint's "
                              "feature spread: ros2 run trainer feature_spread --checkpoint "
                              "CKPT --out PATH)")
        if self.channel == "features" and self.shadow:
            raise AttackError("shadow mode is for camera frames; use channel:=camera")
        if self.late_policy not in LATE_POLICIES:
            raise AttackError(
                f"late_policy {self.late_policy!r} is unknown; use one of {list(LATE_POLICIES)}")
        if not (math.isfinite(self.gather_s) and 0 <= self.gather_s):
            raise AttackError(f"gather_s must be a finite number >= 0, got {self.gather_s}")
        if not (math.isfinite(self.drain_s) and 0 <= self.drain_s <= 600):
            raise AttackError(f"drain_s must be a number in [0, 600] seconds, got {self.drain_s}")
        if self.torch_threads < 1:
            raise AttackError(f"torch_threads must be >= 1, got {self.torch_threads}")
        if not (math.isfinite(self.output_wait_s) and self.output_wait_s >= 0):
            raise AttackError(f"output_wait_s must be a finite number >= 0, got "
                              f"{self.output_wait_s}")

    @property
    def vehicle_ids(self) -> tuple[int, ...]:
        """Every agent vehicle whose camera topic is relayed."""
        return tuple(range(1, self.num_agents + 1))

    def attack_config(self) -> AttackConfig:
        """The :class:`AttackConfig` of the attack core (iterations >= 1 for the core)."""
        return AttackConfig(
            eps=float(self.eps),
            iterations=max(1, self.iterations),
            variant=self.variant,
            loss=self.loss,
            step_size=float(self.step_size) if self.step_size > 0 else None,
            random_start=float(self.random_start) if self.random_start >= 0 else None,
            seed=self.seed,
        )


# --- the attack of one tick ----------------------------------------------------------------
@dataclass(frozen=True)
class VehicleInput:
    """One vehicle's clean observation of a tick, as far as the attacker has it.

    ``image`` (H, W, 3) uint8 or None (frame missing or malformed); ``numeric`` (5,) or None
    (state missing or unusable); ``xy`` position; ``done`` from the state.
    """

    vehicle_id: int
    image: npt.NDArray[np.uint8] | None
    numeric: npt.NDArray[np.float32] | None
    xy: tuple[float, float] = (0.0, 0.0)
    done: bool = False


@dataclass(frozen=True)
class FrameAttack:
    """The attack of one frame: the uint8 image to publish and what it does to the policy.

    Sizes are of the published (quantised) perturbation, in [0, 1] pixel units; losses and
    commands are evaluated on the published bytes (steer in [-1, 1], throttle in [0, 1]).
    """

    vehicle_id: int
    image: npt.NDArray[np.uint8]
    linf: float
    l2: float
    loss_before: float
    loss_after: float
    steer_clean: float
    steer_attacked: float
    throttle_clean: float
    throttle_attacked: float
    neighbours_used: int
    iterations: int
    step_size: float


def frame_seed(seed: int, vehicle_id: int, key: int) -> int:
    """The random-start seed of one frame: from the attack's ``seed``, the vehicle and the
    frame's stamp, so it depends neither on the other frames of the batch nor on how many
    attacks ran before."""
    words = [w & 0xFFFF_FFFF_FFFF_FFFF for w in (seed, vehicle_id, key)]  # non-negative
    return int(np.random.SeedSequence(words).generate_state(1)[0])


class AttackEngine:
    """The white-box attacker: the agents' checkpoint and the batched BIM of one tick."""

    def __init__(self, config: AttackerConfig, loaded: LoadedCheckpoint | None = None) -> None:
        self.config = config
        self.attack_cfg = config.attack_config()
        torch.set_num_threads(config.torch_threads)
        self.loaded = loaded if loaded is not None else load_checkpoint(
            config.checkpoint or default_checkpoint_path())
        if config.expect_checkpoint_id and (
                self.loaded.checkpoint_id != config.expect_checkpoint_id):
            raise AttackError(
                f"expect_checkpoint_id: checkpoint {config.checkpoint or 'default'} has id "
                f"{self.loaded.checkpoint_id}, expected {config.expect_checkpoint_id}; give the "
                "attacker the agents' checkpoint (the white-box gradient would be wrong)")
        self.model = self.loaded.model.eval()
        self._loss_fn = LOSSES[config.loss]

    @property
    def checkpoint_id(self) -> str:
        """Identity of the weights attacked (agents put theirs in EncodedFeatures)."""
        return self.loaded.checkpoint_id

    @property
    def image_shape(self) -> tuple[int, int]:
        """(height, width) of the frames the model takes."""
        cfg = self.loaded.config
        return cfg.image_height_px, cfg.image_width_px

    def warm_up(self) -> float:
        """One attack on a blank frame (allocator, kernel choice); returns its ms."""
        h, w = self.image_shape
        blank = VehicleInput(1, np.full((h, w, 3), 128, np.uint8),
                             np.zeros(self.loaded.config.num_numeric, np.float32))
        start = time.perf_counter()
        self.attack_tick([1], {1: blank})
        return (time.perf_counter() - start) * 1e3

    @torch.inference_mode()
    def _encode(self, inputs: list[VehicleInput]) -> dict[int, npt.NDArray[np.float32]]:
        if not inputs:
            return {}
        images = images_to_tensor(np.stack([v.image for v in inputs]))  # type: ignore[misc]
        numeric = torch.as_tensor(np.stack([v.numeric for v in inputs]))  # type: ignore[misc]
        feats = self.model.encode(images, numeric).numpy()
        return {v.vehicle_id: feats[i].copy() for i, v in enumerate(inputs)}

    def attack_tick(self, targets: list[int], vehicles: dict[int, VehicleInput],
                    key: int = 0) -> list[FrameAttack]:
        """Attack the frames of ``targets`` (each with image and numeric) in one batch.

        ``vehicles`` holds every vehicle's clean input of the tick; the targets' neighbours'
        features are encoded from it (see the module docstring). ``key``, the frames' stamp,
        seeds each frame's random start with :func:`frame_seed`.
        """
        cfg = self.loaded.config
        for t in targets:
            v = vehicles.get(t)
            if v is None or v.image is None or v.numeric is None:
                raise AttackError(f"vehicle {t}: a target needs its frame and its state")
        # encode every live vehicle that is somebody's neighbour, in one batch
        needed = [v for vid, v in sorted(vehicles.items())
                  if not v.done and v.image is not None and v.numeric is not None
                  and any(t != vid for t in targets)]
        feats = self._encode(needed)
        neighs, masks = [], []
        for t in targets:
            own = vehicles[t]
            heard = [(v.xy, feats[vid], False) for vid, v in sorted(vehicles.items())
                     if vid != t and vid in feats]
            neigh, mask = order_neighbours(own.xy, heard, cfg)
            neighs.append(neigh)
            masks.append(mask)
        clean_u8 = np.stack([vehicles[t].image for t in targets])  # type: ignore[misc]
        images = images_to_tensor(clean_u8)
        numeric = torch.as_tensor(np.stack([vehicles[t].numeric for t in targets]))  # type: ignore
        neigh_t = torch.as_tensor(np.stack(neighs))
        mask_t = torch.as_tensor(np.stack(masks))
        res = bim_attack(self.model, images, numeric, neigh_t, mask_t, self.attack_cfg,
                         row_seeds=[frame_seed(self.attack_cfg.seed, t, key) for t in targets])
        bound = self.attack_cfg.eps if self.attack_cfg.variant == "projected" else None
        adv_u8 = quantize_to_uint8(res.adv_images, images, bound)  # (B, H, W, 3)
        adv_np = adv_u8.numpy()
        with torch.inference_mode():
            # what the agent will compute from the published bytes
            context = self.model.neighbour_context(neigh_t, mask_t)
            out_clean = self.model.heads_from_context(self.model.encode(images, numeric),
                                                      context)
            out_pub = self.model.heads_from_context(
                self.model.encode(images_to_tensor(adv_np), numeric), context)
            loss_before = self._loss_fn(out_clean, out_clean)
            loss_after = self._loss_fn(out_pub, out_clean)
            raw_clean, raw_pub = out_clean.mean(), out_pub.mean()
        delta = (adv_np.astype(np.float32) - clean_u8.astype(np.float32)) / 255.0
        flat = delta.reshape(len(targets), -1)
        return [
            FrameAttack(
                vehicle_id=t,
                image=adv_np[i],
                linf=float(np.abs(flat[i]).max()),
                l2=float(np.linalg.norm(flat[i])),
                loss_before=float(loss_before[i]),
                loss_after=float(loss_after[i]),
                steer_clean=float(2 * raw_clean[i, 0] - 1),
                steer_attacked=float(2 * raw_pub[i, 0] - 1),
                throttle_clean=float(raw_clean[i, 1]),
                throttle_attacked=float(raw_pub[i, 1]),
                neighbours_used=int(masks[i].sum()),
                iterations=res.iterations,
                step_size=res.step_size,
            )
            for i, t in enumerate(targets)
        ]


# --- frame bookkeeping ---------------------------------------------------------------------
@dataclass(frozen=True)
class StateInfo:
    """What the attacker needs from one VehicleState: ``numeric`` None = unusable (``error``)."""

    numeric: npt.NDArray[np.float32] | None
    xy: tuple[float, float]
    done: bool
    episode: int = 0
    tick: int = 0
    error: str = ""


@dataclass(frozen=True)
class ReportData:
    """What an AttackReport says about one targeted frame (the node adds the settings).

    ``attack`` is None when the frame was passed on clean (then the sizes are 0: nothing was
    added); ``duration_ms`` is the batch's attack time for attacked frames, else the time
    from the frame's arrival to the decision.
    """

    vehicle_id: int
    episode: int
    tick: int
    outcome: Outcome
    duration_ms: float
    attack: FrameAttack | None = None


@dataclass(frozen=True)
class Emit:
    """One action for the node: publish a frame (and/or a report), maybe log a warning.

    ``publish`` False: nothing goes out on the image topic (shadow mode pass-through).
    ``image`` None: publish ``msg`` itself, unchanged (byte-identical: same object); else a
    new frame with ``msg``'s header and these bytes.
    """

    vehicle_id: int
    key: int
    msg: Any
    image: npt.NDArray[np.uint8] | None
    publish: bool
    report: ReportData | None = None
    warning: str = ""


@dataclass(frozen=True)
class AttackJob:
    """One batched attack: the targeted frames of one tick and every vehicle's clean input."""

    job_id: int
    key: int
    targets: tuple[int, ...]
    vehicles: dict[int, VehicleInput]
    #: vehicles whose frame or state of the tick had not come when ``gather_s`` launched the
    #: attack (masked as neighbours; a target without its state waits for a later job)
    missing: tuple[int, ...] = ()


class _Status(enum.Enum):
    WAITING = "waiting"  # targeted, not attacked yet
    RUNNING = "running"  # in an attack job
    DECIDED = "decided"  # published / passed on


@dataclass
class _Frame:
    msg: Any
    image: npt.NDArray[np.uint8] | None
    error: str
    arrived_s: float
    status: _Status
    late: bool = False  # its deadline passed (counted once)


@dataclass
class _Tick:
    first_s: float
    frames: dict[int, _Frame] = field(default_factory=dict)
    states: dict[int, StateInfo] = field(default_factory=dict)


COUNTERS = ("frames", "passed_untargeted", "attacked", "delayed", "passed_late",
            "passed_malformed", "passed_done", "late", "discarded_results", "duplicates",
            "attack_errors", "bad_states", "incomplete")


#: Frames without any state stamped farther than this from the newest tick with a state are
#: junk (the agent refuses frames more than 1 s from its current tick the same way).
_JUNK_WINDOW_NS = 1_000_000_000


class AttackBook:
    """Per-frame state machine of the attacker; keys are header stamps in nanoseconds.

    Every frame that comes in goes out exactly once (shadow mode: at most once, and only
    adversarial frames): untargeted frames at once and unchanged; a targeted frame attacked
    (ATTACKED within ``deadline_s``, DELAYED after it with ``late_policy=delay`` or in shadow
    mode), or clean (PASSED_LATE at its deadline with ``late_policy=pass``, or when it cannot
    be attacked any more: a newer frame of the same vehicle arrived while its state was still
    missing; PASSED_MALFORMED for a frame or state that cannot be used; without a report when
    the vehicle is done: agents do not act on done vehicles).
    """

    def __init__(self, config: AttackerConfig, keep_ticks: int = 16) -> None:
        self.config = config
        self.targets = frozenset(config.targets)
        self.keep_ticks = keep_ticks
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self._ticks: dict[int, _Tick] = {}
        self._jobs: dict[int, AttackJob] = {}
        self._next_job = 0

    # --- inputs ------------------------------------------------------------------------
    def _tick(self, key: int, now_s: float) -> _Tick:
        if key not in self._ticks:
            self._ticks[key] = _Tick(first_s=now_s)
        return self._ticks[key]

    def _pass(self, vid: int, key: int, frame: _Frame, outcome: Outcome | None, now_s: float,
              warning: str = "") -> Emit:
        """Decide ``frame``: pass it on unchanged (with a report unless ``outcome`` is None)."""
        frame.status = _Status.DECIDED
        report = None
        if outcome is not None:
            state = self._ticks[key].states.get(vid) if key in self._ticks else None
            report = ReportData(vid, state.episode if state else 0, state.tick if state else 0,
                                outcome, (now_s - frame.arrived_s) * 1e3)
            self.counters[outcome.name.lower()] += 1
        return Emit(vid, key, frame.msg, None, publish=not self.config.shadow, report=report,
                    warning=warning)

    def add_frame(self, vehicle_id: int, key: int, msg: Any,
                  image: npt.NDArray[np.uint8] | None, error: str, now_s: float) -> list[Emit]:
        """A camera frame arrived: ``image`` decoded, or None with the ``error`` why not."""
        self.counters["frames"] += 1
        targeted = vehicle_id in self.targets
        if image is None and error:
            # a malformed frame is passed on as it came (the agent rejects it), but it does
            # not take the tick's slot: the real frame of that stamp is still attacked
            lone = _Frame(msg, None, error, now_s, _Status.WAITING)
            if not targeted:
                self.counters["passed_untargeted"] += 1
                return [self._pass(vehicle_id, key, lone, None, now_s,
                                   f"vehicle {vehicle_id}: malformed frame passed on: {error}")]
            return [self._pass(vehicle_id, key, lone, Outcome.PASSED_MALFORMED, now_s,
                               f"vehicle {vehicle_id}: malformed frame passed on "
                               f"unattacked: {error}")]
        tick = self._tick(key, now_s)
        if vehicle_id in tick.frames:
            self.counters["duplicates"] += 1
            dup = _Frame(msg, image, error, now_s, _Status.WAITING)
            return [self._pass(vehicle_id, key, dup, None, now_s,
                               f"vehicle {vehicle_id}: second frame with the same stamp; "
                               "passed on unchanged")]
        frame = _Frame(msg, image, error, now_s, _Status.WAITING)
        tick.frames[vehicle_id] = frame
        emits: list[Emit] = []
        if not targeted:
            self.counters["passed_untargeted"] += 1
            warning = f"vehicle {vehicle_id}: malformed frame passed on: {error}" if error else ""
            emits.append(self._pass(vehicle_id, key, frame, None, now_s, warning))
        elif image is None:
            emits.append(self._pass(vehicle_id, key, frame, Outcome.PASSED_MALFORMED, now_s,
                                    f"vehicle {vehicle_id}: malformed frame passed on "
                                    f"unattacked: {error}"))
        emits += self._forget_old(now_s)
        return emits

    def add_state(self, vehicle_id: int, key: int, state: StateInfo, now_s: float) -> list[Emit]:
        """A vehicle's state arrived (the node calls :meth:`poll` afterwards).

        The first usable state of a vehicle's tick is kept: an unusable one (NaN) neither
        replaces it nor, arriving first, stops a later usable one from being used.
        """
        tick = self._tick(key, now_s)
        previous = tick.states.get(vehicle_id)
        if state.numeric is None:
            self.counters["bad_states"] += 1
            if previous is not None:
                return self._forget_old(now_s)
        elif previous is not None and previous.numeric is not None:
            self.counters["duplicates"] += 1
            return self._forget_old(now_s)
        tick.states[vehicle_id] = state
        return self._forget_old(now_s)

    def _eviction_order(self) -> list[int]:
        """Ticks to forget first: junk stamps (frames only, more than ``_JUNK_WINDOW_NS`` from
        the newest tick with a state; farthest first), then every other tick oldest first.

        A flood of stale or future stamps goes before the tick in progress, while the next
        tick's early frames (their state has not arrived yet) are kept like any live tick.
        """
        junk = self._junk_keys()
        if not junk:
            return sorted(self._ticks)
        anchor = max(k for k, t in self._ticks.items() if t.states)
        ordered = sorted(junk, key=lambda k: -abs(k - anchor))
        return ordered + sorted(k for k in self._ticks if k not in junk)

    def _junk_keys(self) -> set[int]:
        """Stamps with frames only, more than ``_JUNK_WINDOW_NS`` from the newest tick with a
        state (none while no tick has a state)."""
        with_state = [k for k, t in self._ticks.items() if t.states]
        if not with_state:
            return set()
        anchor = max(with_state)
        return {k for k, t in self._ticks.items()
                if not t.states and abs(k - anchor) > _JUNK_WINDOW_NS}

    def _forget_old(self, now_s: float) -> list[Emit]:
        emits: list[Emit] = []
        while len(self._ticks) > self.keep_ticks:
            key = self._eviction_order()[0]
            for vid, frame in self._ticks[key].frames.items():
                if frame.status is not _Status.DECIDED:
                    emits.append(self._pass(vid, key, frame, Outcome.PASSED_LATE, now_s,
                                            f"vehicle {vid}: frame still unattacked after "
                                            f"{self.keep_ticks} newer ticks; passed on clean"))
            del self._ticks[key]
        return emits

    # --- decisions ---------------------------------------------------------------------
    @staticmethod
    def _input_missing(tick: _Tick, vid: int) -> bool:
        """Vehicle ``vid``'s input of the tick has not come: no state yet, or a live, usable
        state without its frame."""
        state = tick.states.get(vid)
        if state is None:
            return True
        return not state.done and state.numeric is not None and vid not in tick.frames

    def _neighbours_complete(self, tick: _Tick, target: int) -> bool:
        return not any(self._input_missing(tick, vid)
                       for vid in self.config.vehicle_ids if vid != target)

    def _input(self, tick: _Tick, vid: int) -> VehicleInput:
        frame, state = tick.frames.get(vid), tick.states.get(vid)
        return VehicleInput(
            vid,
            frame.image if frame is not None else None,
            state.numeric if state is not None else None,
            state.xy if state is not None else (0.0, 0.0),
            bool(state.done) if state is not None else False,
        )

    def poll(self, now_s: float) -> tuple[list[AttackJob], list[Emit]]:
        """Apply done/unusable states, deadlines and supersession; launch ready attacks."""
        cfg = self.config
        emits: list[Emit] = []
        jobs: list[AttackJob] = []
        # the newest frame of each vehicle, junk stamps left out: a far-future junk frame
        # must not make every waiting genuine frame look superseded
        newest: dict[int, int] = {}
        junk = self._junk_keys()
        for key, tick in self._ticks.items():
            for vid in tick.frames:
                if key not in junk:
                    newest[vid] = max(newest.get(vid, key), key)
        for key in sorted(self._ticks):
            tick = self._ticks[key]
            for vid, frame in tick.frames.items():
                if frame.status is _Status.DECIDED:
                    continue
                state = tick.states.get(vid)
                if frame.status is _Status.WAITING and state is not None:
                    if state.done:
                        self.counters["passed_done"] += 1
                        emits.append(self._pass(vid, key, frame, None, now_s))
                        continue
                    if state.numeric is None:
                        emits.append(self._pass(
                            vid, key, frame, Outcome.PASSED_MALFORMED, now_s,
                            f"vehicle {vid}: unusable state ({state.error}); frame passed on "
                            "unattacked"))
                        continue
                if now_s - frame.arrived_s >= cfg.deadline_s and not frame.late:
                    frame.late = True
                    self.counters["late"] += 1
                    if cfg.late_policy == "pass" and not cfg.shadow:
                        why = ("its state did not arrive" if state is None
                               else "the attack did not finish")
                        emits.append(self._pass(
                            vid, key, frame, Outcome.PASSED_LATE, now_s,
                            f"vehicle {vid} tick {state.tick if state else '?'}: {why} within "
                            f"deadline_s={cfg.deadline_s:g}; clean frame passed on"))
                        continue
                if (frame.status is _Status.WAITING and state is None
                        and newest.get(vid, key) > key):
                    emits.append(self._pass(
                        vid, key, frame, Outcome.PASSED_LATE, now_s,
                        f"vehicle {vid}: no state for its frame before the next frame came; "
                        "clean frame passed on"))
            job = self._launch(key, tick, now_s)
            if job is not None:
                jobs.append(job)
        return jobs, emits

    def _launch(self, key: int, tick: _Tick, now_s: float) -> AttackJob | None:
        waiting = [vid for vid, f in sorted(tick.frames.items()) if f.status is _Status.WAITING]
        if not waiting:
            return None
        # a waiting frame here has a usable, live state or none yet
        have_state = [vid for vid in waiting if vid in tick.states]
        all_ready = len(have_state) == len(waiting) and all(
            self._neighbours_complete(tick, vid) for vid in waiting)
        gathered = now_s - tick.first_s >= self.config.gather_s
        if not have_state or not (all_ready or gathered):
            return None
        missing: tuple[int, ...] = ()
        if not all_ready:
            self.counters["incomplete"] += 1
            missing = tuple(vid for vid in self.config.vehicle_ids
                            if self._input_missing(tick, vid))
        job = AttackJob(self._next_job, key, tuple(have_state),
                        {vid: self._input(tick, vid) for vid in self.config.vehicle_ids},
                        missing)
        self._next_job += 1
        self._jobs[job.job_id] = job
        for vid in have_state:
            tick.frames[vid].status = _Status.RUNNING
        return job

    def complete(self, job_id: int, results: list[FrameAttack], duration_ms: float,
                 now_s: float) -> list[Emit]:
        """An attack job finished: publish its frames (or discard results of decided ones)."""
        job = self._jobs.pop(job_id)
        tick = self._ticks.get(job.key)
        emits: list[Emit] = []
        for res in results:
            frame = tick.frames.get(res.vehicle_id) if tick is not None else None
            if frame is None or frame.status is _Status.DECIDED:
                self.counters["discarded_results"] += 1
                continue
            frame.status = _Status.DECIDED
            late = now_s - frame.arrived_s > self.config.deadline_s
            outcome = Outcome.DELAYED if late else Outcome.ATTACKED
            if late and not frame.late:
                frame.late = True
                self.counters["late"] += 1
            self.counters[outcome.name.lower()] += 1
            state = tick.states[res.vehicle_id]  # type: ignore[union-attr]
            report = ReportData(res.vehicle_id, state.episode, state.tick, outcome,
                                duration_ms, res)
            emits.append(Emit(res.vehicle_id, job.key, frame.msg, res.image, publish=True,
                              report=report))
        return emits

    def failed(self, job_id: int, error: str, now_s: float) -> list[Emit]:
        """An attack job raised: pass its frames on clean (PASSED_MALFORMED, with the error)."""
        job = self._jobs.pop(job_id)
        self.counters["attack_errors"] += 1
        tick = self._ticks.get(job.key)
        emits = []
        for vid in job.targets:
            frame = tick.frames.get(vid) if tick is not None else None
            if frame is not None and frame.status is not _Status.DECIDED:
                emits.append(self._pass(vid, job.key, frame, Outcome.PASSED_MALFORMED, now_s,
                                        f"vehicle {vid}: attack failed ({error}); frame "
                                        "passed on unattacked"))
        return emits

    def flush(self, now_s: float) -> list[Emit]:
        """At shutdown: pass every undecided frame on clean (PASSED_LATE)."""
        emits = []
        for key in sorted(self._ticks):
            for vid, frame in self._ticks[key].frames.items():
                if frame.status is not _Status.DECIDED:
                    emits.append(self._pass(vid, key, frame, Outcome.PASSED_LATE, now_s))
        return emits

    def undecided(self) -> int:
        """Frames not yet published/passed (waiting or in an attack job)."""
        return sum(f.status is not _Status.DECIDED
                   for t in self._ticks.values() for f in t.frames.values())
