"""Bag recorder and player, dataset, in-process collector, trainers and evaluation."""
