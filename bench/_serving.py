"""A real ``mmrnet serve`` on localhost for the benchmarks that measure the service over HTTP.

One uvicorn worker, in the process this starts (so its PID is the server's, for /proc), with
the caller's ``MMRNET_*`` settings only: none of this shell's leak in.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def service(
    model: Path, port: int, settings: Mapping[str, str] | None = None
) -> Iterator[tuple[subprocess.Popen, Path]]:
    """``mmrnet serve --model model`` on 127.0.0.1:``port`` with ``settings`` (``MMRNET_*``
    variables; the rest default), until ready; its output goes to a log file."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MMRNET_")}
    env.update({"MMRNET_LOG_LEVEL": "warning", "MMRNET_WARMUP_RUNS": "2", **(settings or {})})
    cmd = [sys.executable, "-m", "service.cli", "serve", "--model", str(model)]
    cmd += ["--host", "127.0.0.1", "--port", str(port)]
    log = Path(tempfile.mkdtemp(prefix="bench-service-")) / "service.log"
    with log.open("wb") as out:  # a file, not a pipe: a full pipe would stall the service
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"service exited: {log.read_text()[-2000:]}")
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        else:
            raise RuntimeError("service not ready after 180 s")
        yield proc, log
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
