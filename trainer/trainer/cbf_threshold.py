"""``python -m trainer.cbf_threshold``: runs :func:`trainer.learning.cbf_threshold.main`."""

from trainer.learning.cbf_threshold import main

if __name__ == "__main__":
    raise SystemExit(main())
