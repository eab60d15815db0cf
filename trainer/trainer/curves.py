"""``python -m trainer.curves``: runs :func:`trainer.learning.curves.main`."""

from trainer.learning.curves import main

if __name__ == "__main__":
    raise SystemExit(main())
