"""``python -m trainer.bag_compare``: runs :func:`trainer.bags.compare.main`."""

from trainer.bags.compare import main

if __name__ == "__main__":
    raise SystemExit(main())
