"""``python -m trainer.aggregate``: runs :func:`trainer.reporting.seeds.main`."""

from trainer.reporting.seeds import main

if __name__ == "__main__":
    raise SystemExit(main())
