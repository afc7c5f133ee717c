"""Fixtures for the operations tests (docker/, scripts/, dashboard/)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from ops_helpers import REPO


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def promtool() -> str:
    path = shutil.which("promtool")
    if path is None:
        pytest.skip("promtool not installed (apt-get install -y prometheus)")
    return path
