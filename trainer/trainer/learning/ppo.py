"""One MAPPO-style PPO update of the universal shared policy, for every method.

Reads top to bottom like CleanRL's ``ppo_continuous_action.py``: build the batch
(:func:`build_batch`: GAE, safety-to-go, neighbour slots), then :func:`ppo_update`: epochs over
shuffled minibatches, recompute log-probs / values / safety with the current network, the
clipped objective, value loss, entropy bonus, the method's extra terms
(:mod:`trainer.learning.methods`), grad-norm clip, and for R-CCMARL the dual ascent of alpha and
beta after every policy step (eq. 34 then eq. 35, alternating).

Parameters are shared by all agents (one universal policy); the critic is centralised in the
MAPPO sense: it sees the fused own + neighbours' features (the shared information).

Minibatches are made of whole ticks ("frames"): an agent's input includes its neighbours'
features, which the current encoder must recompute from the neighbours' images of the same
tick, so all N agents of a tick are encoded together. Losses average over the *valid*
agent-ticks of the minibatch (alive, with a usable return).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from agent_node.model import PolicyOutput, UniversalPolicy
from rccmarl_common.contract import Status
from trainer.bags.schema import EpisodeData
from trainer.errors import DataError
from trainer.learning import losses
from trainer.learning.config import TrainConfig
from trainer.learning.distributed import SINGLE, Dist
from trainer.learning.methods import (
    MethodSpec,
    c2_advantage,
    ernie_term,
    get_method,
    perturbation_term,
)
from trainer.learning.minibatch import (
    Minibatch,
    StatLog,
    Step,
    forward_frames,
    frames_to_tensor,
)
from trainer.rollout.step import neighbour_slots

__all__ = [
    "Batch",
    "Multipliers",
    "build_batch",
    "fit_critic",
    "forward_frames",
    "ppo_update",
    "terminal_safety",
]

_LOG = logging.getLogger(__name__)

# Vehicle statuses are the wire contract's Status: a time-limit end is a truncation, not a
# terminal state; the goal is the safe absorbing state.


@dataclass
class Multipliers:
    """R-CCMARL's Lagrange multipliers (eq. 28), kept in ``[0, multiplier_max]``.

    ``alpha`` weighs the perturbation constraint ``C_pi = mu_pi - D(pi(s), pi(s_A)) >= 0``,
    ``beta`` the CBF constraint ``E[C2] >= 0`` (docs/training.md).
    """

    alpha: float
    beta: float


@dataclass
class Batch:
    """The experience of one iteration, frame-major: ``M`` ticks x ``N`` agents.

    Images stay uint8 (a 5000-sample float batch would be 4x larger); minibatches convert.
    Rewards are already scaled by ``TrainConfig.reward_scale`` in ``advantages``/``returns``.
    """

    images: npt.NDArray[np.uint8]  # (M, N, 80, 160, 3)
    numeric: torch.Tensor  # (M, N, 5)
    neigh_idx: torch.Tensor  # (M, N, K) long, agent index of each neighbour slot
    neigh_mask: torch.Tensor  # (M, N, K) bool
    actions: torch.Tensor  # (M, N, 2) raw actions in (0, 1); 0.5 on rows not alive
    logprobs: torch.Tensor  # (M, N) behaviour log-probs
    values: torch.Tensor  # (M, N)
    safety: torch.Tensor  # (M, N)
    advantages: torch.Tensor  # (M, N) reward GAE
    returns: torch.Tensor  # (M, N)
    safety_advantages: torch.Tensor  # (M, N) S_t - S_theta
    safety_returns: torch.Tensor  # (M, N) S_t (eq. 12)
    cbf: torch.Tensor  # (M, N) C2 along the observed motion (eq. 25, h detached)
    cbf_valid: torch.Tensor  # (M, N) bool: the next safety value of the vehicle exists
    valid: torch.Tensor  # (M, N) bool: counts in the losses
    episode_returns: list[float] = field(default_factory=list)  # team return per episode
    episode_success: list[float] = field(default_factory=list)  # share of agents at the goal
    episode_risk: list[float] = field(default_factory=list)  # mean P_tot per alive agent-tick
    # the collector's stored adversaries (M, N, 80, 160, 3) and the ticks that have them (M,);
    # None unless every episode carries them (R-CCMARL's train_attack_source "stored")
    adv_images: npt.NDArray[np.uint8] | None = None
    adv_mask: torch.Tensor | None = None

    @property
    def num_frames(self) -> int:
        """Number of ticks ``M`` in the batch."""
        return int(self.images.shape[0])

    @property
    def num_samples(self) -> int:
        """Number of valid agent-ticks."""
        return int(self.valid.sum())


def _episode_terminals(ep: EpisodeData) -> npt.NDArray[np.bool_]:
    """Real terminal transitions: done, except by the time limit (a truncation)."""
    return ep.terminations


def terminal_safety(status: npt.NDArray[np.integer]) -> npt.NDArray[np.float32]:
    """Safety-to-go of the absorbing state each status leads to: 1 at the goal, else 0.

    The goal is safe for ever after (no more risk), a collision or leaving the route is the
    unsafe outcome itself; the time limit is not absorbing (bootstrapped), so its value here
    is never used.
    """
    return (np.asarray(status) == Status.GOAL).astype(np.float32)


def _next_safety(
    safety: npt.NDArray[np.float32], alive: npt.NDArray[np.bool_],
    terminals: npt.NDArray[np.bool_], absorbing: npt.NDArray[np.float32],
    bootstrap: npt.NDArray[np.float32] | None,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    """S_theta(s_{t+1}) per row and whether it exists (alive next, terminal, or bootstrapped)."""
    nxt = np.zeros_like(safety)
    ok = np.zeros_like(alive)
    nxt[:-1], ok[:-1] = safety[1:], alive[1:]
    if bootstrap is not None:
        nxt[-1], ok[-1] = bootstrap, True
    nxt = np.where(terminals, absorbing, nxt)
    ok = alive & (ok | terminals)
    return nxt.astype(np.float32), ok


def _as_t(x: npt.NDArray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float32))


def _episode_rows(ep: EpisodeData, cfg: TrainConfig) -> dict[str, npt.NDArray]:
    """One episode's rows of a :class:`Batch`: its inputs, GAE of the reward, safety-to-go
    and the CBF signal (C2), each (T, N, ...)."""
    ep.validate()
    terminals = _episode_terminals(ep)
    alive = np.asarray(ep.alive, dtype=bool)
    status = np.asarray(ep.status)
    boot_v = ep.extra.get("bootstrap_values")
    boot_s = ep.extra.get("bootstrap_safety")
    term_t, alive_t = torch.from_numpy(terminals), torch.from_numpy(alive)
    rew = losses.gae(
        _as_t(ep.rewards) * cfg.reward_scale, _as_t(ep.values), term_t, alive_t, cfg.gamma,
        cfg.gae_lambda, None if boot_v is None else _as_t(boot_v),
    )
    absorbing = terminal_safety(status)
    signal = losses.safety_signal(
        _as_t(ep.p_tot), _as_t(ep.credit), cfg.gamma, cfg.credit_sign_value, cfg.credit_coef
    )
    saf = losses.safety_to_go(
        signal, _as_t(ep.safety), term_t, alive_t, cfg.gamma, cfg.gae_lambda,
        torch.from_numpy(absorbing), None if boot_s is None else _as_t(boot_s),
    )
    safety = np.asarray(ep.safety, dtype=np.float32)
    h_next, cbf_ok = _next_safety(
        safety, alive, terminals, absorbing,
        None if boot_s is None else np.asarray(boot_s, np.float32),
    )
    cbf = losses.cbf_signal(
        torch.from_numpy(safety), torch.from_numpy(h_next), cfg.dt_s, cfg.omega, cfg.eps_safe,
    )
    valid = rew.valid & saf.valid
    idx, mask = neighbour_slots(np.asarray(ep.positions), alive, cfg.model.max_neighbours)
    # Rows of done vehicles get a harmless interior action: the Beta log-density of the
    # stored zeros is -inf, whose gradient would be NaN even when masked out.
    actions = np.where(alive[..., None], np.asarray(ep.raw_actions, np.float32), 0.5)
    return {
        "images": np.asarray(ep.images, dtype=np.uint8),
        "numeric": np.asarray(ep.numeric, dtype=np.float32),
        "neigh_idx": idx,
        "neigh_mask": mask,
        "actions": actions.astype(np.float32),
        "logprobs": np.where(alive, np.asarray(ep.log_probs, np.float32), 0.0),
        "values": np.asarray(ep.values, dtype=np.float32),
        "safety": safety,
        "advantages": rew.advantages.numpy(),
        "returns": rew.returns.numpy(),
        "safety_advantages": saf.advantages.numpy(),
        "safety_returns": saf.returns.numpy(),
        "cbf": cbf.numpy(),
        "cbf_valid": cbf_ok & valid.numpy(),
        "valid": valid.numpy(),
    }


def build_batch(episodes: list[EpisodeData], cfg: TrainConfig) -> Batch:
    """Turn episodes into one frame-major :class:`Batch` with GAE, safety-to-go and C2.

    Uses the recorded (behaviour) values and safety for the targets, as CleanRL does. For a
    truncated end the collector stores ``extra["bootstrap_values"]`` / ``["bootstrap_safety"]``
    (N,) for the state after the last row; without them (a live bag) the last row is
    bootstrap-only. Rewards are scaled by ``cfg.reward_scale``; the safety signal is
    :func:`losses.safety_signal` of the post-action risk and credit (``EpisodeData.p_tot``
    and ``credit`` of row t belong to s_{t+1}).
    """
    if not episodes:
        raise DataError("build_batch: no episodes given; collect or load some experience first")
    num_agents = {ep.num_agents for ep in episodes}
    if len(num_agents) != 1:
        raise DataError(f"build_batch: episodes mix agent counts {sorted(num_agents)}")
    parts: dict[str, list[npt.NDArray]] = {}
    ep_returns: list[float] = []
    ep_success: list[float] = []
    ep_risk: list[float] = []
    with_adv = all(ep.adv_images is not None for ep in episodes)
    for ep in episodes:
        rows = _episode_rows(ep, cfg)
        if with_adv:
            assert ep.adv_images is not None
            stored = ep.extra.get("adv_mask")
            rows["adv_images"] = np.asarray(ep.adv_images, np.uint8)
            rows["adv_mask"] = (np.ones(ep.num_ticks, bool) if stored is None
                                else np.asarray(stored, bool))
        for name, value in rows.items():
            parts.setdefault(name, []).append(value)
        alive, status = np.asarray(ep.alive, dtype=bool), np.asarray(ep.status)
        ep_returns.append(float(np.sum(np.asarray(ep.rewards)[alive])))
        ep_success.append(float(np.mean(np.any(status == Status.GOAL, axis=0))))
        ep_risk.append(float(np.mean(np.asarray(ep.p_tot)[alive])) if alive.any() else 0.0)
    cat = {name: np.concatenate(arrs, axis=0) for name, arrs in parts.items()}
    images = cat.pop("images")
    adv_images = cat.pop("adv_images", None)
    adv_mask = cat.pop("adv_mask", None)
    tensors = {name: torch.from_numpy(arr) for name, arr in cat.items()}
    return Batch(
        images=images, episode_returns=ep_returns, episode_success=ep_success,
        episode_risk=ep_risk, adv_images=adv_images,
        adv_mask=None if adv_mask is None else torch.from_numpy(adv_mask), **tensors,
    )


def ppo_update(
    model: UniversalPolicy,
    optimizer: torch.optim.Optimizer,
    batch: Batch,
    cfg: TrainConfig,
    multipliers: Multipliers,
    generator: torch.Generator,
    world: Dist = SINGLE,
    attack_eps: float | None = None,
) -> dict[str, float]:
    """Run ``update_epochs`` of minibatch PPO on ``batch``; return the iteration's statistics.

    ``attack_eps`` is the budget of the training attacks (R-CCMARL's fresh s_A, ERNIE's
    perturbation) this iteration; None = ``cfg.attack_eps`` (see ``cfg.train_attack_eps``).

    Each minibatch step (:func:`_minibatch_step`) sums the critic losses, the clipped
    surrogate and the method's own terms (:mod:`trainer.learning.methods`); ``multipliers``
    are updated in place by dual ascent for R-CCMARL after every step (eq. 34, then 35).
    ``generator`` drives the minibatch shuffle and the attacks' random starts, so a seeded run
    is reproducible. With ``cfg.target_kl``, the whole update (this epoch and every later one)
    stops before the first minibatch step whose approx-KL to the behaviour policy exceeds 1.5x
    the target.

    With ``world`` of several ranks (:mod:`trainer.learning.distributed`) each rank holds its own
    ``batch``: every epoch splits it into exactly ``num_minibatches`` parts, the advantage
    normalisation uses the statistics of all ranks' minibatch, each rank's loss is weighted by
    its share of the valid samples and the gradients are summed, so one step equals the step
    on the union of the ranks' minibatches; the KL stop and the constraint values of the dual
    ascent are reduced the same way, so every rank takes the same steps and multipliers.
    """
    spec = get_method(cfg.method)
    eps = cfg.attack_eps if attack_eps is None else float(attack_eps)
    model.train()
    start_time = time.perf_counter()
    num_frames = batch.num_frames
    if world.active and num_frames < cfg.num_minibatches:
        raise DataError(
            f"rank {world.rank} has {num_frames} ticks of experience, fewer than the "
            f"{cfg.num_minibatches} minibatches every rank must step through; collect more"
        )
    if (spec.constraints and cfg.train_attack_source == "stored"
            and (batch.adv_images is None or batch.adv_mask is None)):
        raise DataError(
            "train_attack_source 'stored' needs the collector's adversarial frames in every "
            "episode (bags recorded without them cannot train it); use 'fresh'")
    log = StatLog()
    steps = pushed = 0
    stopped_early = 0.0
    for _epoch in range(cfg.update_epochs):
        for inds in _minibatch_indices(torch.randperm(num_frames, generator=generator),
                                       cfg.num_minibatches, world):
            mb = Minibatch.of(batch, inds)
            if not world.active and not bool(mb.valid.any()):
                continue
            if not _minibatch_step(model, optimizer, mb, cfg, spec, multipliers, generator,
                                   world, eps, log):
                stopped_early = 1.0
                break
            steps += 1
            pushed += int(mb.valid.sum())
        if stopped_early:
            break
    stats = log.means()
    valid = batch.valid
    stats["explained_variance"] = losses.explained_variance(
        batch.values[valid], batch.returns[valid]
    )
    if spec.risk:
        stats["safety_explained_variance"] = losses.explained_variance(
            batch.safety[valid], batch.safety_returns[valid]
        )
    if spec.constraints:
        stats["alpha"] = multipliers.alpha
        stats["beta"] = multipliers.beta
    stats["critic_only"] = 0.0
    stats["kl_stop"] = stopped_early
    stats["samples"] = float(batch.num_samples)
    stats["minibatch_steps"] = float(steps)
    if spec.constraints or spec.ernie:
        stats["train_eps"] = eps
    elapsed = time.perf_counter() - start_time
    stats["update_time_s"] = elapsed
    # Samples pushed through the network (one optimiser step each) per second.
    stats["update_samples_per_s"] = pushed / max(elapsed, 1e-9)
    return stats


def _minibatch_indices(order: torch.Tensor, parts: int, world: Dist) -> list[torch.Tensor]:
    """One epoch's minibatches of ticks from a shuffled ``order``: ``parts`` of them on several
    ranks (every rank steps the same number of times), else chunks of ``ceil(M / parts)``."""
    if world.active:
        return list(torch.tensor_split(order, parts))
    size = max(1, -(-order.numel() // parts))
    return [order[start : start + size] for start in range(0, order.numel(), size)]


def _minibatch_step(
    model: UniversalPolicy, optimizer: torch.optim.Optimizer, mb: Minibatch, cfg: TrainConfig,
    spec: MethodSpec, multipliers: Multipliers, generator: torch.Generator, world: Dist,
    eps: float, log: StatLog,
) -> bool:
    """One minibatch step: losses, gradient step, dual ascent; False at the KL stop (no step)."""
    n_local = float(mb.valid.sum())  # this rank's share of the step's valid samples
    share = n_local / max(world.sum_float(n_local), 1.0) if world.active else 1.0
    out, _ = forward_frames(model, mb.images, mb.numeric, mb.neigh_idx, mb.neigh_mask)
    loss = _critic_loss(out, mb, cfg, spec.risk, log)
    step = Step(model, cfg, mb, out, multipliers, generator, world, eps, log)
    dist = out.distribution()
    newlogprob = dist.log_prob(mb.actions)
    entropy_loss = losses.entropy_mean(dist.entropy(), mb.valid)
    adv = mb.advantages
    if spec.risk:
        # Eq. 14 as a raw sum: with rewards x reward_scale both are on the scale of one
        # episode outcome (a collision: about -1 in each); normalised together.
        adv = losses.risk_advantage(adv, mb.safety_advantages, cfg.risk_coef)
    adv = world.normalise(adv, mb.valid)
    c2_value = 0.0
    if spec.constraints:
        adv, c2_value = c2_advantage(step, adv)
    pg = losses.ppo_clip_loss(newlogprob, mb.logprobs, adv, cfg.clip_coef, mb.valid)
    if cfg.target_kl is not None and (world.mean_float(float(pg.approx_kl), n_local)
                                      > 1.5 * cfg.target_kl):
        log("approx_kl", pg.approx_kl)
        return False
    loss = loss + pg.loss - cfg.ent_coef * entropy_loss
    log("policy_loss", pg.loss)
    log("entropy", entropy_loss)
    log("approx_kl", pg.approx_kl)
    log("clip_fraction", pg.clip_fraction)
    c_pi_value: float | None = 0.0
    if spec.constraints:
        term, c_pi_value = perturbation_term(step)
        if term is not None:
            loss = loss + term
    if spec.ernie:
        loss = loss + ernie_term(step)
    optimizer.zero_grad()
    if world.active:
        (loss * share).backward()
        world.sum_grads_(list(model.parameters()))
    else:
        loss.backward()
    grad_norm = nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
    optimizer.step()
    if spec.constraints:
        # Eq. 35 with the policy frozen at this minibatch's step: projected ascent.
        if c_pi_value is not None:
            multipliers.alpha = losses.dual_ascent(
                multipliers.alpha, c_pi_value, cfg.lagrange_lr, cfg.multiplier_max)
        multipliers.beta = losses.dual_ascent(
            multipliers.beta, c2_value, cfg.lagrange_lr, cfg.multiplier_max)
    log("loss", loss)
    log("grad_norm", grad_norm)
    return True


def _critic_loss(out: PolicyOutput, mb: Minibatch, cfg: TrainConfig, risk: bool,
                 log: StatLog) -> torch.Tensor:
    """The value loss, and with ``risk`` the safety network's MSE (eq. 13), weighted."""
    v_loss = losses.value_loss(
        out.value, mb.returns, mb.valid, mb.values if cfg.clip_vloss else None,
        cfg.clip_coef if cfg.clip_vloss else None,
    )
    loss = cfg.vf_coef * v_loss
    if risk:
        s_loss = losses.safety_loss(out.safety, mb.safety_returns, mb.valid)
        loss = loss + cfg.safety_coef * s_loss
        log("safety_loss", s_loss)
    log("value_loss", v_loss)
    return loss


def fit_critic(
    model: UniversalPolicy, batch: Batch, cfg: TrainConfig, generator: torch.Generator,
    world: Dist = SINGLE,
) -> dict[str, float]:
    """Fit the critic (and safety) heads alone on ``batch``: the warm-up of a fine-tuning run.

    A behaviour clone's actor drives well but its critic and safety heads are untrained; if
    the actor moved on their advantages at once it would walk away from the clone. Here the
    trunk (encoder, neighbour layers, both attention modules) runs once over the batch without
    gradients, and the two heads are fitted on those fixed features for
    ``cfg.critic_warmup_epochs`` epochs with their own Adam at ``cfg.critic_warmup_lr``: the
    actor's output cannot change, and it costs one forward pass plus small MLP steps. Several
    ranks step together as in :func:`ppo_update` (same number of minibatches, gradients
    weighted by each rank's share and summed).
    """
    spec = get_method(cfg.method)
    start_time = time.perf_counter()
    was_training = model.training
    model.eval()
    feats: list[torch.Tensor] = []
    with torch.no_grad():
        m_chunk = 64
        for start in range(0, batch.num_frames, m_chunk):
            sl = slice(start, start + m_chunk)
            m = batch.neigh_idx[sl].shape[0]
            own = model.encode(frames_to_tensor(batch.images[sl]),
                               batch.numeric[sl].reshape(-1, batch.numeric.shape[-1]))
            f = own.view(m, -1, own.shape[-1])
            k = batch.neigh_idx.shape[-1]
            neigh = f[torch.arange(m)[:, None, None], batch.neigh_idx[sl]]
            ctx = model.neighbour_context(neigh.reshape(-1, k, own.shape[-1]),
                                          batch.neigh_mask[sl].reshape(-1, k))
            feats.append(model.enhanced_features(own, ctx))
    model.train(was_training)
    enhanced = torch.cat(feats)
    valid = batch.valid.reshape(-1)
    rows = torch.nonzero(valid).squeeze(1)
    returns = batch.returns.reshape(-1)
    safety_returns = batch.safety_returns.reshape(-1)
    heads: list[nn.Module] = [model.critic]
    if spec.risk:
        heads.append(model.safety_net)
    params = [p for h in heads for p in h.parameters()]
    optimizer = torch.optim.Adam(params, lr=cfg.critic_warmup_lr, eps=cfg.adam_eps)
    mb_size = max(1, -(-rows.numel() // cfg.num_minibatches))
    v_loss = s_loss = torch.zeros(())
    for _ in range(cfg.critic_warmup_epochs):
        order = rows[torch.randperm(rows.numel(), generator=generator)]
        if world.active:
            chunks = list(torch.tensor_split(order, cfg.num_minibatches))
        else:
            chunks = [order[start : start + mb_size] for start in range(0, order.numel(), mb_size)]
        for mb in chunks:
            x = enhanced[mb]
            v_loss = losses.value_loss(model.critic(x).squeeze(-1), returns[mb])
            loss = cfg.vf_coef * v_loss
            if spec.risk:
                s_loss = losses.safety_loss(model.safety_net(x).squeeze(-1), safety_returns[mb])
                loss = loss + cfg.safety_coef * s_loss
            optimizer.zero_grad()
            if world.active:
                n_local = float(mb.numel())
                share = n_local / max(world.sum_float(n_local), 1.0)
                # an empty part still joins the sum (its mean loss is NaN-free as 0 * 0)
                (torch.nan_to_num(loss) * share).backward()
                world.sum_grads_(params)
            else:
                loss.backward()
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            optimizer.step()
    with torch.no_grad():
        v_pred = model.critic(enhanced[rows]).squeeze(-1)
    stats = {
        "value_loss": float(v_loss.detach()),
        "explained_variance": losses.explained_variance(batch.values[batch.valid],
                                                        batch.returns[batch.valid]),
        "warmup_explained_variance": losses.explained_variance(v_pred, returns[rows]),
        "critic_only": 1.0,
        "samples": float(batch.num_samples),
        "update_time_s": time.perf_counter() - start_time,
    }
    if spec.risk:
        stats["safety_loss"] = float(s_loss.detach())
    return stats
