"""``python -m trainer.feature_spread``: runs :func:`trainer.reporting.feature_spread.main`."""

from trainer.reporting.feature_spread import main

if __name__ == "__main__":
    raise SystemExit(main())
