"""``python -m trainer.ship``: runs :func:`trainer.learning.ship.main`."""

from trainer.learning.ship import main

if __name__ == "__main__":
    raise SystemExit(main())
