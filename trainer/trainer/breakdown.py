"""``python -m trainer.breakdown``: runs :func:`trainer.reporting.breakdown.main`."""

from trainer.reporting.breakdown import main

if __name__ == "__main__":
    raise SystemExit(main())
