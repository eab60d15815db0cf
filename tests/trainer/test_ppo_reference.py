"""``ppo_update`` gives the updates it gave before its loss terms moved into the methods
(issue 33 item 3): one fixed batch per method and setting, its statistics and the sum of every
parameter after the update against tests/fixtures/ppo_update_reference.json.

The reference was written by this file's ``__main__`` with ``ppo_update`` as of commit
25a7d43 (before the split, run from a worktree of it); after the split the same script gave
the same bytes of every parameter on the machine that wrote it (the ``digest``). The update
runs on one torch thread (a thread count changes the order of reductions); other machines' CPU
kernels may still round differently, so the test compares at a tolerance far below any change
of the maths.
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
from test_ppo import TINY_MODEL, fake_episode, tiny_config

from agent_node.model import UniversalPolicy
from trainer.learning import ppo

REFERENCE = Path(__file__).resolve().parents[1] / "fixtures" / "ppo_update_reference.json"
#: name -> TrainConfig fields (on top of tiny_config): every branch of the update; the
#: regularisers' weights are large so that their gradients, tiny on the random tiny model,
#: decide the step (a term dropped from the loss would show in the parameters)
CASES: dict[str, dict[str, Any]] = {
    "mappo": {"method": "mappo"},
    "mappo_kl_stop": {"method": "mappo", "target_kl": 0.03},
    "risk_only": {"method": "risk_only"},
    "rccmarl_fresh_paper": {"method": "rccmarl", "reg_coef": 100.0},
    "rccmarl_fresh_mean_intent": {"method": "rccmarl", "reg_form": "mean",
                                  "train_attack_loss": "intent"},
    "rccmarl_stored_action": {"method": "rccmarl", "train_attack_source": "stored",
                              "reg_form": "action", "reg_coef": 1000.0, "mu_pi": 0.03,
                              "lagrange_lr": 2.0, "eps_safe": 0.4},
    "ernie": {"method": "ernie", "ernie_coef": 1000.0},
}
#: statistics that are timings, not results
_TIMINGS = {"update_time_s", "update_samples_per_s"}


def run_case(name: str) -> dict[str, Any]:
    """Statistics, per-parameter sums and the bytes' digest after one update of ``name``."""
    fields = dict(CASES[name])
    method = fields.pop("method")
    cfg = tiny_config(method, update_epochs=2, num_minibatches=3, **fields)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # reductions in a fixed order, whatever ran before in the process
    try:
        return _update(cfg)
    finally:
        torch.set_num_threads(threads)


def _update(cfg: Any) -> dict[str, Any]:
    torch.manual_seed(0)
    model = UniversalPolicy(TINY_MODEL)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    episodes = [fake_episode(0, ticks=6), fake_episode(1, ticks=6)]
    batch = ppo.build_batch(episodes, cfg)
    mult = ppo.Multipliers(0.5, 0.5)
    stats = ppo.ppo_update(model, opt, batch, cfg, mult, torch.Generator().manual_seed(3))
    params = [p.detach() for p in model.parameters()]
    digest = hashlib.sha256(b"".join(p.numpy().tobytes() for p in params)).hexdigest()
    return {
        "stats": {k: float(v) for k, v in sorted(stats.items()) if k not in _TIMINGS},
        "multipliers": [mult.alpha, mult.beta],
        "param_sums": [float(p.double().sum()) for p in params],
        "digest": digest,
    }


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_update_is_the_reference_update(name: str) -> None:
    ref = json.loads(REFERENCE.read_text())[name]
    got = run_case(name)
    assert set(got["stats"]) == set(ref["stats"]), name
    for key, value in ref["stats"].items():
        assert got["stats"][key] == pytest.approx(value, rel=1e-4, abs=1e-9), (name, key)
    np.testing.assert_allclose(got["multipliers"], ref["multipliers"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(got["param_sums"], ref["param_sums"], rtol=1e-4, atol=1e-5)


if __name__ == "__main__":
    # python tests/trainer/test_ppo_reference.py write|check  (from the repository root, with
    # PYTHONPATH=tests/trainer plus the packages): write the reference, or compare digests
    results = {name: run_case(name) for name in sorted(CASES)}
    if sys.argv[1:] == ["write"]:
        REFERENCE.write_text(json.dumps(results, indent=1) + "\n")
    else:
        ref = json.loads(REFERENCE.read_text())
        for name, got in results.items():
            same = got["digest"] == ref[name]["digest"]
            print(f"{name}: {'bit-identical' if same else 'DIFFERENT'}")
