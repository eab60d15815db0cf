"""``python -m trainer.verdicts``: runs :func:`trainer.reporting.verdicts.main`."""

from trainer.reporting.verdicts import main

if __name__ == "__main__":
    raise SystemExit(main())
