"""The one training configuration: Table 1 hyper-parameters plus our documented choices.

Table 1 of the paper fixes gamma, the learning-rate range, the Lagrange learning rate, the
initial multipliers, the memory size, the clip ratio and the two constraint thresholds; every
other field is our choice and says so. All methods share every field (only ``method`` selects
the loss terms), so comparisons differ in the method alone.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from agent_node.model import ModelConfig
from attacker_node.bim import DEFAULT_VARIANT, VARIANTS
from trainer.errors import ConfigError

__all__ = ["BCConfig", "METHODS", "PRESETS", "TrainConfig"]

#: PPO-family training methods (``--method``); "bc" (behaviour cloning) is separate.
METHODS: tuple[str, ...] = ("mappo", "risk_only", "rccmarl", "ernie")
CREDIT_SIGNS: tuple[str, ...] = ("penalise", "as_printed")
#: How eq. 21 compares pi(s) and pi(s_A): "paper" the full KL of the two Betas, "mean" the KL
#: with the attacked Beta given the clean one's concentration (only the mean action may move;
#: docs/training.md says why).
REG_FORMS: tuple[str, ...] = ("paper", "mean", "action")
#: named sets of TrainConfig values for ``python -m trainer.train --preset``: ``table1`` is the
#: dataclass defaults (the paper's Table 1); ``dual`` is what the shipped R-CCMARL runs use
#: (docs/training.md: with Table 1's reg_coef and Lagrange lr, alpha rose 0.003 per iteration
#: and D stayed flat; the mean-action distance, because eq. 21's KL is 1.3 at eps 0.005 on the
#: clone's concentrated Betas). Options given on the command line win over a preset's.
PRESETS: dict[str, dict[str, object]] = {
    "table1": {},
    "dual": {"reg_form": "action", "reg_coef": 0.0, "mu_pi": 0.03, "lagrange_lr": 2.0},
}
#: What R-CCMARL's training attack maximises (attacker_node.bim.LOSSES names).
TRAIN_ATTACK_LOSSES: tuple[str, ...] = ("kl", "intent")
#: Where R-CCMARL's s_A comes from: "fresh" PGD against the current policy in every minibatch,
#: or "stored": BIM adversaries made by the collector against the policy that collected the
#: iteration (Algorithm 1 lines 7 and 9), at the evaluation attack's strength.
TRAIN_ATTACK_SOURCES: tuple[str, ...] = ("fresh", "stored")


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of one training run (validated on construction).

    Table 1 (paper): ``gamma`` 0.99; RL learning rate 1e-4 .. 1e-6 (here: linear decay from
    ``lr_start`` to ``lr_end`` over ``iterations``); Lagrange learning rate ``lagrange_lr``
    1e-2 (Table 1 gives 1e-2 .. 1e-4; kept constant); ``alpha_init`` = ``beta_init`` = 0.01;
    memory size ``memory_size`` 5000 (samples per iteration, a sample = one alive agent-tick);
    clip ratio ``clip_coef`` 0.2; safe-set threshold ``eps_safe`` 0.1. Table 1's ``mu`` = 0.001
    bounds the attacker's image change (C1), which here is the attack budget ``attack_eps``
    enforced by projection; the constraint on the policy is ``mu_pi`` (docs/training.md).

    Our choices (each explained in docs/training.md): ``gae_lambda`` 0.95, ``update_epochs``
    4, ``num_minibatches`` 4, ``ent_coef`` 0.001, ``vf_coef`` 0.5, ``safety_coef`` 0.5,
    ``max_grad_norm`` 0.5, ``target_kl`` 0.03, ``reward_scale`` 0.01, ``critic_warmup_iters``
    2, ``risk_coef`` 1.0, ``omega`` 1.0 (CBF class-K gain, 1/s), ``reg_coef`` 1.0, ``mu_pi``
    0.5, ``multiplier_max`` 10, the training attack (PGD, 2 steps, random start) and ERNIE's.
    """

    method: str = "rccmarl"  # METHODS: the loss terms (trainer.learning.methods)
    seed: int = 0  # the run's seed: weights of a fresh model, episode seeds, actions, shuffles
    scenario: str = "S1"  # the sim's scenario (S1, S2)
    # -- schedule ---------------------------------------------------------------------------
    iterations: int = 100  # total PPO iterations of the run (resume continues up to this)
    episodes_per_iter: int = 8  # episodes collected per iteration (fewer if memory is full)
    memory_size: int = 5000  # Table 1: cap on samples (alive agent-ticks) per iteration
    max_ticks: int | None = None  # override SimConfig's episode length (ticks), None = keep
    # -- PPO --------------------------------------------------------------------------------
    gamma: float = 0.99  # discount factor (Table 1)
    gae_lambda: float = 0.95  # GAE's lambda (rewards and safety)
    lr_start: float = 1e-4  # learning rate of the first iteration (Table 1's upper end)
    lr_end: float = 1e-6  # learning rate of the last, reached linearly (Table 1's lower end)
    anneal_lr: bool = True  # decay the learning rate linearly from lr_start to lr_end
    clip_coef: float = 0.2  # PPO's clip ratio (Table 1)
    update_epochs: int = 4  # passes over the iteration's batch
    num_minibatches: int = 4  # minibatches are whole ticks (all agents of a tick together)
    clip_vloss: bool = False  # off: returns reach -100 (collisions); 0.2 would stall V
    ent_coef: float = 0.001  # weight of the entropy bonus
    vf_coef: float = 0.5  # weight of the value loss
    safety_coef: float = 0.5  # weight of the eq. 13 MSE (risk_only, rccmarl)
    max_grad_norm: float = 0.5  # clip of the gradient's global norm
    adam_eps: float = 1e-5  # Adam's epsilon
    target_kl: float | None = 0.03  # end the update before a step past 1.5x this approx-KL
    reward_scale: float = 0.01  # rewards x this for the critic (returns of +-100 -> +-1)
    critic_warmup_iters: int = 2  # first iterations fit the critic/safety heads only
    critic_warmup_epochs: int = 20  # epochs of each warm-up iteration (heads only: cheap)
    critic_warmup_lr: float = 1e-3  # Adam step of the warm-up (heads only)
    # -- risk (eq. 12-15) -------------------------------------------------------------------
    credit_sign: str = "penalise"  # "penalise": the risk agent i adds is a cost; "as_printed"
    credit_coef: float = 1.0  # weight of the credit (the risk agent i adds) in the signal
    risk_coef: float = 1.0  # weight of S_t - S_theta in eq. 14's raw sum (1 = as printed)
    # -- R-CCMARL (eq. 21-35) ---------------------------------------------------------------
    reg_coef: float = 1.0  # fixed weight of L_reg (eq. 21); alpha adds to it
    # REG_FORMS: what D compares: "paper" the full KL (eq. 21), "mean" the KL at the clean
    # concentration, "action" the distance of the mean actions (losses.mean_action_distance)
    reg_form: str = "paper"
    reg_eps: float = 1e-6  # inside the sqrt of eq. 21, for a finite gradient at KL = 0
    mu_pi: float = 0.5  # bound on D = sqrt(0.5 KL(pi(s) || pi(s_A))): C_pi = mu_pi - D >= 0
    eps_safe: float = 0.1  # Table 1: safe-set threshold of C2 (S in [0, 1])
    omega: float = 1.0  # CBF gain (1/s)
    dt_s: float = 0.1  # tick length for the state derivative (10 Hz)
    lagrange_lr: float = 1e-2  # multipliers' dual-ascent step per minibatch (eq. 35; Table 1)
    alpha_init: float = 0.01  # starting value of alpha, C_pi's multiplier (Table 1)
    beta_init: float = 0.01  # starting value of beta, C2's multiplier (Table 1)
    multiplier_max: float = 10.0  # alpha, beta are projected onto [0, this]
    # -- attack budget: the evaluation's BIM (attacker_node.bim) and the training attacks -----
    attack_eps: float = 0.1  # L-inf budget (paper: eps 0.1); R-CCMARL and ERNIE train to it
    # R-CCMARL and ERNIE: the training attacks' budget grows linearly from attack_eps / N to
    # attack_eps over the first N actor iterations (after the critic warm-up); 0 = the full
    # budget from the first actor step. As SA-PPO schedules its eps (docs/training.md).
    attack_eps_ramp_iters: int = 0
    attack_iterations: int = 20  # BIM iterations of stored adversarial frames (collector)
    attack_variant: str = DEFAULT_VARIANT  # BIM variant of stored adversaries (projected, paper)
    adv_every_k_ticks: int = 1  # stored adversarial frames every k ticks (collector --adversarial)
    train_attack_steps: int = 2  # R-CCMARL: PGD steps (random start) per minibatch, fresh s_A
    # R-CCMARL: the loss the fresh s_A maximises: "kl" = D itself (eq. 21's max over the ball,
    # symmetric), "intent" = the evaluation attacker's (throttle up; biased, docs/training.md)
    train_attack_loss: str = "kl"
    adv_fraction: float = 0.5  # R-CCMARL: share of a minibatch's ticks given a fresh s_A
    # R-CCMARL: "fresh" (PGD-train_attack_steps in the update) or "stored" (the collector's
    # BIM-attack_iterations adversaries of every adv_every_k_ticks-th tick, maximising
    # train_attack_loss; adv_fraction of the minibatch's ticks that have one are used)
    train_attack_source: str = "fresh"
    # -- ERNIE (adversarial regularisation of the policy's smoothness) -----------------------
    ernie_steps: int = 3  # projected gradient steps to find the worst perturbation
    ernie_step_size: float | None = None  # None: 2.5 * eps / steps (PGD rule)
    ernie_coef: float = 1.0  # lambda of the regulariser
    # -- collection / runtime ---------------------------------------------------------------
    deterministic_actions: bool = False  # collect with the Beta mean instead of a sample
    num_threads: int = 2  # torch.set_num_threads
    model: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first invalid field and what is allowed."""
        if self.method not in METHODS:
            raise ConfigError(
                f"TrainConfig.method {self.method!r} is unknown; valid methods: {list(METHODS)} "
                "(behaviour cloning is `python -m trainer.train --method bc`)"
            )
        _choice("credit_sign", self.credit_sign, CREDIT_SIGNS)
        _choice("reg_form", self.reg_form, REG_FORMS)
        _choice("train_attack_loss", self.train_attack_loss, TRAIN_ATTACK_LOSSES)
        _choice("train_attack_source", self.train_attack_source, TRAIN_ATTACK_SOURCES)
        if self.train_attack_source == "stored" and self.attack_eps_ramp_iters:
            raise ConfigError(
                "TrainConfig.attack_eps_ramp_iters must be 0 with train_attack_source 'stored' "
                f"(the collector's adversaries use the full attack_eps), got "
                f"{self.attack_eps_ramp_iters}")
        _choice("attack_variant", self.attack_variant, VARIANTS)
        for name in (
            "iterations", "episodes_per_iter", "memory_size", "update_epochs",
            "num_minibatches", "adv_every_k_ticks", "num_threads",
        ):
            _positive_int(name, getattr(self, name))
        for name in ("attack_iterations", "ernie_steps", "train_attack_steps",
                     "critic_warmup_iters", "critic_warmup_epochs", "attack_eps_ramp_iters"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ConfigError(f"TrainConfig.{name} must be an int >= 0, got {value!r}")
        if self.max_ticks is not None:
            _positive_int("max_ticks", self.max_ticks)
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"TrainConfig.seed must be an int >= 0, got {self.seed!r}")
        for name in ("gamma", "gae_lambda"):
            value = getattr(self, name)
            if not (_finite(value) and 0.0 <= value <= 1.0):
                raise ConfigError(f"TrainConfig.{name} must be in [0, 1], got {value!r}")
        for name in ("lr_start", "lr_end", "clip_coef", "max_grad_norm", "adam_eps", "dt_s",
                     "reward_scale", "critic_warmup_lr"):
            value = getattr(self, name)
            if not (_finite(value) and value > 0.0):
                raise ConfigError(f"TrainConfig.{name} must be > 0, got {value!r}")
        if self.lr_end > self.lr_start:
            raise ConfigError(
                f"TrainConfig.lr_end ({self.lr_end}) must be <= lr_start ({self.lr_start})"
            )
        for name in (
            "ent_coef", "vf_coef", "safety_coef", "credit_coef", "risk_coef", "reg_coef",
            "reg_eps", "mu_pi", "omega", "lagrange_lr", "alpha_init", "beta_init",
            "multiplier_max", "attack_eps", "ernie_coef",
        ):
            value = getattr(self, name)
            if not (_finite(value) and value >= 0.0):
                raise ConfigError(f"TrainConfig.{name} must be >= 0, got {value!r}")
        if not (_finite(self.adv_fraction) and 0.0 < self.adv_fraction <= 1.0):
            raise ConfigError(
                f"TrainConfig.adv_fraction must be in (0, 1], got {self.adv_fraction!r}"
            )
        if not _finite(self.eps_safe):
            raise ConfigError(f"TrainConfig.eps_safe must be finite, got {self.eps_safe!r}")
        for name in ("target_kl", "ernie_step_size"):
            value = getattr(self, name)
            if value is not None and not (_finite(value) and value > 0.0):
                raise ConfigError(f"TrainConfig.{name} must be None or > 0, got {value!r}")
        if not isinstance(self.model, ModelConfig):
            raise ConfigError(
                f"TrainConfig.model must be an agent_node.model.ModelConfig, "
                f"got {type(self.model).__name__}"
            )

    @property
    def credit_sign_value(self) -> float:
        """-1 to penalise the agent's risk contribution (default), +1 for eq. 14 as printed."""
        return 1.0 if self.credit_sign == "as_printed" else -1.0

    def train_attack_eps(self, iteration: int) -> float:
        """Budget of the training attacks in (0-based) ``iteration``: ``attack_eps``, or with
        ``attack_eps_ramp_iters`` = N, ``attack_eps * k / N`` in the k-th actor iteration
        (k = 1 right after the critic warm-up) up to ``attack_eps``."""
        if self.attack_eps_ramp_iters == 0:
            return self.attack_eps
        k = iteration - self.critic_warmup_iters + 1
        return self.attack_eps * min(max(k, 1), self.attack_eps_ramp_iters) / (
            self.attack_eps_ramp_iters)

    def learning_rate(self, iteration: int) -> float:
        """Learning rate of (0-based) ``iteration``: linear from lr_start to lr_end."""
        if not self.anneal_lr or self.iterations <= 1:
            return self.lr_start
        frac = min(max(iteration / (self.iterations - 1), 0.0), 1.0)
        return self.lr_start + frac * (self.lr_end - self.lr_start)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (for checkpoints, TensorBoard hparams and logs)."""
        out = asdict(self)
        out["model"] = self.model.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; unknown fields raise :class:`ConfigError`."""
        names = {f.name for f in fields(cls)}
        # a field removed since (never read by the code): older checkpoints still carry it
        data = {k: v for k, v in data.items() if k not in _REMOVED_FIELDS}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"TrainConfig dict has unknown fields {unknown}")
        kwargs = dict(data)
        if "model" in kwargs and isinstance(kwargs["model"], dict):
            kwargs["model"] = ModelConfig.from_dict(kwargs["model"])
        return cls(**kwargs)


@dataclass(frozen=True)
class BCConfig:
    """Settings of one behaviour-cloning run (``python -m trainer.train --method bc``; validated
    on construction): DAgger from an expert, the sim's autopilot or a teacher policy
    (:func:`trainer.learning.train.behaviour_clone`)."""

    samples: int = 2000  # agent-ticks each round adds
    epochs: int = 6  # epochs of Beta log-likelihood over everything collected, per round
    dagger_rounds: int = 4  # rounds where the policy drives and the expert labels (after round 0)
    minibatch: int = 64  # frames per gradient step
    lr: float = 3e-4  # Adam's learning rate
    seed: int = 0  # weights of a fresh model, episode seeds, steering noise, shuffles
    scenario: str = "S1"  # the sim's scenario (S1, S2)
    max_ticks: int | None = None  # override SimConfig's episode length (ticks), None = keep
    steer_noise: float = 0.1  # round 0: the expert's steering plus uniform noise of +- this
    num_threads: int = 2  # torch.set_num_threads
    adv_eps: float = 0.0  # adversarial training at this L-inf budget (0 = plain cloning)
    adv_steps: int = 2  # PGD steps of that attack
    # every second DAgger episode is driven under projected BIM of this many steps at adv_eps
    # on every agent, so the states an attack leads to get labels (0 = never)
    drive_attack_steps: int = 0

    def __post_init__(self) -> None:
        for name in ("samples", "epochs", "minibatch", "num_threads"):
            if getattr(self, name) < 1:
                raise ConfigError(f"BCConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.dagger_rounds < 0:
            raise ConfigError(f"BCConfig.dagger_rounds must be >= 0, got {self.dagger_rounds}")
        if not (_finite(self.lr) and self.lr > 0) or not _finite(self.steer_noise):
            raise ConfigError(f"BCConfig.lr must be > 0 and steer_noise finite, got "
                              f"{self.lr}, {self.steer_noise}")
        if not (_finite(self.adv_eps) and 0.0 <= self.adv_eps <= 1.0) or self.adv_steps < 0:
            raise ConfigError("--bc-adv-eps must be in [0, 1] and --bc-adv-steps >= 0")
        if self.drive_attack_steps < 0 or (self.drive_attack_steps > 0
                                           and self.adv_eps <= 0.0):
            raise ConfigError("--bc-drive-attack-steps must be >= 0, and > 0 only with "
                              "--bc-adv-eps > 0 (the attack's budget)")


#: fields of older TrainConfigs that no code read; dropped when an old checkpoint is resumed
_REMOVED_FIELDS = frozenset({"norm_adv"})


def _finite(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _positive_int(name: str, value: object) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ConfigError(f"TrainConfig.{name} must be a positive int, got {value!r}")


def _choice(name: str, value: object, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"TrainConfig.{name} must be one of {list(allowed)}, got {value!r}")
