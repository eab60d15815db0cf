"""One MAPPO-style PPO update of the universal shared policy, for every method.

Reads top to bottom like CleanRL's ``ppo_continuous_action.py``: build the batch
(:func:`build_batch`: GAE, safety-to-go, neighbour slots), then :func:`ppo_update`: epochs over
shuffled minibatches, recompute log-probs / values / safety with the current network, the
clipped objective, value loss, entropy bonus, the method's extra terms
(:mod:`trainer.methods`), grad-norm clip, and for R-CCMARL the dual ascent of alpha and beta
after every policy step (eq. 34 then eq. 35, alternating).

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

from agent_node.model import PolicyOutput, UniversalPolicy, images_to_tensor
from trainer import losses
from trainer.config import TrainConfig
from trainer.errors import DataError
from trainer.methods import MethodSpec, ernie_regulariser, get_method
from trainer.schema import EpisodeData

__all__ = [
    "Batch",
    "Multipliers",
    "STATUS_TIME_LIMIT",
    "build_batch",
    "forward_frames",
    "neighbour_slots",
    "ppo_update",
]

_LOG = logging.getLogger(__name__)

#: VehicleState.STATUS_TIME_LIMIT: a time-limit end is a truncation, not a terminal state.
STATUS_TIME_LIMIT = 5


@dataclass
class Multipliers:
    """The Lagrange multipliers of R-CCMARL (eq. 28), kept >= 0 by :func:`losses.dual_ascent`."""

    alpha: float
    beta: float


@dataclass
class Batch:
    """The experience of one iteration, frame-major: ``M`` ticks x ``N`` agents.

    Images stay uint8 (a 5000-sample float batch would be 4x larger); minibatches convert.
    """

    images: npt.NDArray[np.uint8]  # (M, N, 80, 160, 3)
    adv_images: npt.NDArray[np.uint8] | None  # (M, N, 80, 160, 3) or None
    adv_valid: torch.Tensor  # (M,) bool, an adversarial frame was generated for this tick
    numeric: torch.Tensor  # (M, N, 5)
    neigh_idx: torch.Tensor  # (M, N, K) long, agent index of each neighbour slot
    neigh_mask: torch.Tensor  # (M, N, K) bool
    next_frame: torch.Tensor  # (M,) long, frame index of tick t+1 of the same episode, or -1
    next_alive: torch.Tensor  # (M, N) bool, the same vehicle acts at t+1 (CBF pairs)
    actions: torch.Tensor  # (M, N, 2) raw actions in [0, 1]
    logprobs: torch.Tensor  # (M, N) behaviour log-probs
    values: torch.Tensor  # (M, N)
    safety: torch.Tensor  # (M, N)
    advantages: torch.Tensor  # (M, N) reward GAE
    returns: torch.Tensor  # (M, N)
    safety_advantages: torch.Tensor  # (M, N) S_t - S_theta
    safety_returns: torch.Tensor  # (M, N) S_t (eq. 12)
    credit: torch.Tensor  # (M, N) recorded eq. 15
    valid: torch.Tensor  # (M, N) bool: counts in the losses
    episode_returns: list[float] = field(default_factory=list)  # team return per episode
    episode_success: list[float] = field(default_factory=list)  # share of agents at the goal

    @property
    def num_frames(self) -> int:
        """Number of ticks ``M`` in the batch."""
        return int(self.images.shape[0])

    @property
    def num_samples(self) -> int:
        """Number of valid agent-ticks."""
        return int(self.valid.sum())


def neighbour_slots(
    positions: npt.NDArray[np.floating], alive: npt.NDArray[np.bool_], max_neighbours: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Batched :func:`agent_node.model.order_neighbours`: slots nearest first, done masked.

    ``positions (M, N, 2)``, ``alive (M, N)`` -> ``idx (M, N, K)``, ``mask (M, N, K)``. Agent
    ``n``'s slots hold the other alive agents of the same tick sorted by distance (a stable
    sort, so ties keep vehicle order as ``order_neighbours`` does); missing slots are masked.
    """
    m, n = alive.shape
    pos = positions.astype(np.float64)
    dist = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)  # (M, N, N)
    dist = np.where(alive[:, None, :], dist, np.inf)
    dist[:, np.arange(n), np.arange(n)] = np.inf
    order = np.argsort(dist, axis=-1, kind="stable")
    k_have = min(max_neighbours, max(n - 1, 0))
    idx = np.zeros((m, n, max_neighbours), dtype=np.int64)
    mask = np.zeros((m, n, max_neighbours), dtype=np.bool_)
    if k_have > 0:
        idx[:, :, :k_have] = order[:, :, :k_have]
        mask[:, :, :k_have] = np.isfinite(np.take_along_axis(dist, order[:, :, :k_have], -1))
    return idx, mask


def forward_frames(
    model: UniversalPolicy,
    images: torch.Tensor,
    numeric: torch.Tensor,
    neigh_idx: torch.Tensor,
    neigh_mask: torch.Tensor,
    detach_neighbours: bool = False,
) -> tuple[PolicyOutput, torch.Tensor]:
    """Policy outputs of all agents of ``m`` frames: encode every image, then the heads.

    ``images (m*N, 3, H, W)`` float, ``numeric (m*N, 5)``, ``neigh_idx / neigh_mask (m, N, K)``.
    Each agent's neighbour slots are gathered from the same frame's freshly encoded features.
    Returns the flattened ``PolicyOutput`` (m*N) and the features ``(m, N, F)``.
    """
    m, n, k = neigh_idx.shape
    feats = model.encode(images, numeric).view(m, n, -1)
    neigh = feats[torch.arange(m)[:, None, None], neigh_idx]  # (m, N, K, F)
    if detach_neighbours:
        neigh = neigh.detach()
    out = model.heads(
        feats.reshape(m * n, -1), neigh.reshape(m * n, k, -1), neigh_mask.reshape(m * n, k)
    )
    return out, feats


def _episode_terminals(ep: EpisodeData) -> npt.NDArray[np.bool_]:
    """Real terminal transitions: done, except by the time limit (a truncation)."""
    return np.asarray(ep.dones, dtype=bool) & (np.asarray(ep.status) != STATUS_TIME_LIMIT)


def build_batch(episodes: list[EpisodeData], cfg: TrainConfig, spec: MethodSpec) -> Batch:
    """Turn episodes into one frame-major :class:`Batch` with GAE and safety-to-go targets.

    Uses the recorded (behaviour) values and safety for the targets, as CleanRL does. For a
    truncated end the collector stores ``extra["bootstrap_values"]`` / ``["bootstrap_safety"]``
    (N,) for the state after the last row; without them (a live bag) the last row is
    bootstrap-only. Raises :class:`DataError` when the method needs adversarial images and an
    episode has none.
    """
    if not episodes:
        raise DataError("build_batch: no episodes given; collect or load some experience first")
    num_agents = {ep.num_agents for ep in episodes}
    if len(num_agents) != 1:
        raise DataError(f"build_batch: episodes mix agent counts {sorted(num_agents)}")
    k_slots = cfg.model.max_neighbours
    parts: dict[str, list[npt.NDArray]] = {}
    adv_parts: list[npt.NDArray[np.uint8]] = []
    offset = 0
    ep_returns: list[float] = []
    ep_success: list[float] = []
    for ep in episodes:
        ep.validate()
        t_len = ep.num_ticks
        if spec.needs_adv_images and ep.adv_images is None:
            raise DataError(
                f"method {spec.name!r} needs adversarial images beside the clean ones, but "
                f"episode {ep.episode} ({ep.source or 'unknown source'}) has none; collect "
                "with the in-process collector (it generates them) or record the attacker's "
                "camera/image_adversarial topic"
            )
        terminals = _episode_terminals(ep)
        alive = np.asarray(ep.alive, dtype=bool)

        def as_t(x: npt.NDArray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x, dtype=np.float32))

        boot_v = ep.extra.get("bootstrap_values")
        boot_s = ep.extra.get("bootstrap_safety")
        rew = losses.gae(
            as_t(ep.rewards), as_t(ep.values), torch.from_numpy(terminals),
            torch.from_numpy(alive), cfg.gamma, cfg.gae_lambda,
            None if boot_v is None else as_t(boot_v),
        )
        saf = losses.safety_to_go(
            as_t(ep.p_tot), as_t(ep.safety), torch.from_numpy(terminals),
            torch.from_numpy(alive), cfg.gamma, cfg.gae_lambda,
            None if boot_s is None else as_t(boot_s),
        )
        valid = rew.valid & saf.valid
        idx, mask = neighbour_slots(np.asarray(ep.positions), alive, k_slots)
        next_frame = np.where(np.arange(t_len) + 1 < t_len, offset + np.arange(t_len) + 1, -1)
        next_alive = np.zeros_like(alive)
        next_alive[:-1] = alive[1:]
        adv_valid = np.zeros(t_len, dtype=bool)
        if ep.adv_images is not None:
            adv_valid = np.asarray(ep.extra.get("adv_mask", np.ones(t_len, bool)), dtype=bool)
            adv_parts.append(np.asarray(ep.adv_images, dtype=np.uint8))
        elif adv_parts:
            adv_parts.append(np.asarray(ep.images, dtype=np.uint8))  # masked out by adv_valid
        for name, value in (
            ("images", np.asarray(ep.images, dtype=np.uint8)),
            ("numeric", np.asarray(ep.numeric, dtype=np.float32)),
            ("neigh_idx", idx),
            ("neigh_mask", mask),
            ("next_frame", next_frame.astype(np.int64)),
            ("next_alive", next_alive),
            ("adv_valid", adv_valid),
            ("actions", np.asarray(ep.raw_actions, dtype=np.float32)),
            ("logprobs", np.asarray(ep.log_probs, dtype=np.float32)),
            ("values", np.asarray(ep.values, dtype=np.float32)),
            ("safety", np.asarray(ep.safety, dtype=np.float32)),
            ("advantages", rew.advantages.numpy()),
            ("returns", rew.returns.numpy()),
            ("safety_advantages", saf.advantages.numpy()),
            ("safety_returns", saf.returns.numpy()),
            ("credit", np.asarray(ep.credit, dtype=np.float32)),
            ("valid", valid.numpy()),
        ):
            parts.setdefault(name, []).append(value)
        offset += t_len
        ep_returns.append(float(np.sum(np.asarray(ep.rewards)[alive])))
        ep_success.append(float(np.mean(np.any(np.asarray(ep.status) == 1, axis=0))))
    if adv_parts and len(adv_parts) != len(episodes):
        # Episodes before the first one with adversarial images: pad with clean (masked).
        missing = len(episodes) - len(adv_parts)
        adv_parts = [np.asarray(ep.images, np.uint8) for ep in episodes[:missing]] + adv_parts
    cat = {name: np.concatenate(arrs, axis=0) for name, arrs in parts.items()}
    images = cat.pop("images")
    tensors = {name: torch.from_numpy(arr) for name, arr in cat.items()}
    return Batch(
        images=images,
        adv_images=np.concatenate(adv_parts, axis=0) if adv_parts else None,
        episode_returns=ep_returns,
        episode_success=ep_success,
        **tensors,
    )


def _frames_to_tensor(images: npt.NDArray[np.uint8]) -> torch.Tensor:
    """uint8 ``(m, N, H, W, 3)`` -> float ``(m*N, 3, H, W)`` in [0, 1]."""
    return images_to_tensor(images.reshape(-1, *images.shape[2:]))


def ppo_update(
    model: UniversalPolicy,
    optimizer: torch.optim.Optimizer,
    batch: Batch,
    cfg: TrainConfig,
    multipliers: Multipliers,
    generator: torch.Generator,
) -> dict[str, float]:
    """Run ``update_epochs`` of minibatch PPO on ``batch``; return the iteration's statistics.

    The loss terms follow ``cfg.method`` (see :mod:`trainer.methods`); ``multipliers`` are
    updated in place by dual ascent for R-CCMARL. ``generator`` drives the minibatch shuffle
    and ERNIE's random starts, so a seeded run is reproducible.
    """
    spec = get_method(cfg.method)
    if spec.needs_adv_images and batch.adv_images is None:
        raise DataError(f"method {spec.name!r} needs adversarial images; the batch has none")
    model.train()
    start_time = time.perf_counter()
    num_frames = batch.num_frames
    mb_frames = max(1, -(-num_frames // cfg.num_minibatches))
    sums: dict[str, float] = {}
    steps = 0
    epochs_run = 0

    def log(name: str, value: torch.Tensor | float) -> None:
        sums[name] = sums.get(name, 0.0) + float(
            value.detach() if isinstance(value, torch.Tensor) else value
        )

    for epoch in range(cfg.update_epochs):
        b_inds = torch.randperm(num_frames, generator=generator)
        epoch_kl: list[float] = []
        for start in range(0, num_frames, mb_frames):
            mb_inds = b_inds[start : start + mb_frames]
            mb_valid = batch.valid[mb_inds].reshape(-1)
            if not bool(mb_valid.any()):
                continue
            mb_np = mb_inds.numpy()
            mb_images = _frames_to_tensor(batch.images[mb_np])
            mb_numeric = batch.numeric[mb_inds].reshape(-1, batch.numeric.shape[-1]).clone()
            mb_idx, mb_mask = batch.neigh_idx[mb_inds], batch.neigh_mask[mb_inds]
            if spec.constraints:
                # The CBF needs grad_s h w.r.t. the clean state (image + numeric).
                mb_images.requires_grad_(True)
                mb_numeric.requires_grad_(True)
            out, feats = forward_frames(model, mb_images, mb_numeric, mb_idx, mb_mask)
            dist = out.distribution()
            newlogprob = dist.log_prob(batch.actions[mb_inds].reshape(-1, 2))
            entropy = dist.entropy()

            mb_advantages = batch.advantages[mb_inds].reshape(-1)
            if spec.risk:
                mb_advantages = losses.risk_advantage(
                    mb_advantages,
                    batch.safety_advantages[mb_inds].reshape(-1),
                    batch.credit[mb_inds].reshape(-1),
                    cfg.credit_sign_value,
                    cfg.credit_coef,
                )
            if cfg.norm_adv:
                sel = mb_advantages[mb_valid]
                std = sel.std(unbiased=False) if sel.numel() > 1 else torch.tensor(1.0)
                mb_advantages = (mb_advantages - sel.mean()) / (std + 1e-8)

            pg = losses.ppo_clip_loss(
                newlogprob, batch.logprobs[mb_inds].reshape(-1), mb_advantages,
                cfg.clip_coef, mb_valid,
            )
            v_loss = losses.value_loss(
                out.value, batch.returns[mb_inds].reshape(-1), mb_valid,
                batch.values[mb_inds].reshape(-1) if cfg.clip_vloss else None,
                cfg.clip_coef if cfg.clip_vloss else None,
            )
            entropy_loss = losses.entropy_mean(entropy, mb_valid)
            policy_loss = pg.loss
            loss_extra = torch.zeros(())

            if spec.risk:
                s_loss = losses.safety_loss(
                    out.safety, batch.safety_returns[mb_inds].reshape(-1), mb_valid
                )
                loss_extra = loss_extra + cfg.safety_coef * s_loss
                log("safety_loss", s_loss)

            c1_value = c2_value = None
            if spec.kl_regulariser or spec.constraints:
                assert batch.adv_images is not None
                mb_adv_ok = mb_valid & batch.adv_valid[mb_inds].repeat_interleave(
                    batch.valid.shape[1]
                )
                adv_x = _frames_to_tensor(batch.adv_images[mb_np])
                reg = torch.zeros(())
                if spec.kl_regulariser:
                    # Attacked state of every agent: own and neighbours' features from the
                    # adversarial images (Algorithm 1: all agents attacked, eq. 16-21).
                    out_adv, _ = forward_frames(model, adv_x, mb_numeric.detach(), mb_idx, mb_mask)
                    reg = losses.masked_mean(
                        losses.kl_regulariser(
                            out.alpha, out.beta, out_adv.alpha, out_adv.beta, cfg.reg_eps
                        ),
                        mb_adv_ok,
                    )
                    log("reg", reg)
                c1 = c2 = torch.zeros(())
                if spec.constraints:
                    c1 = losses.masked_mean(
                        losses.perturbation_constraint(
                            adv_x, mb_images.detach(), cfg.mu, cfg.c1_scale
                        ),
                        mb_adv_ok,
                    )
                    c2 = _cbf_term(model, batch, mb_inds, mb_images, mb_numeric, feats, cfg)
                    c1_value, c2_value = float(c1), float(c2.detach())
                    log("c1", c1_value)
                    log("c2", c2_value)
                policy_loss = losses.lagrangian_policy_loss(
                    pg.loss, cfg.reg_coef * reg, c1, c2, multipliers.alpha, multipliers.beta
                )

            if spec.ernie:
                m_frames = mb_idx.shape[0]

                def policy_fn(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                    o, _ = forward_frames(model, x, mb_numeric.detach(), mb_idx, mb_mask)
                    return o.alpha, o.beta

                ernie_all = ernie_regulariser(
                    policy_fn, mb_images.detach(), out.alpha, out.beta, cfg.ernie_eps,
                    cfg.ernie_steps, cfg.ernie_step_size, generator,
                )
                ernie_reg = losses.masked_mean(ernie_all, mb_valid)
                assert ernie_all.shape[0] == m_frames * mb_idx.shape[1]
                loss_extra = loss_extra + cfg.ernie_coef * ernie_reg
                log("ernie_reg", ernie_reg)

            loss = policy_loss - cfg.ent_coef * entropy_loss + cfg.vf_coef * v_loss + loss_extra

            optimizer.zero_grad()
            loss.backward()
            grad_norm = nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
            optimizer.step()

            if spec.constraints and c1_value is not None and c2_value is not None:
                # Eq. 35 with the policy frozen at this minibatch's step: projected ascent.
                lr_dual = cfg.lagrange_lr
                multipliers.alpha = losses.dual_ascent(multipliers.alpha, c1_value, lr_dual)
                multipliers.beta = losses.dual_ascent(multipliers.beta, c2_value, lr_dual)

            steps += 1
            epoch_kl.append(float(pg.approx_kl))
            log("policy_loss", pg.loss.detach())
            log("value_loss", v_loss.detach())
            log("entropy", entropy_loss.detach())
            log("approx_kl", pg.approx_kl)
            log("clip_fraction", pg.clip_fraction)
            log("loss", loss.detach())
            log("grad_norm", grad_norm)
        epochs_run += 1
        if cfg.target_kl is not None and epoch_kl and np.mean(epoch_kl) > cfg.target_kl:
            _LOG.info("epoch %d: approx-KL %.4f > target %.4f, stopping early",
                      epoch, float(np.mean(epoch_kl)), cfg.target_kl)
            break

    stats = {name: total / max(steps, 1) for name, total in sums.items()}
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
    stats["samples"] = float(batch.num_samples)
    stats["minibatch_steps"] = float(steps)
    elapsed = time.perf_counter() - start_time
    stats["update_time_s"] = elapsed
    # Samples pushed through the network per second, over all epochs run.
    stats["update_samples_per_s"] = batch.num_samples * epochs_run / max(elapsed, 1e-9)
    return stats


def _cbf_term(
    model: UniversalPolicy,
    batch: Batch,
    mb_inds: torch.Tensor,
    mb_images: torch.Tensor,
    mb_numeric: torch.Tensor,
    feats: torch.Tensor,
    cfg: TrainConfig,
) -> torch.Tensor:
    """Mean C2 (eq. 25) over the minibatch's agent-ticks whose next tick exists.

    ``h`` is the safety network on the clean state with the neighbours' features detached, so
    ``grad_s h`` of sample b is w.r.t. agent b's own image and numeric features only
    (``grad_{s^i} h``; the neighbours ``s^{-k}`` are given). The gradient keeps its graph
    (double backward), so C2 trains the safety network and the shared encoder.
    """
    m, n, k = batch.neigh_idx[mb_inds].shape
    neigh = feats.detach()[torch.arange(m)[:, None, None], batch.neigh_idx[mb_inds]]
    h = model.heads(
        feats.reshape(m * n, -1), neigh.reshape(m * n, k, -1),
        batch.neigh_mask[mb_inds].reshape(m * n, k),
    ).safety
    grads = losses.state_gradient(h, (mb_images, mb_numeric), create_graph=True)
    nxt = batch.next_frame[mb_inds]
    has_next = nxt >= 0
    safe_next = torch.where(has_next, nxt, mb_inds)  # placeholder rows are masked below
    next_images = _frames_to_tensor(batch.images[safe_next.numpy()])
    next_numeric = batch.numeric[safe_next].reshape(m * n, -1)
    c2_all = losses.cbf_constraint(
        h, grads, (mb_images.detach(), mb_numeric.detach()), (next_images, next_numeric),
        cfg.dt_s, cfg.omega, cfg.eps_safe,
    )
    pair_ok = (
        batch.valid[mb_inds] & batch.next_alive[mb_inds] & has_next[:, None]
    ).reshape(-1)
    return losses.masked_mean(c2_all, pair_ok)
