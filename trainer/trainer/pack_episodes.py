"""``python -m trainer.pack_episodes``: runs :func:`trainer.reporting.records.main`."""

from trainer.reporting.records import main

if __name__ == "__main__":
    raise SystemExit(main())
