"""Exceptions of the trainer package: one root (`TrainerError`) for every trainer failure.

Messages say what was wrong and what to do about it. ``BagError`` (bag reading/writing) lives
with the bag code and also derives from :class:`TrainerError` there.
"""

from __future__ import annotations

__all__ = ["TrainerError", "ConfigError", "DataError"]


class TrainerError(Exception):
    """Root of every error raised by the trainer package."""


class ConfigError(TrainerError):
    """A training configuration field is out of range, or an unknown method was asked for."""


class DataError(TrainerError):
    """Experience data does not fit what a method needs (e.g. no adversarial images)."""
