"""The three episode loops give the episodes they gave before they shared one driver (issue 33
item 1): the collector's episodes, behaviour cloning's rollouts and the evaluation's episodes
(one at a time and batched, camera and V2V attacks) on fixed seeds, against
tests/fixtures/episode_reference.json.

The reference was written by this file's ``__main__`` with the loops as of commit 6af2971
(before ``trainer.rollout.driver``); after the change the same script gave the same digests on
the machine that wrote it. Everything runs on one torch thread. The digests are of exact bytes,
which another machine's CPU kernels may round differently, so the test compares the figures
(arrays' sums, metrics) at a tolerance far below any change of an episode (a tick more or less,
another seed, an action drawn in another order all move them by far more).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from agent_node.checkpoint import load_checkpoint
from agent_node.model import UniversalPolicy

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = ROOT / "tests" / "fixtures" / "episode_reference.json"
#: a real policy (the shipped S1 clone), so that episodes end in goals, collisions and time
#: limits alike
POLICY = ROOT / "models" / "S1" / "bc" / "clone_seed0.pt"
MAX_TICKS = 200


def _model() -> UniversalPolicy:
    return load_checkpoint(POLICY).model.eval()


def _summary(arrays: dict[str, Any]) -> dict[str, Any]:
    """Per array its shape and float64 sum, and one digest of every array's bytes."""
    h = hashlib.sha256()
    out: dict[str, Any] = {}
    for key in sorted(arrays):
        a = np.ascontiguousarray(np.asarray(arrays[key]))
        h.update(key.encode() + a.tobytes())
        out[key] = [list(a.shape), float(a.astype(np.float64).sum())]
    return {"arrays": out, "digest": h.hexdigest()}


def case_collector() -> dict[str, Any]:
    """Stochastic episodes with stored BIM frames every 3rd tick until the sample budget cuts
    one."""
    from trainer.learning.config import TrainConfig
    from trainer.rollout.collector import Collector

    cfg = TrainConfig(method="mappo", seed=5, max_ticks=MAX_TICKS, adv_every_k_ticks=3,
                      attack_iterations=2, model=load_checkpoint(POLICY).config)
    col = Collector(_model(), cfg, generate_adv=True)
    try:
        episodes, stats = col.collect(3, max_samples=900)
    finally:
        col.close()
    result: dict[str, Any] = {"stats": [stats.episodes, stats.ticks, stats.samples,
                                        stats.adv_frames]}
    for i, ep in enumerate(episodes):
        arrays = {k: getattr(ep, k) for k in ("images", "numeric", "positions", "raw_actions",
                                              "log_probs", "values", "safety", "rewards",
                                              "dones", "alive", "p_tot", "credit",
                                              "p_tot_system", "status", "adv_images")}
        arrays["truncations"] = ep.truncated_rows
        arrays.update({f"extra.{k}": v for k, v in ep.extra.items()})
        result[f"episode{i}"] = {"seed": ep.seed, "truncated": ep.truncated, **_summary(arrays)}
    return result


def case_clone() -> dict[str, Any]:
    """Behaviour cloning's rollouts: the autopilot with steering noise, the policy driving,
    the policy driving under the camera attack every second episode."""
    from attacker_node.bim import AttackConfig
    from sim_node.core.config import SimConfig
    from sim_node.core.env import IntersectionEnv
    from trainer.learning import train

    env = IntersectionEnv(SimConfig(scenario="S1", render_images=True, max_ticks=MAX_TICKS))
    model = _model()
    attack = AttackConfig(eps=0.1, iterations=2, variant="projected", loss="intent", seed=0)
    result: dict[str, Any] = {}
    try:
        for name, driver, drive_attack in (("autopilot", None, None), ("policy", model, None),
                                           ("attacked", model, attack)):
            data = train._CloneData()
            seed_rng = np.random.Generator(np.random.PCG64(11))
            noise_rng = np.random.Generator(np.random.PCG64(12))
            roll = train._clone_rollouts(env, data, 900, seed_rng, noise_rng, 0.3, driver,
                                         None, drive_attack)
            arrays = {k: np.stack(getattr(data, k)) for k in ("images", "numeric", "positions",
                                                              "alive", "labels")}
            result[name] = {"roll": roll, "samples": data.samples, **_summary(arrays)}
    finally:
        env.close()
    return result


def case_evaluation() -> dict[str, Any]:
    """The evaluation's episodes of one model, one at a time and two at a time: clean, camera
    BIM on agent 0 with the deviation kept, and PGD on agent 1's outgoing features."""
    from attacker_node.bim import AttackConfig
    from attacker_node.v2v import V2VAttackConfig
    from sim_node.core.config import SimConfig
    from sim_node.core.env import IntersectionEnv
    from trainer.reporting.episodes import EpisodeRunner, EpisodeTask, episode_to_json
    from trainer.reporting.feature_spread import measure_spread

    model = _model()
    sim = SimConfig(scenario="S1", render_images=True, max_ticks=MAX_TICKS)
    attack = AttackConfig(eps=0.1, iterations=2, variant="projected", loss="intent", seed=0)
    result: dict[str, Any] = {}
    for batch in (1, 2):
        runner = EpisodeRunner(model, lambda: IntersectionEnv(sim), attack,
                               V2VAttackConfig(iterations=2), batch)
        try:
            spread = measure_spread(runner.env(0), model, "clone", 1, 7)
            tasks = [EpisodeTask(seed=s) for s in (21, 22, 23)]
            conditions: tuple[tuple[str, dict[str, Any]], ...] = (
                ("none", {}), ("camera", {"targets": (0, 1, 2), "deviation": True}),
                ("v2v1", {"senders": (1,), "spread": spread}))
            for cond, kwargs in conditions:
                eps = runner.run(tasks, **kwargs)
                result[f"batch{batch}.{cond}"] = [episode_to_json(e) for e in eps]
        finally:
            runner.close()
    return result


CASES = {"collector": case_collector, "clone": case_clone, "evaluation": case_evaluation}


def run_case(name: str) -> dict[str, Any]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return CASES[name]()
    finally:
        torch.set_num_threads(threads)


def _close(got: Any, ref: Any, where: str) -> None:
    """``got`` equals ``ref`` in structure, exactly in ints, bools and strings (digests
    excepted), and within 1e-4 (relative) in floats."""
    if isinstance(ref, dict):
        keys = set(ref) - {"digest"}
        assert set(got) - {"digest"} == keys, where
        for k in keys:
            _close(got[k], ref[k], f"{where}.{k}")
    elif isinstance(ref, list):
        assert isinstance(got, list) and len(got) == len(ref), where
        for i, (g, r) in enumerate(zip(got, ref)):
            _close(g, r, f"{where}[{i}]")
    elif isinstance(ref, float):
        assert got == pytest.approx(ref, rel=1e-4, abs=1e-6), where
    else:
        assert got == ref, where


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_episodes_are_the_reference_episodes(name: str) -> None:
    ref = json.loads(REFERENCE.read_text())[name]
    got = json.loads(json.dumps(run_case(name)))  # the same types as the stored reference
    _close(got, ref, name)


def _digests(tree: Any, prefix: str = "") -> dict[str, str]:
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            if k == "digest":
                out[prefix] = v
            else:
                out.update(_digests(v, f"{prefix}.{k}" if prefix else k))
        return out
    return {}


if __name__ == "__main__":
    # python tests/trainer/test_episode_reference.py write|check  (from the repository root,
    # with PYTHONPATH=tests/trainer plus the packages): write the reference, or compare
    results = {name: run_case(name) for name in sorted(CASES)}
    if sys.argv[1:] == ["write"]:
        REFERENCE.write_text(json.dumps(results, indent=1) + "\n")
    else:
        ref = json.loads(REFERENCE.read_text())
        for name, got in results.items():
            got = json.loads(json.dumps(got))
            same_metrics = True
            try:
                _close(got, ref[name], name)
            except AssertionError as exc:
                same_metrics = False
                print(f"{name}: differs at {exc}")
            d_got, d_ref = _digests(got), _digests(ref[name])
            exact = all(d_got.get(k) == v for k, v in d_ref.items())
            print(f"{name}: {'bit-identical' if exact else 'digests DIFFER'}"
                  f"{'' if same_metrics else ', figures differ'}")
