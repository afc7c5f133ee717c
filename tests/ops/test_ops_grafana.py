"""Grafana provisioning and dashboard JSON: structure, datasource uid, and queries that name
only metrics the service exports (docs/contracts.md section 4), parsed by promtool."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from ops_helpers import (
    DASHBOARD_JSON,
    DATASOURCE_UID,
    GRAFANA,
    allowed_series,
    check_expr,
    contract_metrics,
    grafana_to_promql,
    metric_names,
    run_ok,
)


def _dashboard() -> dict[str, Any]:
    return json.loads(DASHBOARD_JSON.read_text(encoding="utf-8"))


def _panels(dash: dict[str, Any]) -> Iterator[dict[str, Any]]:
    for panel in dash["panels"]:
        yield panel
        yield from panel.get("panels", [])


def _targets(dash: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    return [
        (panel["title"], target) for panel in _panels(dash) for target in panel.get("targets", [])
    ]


def test_datasource_provisioning_has_fixed_uid() -> None:
    config = yaml.safe_load((GRAFANA / "provisioning/datasources/prometheus.yml").read_text())
    assert config["apiVersion"] == 1
    (source,) = config["datasources"]
    assert source["uid"] == DATASOURCE_UID
    assert source["type"] == "prometheus"
    assert source["url"] == "http://prometheus:9090"
    assert source["isDefault"] is True


def test_dashboard_provider_points_at_the_dashboard_folder() -> None:
    config = yaml.safe_load((GRAFANA / "provisioning/dashboards/mmrnet.yml").read_text())
    (provider,) = config["providers"]
    assert provider["type"] == "file"
    # docker-compose.yml mounts docker/grafana/dashboards here
    assert provider["options"]["path"] == "/etc/grafana/dashboards"
    compose = yaml.safe_load((GRAFANA.parents[1] / "docker-compose.yml").read_text())
    volumes = compose["services"]["grafana"]["volumes"]
    assert any(v.startswith("./docker/grafana/dashboards:/etc/grafana/dashboards") for v in volumes)


def test_dashboard_structure() -> None:
    dash = _dashboard()
    assert dash["uid"] == "mmrnet-overview"
    assert dash["title"]
    assert isinstance(dash["schemaVersion"], int) and dash["schemaVersion"] >= 36
    ids = [panel["id"] for panel in _panels(dash)]
    assert len(ids) == len(set(ids)), "panel ids must be unique"
    for panel in _panels(dash):
        grid = panel["gridPos"]
        assert {"h", "w", "x", "y"} <= grid.keys()
        assert grid["x"] >= 0 and grid["x"] + grid["w"] <= 24, panel["title"]
        if panel["type"] == "row":
            continue
        assert panel["title"] and panel.get("targets"), panel["title"]
        assert panel["datasource"]["uid"] == DATASOURCE_UID
        refs = [t["refId"] for t in panel["targets"]]
        assert len(refs) == len(set(refs)), panel["title"]
        for target in panel["targets"]:
            assert target["datasource"]["uid"] == DATASOURCE_UID
            assert target["expr"].strip()
    for var in dash["templating"]["list"]:
        if var["type"] == "query":
            assert var["datasource"]["uid"] == DATASOURCE_UID


def test_dashboard_covers_the_issue() -> None:
    """MC histograms as heatmaps, unsafe rate, modality health, latency."""
    dash = _dashboard()
    heatmaps = [p for p in _panels(dash) if p["type"] == "heatmap"]
    heat_metrics = {m for p in heatmaps for t in p["targets"] for m in metric_names(t["expr"])}
    assert {"mmrnet_image_mc_score_bucket", "mmrnet_object_mc_score_bucket"} <= heat_metrics
    for panel in heatmaps:
        assert all(t.get("format") == "heatmap" for t in panel["targets"])
        assert panel["options"]["calculate"] is False  # buckets come from Prometheus
    used = {m for _, t in _targets(dash) for m in metric_names(t["expr"])}
    for name in (
        "mmrnet_unsafe_objects_total",
        "mmrnet_objects_total",
        "mmrnet_segment_mode_total",
        "mmrnet_modality_unavailable_total",
        "mmrnet_request_duration_seconds_bucket",
        "mmrnet_requests_total",
    ):
        assert name in used, name


def test_dashboard_queries_name_only_exported_metrics() -> None:
    problems = [
        f"{title}: {problem}"
        for title, target in _targets(_dashboard())
        for problem in check_expr(grafana_to_promql(target["expr"]), allowed_series())
    ]
    assert problems == []


def test_dashboard_uses_every_service_metric() -> None:
    used = {m for _, t in _targets(_dashboard()) for m in metric_names(t["expr"])}
    for metric in contract_metrics().values():
        assert any(name in used for name in metric.series_names()), metric.name


def test_dashboard_queries_parse(promtool: str, tmp_path: Path) -> None:
    """promtool parses every query (as a recording rule) with Grafana's variables filled in."""
    rules = [
        {"record": f"grafana:panel_{i}", "expr": grafana_to_promql(target["expr"])}
        for i, (_, target) in enumerate(_targets(_dashboard()))
    ]
    path = tmp_path / "grafana_queries.yml"
    path.write_text(yaml.safe_dump({"groups": [{"name": "grafana", "rules": rules}]}))
    run_ok([promtool, "check", "rules", str(path)])


@pytest.mark.parametrize(
    ("expr", "names"),
    [
        (
            'sum by (kind, le) (rate(mmrnet_image_mc_score_bucket{kind="box"}[5m]))',
            {"mmrnet_image_mc_score_bucket"},
        ),
        ("a / on (job) group_left b > 0.5 and c offset 5m", {"a", "b", "c"}),
        ('histogram_quantile(0.95, x{le=~"1e3"}) > 1e-3', {"x"}),
        ('up{job="mmrnet", instance=~"$instance"} == 0', {"up"}),
    ],
)
def test_metric_name_extraction(expr: str, names: set[str]) -> None:
    assert metric_names(grafana_to_promql(expr)) == names


def test_check_expr_rejects_unknown_metrics_and_labels() -> None:
    allowed = allowed_series()
    assert check_expr("rate(mmrnet_bogus_total[5m])", allowed)
    assert check_expr('mmrnet_image_mc_score_bucket{modality="rgb"}', allowed)
    assert check_expr('mmrnet_image_mc_score_bucket{kind="box", le="0.5"}', allowed) == []
