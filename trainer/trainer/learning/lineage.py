"""A checkpoint's making, readable from the file alone (docs/protocol.md, "Lineage").

Every checkpoint the trainer writes carries in ``extra``:

``init_checkpoint_id``
    the id of the checkpoint it started from (None: randomly initialised weights);
``lineage``
    a list of steps, oldest first, the last one being its own making. Each step is a dict
    with at least ``method``, ``iterations``, ``init`` (the id it started from, or
    ``"random (seed N)"``) and ``attack`` (the attack it trained against, ``"none"`` if none),
    plus ``scenario`` and ``seed``.

A start that was written before lineage existed contributes one step rebuilt from its method
and ``extra``, marked ``"reconstructed": True``.

Pure (no torch at import).
"""

from __future__ import annotations

from typing import Any

__all__ = ["lineage_of", "ppo_attack", "step"]


def step(method: str, iterations: int, init: str, attack: str, **more: Any) -> dict[str, Any]:
    """One lineage step."""
    return {"method": method, "iterations": int(iterations), "init": init, "attack": attack,
            **more}


def lineage_of(checkpoint_id: str, method: str, meta: dict[str, Any]) -> list[dict[str, Any]]:
    """The lineage of a loaded checkpoint (``meta``: its ``extra``), ending with itself."""
    recorded = meta.get("lineage")
    if isinstance(recorded, list) and all(isinstance(s, dict) for s in recorded):
        return [dict(s) for s in recorded]
    iterations = meta.get("iteration", meta.get("dagger_rounds", 0))
    adv = meta.get("adv_eps")
    attack = (f"adversarial frames at eps {adv:g}" if isinstance(adv, (int, float)) and adv > 0
              else "unknown")
    return [step(method, int(iterations) if isinstance(iterations, int) else 0, "unknown",
                 attack, checkpoint_id=checkpoint_id, reconstructed=True)]


def ppo_attack(cfg: Any) -> str:
    """The training attack of a PPO run of ``cfg`` (a ``TrainConfig``), in words."""
    from trainer.learning.methods import get_method

    spec = get_method(cfg.method)
    ramp = (f", budget ramped over {cfg.attack_eps_ramp_iters} iterations"
            if cfg.attack_eps_ramp_iters else "")
    if spec.constraints:
        if cfg.train_attack_source == "stored":
            return (f"stored {cfg.attack_variant} BIM-{cfg.attack_iterations} eps "
                    f"{cfg.attack_eps:g}, loss {cfg.train_attack_loss}, every "
                    f"{cfg.adv_every_k_ticks} tick(s){ramp}")
        return (f"fresh PGD-{cfg.train_attack_steps} eps {cfg.attack_eps:g} (random start), "
                f"loss {cfg.train_attack_loss}, on {cfg.adv_fraction:g} of the ticks{ramp}")
    if spec.ernie:
        return (f"ERNIE smoothness PGD-{cfg.ernie_steps} eps {cfg.attack_eps:g}, coefficient "
                f"{cfg.ernie_coef:g}{ramp}")
    return "none"
