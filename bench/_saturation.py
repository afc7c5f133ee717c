"""Section 3 of bench_service.py: the raw model's rate, a real service under load, and where
each request's CPU goes.

On a machine whose cores the model already fills, served/raw is bounded by CPU, not by
scheduling: a served request costs the model's CPU plus decode, preprocessing, paste, JSON and
HTTP on the same cores. So besides the rates this measures the CPU behind them (the server's
from /proc, the load generator's from getrusage, the raw model's from process_time) and prints
the ceiling they set.
"""

from __future__ import annotations

import http.client
import os
import resource
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
from _serving import free_port, service

from service.inference.session import OnnxModel


@dataclass(frozen=True)
class Rate:
    """A throughput measurement and the CPU seconds behind each unit of it."""

    per_s: float  # runs or requests per second
    cpu_s: float  # CPU seconds (all threads, user + system) per run or request
    client_cpu_s: float = 0.0  # the load generator's, per request (it shares the cores)
    codes: dict[int, int] | None = None  # HTTP status counts


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far, all its threads (/proc/pid/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def own_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def in_threads(worker: Callable[[int], None], n: int) -> None:
    """``worker(0)`` ... ``worker(n - 1)`` on ``n`` threads at once, until all return."""
    threads = [threading.Thread(target=worker, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def raw_model_rate(
    model: OnnxModel, concurrency: int, seconds: float, inputs: tuple[np.ndarray, np.ndarray]
) -> Rate:
    """Runs/s of ``model`` with ``concurrency`` calls at once, on ``inputs`` (the upload's own
    model tensors, so that the heads work on the served request's detections): what
    MMRNET_MAX_CONCURRENCY x MMRNET_INTRA_OP_THREADS can reach with nothing but the model to do.
    """
    runs = [0] * concurrency
    stop = time.perf_counter() + seconds

    def worker(k: int) -> None:
        while time.perf_counter() < stop:
            model.run(*inputs, (1.0, 1.0))
            runs[k] += 1

    cpu0, t0 = time.process_time(), time.perf_counter()
    in_threads(worker, concurrency)
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    return Rate(sum(runs) / wall, cpu / max(sum(runs), 1))


@contextmanager
def serving(
    model_path: Path, threads: int, concurrency: int, queue: int, safety_policy: str
) -> Iterator[tuple[str, int]]:
    """A real service in this configuration on localhost; yields its URL and PID."""
    port = free_port()
    settings = {
        "MMRNET_INTRA_OP_THREADS": str(threads),
        "MMRNET_MAX_CONCURRENCY": str(concurrency),
        "MMRNET_MAX_QUEUE": str(queue),
        "MMRNET_SAFETY_POLICY": safety_policy,  # "mc" where the model has no risk file
    }
    with service(model_path, port, settings) as (proc, _):
        yield f"http://127.0.0.1:{port}", proc.pid


def http_round_trip(base: str, files: dict, reps: int) -> tuple[float, float]:
    """Median ms of one POST /v1/segment at a time: the client's wall time, and what it adds to
    the pipeline's own ``timings_ms.total`` (HTTP, multipart, JSON, both sides)."""
    import httpx

    walls, added = [], []
    with httpx.Client(base_url=base, timeout=30) as c:
        for i in range(reps + 1):
            t0 = time.perf_counter()
            r = c.post("/v1/segment", files=files)
            wall = (time.perf_counter() - t0) * 1e3
            r.raise_for_status()
            if i:  # the first request warms the connection
                walls.append(wall)
                added.append(wall - r.json()["timings_ms"]["total"])
    return float(np.median(walls)), float(np.median(added))


def http_rate(base: str, pid: int, files: dict, seconds: float, clients: int) -> Rate:
    """Requests/s of POST /v1/segment at saturation, ``clients`` at once, and the server's and
    the load generator's CPU per answered request."""
    import httpx

    # The load generator shares the service's cores, so what it spends is taken from the
    # service being measured: the multipart body is encoded once, and each client is a
    # keep-alive stdlib connection (~1 ms of CPU a request here, against ~11 ms for httpx).
    upload = httpx.Request("POST", f"{base}/v1/segment", files=files)
    body, headers = upload.read(), {"content-type": upload.headers["content-type"]}
    url = urlsplit(base)
    codes: dict[int, int] = {}
    lock = threading.Lock()
    stop = time.perf_counter() + seconds

    def worker(_: int) -> None:
        conn = http.client.HTTPConnection(url.hostname or "127.0.0.1", url.port, timeout=30)
        try:
            while time.perf_counter() < stop:
                conn.request("POST", "/v1/segment", body=body, headers=headers)
                response = conn.getresponse()
                response.read()
                with lock:
                    codes[response.status] = codes.get(response.status, 0) + 1
        finally:
            conn.close()

    server0, client0, t0 = process_cpu_s(pid), own_cpu_s(), time.perf_counter()
    in_threads(worker, clients)
    wall = time.perf_counter() - t0
    answered = max(codes.get(200, 0), 1)
    return Rate(
        codes.get(200, 0) / wall,
        (process_cpu_s(pid) - server0) / answered,
        (own_cpu_s() - client0) / answered,
        codes,
    )


@dataclass(frozen=True)
class Round:
    raw: Rate
    served: Rate

    @property
    def ratio(self) -> float:
        return self.served.per_s / self.raw.per_s

    @property
    def ceiling(self) -> float:
        """The ratio the CPU allows: a raw run's CPU over a served request's (the load
        generator's included: it shares the cores)."""
        return self.raw.cpu_s / (self.served.cpu_s + self.served.client_cpu_s)


def saturation_rounds(
    base: str,
    pid: int,
    model: OnnxModel,
    concurrency: int,
    inputs: tuple[np.ndarray, np.ndarray],
    files: dict,
    seconds: float,
    clients: int,
    rounds: int,
) -> list[Round]:
    """``rounds`` of the raw model (in this process, the server idle) then the service at
    saturation, in turn, so that a change in the machine's speed (this VM's varies by tens of
    percent over minutes) hits both sides of each ratio alike."""
    return [
        Round(
            raw_model_rate(model, concurrency, seconds, inputs),
            http_rate(base, pid, files, seconds, clients),
        )
        for _ in range(rounds)
    ]
