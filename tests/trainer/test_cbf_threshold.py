"""C2's threshold from measured safety values: the printed zero-mean threshold zeroes mean C2."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from test_cli_errors import one_line_error, run
from test_ppo import TINY_MODEL, tiny_config

from trainer.learning.cbf_threshold import measure_margins
from trainer.learning.ppo import build_batch
from trainer.learning.train import _seeded_model
from trainer.rollout.collector import Collector

pytest.importorskip("pybullet")


def test_the_zero_mean_threshold_makes_the_training_batchs_mean_c2_zero() -> None:
    model = _seeded_model(TINY_MODEL, 0)
    h, margin = measure_margins(model, episodes=2, seed=3, omega=2.0, max_ticks=6)
    assert h.shape == margin.shape and h.size > 0
    # The same episodes as a training run with that seed collects, with eps_safe at the mean
    # margin: C2's mean over its valid rows is zero, and its rows are omega (margin - eps).
    cfg = dataclasses.replace(tiny_config("rccmarl", max_ticks=6), seed=3, omega=2.0,
                              eps_safe=float(margin.mean()), episodes_per_iter=2)
    collector = Collector(model, cfg)
    try:
        episodes, _ = collector.collect(2, 10**9)
    finally:
        collector.close()
    batch = build_batch(episodes, cfg)
    ok = batch.cbf_valid.numpy()
    c2 = batch.cbf.numpy()[ok]
    np.testing.assert_allclose(batch.safety.numpy()[ok], h)
    np.testing.assert_allclose(c2, 2.0 * (margin - margin.mean()), atol=1e-4)
    assert abs(float(c2.mean())) < 1e-4
    assert c2.std() > 0  # the rows differ: a threshold decides which of them bind


def test_cli_writes_the_figures_and_rejects_bad_input(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from agent_node.checkpoint import save_checkpoint

    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, _seeded_model(TINY_MODEL, 0), method="rccmarl")
    out = tmp_path / "t.json"
    res = run("trainer.cbf_threshold", "--checkpoint", str(ckpt), "--episodes", "1",
              "--max-ticks", "4", "--out", str(out))
    assert res.returncode == 0, res.stderr
    report = json.loads(out.read_text())
    assert report["rows"] > 0 and report["episodes"] == 1
    assert "zero-mean threshold: eps_safe" in res.stderr
    assert report["margin_quantiles"]["0.25"] <= report["margin_quantiles"]["0.75"]
    one_line_error(run("trainer.cbf_threshold", "--checkpoint", "nope.pt"), "nope.pt")
    one_line_error(run("trainer.cbf_threshold", "--checkpoint", str(ckpt), "--omega", "0"),
                   "--omega must be > 0")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    one_line_error(run("trainer.cbf_threshold", "--checkpoint", str(bad)),
                   "cannot load checkpoint")
