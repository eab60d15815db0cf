"""``python -m trainer.live_eval``: runs :func:`trainer.live.live_eval.main`."""

from trainer.live.live_eval import main

if __name__ == "__main__":
    raise SystemExit(main())
