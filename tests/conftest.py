"""Shared pytest setup: the system-test harness fixture (see tests/harness.py)."""

from harness import pytest_runtest_makereport, ros_system  # noqa: F401  (fixtures/hooks)
