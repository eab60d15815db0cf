"""Checkpoints of the universal policy: save, load (weights_only), identify, ship a default.

File format (``torch.save`` of a plain dict, read back with ``torch.load(weights_only=True)``
so loading a checkpoint never runs pickled code)::

    {
        "format": "rccmarl-policy",
        "format_version": 1,
        "method": "mappo" | "risk_only" | "rccmarl" | "ernie" | "init" | "bc",
        "config": ModelConfig.to_dict(),           # primitives only
        "state_dict": {name: tensor, ...},         # UniversalPolicy.state_dict(), on CPU
        "checkpoint_id": "<16 hex>",               # sha256 of config + weights, see below
        "extra": {...},                            # free metadata: str/int/float/bool/None,
    }                                              # lists, dicts, tensors

``checkpoint_id`` is recomputed on load from the weights actually read and compared with the
stored one, so a silently corrupted file is caught. It travels in ``EncodedFeatures`` so an
agent rejects features encoded by another model.

The shipped default checkpoint (``data/default.pt``, method "rccmarl", id 4f14fe98ce215e3a) is
S1 R-CCMARL trained for four iterations (stored BIM-20 adversaries) from a distilled policy, the
iteration picked by a validation rule fixed beforehand (its card in models/README.md). It was
written from the resumable file with::

    python -m trainer.ship --policy-of models/variants/distilled_ft4/S1/rccmarl/seed0.pt \
        --out agent_node/agent_node/data/default.pt

and that file was trained with::

    python -m trainer.train --method rccmarl --preset dual --train-attack-source stored \
        --alpha-init 4.2 --critic-warmup 0 --lr-start 3e-5 --lr-end 3e-5 --iterations 6 \
        --seed 0 --threads 1 --init-checkpoint models/S1/bc/distilled_default_eps0.1.pt \
        --out runs/S1_rccmarl_distilled_ft    # stopped after iteration 4

Its starting point (``models/S1/bc/distilled_default_eps0.1.pt``, id b168db511806914a, the
default before it) is the best S1 R-CCMARL policy of the seed runs (seed 0 at iteration 20 of
the dual run, id e49b8038dd6c136b, kept at ``models/variants/default_iter20/``) distilled into a
policy that acts on attacked camera images as the R-CCMARL policy acts on clean ones
(docs/training.md, "Robust distillation"), made with::

    python -m trainer.train --method bc --seed 0 --threads 1 \
        --init-checkpoint models/variants/default_iter20/S1/rccmarl/seed0.pt \
        --bc-teacher models/variants/default_iter20/S1/rccmarl/seed0.pt --bc-adv-eps 0.1 \
        --bc-adv-steps 3 --bc-drive-attack-steps 5 --bc-dagger-rounds 4 --bc-samples 2000 \
        --bc-epochs 3 --out runs/distill_A

and saved without the trainer state. A seeded untrained initialisation (method "init"), e.g.
for tests, comes from::

    python -m agent_node.checkpoint --make-default [--seed 0] --out PATH
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from agent_node.errors import CheckpointError, ModelError
from agent_node.model import ModelConfig, UniversalPolicy

__all__ = [
    "CHECKPOINT_FORMAT",
    "FORMAT_VERSION",
    "METHODS",
    "LoadedCheckpoint",
    "checkpoint_id_of",
    "default_checkpoint_path",
    "load_checkpoint",
    "make_default_checkpoint",
    "save_checkpoint",
]

_LOG = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "rccmarl-policy"
FORMAT_VERSION = 1
#: Training methods a checkpoint may come from ("init": seeded initialisation, "bc": cloned).
METHODS: tuple[str, ...] = ("mappo", "risk_only", "rccmarl", "ernie", "init", "bc")
DEFAULT_SEED = 0
_ID_HEX_CHARS = 16
_REQUIRED_KEYS = ("format", "format_version", "method", "config", "state_dict", "checkpoint_id")


@dataclass
class LoadedCheckpoint:
    """A checkpoint read from disk: the model in eval mode on ``map_location`` and its facts.

    ``meta`` holds the stored ``extra`` dict plus ``path`` and ``format_version``.
    """

    model: UniversalPolicy
    config: ModelConfig
    method: str
    checkpoint_id: str
    meta: dict[str, Any] = field(default_factory=dict)


def checkpoint_id_of(config: ModelConfig, state_dict: Mapping[str, torch.Tensor]) -> str:
    """Short hex digest of the config and every tensor (name, dtype, shape, bytes).

    Independent of the device and of the pickling details, so it is stable across
    save/load and across machines for the same weights.
    """
    digest = hashlib.sha256()
    digest.update(json.dumps(config.to_dict(), sort_keys=True).encode())
    for name in sorted(state_dict):
        tensor = state_dict[name].detach().to("cpu").contiguous()
        digest.update(name.encode())
        digest.update(str(tensor.dtype).encode())
        digest.update(str(tuple(tensor.shape)).encode())
        # View as bytes (uint8) so any dtype hashes without a numpy conversion.
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:_ID_HEX_CHARS]


def _check_extra(value: Any, where: str) -> None:
    """Reject metadata that ``torch.load(weights_only=True)`` could not read back."""
    if value is None or isinstance(value, (str, bool, int, torch.Tensor)):
        return
    if isinstance(value, float):
        return
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check_extra(item, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise CheckpointError(f"extra{where}: dict keys must be str, got {key!r}")
            _check_extra(item, f"{where}[{key!r}]")
        return
    raise CheckpointError(
        f"extra{where} has type {type(value).__name__}; only str/int/float/bool/None, lists, "
        "dicts and tensors can be stored (weights_only loading)"
    )


def save_checkpoint(
    path: str | os.PathLike[str],
    model: UniversalPolicy,
    *,
    method: str,
    extra: dict[str, Any] | None = None,
) -> str:
    """Write ``model`` to ``path`` (atomically: temp file + rename); return its checkpoint_id."""
    if method not in METHODS:
        raise CheckpointError(f"unknown training method {method!r}; use one of {list(METHODS)}")
    extra = dict(extra) if extra is not None else {}
    _check_extra(extra, "")
    state_dict = {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()}
    ckpt_id = checkpoint_id_of(model.config, state_dict)
    payload: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "format_version": FORMAT_VERSION,
        "method": method,
        "config": model.config.to_dict(),
        "state_dict": state_dict,
        "checkpoint_id": ckpt_id,
        "extra": extra,
    }
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    # A reader (an agent loading while the trainer saves) never sees a half-written file.
    tmp = target.with_name(f".{target.name}.tmp{os.getpid()}")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()
    _LOG.info("saved checkpoint %s (method %s, id %s)", target, method, ckpt_id)
    return ckpt_id


def _read_payload(path: Path, map_location: str | torch.device) -> dict[str, Any]:
    if not path.exists():
        raise CheckpointError(f"checkpoint {path}: no such file")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: not a regular file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for bad zips/pickles
        raise CheckpointError(
            f"checkpoint {path}: not a readable checkpoint (corrupted or truncated file?): "
            f"{type(exc).__name__}: {exc}"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint {path}: not an rccmarl policy checkpoint (no format "
            f"{CHECKPOINT_FORMAT!r}); write it with agent_node.checkpoint.save_checkpoint"
        )
    version = payload.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path}: format version {version!r}, this code reads version "
            f"{FORMAT_VERSION}; re-save it with the matching rccmarl version"
        )
    missing = [k for k in _REQUIRED_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path}: corrupted, missing entries {missing}")
    return payload


def _config_diff(got: ModelConfig, want: ModelConfig) -> list[str]:
    got_d, want_d = got.to_dict(), want.to_dict()
    return [
        f"{k}: file {got_d[k]!r} != expected {want_d[k]!r}"
        for k in got_d
        if got_d[k] != want_d[k]
    ]


def load_checkpoint(
    path: str | os.PathLike[str],
    *,
    expect_config: ModelConfig | None = None,
    map_location: str | torch.device = "cpu",
) -> LoadedCheckpoint:
    """Read a checkpoint and build its model (eval mode) on ``map_location``.

    Raises :class:`CheckpointError` naming the file and the problem: missing file, not a
    checkpoint / corrupted / truncated, wrong format version, config differing from
    ``expect_config`` (naming the fields), weights not fitting the config (naming the tensor),
    or weights not matching the stored checkpoint_id.
    """
    target = Path(path)
    payload = _read_payload(target, map_location)
    method = payload["method"]
    if method not in METHODS:
        raise CheckpointError(f"checkpoint {target}: unknown training method {method!r}")
    try:
        config = ModelConfig.from_dict(dict(payload["config"]))
    except (ModelError, TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {target}: invalid model config: {exc}") from exc
    if expect_config is not None:
        diff = _config_diff(config, expect_config)
        if diff:
            raise CheckpointError(
                f"checkpoint {target}: model config differs from the expected one: "
                + "; ".join(diff)
            )
    state_dict = payload["state_dict"]
    if not isinstance(state_dict, dict):
        raise CheckpointError(f"checkpoint {target}: corrupted, state_dict is not a dict")
    model = UniversalPolicy(config)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f"checkpoint {target}: weights do not fit the model: missing tensors {missing}, "
            f"unexpected tensors {unexpected}"
        )
    for name, tensor in expected.items():
        stored = state_dict[name]
        if not isinstance(stored, torch.Tensor) or stored.shape != tensor.shape:
            shape = tuple(stored.shape) if isinstance(stored, torch.Tensor) else type(stored)
            raise CheckpointError(
                f"checkpoint {target}: tensor {name!r} has shape {shape}, the model "
                f"config needs {tuple(tensor.shape)}"
            )
    ckpt_id = checkpoint_id_of(config, state_dict)
    if ckpt_id != payload["checkpoint_id"]:
        raise CheckpointError(
            f"checkpoint {target}: weights hash to {ckpt_id} but the file says "
            f"{payload['checkpoint_id']!r}: the file is corrupted or was edited"
        )
    model.load_state_dict(state_dict)
    model.to(map_location)
    model.eval()
    extra = payload.get("extra") or {}
    meta = dict(extra) if isinstance(extra, dict) else {"extra": extra}
    meta.setdefault("path", str(target))
    meta.setdefault("format_version", FORMAT_VERSION)
    _LOG.info("loaded checkpoint %s (method %s, id %s)", target, method, ckpt_id)
    return LoadedCheckpoint(
        model=model, config=config, method=method, checkpoint_id=ckpt_id, meta=meta
    )


def default_checkpoint_path() -> Path:
    """Path of the checkpoint shipped in the package (``agent_node/data/default.pt``)."""
    resource = resources.files("agent_node").joinpath("data", "default.pt")
    path = Path(str(resource))
    if not path.is_file():
        raise CheckpointError(
            f"default checkpoint {path} is not installed; rebuild the workspace "
            "(bash ros_ws/setup.sh) so agent_node's package data is installed"
        )
    return path


def make_default_checkpoint(path: str | os.PathLike[str], *, seed: int = DEFAULT_SEED) -> str:
    """Write a seeded-initialisation checkpoint (method "init") to ``path``; return its id.

    (The shipped default checkpoint is a trained policy; see the module docstring.)
    """
    target = Path(path)
    generator_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        model = UniversalPolicy(ModelConfig())
    finally:
        torch.random.set_rng_state(generator_state)
    params = sum(p.numel() for p in model.parameters())
    return save_checkpoint(
        target,
        model,
        method="init",
        extra={"seed": seed, "iteration": 0, "parameters": params, "note": "untrained init"},
    )


def main(argv: list[str] | None = None) -> int:
    """CLI: ``python -m agent_node.checkpoint --make-default`` or ``--info PATH``."""
    parser = argparse.ArgumentParser(prog="python -m agent_node.checkpoint")
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--make-default", action="store_true", help="write a seeded init")
    group.add_argument("--info", metavar="PATH", help="print facts about a checkpoint")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    parser.add_argument("--out", default=None, help="output path (required with --make-default)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.make_default:
        if not args.out:
            parser.error("--make-default needs --out PATH (it never overwrites the shipped "
                         "default policy)")
        make_default_checkpoint(args.out, seed=args.seed)
        return 0
    loaded = load_checkpoint(args.info)
    info = {
        "method": loaded.method,
        "checkpoint_id": loaded.checkpoint_id,
        "config": loaded.config.to_dict(),
        "meta": {k: v for k, v in loaded.meta.items() if not isinstance(v, torch.Tensor)},
    }
    # Plain stdout here is the CLI's output, not library logging.
    print(json.dumps(info, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
