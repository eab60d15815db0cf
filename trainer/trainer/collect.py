"""``python -m trainer.collect``: runs :func:`trainer.rollout.collector.main`."""

from trainer.rollout.collector import main

if __name__ == "__main__":
    raise SystemExit(main())
