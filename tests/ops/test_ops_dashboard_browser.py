"""The reliability dashboard in a real headless Chromium (Debian's, driven by Playwright)
against the real running service: no console errors, a posted request appears in the gallery,
the charts update, its detail and gate heatmaps render; objects read by verdict with the pick
order, a healthy fused mode reads green (not alarm red), the unsafe rate is shown against the
threshold of its Prometheus alert, and the per-pass debug view switches; screenshots in
test-artifacts/ (dashboard.png, dashboard-detail.png, dashboard-debug-view.png). With an API
key, the key form lets a browser in."""

from __future__ import annotations

import re
import shutil
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
from ops_live import (
    LiveService,
    Sample,
    free_port,
    post_segment,
    running_server,
    service_env,
)

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO / "test-artifacts"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium_path() -> str | None:
    for name in ("chromium", "chromium-browser"):
        if path := shutil.which(name):
            return path
    return None


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright")
    executable = chromium_path()
    if executable is None:
        pytest.skip("chromium not installed (apt-get install -y chromium)")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS, timeout=60_000)
        try:
            yield browser
        finally:
            browser.close()


# The sample scene's camera (tests/data/sample/annotations.json): the 3D per object needs it.
SAMPLE_INTRINSICS = '{"fx": 286.02055158979795, "fy": 286.02055158979795, "cx": 159.5, "cy": 119.5}'


def unsafe_alert() -> tuple[float, int, int]:
    """(threshold, minimum objects, window seconds) of MMRNetUnsafeObjectRateHigh."""
    rules = yaml.safe_load((REPO / "docker" / "prometheus" / "alerts.yml").read_text())
    rule = next(
        r
        for g in rules["groups"]
        for r in g["rules"]
        if r.get("alert") == "MMRNetUnsafeObjectRateHigh"
    )
    expr = " ".join(rule["expr"].split())
    threshold = float(re.search(r"\)\s*>\s*([0-9.]+)\s+and", expr).group(1))
    minimum = int(re.search(r">=\s*([0-9]+)", expr).group(1))
    window = re.search(r"\[([0-9]+)m\]", expr).group(1)
    return threshold, minimum, int(window) * 60


def _dataset_length(page: Any, chart: str, index: int = 0) -> int:
    return int(
        page.evaluate(f"window.mmrnetDashboard.charts.{chart}.data.datasets[{index}].data.length")
    )


def test_dashboard_live(browser: Any, live_service: LiveService, sample: Sample) -> None:
    post_segment(live_service.url, sample)  # something in the window before the page opens
    degraded = httpx.post(  # and a one-camera request: its card and objects read amber
        f"{live_service.url}/v1/segment",
        files={"rgb": sample.multipart()["rgb"]},
        timeout=60,
    )
    assert degraded.status_code == 200 and degraded.json()["mode"] == "rgb_only"
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    problems: list[str] = []
    page.on(
        "console",
        lambda m: (
            problems.append(f"console.{m.type}: {m.text}")
            if m.type in ("error", "warning")
            else None
        ),
    )
    page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
    page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
    page.on(
        "request",
        lambda r: (
            problems.append(f"off-service request: {r.url}")
            if not r.url.startswith((live_service.url, "data:", "blob:"))
            else None
        ),
    )
    page.on(
        "response",
        lambda r: problems.append(f"HTTP {r.status}: {r.url}") if r.status >= 400 else None,
    )

    page.goto(f"{live_service.url}/dashboard", wait_until="load", timeout=30_000)
    page.wait_for_selector("[data-testid=gallery-card]", timeout=20_000)
    page.wait_for_function("window.mmrnetDashboard.state.polls >= 1", timeout=20_000)
    assert page.locator("#status").inner_text() == "live"
    # vendored charting library, not a CDN
    assert page.evaluate("typeof window.Chart") == "function"
    points_before = _dataset_length(page, "latency")

    request_id = f"ops-{uuid.uuid4().hex[:12]}"
    response = httpx.post(
        f"{live_service.url}/v1/segment",
        files=sample.multipart(),
        data={"intrinsics": SAMPLE_INTRINSICS},
        headers={"X-Request-ID": request_id},
        timeout=60,
    )
    assert response.status_code == 200, response.text[:300]
    body = response.json()
    assert body["request_id"] == request_id
    card = page.locator(f'[data-testid=gallery-card][data-id="{request_id}"]')
    card.wait_for(timeout=20_000)  # the dashboard polls every 2 s
    assert _dataset_length(page, "latency") > points_before  # the charts updated
    assert _dataset_length(page, "mc") == _dataset_length(page, "latency")
    # the per-camera trend: one point per request and camera (null outside fused mode)
    assert _dataset_length(page, "cameras", 0) == _dataset_length(page, "latency")
    assert _dataset_length(page, "cameras", 1) == _dataset_length(page, "latency")
    assert "median of the last" in page.locator("[data-testid=cameras-note]").inner_text()
    page.wait_for_function(  # its overlay thumbnail loaded
        f"""document.querySelector('[data-id="{request_id}"] img')?.naturalWidth > 0""",
        timeout=20_000,
    )

    card.click()
    page.wait_for_function(
        f"document.getElementById('detail-id').textContent === '{request_id}'", timeout=20_000
    )
    rows = page.locator("[data-testid=object-row]")
    assert rows.count() == body["n_objects"]
    unsafe_rows = page.locator("[data-testid=object-row].row-unsafe")
    assert unsafe_rows.count() == body["n_unsafe"]
    if body["n_unsafe"]:
        assert unsafe_rows.first.locator("td.why li").count() >= 1  # says why
    detail_gates = page.evaluate(
        "window.mmrnetDashboard.state.detail && window.mmrnetDashboard.state.detail.gate_weights"
    )
    if detail_gates is not None:
        h, w = len(detail_gates[0]), len(detail_gates[0][0])
        assert _dataset_length(page, "rgb") == h * w
        assert _dataset_length(page, "depth") == h * w
    health = page.locator("[data-testid=health] .sensor")
    assert health.count() == 2
    assert page.locator("[data-testid=kpi-count]").inner_text() != "–"

    # Objects by verdict, the pick order numbered, the pick points listed.
    verdicts = [rows.nth(k).get_attribute("data-verdict") for k in range(rows.count())]
    assert verdicts == [o["verdict"] for o in body["objects"]]
    ranks = page.locator("[data-testid=pick-rank] .rank")
    assert ranks.count() == len(body["pick_order"]) >= 1
    first = page.locator(f'[data-testid=object-row][data-id="{body["pick_order"][0]}"]')
    assert first.locator("[data-testid=pick-rank]").inner_text() == "1"
    assert "pick order: " in page.locator("[data-testid=detail-pick]").inner_text()
    # A healthy fused mode reads green, not in alarm red.
    assert body["mode"] == "fused"
    mode_colour = page.evaluate("getComputedStyle(document.getElementById('kpi-mode')).color")
    assert mode_colour == "rgb(46, 158, 79)", mode_colour
    # The unsafe rate against the threshold its alert uses (docker/prometheus/alerts.yml).
    threshold, minimum, window = unsafe_alert()
    constants = page.evaluate(
        "import('/dashboard/static/format.js').then((m) => "
        "[m.UNSAFE_RATE_ALERT, m.UNSAFE_ALERT_MIN_OBJECTS, m.UNSAFE_ALERT_WINDOW_S])"
    )
    assert constants == [threshold, minimum, window]
    sub = page.locator("[data-testid=kpi-unsafe-sub]").inner_text()
    assert f"alert above {threshold * 100:.1f}%" in sub, sub
    line = page.evaluate("window.mmrnetDashboard.charts.unsafe.data.datasets[2].data")
    assert line and all(p["y"] == threshold for p in line)

    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "dashboard.png"), full_page=True)
    page.locator("[data-testid=detail]").screenshot(path=str(ARTIFACTS / "dashboard-detail.png"))

    # The per-pass colours live in the debug view.
    verdict_src = page.locator("[data-testid=detail-img]").get_attribute("src")
    with page.expect_response(lambda r: "view=passes" in r.url and r.status == 200):
        page.check("input[name=overlay-view][value=passes]")
    page.wait_for_function(
        f"document.getElementById('detail-img').src !== {verdict_src!r} && "
        "document.getElementById('detail-img').naturalWidth > 0",
        timeout=20_000,
    )
    page.locator("[data-testid=detail]").screenshot(
        path=str(ARTIFACTS / "dashboard-debug-view.png")
    )
    page.close()
    assert problems == []


def test_dashboard_static_assets_are_served(live_service: LiveService) -> None:
    from ops_live import http_get

    for path in (
        "/dashboard",
        "/dashboard/static/app.js",
        "/dashboard/static/cameras.js",
        "/dashboard/static/style.css",
        "/dashboard/static/vendor/chart.umd.min.js",
        "/dashboard/static/vendor/chartjs-chart-matrix.min.js",
    ):
        status, body = http_get(f"{live_service.url}{path}")
        assert status == 200 and body, path


def test_dashboard_key_form(browser: Any, model_path: Path, sample: Sample, tmp_path: Path) -> None:
    """With MMRNET_API_KEY set, the page opens in a browser (which cannot add a header to a
    typed URL), asks for the key, refuses a wrong one, keeps the right one in sessionStorage
    for this tab only and sends it with every data request."""
    key = f"dash-{uuid.uuid4().hex[:12]}"
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    command = [sys.executable, "-m", "service.cli", "serve", "--model", str(model_path)]
    command += ["--host", "127.0.0.1", "--port", str(port)]
    env = service_env(MMRNET_API_KEY=key)
    with running_server(
        "keyed service", command, f"{url}/readyz", tmp_path / "log", 180, REPO, env
    ):
        r = httpx.post(
            f"{url}/v1/segment", files=sample.multipart(), headers={"X-API-Key": key}, timeout=60
        )
        assert r.status_code == 200, r.text[:300]
        request_id = r.json()["request_id"]
        context = browser.new_context(viewport={"width": 1400, "height": 1000})
        page = context.new_page()
        problems: list[str] = []
        page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
        page.on(
            "console",
            lambda m: (
                problems.append(f"console.{m.type}: {m.text}")
                if m.type == "error" and "401" not in m.text
                else None
            ),
        )
        page.on(
            "response",
            lambda r: (
                problems.append(f"HTTP {r.status}: {r.url}")
                if r.status >= 400 and not (r.status == 401 and "/v1/" in r.url)
                else None
            ),
        )
        page.goto(f"{url}/dashboard", wait_until="load", timeout=30_000)
        form = page.locator("[data-testid=keyform]")
        form.wait_for(state="visible", timeout=20_000)
        assert page.locator("#status").inner_text() == "API key needed"

        page.fill("[data-testid=apikey]", "not-the-key")
        page.click("[data-testid=apikey-submit]")
        page.locator("[data-testid=keyerror]").wait_for(state="visible", timeout=20_000)

        page.fill("[data-testid=apikey]", key)
        page.click("[data-testid=apikey-submit]")
        page.wait_for_function(
            "document.getElementById('status').textContent === 'live'", timeout=20_000
        )
        assert form.is_hidden()
        card = page.locator(f'[data-testid=gallery-card][data-id="{request_id}"]')
        card.wait_for(timeout=20_000)
        page.wait_for_function(  # the overlay is fetched with the header too
            f"""document.querySelector('[data-id="{request_id}"] img')?.naturalWidth > 0""",
            timeout=20_000,
        )
        assert page.evaluate("sessionStorage.getItem('mmrnet.apiKey')") == key
        assert page.evaluate("localStorage.getItem('mmrnet.apiKey')") is None
        context.close()
        assert problems == []

        # A new browser session starts without the key.
        other = browser.new_context()
        fresh = other.new_page()
        fresh.goto(f"{url}/dashboard", wait_until="load", timeout=30_000)
        fresh.locator("[data-testid=keyform]").wait_for(state="visible", timeout=20_000)
        other.close()
