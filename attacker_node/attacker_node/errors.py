"""Exceptions of attacker_node: one root, raised with a message saying what to fix."""

from __future__ import annotations

__all__ = ["AttackError"]


class AttackError(Exception):
    """Root of every error raised by attacker_node (bad attack config, inputs or loss)."""
