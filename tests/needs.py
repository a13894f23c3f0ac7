"""What a test module needs from the machine: a skip that says what is missing and how to install
it, or, under CI (CI=true), a failure. `make test` installs chromium, playwright and ray, so a CI
run that would skip them is a broken install that a green suite would hide."""

from __future__ import annotations

import os

import pytest


def missing(what: str, install: str) -> None:
    """Skip the calling test module because `what` is missing, naming the `install` step; fail the
    run instead when the CI environment variable is "true"."""
    message = f"{what} is missing; install it with: {install}"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true and {message}", pytrace=False)
    pytest.skip(message, allow_module_level=True)
