"""Exceptions of agent_node: one root (`AgentError`) so callers can catch the package's failures.

Every error message says what was wrong and, where possible, what to do about it.
"""

from __future__ import annotations

__all__ = ["AgentError", "CheckpointError", "ModelError"]


class AgentError(Exception):
    """Root of every error raised by agent_node (model, checkpoint, node)."""


class ModelError(AgentError):
    """Bad model configuration or inputs of the wrong shape/dtype given to the policy model."""


class CheckpointError(AgentError):
    """A checkpoint file is missing, unreadable, of another format version or does not fit."""
