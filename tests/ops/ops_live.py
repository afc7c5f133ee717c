"""Running the real service and other servers for the operations tests (loopback only)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
from ops_helpers import REPO

SAMPLE_DIR = REPO / "tests" / "data" / "sample"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def http_get(url: str, timeout: float = 10.0) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def wait_until_ok(url: str, timeout_s: float, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"process exited with {proc.returncode} before {url} was ready")
        try:
            status, _ = http_get(url, timeout=2)
            if status == 200:
                return
            last = f"HTTP {status}"
        except OSError as exc:
            last = str(exc)
        time.sleep(0.5)
    raise TimeoutError(f"{url} not ready after {timeout_s:.0f} s ({last})")


@contextmanager
def running_server(
    name: str,
    command: list[str],
    ready_url: str,
    log: Path,
    timeout_s: float,
    cwd: Path,
    env: dict[str, str] | None = None,
) -> Iterator[subprocess.Popen]:
    """Start ``command`` with output to ``log``, wait for ``ready_url``, stop it on exit.

    A server that does not come up fails the test with the tail of its log.
    """
    with log.open("wb") as out:
        proc = subprocess.Popen(command, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_until_ok(ready_url, timeout_s=timeout_s, proc=proc)
    except (RuntimeError, TimeoutError) as exc:
        stop(proc)
        pytest.fail(f"{name} did not start: {exc}\n{log.read_text(errors='replace')[-3000:]}")
    try:
        yield proc
    finally:
        stop(proc)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


@dataclass(frozen=True)
class LiveService:
    url: str
    port: int
    log: Path


@dataclass(frozen=True)
class Sample:
    rgb: Path
    depth: Path

    def multipart(self) -> dict[str, tuple[str, bytes, str]]:
        return {
            "rgb": ("rgb.png", self.rgb.read_bytes(), "image/png"),
            "depth": ("depth.png", self.depth.read_bytes(), "image/png"),
        }


def service_env(**extra: str) -> dict[str, str]:
    """The environment for a service subprocess: none of the developer's MMRNET_* settings."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MMRNET_")}
    env.update(
        {"MMRNET_WARMUP_RUNS": "1", "MMRNET_INTRA_OP_THREADS": "2", "MMRNET_LOG_LEVEL": "warning"}
    )
    env.update(extra)
    return env


def post_segment(url: str, sample: Sample, request_id: str | None = None) -> dict:
    """POST /v1/segment with the sample scene; returns the JSON body."""
    import httpx

    headers = {"X-Request-ID": request_id} if request_id else {}
    response = httpx.post(
        f"{url}/v1/segment", files=sample.multipart(), headers=headers, timeout=60
    )
    assert response.status_code == 200, response.text[:500]
    return json.loads(response.text)
