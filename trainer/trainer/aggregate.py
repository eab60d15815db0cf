"""``python -m trainer.aggregate``: runs :func:`trainer.reporting.aggregate.main`."""

from trainer.reporting.aggregate import main

if __name__ == "__main__":
    raise SystemExit(main())
