"""``python -m trainer.pack_episodes``: runs :func:`trainer.reporting.pack_episodes.main`."""

from trainer.reporting.pack_episodes import main

if __name__ == "__main__":
    raise SystemExit(main())
