"""The typed client (client/) against a live service on 127.0.0.1, and its retry logic against a
scripted transport."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from pycocotools import mask as mask_utils

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "client" / "src"))  # as `pip install ./client` would provide
sys.path.insert(0, str(REPO / "tests" / "ops"))

from mmrnet_client import (  # noqa: E402
    Client,
    InputRejected,
    Overloaded,
    ServiceTimeout,
    ServiceUnavailable,
    Unauthorized,
    decode_rle,
    retry_after_s,
)
from ops_live import free_port, running_server, service_env  # noqa: E402

SAMPLE = REPO / "tests" / "data" / "sample"
INTRINSICS = {"fx": 286.02055158979795, "fy": 286.02055158979795, "cx": 159.5, "cy": 119.5}
KEY = "client-test-key"


@pytest.fixture(scope="module")
def service(model_path: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The real service with an API key, one pipeline and no queue (so a burst gets 503s)."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    command = [sys.executable, "-m", "service.cli", "serve", "--model", str(model_path)]
    command += ["--host", "127.0.0.1", "--port", str(port)]
    env = service_env(MMRNET_API_KEY=KEY, MMRNET_MAX_CONCURRENCY="1", MMRNET_MAX_QUEUE="0")
    log = tmp_path_factory.mktemp("client") / "service.log"
    with running_server("service", command, f"{url}/readyz", log, 180, REPO, env):
        yield url


@pytest.fixture(scope="module")
def sample() -> tuple[Path, Path]:
    if not (SAMPLE / "rgb.png").is_file():
        pytest.skip("tests/data/sample missing")
    return SAMPLE / "rgb.png", SAMPLE / "depth.png"


def test_segment_returns_typed_objects_with_numpy_masks_and_3d(service, sample) -> None:
    with Client(service, api_key=KEY, timeout=60) as c:
        assert c.ready()
        r = c.segment(*sample, intrinsics=INTRINSICS, request_id="client-1")
    assert r.request_id == "client-1" and r.mode == "fused" and (r.width, r.height) == (320, 240)
    assert len(r.objects) >= 5  # a floor: the bundled model finds 13 here
    for o in r.objects:
        assert o.mask.dtype == bool and o.mask.shape == (240, 320)
        assert int(o.mask.sum()) == o.area
        coco = {"size": o.rle["size"], "counts": o.rle["counts"].encode()}
        np.testing.assert_array_equal(o.mask, mask_utils.decode(coco).astype(bool))
        assert o.verdict in ("safe", "unsafe") and o.geometry is not None
    assert r.camera is not None and r.camera["intrinsics_source"] == "request"
    safe = {o.id for o in r.objects if o.pick_safe}
    assert set(r.pick_order) <= safe and len(r.pick_order) >= 1
    pick = r.next_pick
    assert pick is not None and pick.id == r.pick_order[0] and pick.geometry is not None
    p = pick.geometry.pick
    assert p is not None and p.point_m.shape == (3,) and 0.3 < p.point_m[2] < 2.0
    np.testing.assert_allclose(p.approach, -p.normal, atol=1e-3)
    assert [o.id for o in r.picks] == r.pick_order


def test_arrays_are_encoded_like_files(service, sample) -> None:
    rgb = cv2.cvtColor(cv2.imread(str(sample[0])), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(str(sample[1]), cv2.IMREAD_UNCHANGED)
    with Client(service, api_key=KEY, timeout=60) as c:
        a = c.segment(*sample)
        b = c.segment(rgb, depth)  # PNG and .npy written by the client itself
        m = c.segment(rgb, depth.astype(np.float32) / 1000)  # float metres
    assert a.geometry_unavailable == "no_intrinsics"  # no default intrinsics configured
    assert [o.box for o in a.objects] == [o.box for o in b.objects] == [o.box for o in m.objects]


def test_errors_are_typed_and_carry_the_service_code(service, sample) -> None:
    with Client(service, timeout=60) as c, pytest.raises(Unauthorized) as err:
        c.segment(*sample)
    assert err.value.code == "unauthorized" and err.value.status == 401
    with Client(service, api_key=KEY, timeout=60) as c:
        with pytest.raises(InputRejected) as err:
            c.segment(*sample, intrinsics={"fx": 286.0, "fy": 286.0, "cx": 900, "cy": 119.5})
        assert err.value.code == "invalid_intrinsics" and err.value.status == 422
        assert "intrinsics" in err.value.message and err.value.request_id
        with pytest.raises(InputRejected) as err:
            c.segment(b"not an image")
        assert err.value.code == "rgb_unsupported_format" and err.value.status == 415
    with Client(service, api_key=KEY, timeout=0.001) as c, pytest.raises(ServiceTimeout) as err:
        c.segment(*sample)
    assert err.value.code == "client_timeout"


def test_the_mask_mc_threshold_and_its_deprecated_name(service, sample) -> None:
    with Client(service, api_key=KEY, timeout=60) as c:
        assert c.segment(*sample, mc_mask_threshold=0.6).raw["thresholds"]["mc_mask"] == 0.6
        with pytest.warns(DeprecationWarning, match="use mc_mask_threshold"):
            old = c.segment(*sample, mc_threshold=0.65)
        assert old.raw["thresholds"]["mc_mask"] == 0.65
        with pytest.raises(ValueError, match="deprecated name"):
            c.segment(*sample, mc_threshold=0.6, mc_mask_threshold=0.6)


def test_a_burst_is_retried_after_retry_after(service, sample) -> None:
    """One pipeline and no queue: of three requests at once, two are refused 503 queue_full
    with Retry-After and succeed on a retry."""
    results, errors = [], []

    def call(k: int) -> None:
        try:
            with Client(
                service, api_key=KEY, timeout=60, max_retries=30, max_retry_wait_s=0.5
            ) as c:
                results.append(c.segment(*sample, request_id=f"burst-{k}"))
        except Exception as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=call, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert errors == [] and len(results) == 3
    metrics = httpx.get(f"{service}/metrics", headers={"X-API-Key": KEY}).text
    refused = [
        float(line.rsplit(" ", 1)[1])
        for line in metrics.splitlines()
        if line.startswith("mmrnet_rejected_requests_total") and "queue_full" in line
    ]
    assert refused and refused[0] >= 1  # the service did refuse, the client retried


# --- retry logic against a scripted transport --------------------------------------------------


def scripted(*answers: tuple[int, dict[str, str], dict]) -> tuple[httpx.MockTransport, list]:
    seen: list[httpx.Request] = []
    queue = list(answers)

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        status, headers, body = queue.pop(0)
        return httpx.Response(status, headers=headers, content=json.dumps(body).encode())

    return httpx.MockTransport(handler), seen


BUSY = (503, {"Retry-After": "2"}, {"error": {"code": "queue_full", "message": "full"}})
OK = (200, {}, {"status": "ok"})


def test_retry_after_is_honoured_and_bounded() -> None:
    waits: list[float] = []
    transport, seen = scripted(BUSY, BUSY, OK)
    with Client("http://x", transport=transport, sleep=waits.append, max_retry_wait_s=1.5) as c:
        assert c.model() == {"status": "ok"}
    assert waits == [1.5, 1.5] and len(seen) == 3  # Retry-After 2, capped at 1.5
    transport, seen = scripted(BUSY, BUSY, BUSY)
    client = Client("http://x", transport=transport, sleep=waits.append, max_retries=2)
    with client as c, pytest.raises(Overloaded) as err:
        c.model()
    assert err.value.code == "queue_full" and err.value.retry_after_s == 2 and len(seen) == 3


def test_api_key_header_and_unreachable_service() -> None:
    transport, seen = scripted(OK)
    with Client("http://x", api_key="k", transport=transport) as c:
        c.model()
    assert seen[0].headers["x-api-key"] == "k"
    waits: list[float] = []
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    with Client(url, max_retries=2, sleep=waits.append) as c, pytest.raises(ServiceUnavailable):
        c.model()
    assert waits == [0.5, 1.0]


def test_helpers() -> None:
    assert retry_after_s("3") == 3.0 and retry_after_s(None) is None and retry_after_s("x") is None
    assert retry_after_s("Wed, 21 Oct 2015 07:28:00 GMT") == 0.0  # a date in the past
    m = np.zeros((5, 7), bool)
    m[1:4, 2:6] = True
    rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
    rle["counts"] = rle["counts"].decode()
    np.testing.assert_array_equal(decode_rle(rle), m)


def test_the_client_needs_neither_torch_nor_onnxruntime_nor_the_service() -> None:
    code = (
        "import sys, mmrnet_client\n"
        "bad = {'torch', 'onnxruntime', 'service', 'cv2', 'pycocotools'} & set(sys.modules)\n"
        "assert not bad, bad"
    )
    env = {"PYTHONPATH": str(REPO / "client" / "src"), "PATH": "/usr/bin:/bin"}
    subprocess.run([sys.executable, "-c", code], cwd="/", env=env, check=True)
