"""Shared test helpers.

``require(condition, reason)`` skips a test whose environment is missing, but
in CI (CI=true) it fails instead, so nothing passes in CI by skipping.
"""
import os

import pytest

IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def require(condition: bool, reason: str) -> None:
    if condition:
        return
    if IN_CI:
        pytest.fail(f"environment missing in CI (CI=true): {reason}")
    pytest.skip(reason)
