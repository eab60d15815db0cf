"""``python -m trainer.record``: runs :func:`trainer.nodes.record.main`."""

from trainer.nodes.record import main

if __name__ == "__main__":
    raise SystemExit(main())
