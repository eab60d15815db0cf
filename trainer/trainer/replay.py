"""``python -m trainer.replay``: runs :func:`trainer.nodes.replay.main`."""

from trainer.nodes.replay import main

if __name__ == "__main__":
    raise SystemExit(main())
