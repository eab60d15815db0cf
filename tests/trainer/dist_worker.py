"""One rank of tests/trainer/test_distributed.py, started by torchrun (not a test module).

``torchrun --nproc-per-node 2 tests/trainer/dist_worker.py METHOD OUT``: rank r updates the
tiny model on its own fake episode ``r`` (one epoch, one minibatch) and saves its parameters,
multipliers and statistics to ``OUT/rank{r}.pt``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # test_ppo's fixtures

from test_ppo import TINY_MODEL, fake_episode, tiny_config  # noqa: E402

from agent_node.model import UniversalPolicy  # noqa: E402
from trainer.learning import ppo  # noqa: E402
from trainer.learning.distributed import init_from_env  # noqa: E402


def main() -> None:
    method, out = sys.argv[1], Path(sys.argv[2])
    world = init_from_env()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = UniversalPolicy(TINY_MODEL)
    world.broadcast_module_(model)
    cfg = tiny_config(method, num_minibatches=1, update_epochs=1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    batch = ppo.build_batch([fake_episode(world.rank, ticks=6)], cfg)
    mult = ppo.Multipliers(0.01, 0.01)
    stats = ppo.ppo_update(model, opt, batch, cfg, mult, torch.Generator().manual_seed(0),
                           world)
    torch.save({"params": {k: v.detach().clone() for k, v in model.state_dict().items()},
                "alpha": mult.alpha, "beta": mult.beta, "stats": stats},
               out / f"rank{world.rank}.pt")
    world.close()


if __name__ == "__main__":
    main()
