"""Issue 29, swap without downtime: ``POST /v1/model/reload`` and SIGHUP load the file at
``MMRNET_MODEL_PATH`` (and its card and risk model) beside the model serving and switch to it;
requests in flight finish on the old model, none is dropped, and a model that cannot serve
leaves the old one serving. Issue 28: ``Retry-After`` while a load runs is computed.

The models: the bundled float file first, then its INT8 quantization (another sha256, and
``precision`` tells in each response which of the two answered). Every wait is bounded.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from api_helpers import files_of, metric
from test_hostile_http import loopback_server, settings_for

from service.api.main import create_app
from service.api.metrics import Metrics
from service.api.reload import SighupReload, load_served_model
from service.api.state import LoadClock
from service.inference.provenance import file_sha256
from service.inference.session import ModelInfo
from service.settings import Settings

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests" / "ops"))
from ops_live import free_port, running_server, service_env  # noqa: E402

SUFFIXES = (".onnx", ".json", ".risk.json")  # the model, its card, its risk model


@pytest.fixture
def int8_path(model_path: Path) -> Path:
    path = model_path.with_name(model_path.stem + ".int8.onnx")
    if not path.is_file():
        pytest.skip(f"{path} (mmrnet quantize) not there")
    return path


def place(source: Path, served: Path) -> str:
    """Put the model ``source`` and the files beside it at ``served`` the way a deployment
    should: each written beside, then renamed over. Returns the model's sha256."""
    for suffix in SUFFIXES:
        src = source.with_name(source.name.removesuffix(".onnx") + suffix)
        dst = served.with_name(served.name.removesuffix(".onnx") + suffix)
        tmp = dst.with_name(dst.name + ".part")
        shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    return file_sha256(served)


@pytest.fixture
def served_path(model_path: Path, tmp_path: Path) -> Path:
    """MMRNET_MODEL_PATH for the test: a copy of the bundled float model and its files."""
    path = tmp_path / "m.onnx"
    place(model_path, path)
    return path


class GatedModel:
    """The real model, each run held until ``release`` is set: a request in flight for as long
    as the test needs."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.info = inner, inner.info
        self.entered, self.release = threading.Event(), threading.Event()

    def run(self, *args: Any, **kwargs: Any) -> Any:
        self.entered.set()
        assert self.release.wait(60), "the test never released the held request"
        return self.inner.run(*args, **kwargs)


def test_reload_under_a_steady_stream_answers_every_request(
    served_path: Path, int8_path: Path, scene_files: dict[str, bytes]
) -> None:
    """Three clients post without pause over loopback while the model file is replaced and
    reloaded: every answer is 200, requests go on being answered while the new model loads,
    the new model answers every request sent after the switch, and /v1/model reports the new
    sha256."""
    float_sha = file_sha256(served_path)
    settings = settings_for(
        served_path, max_concurrency=1, max_queue=4, request_timeout_s=60, shutdown_grace_s=5
    )
    answers: list[tuple[int, str, float, float]] = []  # status, precision, sent, answered
    stop = threading.Event()

    def client(url: str) -> None:
        with httpx.Client(timeout=60) as c:
            for _ in range(40):  # bounded; the test stops the stream well before
                if stop.is_set():
                    return
                t0 = time.monotonic()
                r = c.post(f"{url}/v1/segment", files=files_of(**scene_files))
                precision = r.json()["model"]["precision"] if r.status_code == 200 else r.text
                answers.append((r.status_code, precision, t0, time.monotonic()))

    def wait_for_answers(n: int, deadline: float) -> None:
        while len(answers) < n and time.monotonic() < deadline:
            time.sleep(0.05)

    with loopback_server(settings) as s, ThreadPoolExecutor(3) as pool:
        streams = [pool.submit(client, s.url) for _ in range(3)]
        deadline = time.monotonic() + 120
        wait_for_answers(3, deadline)
        int8_sha = place(int8_path, served_path)
        reload_sent = time.monotonic()
        r = httpx.post(f"{s.url}/v1/model/reload", timeout=120)
        reload_answered = time.monotonic()
        wait_for_answers(len(answers) + 6, deadline)
        stop.set()
        for stream in streams:
            stream.result(timeout=120)
        model = httpx.get(f"{s.url}/v1/model", timeout=10).json()
        text = httpx.get(f"{s.url}/metrics", timeout=10).text

    assert {a[0] for a in answers} == {200}, [a for a in answers if a[0] != 200]
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["model"]["sha256"] == int8_sha and body["model"]["precision"] == "int8"
    assert body["previous"]["sha256"] == float_sha and body["previous"]["precision"] == "float32"
    assert body["load_s"] > 0
    during = [a for a in answers if reload_sent < a[3] < reload_answered]
    assert during, "no request was answered while the new model loaded"
    after = [a for a in answers if a[2] > reload_answered]
    assert len(after) >= 6 and {a[1] for a in after} == {"int8"}, after
    assert "float32" in {a[1] for a in answers}, "the old model never answered"
    assert model["sha256"] == int8_sha and model["precision"] == "int8"
    assert metric(text, "mmrnet_model_reloads_total", outcome="success") == 1
    assert metric(text, "mmrnet_model_info") == 1


def test_requests_in_flight_finish_on_the_old_model(
    make_client: Callable[..., Any],
    served_path: Path,
    int8_path: Path,
    scene_files: dict[str, bytes],
) -> None:
    """A request held inside the old model across the reload answers from the old model; a
    request sent meanwhile is served by the new one."""
    c = make_client(model_path=served_path, max_concurrency=2)
    state = c.app.state.mmrnet
    gated = GatedModel(state.served.model)
    state.served = replace(state.served, model=gated)
    with ThreadPoolExecutor(1) as pool:
        held = pool.submit(c.post, "/v1/segment", files=files_of(**scene_files))
        try:
            assert gated.entered.wait(30), "the held request never reached the model"
            int8_sha = place(int8_path, served_path)
            r = c.post("/v1/model/reload")
            assert r.status_code == 200, r.text
            meanwhile = c.post("/v1/segment", files=files_of(**scene_files))
            assert meanwhile.status_code == 200
            assert meanwhile.json()["model"]["precision"] == "int8"
            assert not held.done(), "the held request ended before the switch"
        finally:
            gated.release.set()
        old = held.result(timeout=60)
    assert old.status_code == 200, old.text
    assert old.json()["model"]["precision"] == "float32"
    assert c.get("/v1/model").json()["sha256"] == int8_sha


def _truncate(served: Path, int8: Path) -> None:
    served.write_bytes(b"\x08\x07garbage, not a protobuf" * 100)


def _card_of_another_file(served: Path, int8: Path) -> None:
    shutil.copyfile(int8, served)  # the float model's card and risk model stay beside it


def _missing(served: Path, int8: Path) -> None:
    served.unlink()


@pytest.mark.parametrize(
    ("breaks", "why"),
    [
        (_truncate, "cannot load ONNX model"),
        (_card_of_another_file, "model card"),
        (_missing, "cannot read model file"),
    ],
)
def test_a_model_that_cannot_serve_leaves_the_old_one_serving(
    make_client: Callable[..., Any],
    served_path: Path,
    int8_path: Path,
    scene_files: dict[str, bytes],
    breaks: Callable[[Path, Path], None],
    why: str,
) -> None:
    c = make_client(model_path=served_path)
    float_sha = c.get("/v1/model").json()["sha256"]
    breaks(served_path, int8_path)
    r = c.post("/v1/model/reload")
    assert r.status_code == 422, r.text
    error = r.json()["error"]
    assert error["code"] == "model_reload_failed"
    assert why in error["message"] and str(served_path) in error["message"]
    assert float_sha in error["message"], "the answer names the model serving on"
    assert c.get("/readyz").status_code == 200
    assert c.get("/v1/model").json()["sha256"] == float_sha
    seg = c.post("/v1/segment", files=files_of(**scene_files))
    assert seg.status_code == 200 and seg.json()["model"]["precision"] == "float32"
    text = c.get("/metrics").text
    assert metric(text, "mmrnet_model_reloads_total", outcome="failed") == 1
    assert metric(text, "mmrnet_model_reloads_total", outcome="success") == 0
    assert metric(text, "mmrnet_model_info") == 1


def test_reload_needs_the_api_key(make_client: Callable[..., Any], served_path: Path) -> None:
    c = make_client(model_path=served_path, api_key="s3cret")
    r = c.post("/v1/model/reload")
    assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
    assert c.post("/v1/model/reload", headers={"X-API-Key": "wrong"}).status_code == 401
    text = c.get("/metrics", headers={"X-API-Key": "s3cret"}).text
    assert metric(text, "mmrnet_model_reloads_total") == 0, "refused, yet it reloaded"
    r = c.post("/v1/model/reload", headers={"X-API-Key": "s3cret"})
    assert r.status_code == 200, r.text


def test_a_reload_during_another_answers_409(
    make_client: Callable[..., Any], served_path: Path
) -> None:
    c = make_client(model_path=served_path)
    state = c.app.state.mmrnet
    clock = LoadClock()
    clock.started -= 2.5  # a load that has run 2.5 s and timed no warm-up run yet
    c.portal.call(state.reload_lock.acquire)  # on the app's loop: another reload is running
    state.loading = clock
    try:
        r = c.post("/v1/model/reload")
        assert r.status_code == 409
        assert r.json()["error"]["code"] == "model_reload_in_progress"
        assert r.headers["retry-after"] == "3"
        assert c.get("/readyz").status_code == 200, "the model serving serves on"
    finally:
        state.loading = None
        c.portal.call(state.reload_lock.release)
    assert c.post("/v1/model/reload").status_code == 200


def test_after_a_failed_start_retry_after_follows_the_load_and_a_reload_makes_it_ready(
    make_client: Callable[..., Any], model_path: Path, served_path: Path
) -> None:
    served_path.write_bytes(b"not a model")
    c = make_client(model_path=served_path)
    r = c.get("/readyz")
    assert r.status_code == 503 and str(served_path) in r.json()["error"]["message"]
    assert "retry-after" not in r.headers, "nothing will change until a reload"

    state = c.app.state.mmrnet
    clock = state.loading = LoadClock()
    try:
        clock.started -= 2.2  # no warm-up run timed yet: as long again as so far
        r = c.get("/readyz")
        assert r.status_code == 503 and r.headers["retry-after"] == "3"
        clock.warming(3, 1.5)  # 3 runs left at the 1.5 s the runs so far took
        r = c.post("/v1/segment", files=files_of(rgb=b"x"))  # refused before its form is read
        assert r.status_code == 503 and r.headers["retry-after"] in {"4", "5"}
    finally:
        state.loading = None

    place(model_path, served_path)
    r = c.post("/v1/model/reload")
    assert r.status_code == 200, r.text
    assert r.json()["previous"] is None
    assert c.get("/readyz").status_code == 200


def test_the_loaded_model_times_its_warm_up_and_owns_its_outputs(served_path: Path) -> None:
    """Retry-After is computed from the warm-up runs as they are measured; and the served model's
    outputs are no views of onnxruntime's memory (one kept in the request window would keep a
    replaced session's whole arena alive)."""
    seen: list[tuple[int, float]] = []

    class Recording(LoadClock):
        def warming(self, runs_left: int, seconds_per_run: float) -> None:
            seen.append((runs_left, seconds_per_run))
            super().warming(runs_left, seconds_per_run)

    settings = Settings(model_path=served_path, warmup_runs=3, intra_op_threads=2, api_key=None)
    served = load_served_model(settings, Recording())
    assert [left for left, _ in seen] == [2, 1, 0]
    assert all(0 < s < served.load_s for _, s in seen)
    assert served.sha256 == file_sha256(served_path)

    h, w = served.info.input_height, served.info.input_width
    out = served.model.run(np.zeros((3, h, w), np.float32), np.zeros((h, w), np.float32), (1, 1))
    arrays = [a for p in out.passes.values() for a in (p.boxes, p.scores, p.masks)]
    assert out.gate_weights is not None
    for a in [*arrays, out.gate_weights]:
        assert a.base is None and a.flags.owndata, type(a.base)


def test_model_info_names_only_the_model_serving() -> None:
    def info(version: str) -> ModelInfo:
        return ModelInfo("m.onnx", "mmrnet_default", version, "gated", 240, 320, 28, 0.5)

    m = Metrics(0.5)
    m.model_served(info("0.4.2"))
    m.model_served(info("0.5.0"), previous=info("0.4.2"))
    text = m.render()[0].decode()
    assert metric(text, "mmrnet_model_info", version="0.5.0") == 1
    assert 'version="0.4.2"' not in text
    m.model_served(info("0.5.0"), previous=info("0.5.0"))  # same labels (float -> int8)
    assert metric(m.render()[0].decode(), "mmrnet_model_info", version="0.5.0") == 1


def test_the_sighup_handler_is_installed_and_restored() -> None:
    """In the main thread the lifespan's SighupReload takes SIGHUP and gives back the one
    that was there before (here a test's own)."""
    state = create_app(Settings(model_path=REPO / "no-such-model.onnx", api_key=None)).state.mmrnet
    before = signal.signal(signal.SIGHUP, lambda *_: None)
    ours = signal.getsignal(signal.SIGHUP)

    async def cycle() -> Any:
        sighup = SighupReload(state)
        sighup.install()
        during = signal.getsignal(signal.SIGHUP)
        await sighup.uninstall()
        return during

    try:
        during = asyncio.run(cycle())
        assert during is not ours, "SighupReload did not take SIGHUP"
        assert signal.getsignal(signal.SIGHUP) is ours, "the previous handler was not restored"
    finally:
        signal.signal(signal.SIGHUP, before)


@pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="no SIGHUP on this platform")
def test_sighup_reloads_the_running_service(
    served_path: Path, int8_path: Path, tmp_path: Path
) -> None:
    """``mmrnet serve`` in a subprocess on loopback: SIGHUP after the file is replaced switches
    it to the new model, and the process lives on (SIGHUP's default would end it)."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    command = [sys.executable, "-m", "service.cli", "serve", "--model", str(served_path)]
    command += ["--host", "127.0.0.1", "--port", str(port)]
    log = tmp_path / "service.log"
    with running_server("service", command, f"{url}/readyz", log, 180, REPO, service_env()) as p:
        float_sha = httpx.get(f"{url}/v1/model", timeout=10).json()["sha256"]
        int8_sha = place(int8_path, served_path)
        os.kill(p.pid, signal.SIGHUP)
        deadline = time.monotonic() + 90
        sha = float_sha
        while sha != int8_sha and time.monotonic() < deadline:
            time.sleep(0.25)
            if p.poll() is not None:
                break
            sha = httpx.get(f"{url}/v1/model", timeout=10).json()["sha256"]
        assert p.poll() is None, "SIGHUP ended the service:\n" + log.read_text()[-3000:]
        assert sha == int8_sha, "SIGHUP did not reload:\n" + log.read_text()[-3000:]
        text = httpx.get(f"{url}/metrics", timeout=10).text
        assert metric(text, "mmrnet_model_reloads_total", outcome="success") == 1
