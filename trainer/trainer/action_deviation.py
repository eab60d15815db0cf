"""``python -m trainer.action_deviation``: runs :func:`trainer.live.action_deviation.main`."""

from trainer.live.action_deviation import main

if __name__ == "__main__":
    raise SystemExit(main())
