"""``python -m trainer.evaluate``: runs :func:`trainer.reporting.evaluate.main`."""

from trainer.reporting.evaluate import main

if __name__ == "__main__":
    raise SystemExit(main())
