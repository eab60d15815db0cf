"""``python -m trainer.bag_repair``: runs :func:`trainer.bags.repair.main`."""

from trainer.bags.repair import main

if __name__ == "__main__":
    raise SystemExit(main())
