"""Shared fixtures: the bundled ONNX model, app clients, RGB-D scenes and encoders.

API tests drive the real app with the real bundled model (no mocks); they skip with a clear
reason if ``models/mmrnet_default.onnx`` has not been exported yet.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from api_helpers import png_bytes, synthetic_scene

REPO = Path(__file__).resolve().parent.parent
# MMRNET_TEST_MODEL runs the suite against another export that follows the same contract.
MODEL_PATH = Path(os.environ.get("MMRNET_TEST_MODEL", REPO / "models" / "mmrnet_default.onnx"))
SAMPLE_DIR = REPO / "tests" / "data" / "sample"


@pytest.fixture(scope="session")
def scene() -> tuple[np.ndarray, np.ndarray]:
    """The repo's sample RGB-D scene if present (from ``mmrnet sim``), else a synthetic one."""
    rgb_path, depth_path = SAMPLE_DIR / "rgb.png", SAMPLE_DIR / "depth.png"
    if rgb_path.is_file() and depth_path.is_file():
        rgb = cv2.cvtColor(cv2.imread(str(rgb_path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        return rgb, depth
    return synthetic_scene()


@pytest.fixture(scope="session")
def scene_files(scene: tuple[np.ndarray, np.ndarray]) -> dict[str, bytes]:
    rgb, depth = scene
    return {"rgb": png_bytes(rgb), "depth": png_bytes(depth)}


@pytest.fixture(scope="session")
def model_path() -> Path:
    if not MODEL_PATH.is_file():
        pytest.skip(f"bundled model {MODEL_PATH} not exported yet")
    return MODEL_PATH


def _settings(model_path: Path, **overrides: Any):
    from service.settings import Settings

    base: dict[str, Any] = {
        "model_path": model_path,
        "warmup_runs": 1,
        "intra_op_threads": 2,
        "api_key": None,
        "max_concurrency": 1,
        "max_queue": 4,
    }
    base.update(overrides)
    # init kwargs beat MMRNET_* variables of the developer's shell
    return Settings(**base)


@pytest.fixture
def make_client(model_path: Path) -> Iterator[Callable[..., Any]]:
    """Factory: ``make_client(**settings_overrides)`` -> a started TestClient (lifespan ran)."""
    from fastapi.testclient import TestClient

    from service.api.main import create_app

    with ExitStack() as stack:

        def make(**overrides: Any) -> TestClient:
            settings = _settings(overrides.pop("model_path", model_path), **overrides)
            client = TestClient(create_app(settings), raise_server_exceptions=False)
            return stack.enter_context(client)

        yield make


@pytest.fixture(scope="module")
def client(model_path: Path) -> Iterator[Any]:
    """One app with default settings, shared by a test module (loads the model once)."""
    from fastapi.testclient import TestClient

    from service.api.main import create_app

    with TestClient(create_app(_settings(model_path)), raise_server_exceptions=False) as c:
        yield c


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Iterator[None]:
    """In CI a skip is a failure: CI installs every tool, so a skip means a broken setup."""
    outcome = yield
    report = outcome.get_result()
    if os.environ.get("CI") and report.skipped and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        report.longrepr = f"skipped in CI: {report.longrepr}"
