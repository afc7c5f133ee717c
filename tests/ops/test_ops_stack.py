"""The ops pieces against the real running service: the smoke script, the container health
check, /metrics against the metric contract, and a real Prometheus server scraping the service
and evaluating the alert rules. Loopback only; every loop is bounded."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.parse
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from ops_helpers import (
    ALERTS,
    DASHBOARD_JSON,
    contract_metrics,
    grafana_to_promql,
    metric_names,
    run_ok,
)
from ops_live import (
    LiveService,
    Sample,
    free_port,
    http_get,
    post_segment,
    running_server,
)

REPO = Path(__file__).resolve().parents[2]


def exposition_families(text: str) -> dict[str, str]:
    """`# TYPE name type` lines of a Prometheus text exposition."""
    return dict(re.findall(r"^# TYPE (\S+) (\S+)$", text, re.M))


def test_smoke_script_passes(live_service: LiveService, sample: Sample) -> None:
    result = run_ok(
        [
            "bash",
            str(REPO / "scripts" / "smoke.sh"),
            live_service.url,
            str(sample.rgb),
            str(sample.depth),
        ],
        timeout=180,
        env={**os.environ, "SMOKE_READY_TIMEOUT": "30"},
    )
    assert "smoke test passed" in result.stdout


def test_smoke_script_fails_on_a_dead_service(sample: Sample) -> None:
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    result = subprocess.run(
        ["bash", str(REPO / "scripts" / "smoke.sh"), url, str(sample.rgb), str(sample.depth)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode != 0
    assert "FAIL" in result.stderr


def test_smoke_script_usage() -> None:
    result = subprocess.run(
        ["bash", str(REPO / "scripts" / "smoke.sh")],
        capture_output=True,
        text=True,
        timeout=10,
        check=False,
    )
    assert result.returncode == 2 and "usage" in result.stderr


def test_container_healthcheck(live_service: LiveService) -> None:
    """docker/healthcheck.py (the image's HEALTHCHECK) against the real service."""
    script = str(REPO / "docker" / "healthcheck.py")
    ok = subprocess.run(
        [sys.executable, script],
        timeout=30,
        check=False,
        env={**os.environ, "MMRNET_PORT": str(live_service.port)},
    )
    assert ok.returncode == 0
    down = subprocess.run(
        [sys.executable, script],
        timeout=30,
        check=False,
        capture_output=True,
        env={**os.environ, "MMRNET_PORT": str(free_port())},
    )
    assert down.returncode == 1


def test_metrics_match_the_contract(live_service: LiveService, sample: Sample) -> None:
    post_segment(live_service.url, sample)
    status, body = http_get(f"{live_service.url}/metrics")
    assert status == 200
    families = exposition_families(body.decode())
    for metric in contract_metrics().values():
        assert families.get(metric.name) == metric.type, (metric.name, families.get(metric.name))


def test_queries_name_series_the_service_exports(live_service: LiveService, sample: Sample) -> None:
    """Every series in the Grafana dashboard and the alert rules is in the real /metrics."""
    post_segment(live_service.url, sample)
    status, body = http_get(f"{live_service.url}/metrics")
    assert status == 200
    families = exposition_families(body.decode())
    exported: set[str] = set()
    for name, kind in families.items():
        exported |= (
            {name, f"{name}_bucket", f"{name}_sum", f"{name}_count"}
            if kind == "histogram"
            else {name}
        )
    builtin = {"up", "ALERTS", "ALERTS_FOR_STATE"}
    rules = [r for g in yaml.safe_load(ALERTS.read_text())["groups"] for r in g["rules"]]
    records = {r["record"] for r in rules if "record" in r}
    exprs = [r["expr"] for r in rules]
    dashboard = json.loads(DASHBOARD_JSON.read_text())
    for panel in dashboard["panels"]:
        exprs += [grafana_to_promql(t["expr"]) for t in panel.get("targets", [])]
    used = set().union(*(metric_names(e) for e in exprs))
    assert used - exported - builtin - records == set()


# --------------------------------------------------------------------------- real Prometheus


@pytest.fixture(scope="module")
def prometheus(
    live_service: LiveService, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[str]:
    binary = shutil.which("prometheus")
    if binary is None:
        pytest.skip("prometheus server not installed (apt-get install -y prometheus)")
    work = tmp_path_factory.mktemp("prometheus")
    shutil.copy(ALERTS, work / "alerts.yml")
    config = {
        "global": {"scrape_interval": "1s", "scrape_timeout": "1s", "evaluation_interval": "1s"},
        "rule_files": ["alerts.yml"],
        "scrape_configs": [
            {
                "job_name": "mmrnet",  # the job name the alert rules select
                "metrics_path": "/metrics",
                "static_configs": [{"targets": [f"127.0.0.1:{live_service.port}"]}],
            }
        ],
    }
    (work / "prometheus.yml").write_text(yaml.safe_dump(config))
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    command = [
        binary,
        f"--config.file={work / 'prometheus.yml'}",
        f"--storage.tsdb.path={work / 'data'}",
        f"--web.listen-address=127.0.0.1:{port}",
        "--storage.tsdb.retention.time=1h",
    ]
    with running_server("prometheus", command, f"{url}/-/ready", work / "prometheus.log", 60, work):
        yield url


def prom_api(url: str, path: str, **params: str) -> Any:
    query = f"?{urllib.parse.urlencode(params)}" if params else ""
    status, body = http_get(f"{url}/api/v1/{path}{query}")
    assert status == 200, body[:300]
    data = json.loads(body)
    assert data["status"] == "success", data
    return data["data"]


def wait_for(fn, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = fn()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def test_prometheus_scrapes_the_service(
    prometheus: str, live_service: LiveService, sample: Sample
) -> None:
    def target_up() -> bool:
        targets = prom_api(prometheus, "targets")["activeTargets"]
        return any(t["labels"]["job"] == "mmrnet" and t["health"] == "up" for t in targets)

    wait_for(target_up, 30, "the mmrnet target to be up")
    # Fused requests only, as counted below: other tests may have sent one-modality requests.
    before = sum(
        float(s["value"][1])
        for s in prom_api(
            prometheus, "query", query='mmrnet_segment_mode_total{job="mmrnet", mode="fused"}'
        )["result"]
    )
    sent = 3
    for _ in range(sent):
        post_segment(live_service.url, sample)

    def counted() -> float:
        result = prom_api(
            prometheus, "query", query='sum(mmrnet_segment_mode_total{job="mmrnet", mode="fused"})'
        )
        total = float(result["result"][0]["value"][1]) if result["result"] else 0.0
        return total if total >= before + sent else 0.0

    wait_for(counted, 30, f"{sent} more fused requests in Prometheus")

    names = set(prom_api(prometheus, "label/__name__/values"))
    for series in (
        "mmrnet_requests_total",
        "mmrnet_request_duration_seconds_bucket",
        "mmrnet_stage_duration_seconds_bucket",
        "mmrnet_image_mc_score_bucket",
        "mmrnet_object_mc_score_bucket",
        "mmrnet_objects_total",
        "mmrnet_requests_in_flight",
        "mmrnet_model_info",
    ):
        assert series in names, series

    info = prom_api(prometheus, "query", query='mmrnet_model_info{job="mmrnet"}')["result"]
    assert info and info[0]["metric"]["name"]
    p95 = prom_api(
        prometheus,
        "query",
        query=(
            "histogram_quantile(0.95, sum by (le) (rate(mmrnet_request_duration_seconds_bucket"
            '{job="mmrnet", endpoint="/v1/segment"}[1m])))'
        ),
    )["result"]
    assert p95, "no segment latency in Prometheus"


def test_prometheus_evaluates_the_alert_rules(prometheus: str) -> None:
    """The real server loads alerts.yml and evaluates every rule without error."""

    def evaluated() -> list[dict[str, Any]]:
        groups = prom_api(prometheus, "rules")["groups"]
        rules = [r for g in groups for r in g["rules"]]
        # before its first evaluation a rule reports health "unknown"
        done = rules and all(r["health"] != "unknown" for r in rules)
        return rules if done else []

    rules = wait_for(evaluated, 30, "the rules to be evaluated")
    expected = [r for g in yaml.safe_load(ALERTS.read_text())["groups"] for r in g["rules"]]
    assert len(rules) == len(expected)
    bad = [(r["name"], r["health"], r.get("lastError")) for r in rules if r["health"] != "ok"]
    assert bad == []
    firing = prom_api(prometheus, "alerts")["alerts"]
    assert not [
        a
        for a in firing
        if a["labels"]["alertname"] in {"MMRNetTargetDown", "MMRNetTargetMissing"}
        and a["state"] == "firing"
    ]
