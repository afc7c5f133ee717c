"""Fixtures for the operations tests (docker/, scripts/, dashboard/).

``live_service`` starts the real service (``python -m service.cli serve``) on a free loopback
port with the bundled model (or ``MMRNET_TEST_MODEL``); it skips, like the API tests, when the
model has not been exported yet. Everything binds to 127.0.0.1 and every wait is bounded.
"""

from __future__ import annotations

import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from ops_helpers import REPO
from ops_live import SAMPLE_DIR, LiveService, Sample, free_port, running_server, service_env


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def promtool() -> str:
    path = shutil.which("promtool")
    if path is None:
        pytest.skip("promtool not installed (apt-get install -y prometheus)")
    return path


@pytest.fixture(scope="session")
def sample(scene_files: dict[str, bytes], tmp_path_factory: pytest.TempPathFactory) -> Sample:
    """tests/data/sample/{rgb,depth}.png, or the shared synthetic scene written to disk."""
    rgb, depth = SAMPLE_DIR / "rgb.png", SAMPLE_DIR / "depth.png"
    if rgb.is_file() and depth.is_file():
        return Sample(rgb, depth)
    out = tmp_path_factory.mktemp("sample")
    (out / "rgb.png").write_bytes(scene_files["rgb"])
    (out / "depth.png").write_bytes(scene_files["depth"])
    return Sample(out / "rgb.png", out / "depth.png")


@pytest.fixture(scope="session")
def live_service(
    model_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[LiveService]:
    """The real service as a subprocess on a free loopback port (one for the whole session)."""
    port = free_port()
    log = tmp_path_factory.mktemp("service") / "service.log"
    url = f"http://127.0.0.1:{port}"
    command = [sys.executable, "-m", "service.cli", "serve", "--model", str(model_path)]
    command += ["--host", "127.0.0.1", "--port", str(port)]
    with running_server("service", command, f"{url}/readyz", log, 180, REPO, service_env()):
        yield LiveService(url, port, log)
