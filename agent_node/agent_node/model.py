"""The universal policy model of R-CCMARL, one module for the agent, the attacker and the trainer.

Paper (Figure 3 and the text after Algorithm 1): every agent runs the same network. A CNN
encoder turns the 160x80 RGB camera image into visual features, which are concatenated with
the 5 numeric features into the agent's *high-level features* (shared with the neighbours).
The neighbours' high-level features are concatenated and passed through two fully-connected
layers into a fused neighbour feature of the same shape. Attention module 1 maps it to
``gamma1 * A`` (no residual sum, ``gamma1`` zero-initialised); the own features are
concatenated with it and go through attention module 2 (with residual, ``x + gamma2 * A``).
Three heads follow: the actor (a Beta distribution over the raw actions in [0, 1]^2), the
critic (value) and the safety network (safety-to-go estimate, eq. 12-13).

Shapes (B = batch, F = ``feature_dim``, K = ``max_neighbours``)::

    images  (B, 3, 80, 160) float in [0, 1]   numeric (B, 5) raw physical units
    encode(images, numeric)            -> (B, F)
    heads(own (B, F), neigh (B, K, F), mask (B, K) bool) -> PolicyOutput
    PolicyOutput.alpha, .beta (B, 2) > 1, .value (B,), .safety (B,)

Every choice the paper leaves open is listed in ``docs/model.md``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as nnf
from torch import nn

from agent_node.errors import ModelError
from rccmarl_common import contract as wire

__all__ = [
    "NUMERIC_FEATURES",
    "ModelConfig",
    "PolicyOutput",
    "TokenSelfAttention",
    "UniversalPolicy",
    "images_to_tensor",
    "order_neighbours",
    "raw_to_command",
    "command_to_raw",
]

_LOG = logging.getLogger(__name__)

#: The paper's 5 numeric features, in the order used everywhere (docs/architecture.md).
NUMERIC_FEATURES: tuple[str, ...] = (
    "throttle",
    "velocity_mps",
    "steer",
    "center_offset_m",
    "heading_error_rad",
)


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of :class:`UniversalPolicy`; stored in every checkpoint.

    Fields:
        image_height_px, image_width_px: camera image size (paper: 160x80, width x height).
        num_numeric: number of numeric features (the paper's 5, see ``NUMERIC_FEATURES``).
        feature_dim: F, length of the high-level feature vector shared with neighbours.
        max_neighbours: K, neighbour slots (3 agents per scenario -> 2 neighbours).
        conv_channels: output channels of the strided 3x3/5x5 convolutions (stride 2 each).
        cnn_hidden: width of the FC layer after the flattened conv output.
        neighbour_hidden: width of the first of the two neighbour FC layers.
        attention_token_dim: the feature vector is viewed as tokens of this width for the
            attention modules (F / token_dim tokens in module 1, 2F / token_dim in module 2).
        head_hidden: width of the hidden layer of each of the three heads.
        numeric_offset, numeric_scale: fixed normalisation ``(x - offset) / scale`` applied
            inside the model, so callers feed raw physical features.
        numeric_clip: normalised numeric features are clipped to +-this; it keeps the outputs
            finite for absurd inputs (a corrupted state message), far outside normal ranges.
        beta_min_concentration: alpha, beta = this + softplus(.); 1 keeps the Beta unimodal.
    """

    image_height_px: int = 80
    image_width_px: int = 160
    num_numeric: int = 5
    feature_dim: int = 64
    max_neighbours: int = 2
    conv_channels: tuple[int, ...] = (16, 32, 32, 32)
    cnn_hidden: int = 128
    neighbour_hidden: int = 128
    attention_token_dim: int = 8
    head_hidden: int = 64
    # throttle [0,1] -> [-1,1]; speed / 10 m/s; steer as is; offset / 2 m; heading / pi.
    numeric_offset: tuple[float, ...] = (0.5, 0.0, 0.0, 0.0, 0.0)
    numeric_scale: tuple[float, ...] = (0.5, 10.0, 1.0, 2.0, math.pi)
    numeric_clip: float = 10.0
    beta_min_concentration: float = 1.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ModelError` naming the first invalid field."""
        for name in (
            "image_height_px",
            "image_width_px",
            "num_numeric",
            "feature_dim",
            "max_neighbours",
            "cnn_hidden",
            "neighbour_hidden",
            "attention_token_dim",
            "head_hidden",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ModelError(f"ModelConfig.{name} must be a positive int, got {value!r}")
        if not self.conv_channels or any(
            not isinstance(c, int) or isinstance(c, bool) or c < 1 for c in self.conv_channels
        ):
            raise ModelError(
                f"ModelConfig.conv_channels must be a non-empty tuple of positive ints, "
                f"got {self.conv_channels!r}"
            )
        down = 2 ** len(self.conv_channels)
        if self.image_height_px < down or self.image_width_px < down:
            raise ModelError(
                f"ModelConfig: image {self.image_width_px}x{self.image_height_px} px is too "
                f"small for {len(self.conv_channels)} stride-2 convolutions; use fewer layers"
            )
        if self.feature_dim % self.attention_token_dim != 0:
            raise ModelError(
                f"ModelConfig.feature_dim ({self.feature_dim}) must be a multiple of "
                f"attention_token_dim ({self.attention_token_dim})"
            )
        for name in ("numeric_offset", "numeric_scale"):
            value = getattr(self, name)
            if len(value) != self.num_numeric or not all(math.isfinite(v) for v in value):
                raise ModelError(
                    f"ModelConfig.{name} must hold {self.num_numeric} finite floats "
                    f"(one per numeric feature), got {value!r}"
                )
        if any(s <= 0 for s in self.numeric_scale):
            raise ModelError(f"ModelConfig.numeric_scale must be > 0, got {self.numeric_scale}")
        if not (math.isfinite(self.numeric_clip) and self.numeric_clip > 0):
            raise ModelError(f"ModelConfig.numeric_clip must be > 0, got {self.numeric_clip}")
        if not (
            math.isfinite(self.beta_min_concentration) and self.beta_min_concentration >= 1.0
        ):
            raise ModelError(
                "ModelConfig.beta_min_concentration must be >= 1 (unimodal Beta), got "
                f"{self.beta_min_concentration}"
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of primitives (tuples as lists) for checkpoints and logs."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown or missing fields raise :class:`ModelError`."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        missing = sorted(names - set(data))
        if unknown or missing:
            raise ModelError(
                f"ModelConfig dict does not match this code: unknown fields {unknown}, "
                f"missing fields {missing}"
            )
        kwargs: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in data.items()
        }
        return cls(**kwargs)


@dataclass
class PolicyOutput:
    """Outputs of the three heads for a batch of B agents.

    ``alpha``, ``beta`` (B, 2): Beta concentrations over raw (steer, throttle) in [0, 1];
    both > 1 so every marginal is unimodal. ``value`` (B,): critic. ``safety`` (B,): safety
    network estimate of the safety-to-go (eq. 12-13).
    """

    alpha: torch.Tensor
    beta: torch.Tensor
    value: torch.Tensor
    safety: torch.Tensor

    def distribution(self) -> torch.distributions.Independent:
        """The policy: a product of two Beta distributions over raw actions (B, 2)."""
        return torch.distributions.Independent(torch.distributions.Beta(self.alpha, self.beta), 1)

    def mean(self) -> torch.Tensor:
        """Beta mean over raw actions (B, 2), the action used at inference (paper 3.5.2)."""
        return self.alpha / (self.alpha + self.beta)


def raw_to_command(raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Map raw actions ``(..., 2)`` in [0, 1] to ``(steer [-1, 1], throttle [0, 1])`` (the
    wire contract's mapping, :func:`rccmarl_common.contract.raw_to_command`)."""
    return wire.raw_to_command(raw[..., 0], raw[..., 1])


def command_to_raw(steer: torch.Tensor, throttle: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`raw_to_command`: ``(...,)`` commands -> raw ``(..., 2)``."""
    return torch.stack(wire.command_to_raw(steer, throttle), dim=-1)


def images_to_tensor(images: npt.NDArray[np.uint8]) -> torch.Tensor:
    """uint8 ``(H, W, 3)`` or ``(B, H, W, 3)`` RGB -> float32 ``(B, 3, H, W)`` in [0, 1].

    The result is a permuted view of a contiguous NHWC buffer, i.e. already in PyTorch's
    channels_last memory format, which the convolutions run fastest on (no copy).
    """
    arr = np.asarray(images)
    if arr.dtype != np.uint8:
        raise ModelError(f"images_to_tensor expects uint8 RGB, got dtype {arr.dtype}")
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ModelError(
            f"images_to_tensor expects shape (H, W, 3) or (B, H, W, 3), got {arr.shape}"
        )
    nhwc = torch.from_numpy(np.ascontiguousarray(arr)).to(torch.float32).div_(255.0)
    return nhwc.permute(0, 3, 1, 2)


def order_neighbours(
    own_xy: Sequence[float],
    neighbours: Sequence[tuple[Sequence[float], Any, bool]],
    config: ModelConfig | None = None,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    """Build the neighbour slots of one agent: nearest first, missing/done masked.

    Args:
        own_xy: the agent's position (x_m, y_m).
        neighbours: ``(xy, features, done)`` per neighbour heard from this tick; ``features``
            is array-like of length F. Done neighbours are dropped; so are neighbours with
            non-finite features (logged), so a slot is either real data or masked zeros.
        config: gives K and F (default :class:`ModelConfig`).

    Returns:
        ``(neigh (K, F) float32, mask (K,) bool)``; beyond K the farthest are dropped.
    """
    cfg = config if config is not None else ModelConfig()
    ox, oy = float(own_xy[0]), float(own_xy[1])
    live: list[tuple[float, npt.NDArray[np.float32]]] = []
    for index, (xy, feats, done) in enumerate(neighbours):
        if done:
            continue
        vec = np.asarray(feats, dtype=np.float32).reshape(-1)
        if vec.shape[0] != cfg.feature_dim:
            raise ModelError(
                f"neighbour {index} has {vec.shape[0]} features, the model expects "
                f"feature_dim={cfg.feature_dim} (another model's features?)"
            )
        if not np.all(np.isfinite(vec)):
            _LOG.warning("neighbour %d sent non-finite features; treating it as missing", index)
            continue
        dist = math.hypot(float(xy[0]) - ox, float(xy[1]) - oy)
        live.append((dist, vec))
    # Stable sort: equal distances keep the caller's order, so the result is deterministic.
    live.sort(key=lambda item: item[0])
    neigh = np.zeros((cfg.max_neighbours, cfg.feature_dim), dtype=np.float32)
    mask = np.zeros((cfg.max_neighbours,), dtype=np.bool_)
    for slot, (_, vec) in enumerate(live[: cfg.max_neighbours]):
        neigh[slot] = vec
        mask[slot] = True
    return neigh, mask


class TokenSelfAttention(nn.Module):
    """SAGAN-style self-attention on a feature vector viewed as tokens.

    The (B, D) vector is reshaped into L = D / d tokens of width d. As in SAGAN's 1x1
    convolutions, query, key and value are per-token linear maps; the attention map
    ``softmax(Q K^T / sqrt(d))`` (B, L, L) mixes the values, an output projection maps back to
    width d, and the result is scaled by a learnable ``gamma`` initialised to 0. With
    ``residual`` the module returns ``x + gamma * A`` (attention module 2), without it just
    ``gamma * A`` (attention module 1, whose summation the paper removes).
    """

    def __init__(self, dim: int, token_dim: int, *, residual: bool) -> None:
        super().__init__()
        if dim % token_dim != 0:
            raise ModelError(f"attention dim {dim} is not a multiple of token_dim {token_dim}")
        self.dim = dim
        self.token_dim = token_dim
        self.num_tokens = dim // token_dim
        self.residual = residual
        # One fused projection for q, k, v: a single matmul is cheaper on CPU than three.
        self.qkv = nn.Linear(token_dim, 3 * token_dim)
        self.out = nn.Linear(token_dim, token_dim)
        self.gamma = nn.Parameter(torch.zeros(1))

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        """The un-scaled attention output A(x), shape (B, D)."""
        tokens = x.reshape(x.shape[0], self.num_tokens, self.token_dim)
        q, k, v = self.qkv(tokens).chunk(3, dim=-1)
        weights = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(self.token_dim), dim=-1)
        return self.out(weights @ v).reshape(x.shape[0], self.dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scaled = self.gamma * self.attention(x)
        return x + scaled if self.residual else scaled


class UniversalPolicy(nn.Module):
    """The one shared policy: encoder, neighbour FC layers, attention modules 1-2, 3 heads."""

    # Buffers registered in __init__ (declared for type checkers).
    numeric_offset: torch.Tensor
    numeric_scale: torch.Tensor

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else ModelConfig()
        feat = cfg.feature_dim

        # Encoder: strided convs (stride 2 each) keep the spatial layout (lane position
        # matters for driving) and the cost low: the attacker runs 20 forward+backward passes
        # per frame on a 2-core CPU. The first conv is 5x5 for a wider receptive field.
        layers: list[nn.Module] = []
        in_ch = 3
        for i, out_ch in enumerate(cfg.conv_channels):
            kernel = 5 if i == 0 else 3
            layers += [nn.Conv2d(in_ch, out_ch, kernel, stride=2, padding=kernel // 2), nn.ReLU()]
            in_ch = out_ch
        self.conv = nn.Sequential(*layers)
        height, width = cfg.image_height_px, cfg.image_width_px
        for _ in cfg.conv_channels:
            height, width = (height + 1) // 2, (width + 1) // 2
        self.conv_out_shape = (in_ch, height, width)
        self.cnn_fc = nn.Linear(in_ch * height * width, cfg.cnn_hidden)
        # Projection of [visual features, normalised numeric] into the high-level features.
        # tanh bounds the shared features to (-1, 1): well scaled on the wire and a
        # neighbour's message can never blow up the receiver's activations.
        self.project = nn.Linear(cfg.cnn_hidden + cfg.num_numeric, feat)

        # Two FC layers on the concatenated neighbour slots plus the mask itself, so a
        # missing neighbour is explicit (mask 0, zero slot) instead of looking like data.
        k_slots = cfg.max_neighbours
        self.neigh_fc1 = nn.Linear(k_slots * feat + k_slots, cfg.neighbour_hidden)
        self.neigh_fc2 = nn.Linear(cfg.neighbour_hidden, feat)

        self.attention1 = TokenSelfAttention(feat, cfg.attention_token_dim, residual=False)
        self.attention2 = TokenSelfAttention(2 * feat, cfg.attention_token_dim, residual=True)

        def head(out_dim: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Linear(2 * feat, cfg.head_hidden),
                nn.Tanh(),
                nn.Linear(cfg.head_hidden, out_dim),
            )

        self.actor = head(4)
        self.critic = head(1)
        self.safety_net = head(1)

        # Not persistent: the constants come from the config, which the checkpoint stores.
        offset = torch.tensor(cfg.numeric_offset, dtype=torch.float32)
        scale = torch.tensor(cfg.numeric_scale, dtype=torch.float32)
        self.register_buffer("numeric_offset", offset, persistent=False)
        self.register_buffer("numeric_scale", scale, persistent=False)
        self._init_weights()
        # NHWC conv weights: ~15-30% faster convolutions on CPU (measured, docs/model.md) for
        # NCHW and NHWC inputs alike. Values, state_dict keys and checkpoint ids are unchanged.
        self.conv.to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    def _init_weights(self) -> None:
        """Orthogonal init as in CleanRL's PPO; small actor output -> near-uniform start."""
        for module in self.modules():
            if isinstance(module, (nn.Linear, nn.Conv2d)):
                nn.init.orthogonal_(module.weight, gain=math.sqrt(2.0))
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        actor_out = self.actor[-1]
        critic_out = self.critic[-1]
        safety_out = self.safety_net[-1]
        assert isinstance(actor_out, nn.Linear)
        assert isinstance(critic_out, nn.Linear) and isinstance(safety_out, nn.Linear)
        nn.init.orthogonal_(actor_out.weight, gain=0.01)
        nn.init.orthogonal_(critic_out.weight, gain=1.0)
        nn.init.orthogonal_(safety_out.weight, gain=1.0)
        # The attention modules' gammas stay at 0 (paper): decisions ignore neighbours at first.

    # ------------------------------------------------------------------ input checks
    def _check(self, name: str, tensor: torch.Tensor, shape: tuple[int | None, ...]) -> None:
        if not isinstance(tensor, torch.Tensor):
            raise ModelError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
        ok = tensor.dim() == len(shape) and all(
            want is None or got == want for got, want in zip(tensor.shape, shape)
        )
        if not ok:
            expected = "(" + ", ".join("B" if s is None else str(s) for s in shape) + ")"
            raise ModelError(f"{name} must have shape {expected}, got {tuple(tensor.shape)}")

    # ------------------------------------------------------------------ public API
    def normalise_numeric(self, numeric: torch.Tensor) -> torch.Tensor:
        """Raw physical numeric features (B, 5) -> normalised, clipped (B, 5)."""
        clip = self.config.numeric_clip
        return ((numeric - self.numeric_offset) / self.numeric_scale).clamp(-clip, clip)

    def encode(self, images: torch.Tensor, numeric: torch.Tensor) -> torch.Tensor:
        """High-level features (B, F) from images (B, 3, H, W) in [0, 1] and numeric (B, 5)."""
        cfg = self.config
        self._check("images", images, (None, 3, cfg.image_height_px, cfg.image_width_px))
        self._check("numeric", numeric, (images.shape[0], cfg.num_numeric))
        visual = self.conv(images).flatten(1)
        visual = nnf.relu(self.cnn_fc(visual))
        fused = torch.cat((visual, self.normalise_numeric(numeric)), dim=1)
        return torch.tanh(self.project(fused))

    def neighbour_context(self, neigh: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``gamma1 * A(fused neighbour feature)`` (B, F); masked slots are zeroed first."""
        cfg = self.config
        self._check("neigh", neigh, (None, cfg.max_neighbours, cfg.feature_dim))
        self._check("mask", mask, (neigh.shape[0], cfg.max_neighbours))
        if mask.dtype != torch.bool:
            raise ModelError(f"mask must be a bool tensor, got {mask.dtype}")
        maskf = mask.to(neigh.dtype)
        # where() rather than multiply: a NaN/inf in a masked slot must not leak (0 * inf = nan).
        slots = torch.where(mask.unsqueeze(-1), neigh, torch.zeros((), dtype=neigh.dtype))
        x = torch.cat((slots.flatten(1), maskf), dim=1)
        fused = self.neigh_fc2(nnf.relu(self.neigh_fc1(x)))
        return self.attention1(fused)

    def enhanced_features(self, own: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """Attention module 2 on ``[own, context]``: the (B, 2F) input of the three heads."""
        return self.attention2(torch.cat((own, context), dim=1))

    def heads_from_context(self, own: torch.Tensor, context: torch.Tensor) -> PolicyOutput:
        """Attention module 2 on ``[own, context]`` then the three heads."""
        cfg = self.config
        self._check("own", own, (None, cfg.feature_dim))
        self._check("context", context, (own.shape[0], cfg.feature_dim))
        enhanced = self.enhanced_features(own, context)
        actor = self.actor(enhanced)
        concentration = cfg.beta_min_concentration + nnf.softplus(actor)
        return PolicyOutput(
            alpha=concentration[:, :2],
            beta=concentration[:, 2:],
            value=self.critic(enhanced).squeeze(-1),
            safety=self.safety_net(enhanced).squeeze(-1),
        )

    def heads(self, own: torch.Tensor, neigh: torch.Tensor, mask: torch.Tensor) -> PolicyOutput:
        """Policy outputs from own features (B, F), neighbour slots (B, K, F), mask (B, K)."""
        if neigh.shape[:1] != own.shape[:1]:
            raise ModelError(
                f"own features and neighbour slots disagree on the batch size: "
                f"{tuple(own.shape)} vs {tuple(neigh.shape)}"
            )
        return self.heads_from_context(own, self.neighbour_context(neigh, mask))

    def forward(
        self,
        images: torch.Tensor,
        numeric: torch.Tensor,
        neigh: torch.Tensor,
        mask: torch.Tensor,
    ) -> PolicyOutput:
        """``encode`` followed by ``heads``."""
        return self.heads(self.encode(images, numeric), neigh, mask)

    def empty_neighbours(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """All-masked neighbour slots ``(B, K, F)``, ``(B, K)`` for an agent alone."""
        cfg = self.config
        device = self.cnn_fc.weight.device
        return (
            torch.zeros(batch, cfg.max_neighbours, cfg.feature_dim, device=device),
            torch.zeros(batch, cfg.max_neighbours, dtype=torch.bool, device=device),
        )
