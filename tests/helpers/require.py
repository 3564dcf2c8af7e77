"""Tests that need real data, weights or a browser: skipped on a machine without them, failed
under CI (``AFFCORRS_REQUIRE_DATA=1``, set by ``.ci/run``), so a broken loader cannot skip
itself green.

Use ``@pytest.mark.needs(AVAILABLE, "what is missing and how to get it")`` (checked at set-up
by ``tests/conftest.py``), or call :func:`missing` inside a test.
"""

from __future__ import annotations

import os
from typing import NoReturn

import pytest

REQUIRE_ENV = "AFFCORRS_REQUIRE_DATA"


def required() -> bool:
    """Whether a missing input fails the test instead of skipping it."""
    return os.environ.get(REQUIRE_ENV, "") == "1"


def missing(reason: str) -> NoReturn:
    """Skip, or under ``$AFFCORRS_REQUIRE_DATA=1`` fail, naming what is missing."""
    if required():
        pytest.fail(f"{reason} (${REQUIRE_ENV}=1: a test that needs it fails instead of skipping)", pytrace=False)
    pytest.skip(reason)
