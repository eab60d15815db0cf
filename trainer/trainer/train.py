"""``python -m trainer.train``: runs :func:`trainer.learning.train.main`."""

from trainer.learning.train import main

if __name__ == "__main__":
    raise SystemExit(main())
