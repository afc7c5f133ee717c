"""Issue 12 over a real socket: the service (uvicorn + the bundled model, in this process) on
127.0.0.1 against stalled uploads, unfinished headers, protocol garbage, too many connections,
disconnects and clients that do not back off.

Every test is bounded: small counts, short timeouts (the server's are set to about a second),
socket timeouts on every read, and the server stops at the end of the module.
"""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from api_helpers import metric

from service.api.main import create_app
from service.api.serve import uvicorn_options
from service.settings import Settings

SAMPLE = Path(__file__).resolve().parent / "data" / "sample"
BOUNDARY = "mmrnet-test-boundary"

# The module's server: one slot and two queue places, timeouts of about a second.
LIMITS: dict[str, Any] = {
    "max_concurrency": 1,
    "max_queue": 2,
    "upload_timeout_s": 4.0,
    "upload_min_bytes_per_s": 16 * 1024,
    "upload_rate_grace_s": 0.5,
    "header_timeout_s": 1.0,
    "keepalive_timeout_s": 1,
    "max_connections": 12,
    "shutdown_grace_s": 1.0,
}


@dataclass
class Live:
    url: str
    port: int
    app: Any
    loop: asyncio.AbstractEventLoop

    @property
    def state(self) -> Any:
        return self.app.state.mmrnet

    def metrics(self) -> str:
        return httpx.get(f"{self.url}/metrics", timeout=10).text


def settings_for(model_path: Path, **overrides: Any) -> Settings:
    base: dict[str, Any] = {
        "model_path": model_path,
        "warmup_runs": 1,
        "intra_op_threads": 2,
        "api_key": None,
        "log_level": "warning",
    }
    return Settings(**{**base, **overrides})


@contextmanager
def loopback_server(settings: Settings) -> Iterator[Live]:
    """The app under uvicorn with the service's own options, on a free 127.0.0.1 port, in a
    thread; stopped (bounded) on exit."""
    app = create_app(settings)
    config = uvicorn.Config(
        app, host="127.0.0.1", port=0, log_level="warning", **uvicorn_options(settings)
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="loopback-uvicorn", daemon=True)
    thread.start()
    deadline = time.monotonic() + 120
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            pytest.fail("loopback server did not start")
        time.sleep(0.05)
    listener = server.servers[0]
    port = listener.sockets[0].getsockname()[1]
    try:
        yield Live(f"http://127.0.0.1:{port}", port, app, listener.get_loop())
    finally:
        server.should_exit = True
        thread.join(timeout=30)


@pytest.fixture(scope="module")
def live(model_path: Path) -> Iterator[Live]:
    with loopback_server(settings_for(model_path, **LIMITS)) as s:
        assert httpx.get(f"{s.url}/readyz", timeout=10).status_code == 200
        yield s


@pytest.fixture(scope="module")
def sample_files() -> dict[str, bytes]:
    return {"rgb": (SAMPLE / "rgb.png").read_bytes(), "depth": (SAMPLE / "depth.png").read_bytes()}


def multipart(files: dict[str, bytes]) -> bytes:
    out = b""
    for name, data in files.items():
        out += (
            (
                f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{name}"; '
                f'filename="{name}.png"\r\nContent-Type: image/png\r\n\r\n'
            ).encode()
            + data
            + b"\r\n"
        )
    return out + f"--{BOUNDARY}--\r\n".encode()


def request_head(body_len: int, request_id: str | None = None) -> bytes:
    rid = f"X-Request-Id: {request_id}\r\n" if request_id else ""
    return (
        f"POST /v1/segment HTTP/1.1\r\nHost: 127.0.0.1\r\n{rid}"
        f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\n"
        f"Content-Length: {body_len}\r\n\r\n"
    ).encode()


def read_response(
    sock: socket.socket, timeout_s: float, data: bytes = b""
) -> tuple[int, dict[str, str], bytes]:
    """(status, headers, body) of one response (``data``: its start, already read), reading
    until it is complete, EOF or ``timeout_s``; status 0 when nothing came."""
    sock.settimeout(0.2)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            if b"\r\n\r\n" in data and _complete(data):
                break
            continue
        except OSError:
            break
        if not chunk:
            break
        data += chunk
        if _complete(data):
            break
    if b"\r\n\r\n" not in data:
        return 0, {}, data
    head, body = data.split(b"\r\n\r\n", 1)
    lines = head.decode("latin-1").split("\r\n")
    headers = dict(line.lower().split(": ", 1) for line in lines[1:] if ": " in line)
    return int(lines[0].split()[1]), headers, body


def _complete(data: bytes) -> bool:
    head, _, body = data.partition(b"\r\n\r\n")
    for line in head.decode("latin-1").lower().split("\r\n"):
        if line.startswith("content-length:"):
            return len(body) >= int(line.split(":")[1])
    return False


def error_code(body: bytes) -> str:
    return json.loads(body)["error"]["code"]


def wait_for(predicate: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


@contextmanager
def held_slots(live: Live, n: int = 1) -> Iterator[None]:
    """Occupy ``n`` inference slots with jobs that wait until the block ends, as slow
    requests would."""
    release = threading.Event()
    limiter = live.state.limiter

    async def hold() -> None:
        limiter.admit()
        await limiter.run(lambda: release.wait(20), live.loop.time() + 30, measure=False)

    futures = [asyncio.run_coroutine_threadsafe(hold(), live.loop) for _ in range(n)]
    assert wait_for(lambda: limiter.admitted >= n, 5)
    try:
        yield
    finally:
        release.set()
        for f in futures:
            f.result(timeout=10)


def slow_uploader(live: Live, body: bytes, stop: threading.Event, results: list) -> None:
    """An attacker: uploads at ~1 KB/s, reconnecting whenever the server ends the upload."""
    while not stop.is_set():
        with socket.create_connection(("127.0.0.1", live.port), timeout=5) as sock:
            sock.sendall(request_head(len(body)))
            sent, status, code = 0, 0, ""
            sock.settimeout(0.25)
            while not stop.is_set() and sent < len(body):
                try:
                    sock.sendall(body[sent : sent + 256])
                    sent += 256
                    answer = sock.recv(65536)  # the server answers (and closes) when it cuts us
                except TimeoutError:
                    continue
                except OSError:
                    break
                if answer:
                    status, _, tail = read_response(sock, 2.0, answer)
                    code = error_code(tail) if tail.startswith(b"{") else ""
                    break
            results.append((status, code))


def test_stalled_uploads_do_not_starve_other_clients(live: Live, sample_files) -> None:
    """Finding 1: four clients trickling 1 KB/s (more than the slot and the queue places)
    must not make anyone else's request a 503; they get a 408 ``upload_too_slow``."""
    body = multipart(sample_files)
    stop, results = threading.Event(), []
    attackers = [
        threading.Thread(target=slow_uploader, args=(live, body, stop, results)) for _ in range(4)
    ]
    for t in attackers:
        t.start()
    try:
        time.sleep(0.3)  # the attackers are connected and uploading
        codes = []
        for _ in range(3):
            r = httpx.post(f"{live.url}/v1/segment", files=sample_files, timeout=20)
            codes.append(r.status_code)
            time.sleep(0.2)
    finally:
        stop.set()
        for t in attackers:
            t.join(timeout=10)
    assert codes == [200, 200, 200], codes
    cut = [r for r in results if r[0]]
    assert cut, "the server never cut a slow upload off"
    assert all(r == (408, "upload_too_slow") for r in cut), results


@pytest.mark.parametrize("trickle", [False, True], ids=["stalled", "trickling"])
def test_unfinished_headers_get_408_and_close(live: Live, trickle: bool) -> None:
    """Finding 1: a connection that never finishes its headers is closed within the header
    timeout (1 s here), with a JSON 408, also when it keeps sending a byte now and then."""
    head = b"POST /v1/segment HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: "
    t0 = time.monotonic()
    with socket.create_connection(("127.0.0.1", live.port), timeout=5) as sock:
        sock.sendall(head)
        if trickle:
            sock.settimeout(0.2)
            for _ in range(10):
                try:
                    sock.sendall(b"a")
                    if sock.recv(65536, socket.MSG_PEEK):
                        break
                except TimeoutError:
                    continue
                except OSError:
                    break
        status, headers, body = read_response(sock, 4.0)
    elapsed = time.monotonic() - t0
    assert status == 408, (status, body)
    assert headers["content-type"] == "application/json"
    assert error_code(body) == "header_timeout"
    assert elapsed < LIMITS["header_timeout_s"] + 1.5


def test_protocol_errors_are_json(live: Live) -> None:
    """Finding 8: a request h11 cannot parse gets the error JSON, not plain text."""
    with socket.create_connection(("127.0.0.1", live.port), timeout=5) as sock:
        sock.sendall(b"NOT HTTP AT ALL\x00\r\n\r\n")
        status, headers, body = read_response(sock, 3.0)
    assert status == 400
    assert headers["content-type"] == "application/json"
    assert error_code(body) == "malformed_http"


@pytest.mark.parametrize("size", [17 * 1024, 64 * 1024])
def test_oversized_headers_are_a_json_400_in_one_read_too(live: Live, size: int) -> None:
    """An attack found a 64 KiB header sent in one write served 200: h11 bounds only an
    incomplete head. Both a head h11 sees incomplete and one it gets whole are refused."""
    head = f"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: {'a' * size}\r\n\r\n"
    with socket.create_connection(("127.0.0.1", live.port), timeout=5) as sock:
        sock.sendall(head.encode())
        status, headers, body = read_response(sock, 3.0)
    assert status == 400
    assert headers["content-type"] == "application/json"
    assert error_code(body) == "malformed_http"


def test_connection_limit_answers_json_503(live: Live) -> None:
    """Finding 1: past ``max_connections`` a connection is refused with a JSON 503, and
    served again once connections close."""
    idle = [
        socket.create_connection(("127.0.0.1", live.port), timeout=5)
        for _ in range(LIMITS["max_connections"])
    ]
    try:
        time.sleep(0.1)
        r = httpx.get(f"{live.url}/healthz", timeout=5)
        assert r.status_code == 503, r.text
        assert r.json()["error"]["code"] == "too_many_connections"
        assert r.headers["retry-after"]
    finally:
        for s in idle:
            s.close()
    assert wait_for(lambda: httpx.get(f"{live.url}/healthz", timeout=5).status_code == 200, 3)


def test_disconnect_mid_upload_is_499_not_500(live: Live, sample_files, caplog) -> None:
    """Finding 4: a client that goes away mid-upload is a 499 in the metrics, not a 500, and
    leaves no traceback in the log."""
    before = live.metrics()
    body = multipart(sample_files)
    with caplog.at_level(logging.INFO):
        with socket.create_connection(("127.0.0.1", live.port), timeout=5) as sock:
            sock.sendall(request_head(len(body)) + body[: len(body) // 3])
            time.sleep(0.1)

        def counted() -> bool:
            m = live.metrics()
            code = {"endpoint": "/v1/segment", "code": "499"}
            return metric(m, "mmrnet_requests_total", **code) > metric(
                before, "mmrnet_requests_total", **code
            )

        assert wait_for(counted, 3), "the disconnect was not counted as 499"
    after = live.metrics()
    five = {"endpoint": "/v1/segment", "code": "500"}
    assert metric(after, "mmrnet_requests_total", **five) == metric(
        before, "mmrnet_requests_total", **five
    )
    assert not [r for r in caplog.records if r.exc_info], "a traceback was logged"


def test_queued_work_of_a_gone_client_is_skipped(live: Live, sample_files) -> None:
    """Finding 4: a request whose client disconnects while it waits for a slot never runs
    and never shows up in the request window."""
    rid = f"gone-{uuid.uuid4().hex[:8]}"
    body = multipart(sample_files)
    limiter = live.state.limiter
    runs = lambda m: metric(m, "mmrnet_stage_duration_seconds_count", stage="inference")  # noqa: E731
    with held_slots(live):
        before = live.metrics()
        with socket.create_connection(("127.0.0.1", live.port), timeout=5) as sock:
            sock.sendall(request_head(len(body), rid) + body)
            assert wait_for(lambda: limiter.admitted >= 2, 5), "the request was not queued"
        code = {"endpoint": "/v1/segment", "code": "499"}
        assert wait_for(
            lambda: (
                metric(live.metrics(), "mmrnet_requests_total", **code)
                > metric(before, "mmrnet_requests_total", **code)
            ),
            3,
        ), "the gone client's queued request was not dropped"
    time.sleep(0.3)
    assert httpx.get(f"{live.url}/v1/requests/{rid}", timeout=5).status_code == 404
    assert runs(live.metrics()) == runs(before)


def test_result_of_a_gone_client_is_not_stored(live: Live, sample_files) -> None:
    """Finding 4: a job already running when its client leaves finishes (threads cannot be
    interrupted) but its result is not stored in the request window."""
    rid = f"left-{uuid.uuid4().hex[:8]}"
    body = multipart(sample_files)
    limiter, real = live.state.limiter, live.state.served
    live.state.served = replace(real, model=PaddedModel(real.model, 1.0))
    try:
        before = live.metrics()
        with socket.create_connection(("127.0.0.1", live.port), timeout=5) as sock:
            sock.sendall(request_head(len(body), rid) + body)
            assert wait_for(lambda: limiter.running >= 1, 5), "the request did not start"
        assert wait_for(lambda: limiter.running == 0, 10), "the job did not finish"
        code = {"endpoint": "/v1/segment", "code": "499"}
        assert wait_for(
            lambda: (
                metric(live.metrics(), "mmrnet_requests_total", **code)
                > metric(before, "mmrnet_requests_total", **code)
            ),
            3,
        )
    finally:
        live.state.served = real
    assert httpx.get(f"{live.url}/v1/requests/{rid}", timeout=5).status_code == 404


def test_upload_bytes_in_flight_are_capped(live: Live, sample_files) -> None:
    """Finding 6: uploads together hold at most ``max_upload_bytes_in_flight``: past it a new
    upload is refused at once (503 ``uploads_busy``), and the budget comes back after."""
    body = multipart(sample_files)
    budget = live.state.uploads
    saved = budget.limit
    budget.limit = int(len(body) * 1.5)
    try:
        with socket.create_connection(("127.0.0.1", live.port), timeout=5) as sock:
            sock.sendall(request_head(len(body)) + body[: len(body) - 100])  # held, unfinished
            assert wait_for(lambda: budget.in_use >= len(body) - 100, 3)
            r = httpx.post(f"{live.url}/v1/segment", files=sample_files, timeout=20)
            assert r.status_code == 503, r.text
            assert r.json()["error"]["code"] == "uploads_busy"
            assert r.headers["retry-after"]
        assert wait_for(lambda: budget.in_use == 0, 3), "the abandoned upload kept its bytes"
        r = httpx.post(f"{live.url}/v1/segment", files=sample_files, timeout=20)
        assert r.status_code == 200
    finally:
        budget.limit = saved


class PaddedModel:
    """The real model, each call padded to at least ``seconds`` (a fixed, known service
    time, so the overload test means the same on a fast and on a busy machine)."""

    def __init__(self, inner: Any, seconds: float) -> None:
        self.inner, self.seconds, self.info = inner, seconds, inner.info

    def run(self, *args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        out = self.inner.run(*args, **kwargs)
        time.sleep(max(0.0, self.seconds - (time.perf_counter() - t0)))
        return out


def test_overload_answers_503_at_once_not_504(model_path: Path, sample_files) -> None:
    """Finding 5: ten clients that never back off, against one slot, eight queue places and
    a 2 s limit at >= 0.3 s per request: the queue admits only what can finish in time; the
    rest get 503 + Retry-After at once, and no accepted request ends 504."""
    settings = settings_for(
        model_path, max_concurrency=1, max_queue=8, request_timeout_s=2.0, shutdown_grace_s=1.0
    )
    with loopback_server(settings) as s:
        s.state.served = replace(s.state.served, model=PaddedModel(s.state.served.model, 0.3))
        stop = time.monotonic() + 3.0

        def client(_: int) -> list[tuple[int, str, float]]:
            seen = []
            with httpx.Client(timeout=20) as c:
                while time.monotonic() < stop:
                    t0 = time.monotonic()
                    r = c.post(f"{s.url}/v1/segment", files=sample_files)
                    code = r.json()["error"]["code"] if r.status_code != 200 else ""
                    seen.append((r.status_code, code, time.monotonic() - t0))
                    if r.status_code == 503:
                        assert r.headers["retry-after"]
            return seen

        with ThreadPoolExecutor(10) as pool:
            answers = [a for seen in pool.map(client, range(10)) for a in seen]
    statuses = [a[0] for a in answers]
    assert 504 not in statuses, answers
    assert set(statuses) <= {200, 503}, answers
    assert statuses.count(200) >= 3
    refused = [a for a in answers if a[0] == 503]
    assert refused, "ten clients on one slot should see some refusals"
    assert {a[1] for a in refused} <= {"queue_full", "would_time_out"}
    # Refused at once, not after waiting out the queue.
    assert sorted(a[2] for a in refused)[len(refused) // 2] < 0.5
