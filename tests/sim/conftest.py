"""Fixtures of the sim_node core tests: environments that are always closed."""

from __future__ import annotations

from typing import Callable, Iterator

import pytest

from sim_node.core.config import SimConfig
from sim_node.core.env import IntersectionEnv


@pytest.fixture
def make_env() -> Iterator[Callable[..., IntersectionEnv]]:
    """Factory: make_env(**SimConfig fields) -> IntersectionEnv, closed after the test."""
    made: list[IntersectionEnv] = []

    def factory(**kwargs: object) -> IntersectionEnv:
        env = IntersectionEnv(SimConfig(**kwargs))  # type: ignore[arg-type]
        made.append(env)
        return env

    yield factory
    for env in made:
        env.close()
