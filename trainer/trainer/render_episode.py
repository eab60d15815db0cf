"""``python -m trainer.render_episode``: runs :func:`trainer.reporting.render_episode.main`."""

from trainer.reporting.render_episode import main

if __name__ == "__main__":
    raise SystemExit(main())
