"""Data-parallel training on torch.distributed: 2 gloo ranks on loopback through torchrun.

- one update on 2 ranks leaves identical parameters on both, equal (to float tolerance) to a
  single-process update on the union of the two ranks' experience (MAPPO and risk-only; for
  R-CCMARL and ERNIE the attacks' random starts come from each rank's own generator, so their
  update cannot equal the single-process one, only agree across ranks);
- a 2-rank CLI run, split with --stop-after and --resume, ends bit for bit where the same run in
  one go ends, and writes one checkpoint and one curves.csv;
- evaluation split over 2 ranks gathers the same results.json as one process;
- a bad world size or an unreachable rendezvous is one line and exit 2.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_ppo import TINY_MODEL, fake_episode, tiny_config

from agent_node.checkpoint import load_checkpoint
from agent_node.model import UniversalPolicy
from trainer.learning import ppo

pytestmark = pytest.mark.slow
HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _env() -> dict[str, str]:
    env = dict(os.environ, MASTER_ADDR="127.0.0.1", GLOO_SOCKET_IFNAME="lo",
               OMP_NUM_THREADS="1")
    paths = [str(REPO / p) for p in ("sim_node", "agent_node", "attacker_node", "trainer")]
    env["PYTHONPATH"] = os.pathsep.join([*paths, env.get("PYTHONPATH", "")])
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_PORT"):
        env.pop(k, None)
    return env


def _torchrun(args: list[str], timeout: float = 300) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
           "--master-addr", "127.0.0.1", "--master-port", str(_free_port()), *args]
    return subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=timeout,
                          cwd=REPO)


@pytest.mark.parametrize("method", ["mappo", "risk_only", "rccmarl"])
def test_two_rank_update_equals_the_union_update(tmp_path: Path, method: str) -> None:
    res = _torchrun([str(HERE / "dist_worker.py"), method, str(tmp_path)])
    assert res.returncode == 0, res.stderr[-2000:]
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=False)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=False)
    for name, value in r0["params"].items():
        assert torch.equal(value, r1["params"][name]), name  # the ranks never drift apart
    assert (r0["alpha"], r0["beta"]) == (r1["alpha"], r1["beta"])
    if method == "rccmarl":
        return  # per-rank attack noise: no single-process twin (module docstring)
    torch.manual_seed(0)
    model = UniversalPolicy(TINY_MODEL)
    start = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = tiny_config(method, num_minibatches=1, update_epochs=1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    union = ppo.build_batch([fake_episode(0, ticks=6), fake_episode(1, ticks=6)], cfg)
    ppo.ppo_update(model, opt, union, cfg, ppo.Multipliers(0.01, 0.01),
                   torch.Generator().manual_seed(0))
    moved = 0.0
    for name, value in model.state_dict().items():
        torch.testing.assert_close(r0["params"][name], value, atol=2e-6, rtol=1e-5)
        moved += float((value - start[name]).abs().sum())
    assert moved > 0.0  # the update did something to compare


def test_two_rank_cli_run_resumes_exactly(tmp_path: Path) -> None:
    common = ["-m", "trainer.train", "--method", "risk_only", "--iterations", "2",
              "--episodes-per-iter", "1", "--max-ticks", "4", "--epochs", "1",
              "--minibatches", "2", "--critic-warmup", "1", "--threads", "1", "--no-progress"]
    full = _torchrun([*common, "--out", str(tmp_path / "full")])
    assert full.returncode == 0, full.stderr[-2000:]
    part = _torchrun([*common, "--out", str(tmp_path / "part"), "--stop-after", "1"])
    assert part.returncode == 0, part.stderr[-2000:]
    rest = _torchrun([*common, "--out", str(tmp_path / "part"), "--resume",
                      str(tmp_path / "part" / "ckpt_last.pt")])
    assert rest.returncode == 0, rest.stderr[-2000:]
    a = load_checkpoint(tmp_path / "full" / "ckpt_last.pt")
    b = load_checkpoint(tmp_path / "part" / "ckpt_last.pt")
    assert a.checkpoint_id == b.checkpoint_id  # the weights' hash: bit for bit
    state = a.meta["trainer_state"]
    assert state["world_size"] == 2 and len(state["ranks"]) == 2
    rows = (tmp_path / "full" / "curves.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2"]
    # each iteration saw both ranks' episodes
    header = rows[0].split(",")
    assert float(rows[2].split(",")[header.index("episodes")]) == 2.0
    # one log: rank 0 alone writes the iteration lines
    assert full.stderr.count("iter 2/2") == 1


def test_resume_with_another_world_size_is_refused(tmp_path: Path) -> None:
    common = ["-m", "trainer.train", "--method", "mappo", "--iterations", "2",
              "--episodes-per-iter", "1", "--max-ticks", "4", "--epochs", "1",
              "--minibatches", "2", "--critic-warmup", "0", "--threads", "1", "--no-progress"]
    part = _torchrun([*common, "--out", str(tmp_path / "run"), "--stop-after", "1"])
    assert part.returncode == 0, part.stderr[-2000:]
    one = subprocess.run([sys.executable, *common, "--out", str(tmp_path / "run"), "--resume",
                          str(tmp_path / "run" / "ckpt_last.pt")], env=_env(),
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert one.returncode == 2
    assert "trained with 2 rank(s), this run has 1" in one.stderr
    assert "Traceback" not in one.stderr


def test_distributed_evaluation_gathers_the_one_process_results(tmp_path: Path) -> None:
    ckpt = tmp_path / "policy.pt"
    from agent_node.checkpoint import save_checkpoint

    torch.manual_seed(0)
    save_checkpoint(ckpt, UniversalPolicy(TINY_MODEL), method="mappo")
    args = ["-m", "trainer.evaluate", "--checkpoints", str(ckpt), "--labels", "T",
            "--episodes", "3", "--max-ticks", "5", "--iterations", "1",
            "--conditions", "none,agent2", "--seed", "7"]
    res = _torchrun([*args, "--out", str(tmp_path / "two")])
    assert res.returncode == 0, res.stderr[-2000:]
    one = subprocess.run([sys.executable, *args, "--out", str(tmp_path / "one")], env=_env(),
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert one.returncode == 0, one.stderr[-2000:]
    a = json.loads((tmp_path / "one" / "results.json").read_text())
    b = json.loads((tmp_path / "two" / "results.json").read_text())
    # One process resumes the two-rank folder: both ranks' records are read back, none is run.
    again = subprocess.run([sys.executable, *args, "--out", str(tmp_path / "two"), "--resume"],
                           env=_env(), capture_output=True, text=True, timeout=300, cwd=REPO)
    assert again.returncode == 0, again.stderr[-2000:]
    assert sorted(p.name for p in (tmp_path / "two").glob("episodes*.jsonl")) == [
        "episodes.rank0.jsonl", "episodes.rank1.jsonl"]
    c = json.loads((tmp_path / "two" / "results.json").read_text())
    assert c["reused_episodes"] == 6 and c["seconds_per_episode"] == {}
    for d in (a, b, c):
        d.pop("seconds_per_episode")
        d.pop("world_size", None)
        d.pop("reused_episodes")
    assert a == b == c


def _bad_env_run(extra: dict[str, str]) -> subprocess.CompletedProcess[str]:
    env = {**_env(), **extra}
    return subprocess.run([sys.executable, "-m", "trainer.train", "--method", "mappo",
                           "--iterations", "1", "--out", "/nonexistent/never-written"],
                          env=env, capture_output=True, text=True, timeout=120, cwd=REPO)


def test_bad_world_size_is_one_line() -> None:
    res = _bad_env_run({"WORLD_SIZE": "2", "RANK": "5", "MASTER_PORT": "29999"})
    assert res.returncode == 2
    assert "RANK=5 is not in 0..WORLD_SIZE-1" in res.stderr
    assert "Traceback" not in res.stderr


def test_unreachable_rendezvous_is_one_line() -> None:
    # Rank 1 of 2 with nobody serving the store on that port.
    res = _bad_env_run({"WORLD_SIZE": "2", "RANK": "1", "MASTER_PORT": str(_free_port()),
                        "RCCMARL_DIST_TIMEOUT_S": "3"})
    assert res.returncode == 2
    assert "cannot join the process group at 127.0.0.1" in res.stderr
    assert "Traceback" not in res.stderr
