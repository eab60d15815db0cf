"""Training runs end to end on tiny data: offline (synthetic episodes) and in-process (sim)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from test_ppo import fake_episode, tiny_config

from agent_node.checkpoint import load_checkpoint, save_checkpoint
from agent_node.model import ModelConfig, UniversalPolicy
from trainer.errors import TrainerError
from trainer.learning.config import BCConfig, TrainConfig
from trainer.learning.train import Trainer, main, parse_args


def _weights(model: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.state_dict().values()]


def _offline(tmp: Path, method: str = "rccmarl", iterations: int = 3, **kw: object) -> Trainer:
    cfg = tiny_config(method, iterations=iterations, episodes_per_iter=1, **kw)
    eps = [fake_episode(s, ticks=4) for s in range(3)]
    return Trainer(cfg, tmp, episodes=eps, progress=False)


def test_offline_training_logs_and_checkpoints(tmp_path: Path) -> None:
    trainer = _offline(tmp_path)
    history = trainer.train()
    assert len(history) == 3
    for key in ("c1", "c2", "alpha", "beta", "reg", "policy_loss", "explained_variance"):
        assert key in history[-1]
    loaded = load_checkpoint(tmp_path / "ckpt_last.pt")
    assert loaded.method == "rccmarl" and loaded.meta["iteration"] == 3
    assert any((tmp_path / "tb").iterdir())


def test_same_seed_same_weights(tmp_path: Path) -> None:
    a = _offline(tmp_path / "a", "ernie")
    a.train()
    b = _offline(tmp_path / "b", "ernie")
    b.train()
    for x, y in zip(_weights(a.model), _weights(b.model)):
        assert torch.equal(x, y)


@pytest.mark.parametrize("method", ["rccmarl", "ernie"])
def test_resume_is_bit_exact(tmp_path: Path, method: str) -> None:
    full = _offline(tmp_path / "full", method, iterations=3)
    full.train()
    part = _offline(tmp_path / "part", method, iterations=3)
    part.train(stop_after=1)
    assert part.iteration == 1
    rest = _offline(tmp_path / "part", method, iterations=3)
    rest.resume(tmp_path / "part" / "ckpt_last.pt")
    rest.train()
    for x, y in zip(_weights(full.model), _weights(rest.model)):
        assert torch.equal(x, y)
    assert full.multipliers == rest.multipliers


def test_resume_into_another_folder_keeps_the_whole_curve(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The curve travels in the checkpoint: a run resumed into a fresh --out writes rows 1-3,
    and rows 1-2 are the first run's."""
    part = _offline(tmp_path / "part", iterations=3)
    part.train(stop_after=2)
    first = (tmp_path / "part" / "curves.csv").read_text().splitlines()
    rest = _offline(tmp_path / "fresh", iterations=3)
    rest.resume(tmp_path / "part" / "ckpt_last.pt")
    rest.train()
    rows = (tmp_path / "fresh" / "curves.csv").read_text().splitlines()
    assert rows[0] == first[0]
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"]
    assert rows[1:3] == first[1:3]
    # A checkpoint from before the curve travelled: a fresh folder gets a warning that names
    # what the new file lacks; the run's own folder still supplies its rows.
    legacy = _offline(tmp_path / "fresh2", iterations=3)
    legacy.iteration = 2
    with caplog.at_level("WARNING"):
        assert legacy._resumed_curve("old.pt", None) == []
    assert "has 0 of its 2 iterations" in caplog.text
    own = _offline(tmp_path / "part", iterations=3)
    own.iteration = 2
    assert own._resumed_curve("old.pt", None) == first[1:3]


def test_every_checkpoint_says_how_it_was_made(tmp_path: Path) -> None:
    """init_checkpoint_id and lineage: the start's steps, then this run's, kept on resume."""
    first = _offline(tmp_path / "a", "mappo", iterations=2)
    first.train()
    a = load_checkpoint(tmp_path / "a" / "ckpt_last.pt")
    assert a.meta["init_checkpoint_id"] is None
    assert a.meta["lineage"] == [{"method": "mappo", "iterations": 2, "init": "random (seed 0)",
                                  "attack": "none", "scenario": "S1", "seed": 0,
                                  "data": "recorded episodes", "episodes_per_iter": 1}]
    cfg = tiny_config("rccmarl", iterations=2, episodes_per_iter=1)
    eps = [fake_episode(s, ticks=4) for s in range(3)]
    part = Trainer(cfg, tmp_path / "b", episodes=eps, progress=False,
                   init_checkpoint=tmp_path / "a" / "ckpt_last.pt")
    part.train(stop_after=1)
    rest = Trainer(cfg, tmp_path / "b", episodes=eps, progress=False)  # no init given again
    rest.resume(tmp_path / "b" / "ckpt_last.pt")
    rest.train()
    b = load_checkpoint(tmp_path / "b" / "ckpt_last.pt")
    assert b.meta["init_checkpoint_id"] == a.checkpoint_id
    steps = b.meta["lineage"]
    assert steps[0] == a.meta["lineage"][0] and len(steps) == 2
    assert steps[1]["method"] == "rccmarl" and steps[1]["iterations"] == 2
    assert steps[1]["init"] == a.checkpoint_id
    assert steps[1]["attack"].startswith("fresh PGD-") and "eps 0.1" in steps[1]["attack"]


def test_a_start_without_lineage_gets_a_reconstructed_step(tmp_path: Path) -> None:
    path = tmp_path / "old.pt"
    save_checkpoint(path, UniversalPolicy(tiny_config("mappo").model), method="bc",
                    extra={"dagger_rounds": 4, "adv_eps": 0.1})
    eps = [fake_episode(s, ticks=4) for s in range(3)]
    trainer = Trainer(tiny_config("ernie", iterations=1, episodes_per_iter=1), tmp_path / "r",
                      episodes=eps, progress=False, init_checkpoint=path)
    trainer.train()
    steps = load_checkpoint(tmp_path / "r" / "ckpt_last.pt").meta["lineage"]
    assert steps[0]["reconstructed"] is True and steps[0]["method"] == "bc"
    assert steps[0]["iterations"] == 4 and "eps 0.1" in steps[0]["attack"]
    assert steps[1]["method"] == "ernie" and steps[1]["attack"].startswith("ERNIE")


def test_checkpoint_of_another_shape_is_a_clear_error(tmp_path: Path) -> None:
    other = UniversalPolicy(ModelConfig(feature_dim=8, conv_channels=(2, 2, 2, 2),
                                        cnn_hidden=8, neighbour_hidden=8, head_hidden=8))
    path = tmp_path / "other.pt"
    save_checkpoint(path, other, method="mappo")
    cfg = tiny_config("mappo")
    with pytest.raises(TrainerError, match="network shape"):
        Trainer(cfg, tmp_path / "run", init_checkpoint=path, episodes=[fake_episode(0)],
                progress=False)


def test_cli_unknown_method_exits_with_message(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--method", "sac", "--out", "x"])
    assert "invalid choice" in capsys.readouterr().err


def test_presets_set_defaults_and_explicit_options_win() -> None:
    base = ["--method", "rccmarl", "--out", "unused"]
    table1 = parse_args(base)
    assert (table1.reg_form, table1.reg_coef, table1.mu_pi, table1.lagrange_lr) == (
        TrainConfig.reg_form, TrainConfig.reg_coef, TrainConfig.mu_pi, TrainConfig.lagrange_lr)
    dual = parse_args([*base, "--preset", "dual"])
    assert (dual.reg_form, dual.reg_coef, dual.mu_pi, dual.lagrange_lr) == (
        "action", 0.0, 0.03, 2.0)
    mixed = parse_args([*base, "--mu-pi", "0.05", "--preset", "dual"])
    assert (mixed.mu_pi, mixed.reg_form) == (0.05, "action")


def test_every_config_field_is_an_option_with_help_and_the_old_names_still_work() -> None:
    """The options are TrainConfig's fields (issue 33 item 4), each with its comment as help;
    the names of the commands written before the options were generated still parse."""
    from dataclasses import fields

    from trainer.cli import config_kwargs
    from trainer.learning.config import TrainConfig
    from trainer.learning.train import build_parser, parse_args

    actions = {a.dest: a for a in build_parser()._actions}
    for f in fields(TrainConfig):
        if f.name in ("method", "model"):
            continue
        assert f.name in actions, f"TrainConfig.{f.name} has no option"
        assert not str(actions[f.name].help).startswith("(default"), f"{f.name}: no help"
    args = parse_args(["--method", "mappo", "--out", "x", "--gamma", "0.9", "--epochs", "3",
                       "--threads", "1", "--no-anneal-lr", "--target-kl", "none",
                       "--ernie-coef", "0.2", "--max-ticks", "7", "--adv-every", "2"])
    cfg = TrainConfig(method=args.method, **config_kwargs(TrainConfig, args, ("method", "model")))
    assert (cfg.gamma, cfg.update_epochs, cfg.num_threads, cfg.anneal_lr, cfg.target_kl,
            cfg.ernie_coef, cfg.max_ticks, cfg.adv_every_k_ticks) == (
        0.9, 3, 1, False, None, 0.2, 7, 2)
    # every other field keeps its dataclass default
    assert cfg.clip_coef == TrainConfig.clip_coef and cfg.iterations == TrainConfig.iterations


def test_cli_unknown_preset_exits_with_message(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--method", "rccmarl", "--out", "unused", "--preset", "fast"])
    assert exc.value.code == 2
    assert "invalid choice: 'fast'" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("method", ["mappo", "risk_only", "rccmarl", "ernie"])
def test_in_process_two_iterations(tmp_path: Path, method: str) -> None:
    pytest.importorskip("pybullet")
    cfg = tiny_config(method, iterations=2, episodes_per_iter=1, max_ticks=4,
                      critic_warmup_iters=1)
    history = Trainer(cfg, tmp_path, progress=False).train()
    assert len(history) == 2
    # Iteration 1 is the critic warm-up (no policy step), iteration 2 trains everything.
    assert history[0]["critic_only"] == 1.0 and "policy_loss" not in history[0]
    for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "mean_return",
                "mean_risk"):
        assert np.isfinite(history[1][key]), (key, history[1])
    if method == "rccmarl":
        assert {"c1", "c_pi", "c2", "alpha", "beta", "reg", "attack_linf"} <= set(history[-1])
    assert load_checkpoint(tmp_path / "ckpt_last.pt").method == method
    rows = (tmp_path / "curves.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,mean_return,success_rate,mean_risk")
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2"]


@pytest.mark.slow
def test_in_process_stored_adversaries(tmp_path: Path) -> None:
    """R-CCMARL with train_attack_source "stored": the collector makes a BIM adversary for every
    alive agent of every tick (inside the eps ball), and the update regularises on them."""
    pytest.importorskip("pybullet")
    cfg = tiny_config("rccmarl", iterations=1, episodes_per_iter=1, max_ticks=4,
                      train_attack_source="stored", attack_iterations=3)
    trainer = Trainer(cfg, tmp_path, progress=False)
    assert trainer.collector.generate_adv
    assert trainer.collector.attack_config.loss == cfg.train_attack_loss == "kl"
    (ep,), _ = trainer.collector.collect(1)
    assert ep.adv_images is not None and bool(np.all(ep.extra["adv_mask"]))
    diff = np.abs(ep.adv_images.astype(int) - ep.images.astype(int))
    assert 0 < diff.max() <= round(cfg.attack_eps * 255) + 1
    history = trainer.train()
    assert history[-1]["reg"] > 0.0
    assert 0.0 < history[-1]["attack_linf"] <= cfg.attack_eps + 1.0 / 255
    # MAPPO with the same option collects no adversaries (it has no regulariser).
    mappo = Trainer(tiny_config("mappo", iterations=1, episodes_per_iter=1, max_ticks=4,
                                train_attack_source="stored"), tmp_path / "m", progress=False)
    assert not mappo.collector.generate_adv


@pytest.mark.slow
def test_in_process_resume_is_bit_exact(tmp_path: Path) -> None:
    pytest.importorskip("pybullet")
    cfg = tiny_config("rccmarl", iterations=3, episodes_per_iter=1, max_ticks=3,
                      critic_warmup_iters=1)
    full = Trainer(cfg, tmp_path / "full", progress=False)
    full.train()
    part = Trainer(cfg, tmp_path / "part", progress=False)
    part.train(stop_after=1)
    rest = Trainer(cfg, tmp_path / "part", progress=False)
    rest.resume(tmp_path / "part" / "ckpt_last.pt")
    rest.train()
    for x, y in zip(_weights(full.model), _weights(rest.model)):
        assert torch.equal(x, y)
    assert full.history[-1]["mean_return"] == rest.history[-1]["mean_return"]
    assert (tmp_path / "full" / "curves.csv").read_text().splitlines()[-1].split(",")[:3] == (
        tmp_path / "part" / "curves.csv").read_text().splitlines()[-1].split(",")[:3]


@pytest.mark.slow
def test_behaviour_clone_tiny(tmp_path: Path) -> None:
    pytest.importorskip("pybullet")
    from test_ppo import TINY_MODEL

    from trainer.learning.train import behaviour_clone

    result = behaviour_clone(tmp_path / "bc.pt", BCConfig(samples=9, epochs=1, dagger_rounds=1,
                                                          max_ticks=3, num_threads=1),
                             model_config=TINY_MODEL, tb_dir=tmp_path / "tb")
    assert np.isfinite(result["nll"])
    ckpt = load_checkpoint(tmp_path / "bc.pt")
    assert ckpt.method == "bc" and ckpt.meta["final_nll"] == result["nll"]
    assert ckpt.meta["init_checkpoint_id"] is None
    assert ckpt.meta["lineage"] == [{
        "method": "bc", "iterations": 1, "init": "random (seed 0)",
        "attack": "none (clean frames only)", "teacher": "sim_node.core.autopilot",
        "scenario": "S1", "seed": 0}]
    # 3 agents x 3 ticks = 9 samples: each round's episode reaches its time limit
    assert result["goal_rate_round0"] == 0.0 and result["goal_rate_round1"] == 0.0
    scalars = _tb_scalars(tmp_path / "tb")
    for tag in ("bc/nll", "bc/mean_abs_error", "bc/goal_rate", "bc/agents_ended", "bc/samples"):
        assert [step for step, _ in scalars[tag]] == [0, 1], tag
    assert scalars["bc/nll"][-1][1] == pytest.approx(result["nll"])
    assert scalars["bc/agents_ended"][0][1] == 3.0


def _tb_scalars(tb_dir: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tb_dir))
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)]
            for tag in events.Tags()["scalars"]}


@pytest.mark.slow
def test_behaviour_clone_round_without_an_ended_agent(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A round that stops before any agent ends logs that, not a goal rate of nan."""
    pytest.importorskip("pybullet")
    from test_ppo import TINY_MODEL

    from trainer.learning.train import behaviour_clone

    caplog.set_level("INFO", logger="trainer.learning.train")
    result = behaviour_clone(tmp_path / "bc.pt", BCConfig(samples=3, epochs=1, dagger_rounds=0,
                                                          max_ticks=5, num_threads=1),
                             model_config=TINY_MODEL, tb_dir=tmp_path / "tb")
    assert "goal_rate_round0" not in result and result["agents_ended"] == 0.0
    assert "no agent ended" in caplog.text and "nan" not in caplog.text
    assert "bc/goal_rate" not in _tb_scalars(tmp_path / "tb")


@pytest.mark.slow
def test_behaviour_clone_from_a_teacher_labels_its_clean_mean_and_drives_attacked(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--bc-teacher: the labels are the teacher's clean Beta means; --bc-drive-attack-steps:
    every second DAgger episode the student drives under the evaluation's attack."""
    pytest.importorskip("pybullet")
    from test_ppo import TINY_MODEL

    import trainer.learning.train as train_mod
    from attacker_node.bim import AttackConfig
    from sim_node.core.config import SimConfig
    from sim_node.core.env import IntersectionEnv
    from trainer.rollout.step import TickView, policy_step

    teacher = train_mod._seeded_model(TINY_MODEL, 1)
    student = train_mod._seeded_model(TINY_MODEL, 2)
    attacked_ticks: list[list[int]] = []
    real = train_mod.attacked_features

    def counting(model, attack, sel, *rest):  # type: ignore[no-untyped-def]
        assert model is student and attack.iterations == 2
        attacked_ticks.append(list(sel))
        return real(model, attack, sel, *rest)

    monkeypatch.setattr(train_mod, "attacked_features", counting)
    env = IntersectionEnv(SimConfig(scenario="S1", render_images=True, max_ticks=2))
    data = train_mod._CloneData()
    try:
        roll = train_mod._clone_rollouts(
            env, data, 12, np.random.default_rng(0), np.random.default_rng(1), 0.1, student,
            teacher, AttackConfig(eps=0.1, iterations=2))
    finally:
        env.close()
    # 3 agents x 2 ticks: two episodes, the second one attacked on both ticks, every agent
    assert roll["episodes"] == 2.0 and roll["attacked_agents_ended"] == 3.0
    assert attacked_ticks == [[0, 1, 2], [0, 1, 2]]
    for frame in range(len(data.labels)):
        tick = TickView(vids=[1, 2, 3], images=data.images[frame],
                        numeric=data.numeric[frame], positions=data.positions[frame],
                        yaw_rad=np.zeros(3), alive=data.alive[frame])
        want = policy_step(teacher, tick).out.mean().numpy()
        np.testing.assert_allclose(data.labels[frame], want, rtol=1e-6)


def test_cli_bc_passes_the_teacher_and_refuses_an_attack_without_a_budget(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    from test_ppo import TINY_MODEL

    import trainer.learning.train as train_mod

    teacher = tmp_path / "teacher.pt"
    ckpt_id = save_checkpoint(teacher, train_mod._seeded_model(TINY_MODEL, 1), method="rccmarl")
    seen: dict[str, object] = {}
    monkeypatch.setattr(train_mod, "behaviour_clone",
                        lambda path, cfg, **kw: seen.update(kw, cfg=cfg) or {})
    assert main(["--method", "bc", "--out", str(tmp_path / "bc"), "--bc-teacher", str(teacher),
                 "--bc-adv-eps", "0.1", "--bc-drive-attack-steps", "5"]) == 0
    assert seen["cfg"].drive_attack_steps == 5 and seen["teacher"] is not None  # type: ignore[attr-defined]
    assert seen["teacher_id"] == f"{teacher} (id {ckpt_id})"
    assert main(["--method", "bc", "--out", str(tmp_path / "bc2"),
                 "--bc-drive-attack-steps", "5"]) == 2
    assert "--bc-drive-attack-steps must be >= 0, and > 0 only with --bc-adv-eps > 0" in (
        caplog.text)
    assert "Traceback" not in caplog.text


def test_cli_bc_writes_tensorboard_under_out(tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import trainer.learning.train as train_mod

    seen: dict[str, object] = {}
    monkeypatch.setattr(train_mod, "behaviour_clone",
                        lambda path, cfg, **kw: seen.update(kw, cfg=cfg) or {})
    assert main(["--method", "bc", "--out", str(tmp_path / "bc"), "--bc-samples", "7",
                 "--seed", "3", "--threads", "1"]) == 0
    assert seen["tb_dir"] == tmp_path / "bc" / "tb"
    # every BCConfig field is an option (--bc-<field>); seed, scenario, ... are the run's
    assert seen["cfg"] == BCConfig(samples=7, seed=3, num_threads=1)


@pytest.mark.slow
def test_cli_trains_and_resumes(tmp_path: Path) -> None:
    pytest.importorskip("pybullet")
    out = tmp_path / "run"
    common = ["--method", "mappo", "--iterations", "2", "--episodes-per-iter", "1",
              "--max-ticks", "2", "--epochs", "1", "--threads", "1", "--no-progress",
              "--out", str(out)]
    assert main(common + ["--stop-after", "1"]) == 0
    assert load_checkpoint(out / "ckpt_last.pt").meta["iteration"] == 1
    assert main(common + ["--resume", str(out / "ckpt_last.pt")]) == 0
    assert load_checkpoint(out / "ckpt_last.pt").meta["iteration"] == 2
    # a different configuration cannot resume this run
    assert main([*common[:-2], "--seed", "1", "--out", str(out),
                 "--resume", str(out / "ckpt_last.pt")]) == 2


def _attacked_nll(model, data, eps: float) -> float:
    """Mean label NLL of ``data`` under a PGD-2 attack on the images (every agent attacked)."""
    from agent_node.model import images_to_tensor
    from trainer.learning.methods import pgd_images
    from trainer.learning.ppo import forward_frames
    from trainer.rollout.step import neighbour_slots

    images = np.stack(data.images)
    x = images_to_tensor(images.reshape(-1, *images.shape[2:]))
    numeric = torch.from_numpy(np.stack(data.numeric)).reshape(-1, 5)
    idx, mask = neighbour_slots(np.stack(data.positions), np.stack(data.alive),
                                model.config.max_neighbours)
    target = torch.from_numpy(np.clip(np.stack(data.labels), 0.01, 0.99)).reshape(-1, 2)

    def policy_fn(z):
        return forward_frames(model, z, numeric, torch.from_numpy(idx),
                              torch.from_numpy(mask))[0]

    with torch.no_grad():
        clean = policy_fn(x)
    adv = pgd_images(policy_fn, x, clean,
                     lambda o, _r: -o.distribution().log_prob(target), eps, 2, None,
                     torch.Generator().manual_seed(5))
    with torch.no_grad():
        return float(-policy_fn(adv).distribution().log_prob(target).mean())


def test_adversarial_cloning_fits_the_attacked_images() -> None:
    """_clone_fit with adv_eps: the labels' NLL under a PGD attack ends lower than after the
    same epochs of plain cloning from the same start (both see the same data and shuffle)."""
    from test_ppo import TINY_MODEL

    from trainer.learning.train import _clone_fit, _CloneData, _seeded_model

    rng = np.random.default_rng(0)
    data = _CloneData()
    for _ in range(12):
        # 12 ticks of 3 agents: noise images, random labels, no numeric signal. Plain cloning
        # can only fit them through pixel detail, which is exactly what an attack moves.
        data.images.append(rng.integers(0, 256, size=(3, 80, 160, 3), dtype=np.uint8))
        data.numeric.append(np.zeros((3, 5), dtype=np.float32))
        data.positions.append(rng.normal(size=(3, 2)).astype(np.float32) * 10)
        data.alive.append(np.ones(3, dtype=bool))
        data.labels.append(rng.uniform(0.2, 0.8, size=(3, 2)).astype(np.float32))
        data.samples += 3
    eps = 0.05
    result = {}
    for adv in (0.0, eps):
        model = _seeded_model(TINY_MODEL, 3)
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        _clone_fit(model, opt, data, epochs=15, minibatch=12,
                   shuffle=torch.Generator().manual_seed(1), adv_eps=adv, adv_steps=2)
        result[adv] = _attacked_nll(model, data, eps)
    assert result[eps] < result[0.0], result
