"""Prometheus config and alert rules: promtool checks and unit tests, and rule hygiene."""

from __future__ import annotations

import subprocess
from typing import Any

import pytest
import yaml
from ops_helpers import (
    ALERTS,
    ALERTS_TEST,
    PROMETHEUS_YML,
    allowed_series,
    check_expr,
    run_ok,
)


def _load(path) -> Any:
    return yaml.safe_load(path.read_text(encoding="utf-8"))


def _rules() -> list[dict[str, Any]]:
    return [rule for group in _load(ALERTS)["groups"] for rule in group["rules"]]


def _alerts() -> list[dict[str, Any]]:
    return [rule for rule in _rules() if "alert" in rule]


def _promtool(promtool: str, *args: str) -> subprocess.CompletedProcess[str]:
    return run_ok([promtool, *args], timeout=120, cwd=ALERTS.parent)


def test_promtool_check_rules(promtool: str) -> None:
    assert "SUCCESS" in _promtool(promtool, "check", "rules", ALERTS.name).stdout


def test_promtool_check_config(promtool: str) -> None:
    _promtool(promtool, "check", "config", PROMETHEUS_YML.name)


def test_promtool_test_rules(promtool: str) -> None:
    assert "SUCCESS" in _promtool(promtool, "test", "rules", ALERTS_TEST.name).stdout


EXPECTED_ALERTS = {
    "MMRNetTargetDown",
    "MMRNetTargetMissing",
    "MMRNetImageMCLow",
    "MMRNetCameraSilentFault",
    "MMRNetRGBBlurred",
    "MMRNetUnsafeObjectRateHigh",
    "MMRNetModalityUnavailable",
    "MMRNetLatencyP95High",
    "MMRNetRequestsRejected",
    "MMRNetServerErrors",
}


def test_the_issue_alerts_exist() -> None:
    assert {rule["alert"] for rule in _alerts()} == EXPECTED_ALERTS


@pytest.mark.parametrize("rule", _alerts(), ids=lambda r: r["alert"])
def test_alert_is_actionable(rule: dict[str, Any]) -> None:
    assert rule["labels"]["severity"] in {"warning", "critical"}
    annotations = rule["annotations"]
    assert 10 <= len(annotations["summary"]) <= 120, "summary: one line for a pager"
    assert len(annotations["description"]) >= 150, "description must say what to check"
    assert "for" in rule, "every alert waits before firing"


@pytest.mark.parametrize("rule", _rules(), ids=lambda r: r.get("alert") or r["record"])
def test_rule_uses_only_contract_metrics(rule: dict[str, Any]) -> None:
    records = {r["record"]: None for r in _rules() if "record" in r}
    assert check_expr(rule["expr"], allowed_series(records)) == []


def test_every_alert_has_firing_and_not_firing_cases() -> None:
    firing: set[str] = set()
    quiet: set[str] = set()
    for case in _load(ALERTS_TEST)["tests"]:
        for check in case.get("alert_rule_test", []):
            (firing if check.get("exp_alerts") else quiet).add(check["alertname"])
    names = {rule["alert"] for rule in _alerts()}
    assert names - firing == set(), "alerts without a firing test case"
    assert names - quiet == set(), "alerts without a not-firing test case"


def test_scrape_config_targets_the_service() -> None:
    config = _load(PROMETHEUS_YML)
    jobs = {job["job_name"]: job for job in config["scrape_configs"]}
    targets = [t for sc in jobs["mmrnet"]["static_configs"] for t in sc["targets"]]
    assert targets == ["mmrnet:8000"]
    assert jobs["mmrnet"].get("metrics_path", "/metrics") == "/metrics"
    assert config["rule_files"] == ["alerts.yml"]
