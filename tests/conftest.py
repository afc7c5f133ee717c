"""Shared fixtures: the bundled ONNX model, app clients, RGB-D scenes and encoders.

API tests drive the real app with the real bundled model (no mocks); they skip with a clear
reason if ``models/mmrnet_default.onnx`` has not been exported yet.
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
# MMRNET_TEST_MODEL runs the suite against another export that follows the same contract.
MODEL_PATH = Path(os.environ.get("MMRNET_TEST_MODEL", REPO / "models" / "mmrnet_default.onnx"))
SAMPLE_DIR = REPO / "tests" / "data" / "sample"


def png_bytes(img: np.ndarray) -> bytes:
    """Encode uint8 RGB [H, W, 3] (converted to BGR for OpenCV) or a uint8/uint16 [H, W] map."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def synthetic_scene(
    height: int = 480, width: int = 640, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """A bin with a few boxes and cylinders: RGB uint8 [H, W, 3], depth uint16 mm [H, W]."""
    rng = np.random.default_rng(seed)
    rgb = np.empty((height, width, 3), np.uint8)
    rgb[:] = (150, 130, 105)
    rgb = np.clip(rgb + rng.normal(0, 6, rgb.shape), 0, 255).astype(np.uint8)
    depth = np.full((height, width), 900, np.uint16)
    s = width / 640
    for k in range(6):
        cx, cy = int((90 + 95 * k) * s), int((140 + 160 * (k % 2)) * s)
        w, h = int((50 + 10 * k) * s), int((60 + 5 * k) * s)
        colour = tuple(int(c) for c in rng.integers(20, 235, 3))
        if k % 2:
            cv2.ellipse(rgb, (cx, cy), (w // 2, h // 2), 0, 0, 360, colour, -1)
            cv2.ellipse(depth, (cx, cy), (w // 2, h // 2), 0, 0, 360, 900 - 60 - 10 * k, -1)
        else:
            cv2.rectangle(rgb, (cx - w // 2, cy - h // 2), (cx + w // 2, cy + h // 2), colour, -1)
            cv2.rectangle(
                depth, (cx - w // 2, cy - h // 2), (cx + w // 2, cy + h // 2), 900 - 80 - 5 * k, -1
            )
    holes = rng.random(depth.shape) < 0.03  # sensor dropouts
    depth[holes] = 0
    return rgb, depth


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


def files_of(**parts: bytes | None) -> dict[str, tuple[str, bytes, str]]:
    """Multipart ``files=`` for httpx from rgb=..., depth=... bytes (None parts are left out)."""
    names = {"rgb": "rgb.png", "depth": "depth.png"}
    return {
        k: (names.get(k, k), v, "application/octet-stream")
        for k, v in parts.items()
        if v is not None
    }
