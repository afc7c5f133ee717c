"""Helpers shared by the operations tests: the metric contract, PromQL name extraction, and
running a checker tool."""

from __future__ import annotations

import re
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
CONTRACTS = REPO / "docs" / "contracts.md"
ALERTS = REPO / "docker" / "prometheus" / "alerts.yml"
ALERTS_TEST = REPO / "docker" / "prometheus" / "alerts_test.yml"
PROMETHEUS_YML = REPO / "docker" / "prometheus" / "prometheus.yml"
GRAFANA = REPO / "docker" / "grafana"
DASHBOARD_JSON = GRAFANA / "dashboards" / "mmrnet.json"
DATASOURCE_UID = "mmrnet-prometheus"

# Series Prometheus itself makes, which queries may use besides the service's own.
PROMETHEUS_BUILTIN = frozenset({"up", "ALERTS", "ALERTS_FOR_STATE", "scrape_duration_seconds"})
TARGET_LABELS = frozenset({"job", "instance"})

_KEYWORDS = frozenset(
    {
        "by",
        "without",
        "on",
        "ignoring",
        "group_left",
        "group_right",
        "bool",
        "and",
        "or",
        "unless",
        "offset",
        "inf",
        "nan",
        "atan2",
    }
)


@dataclass(frozen=True)
class ContractMetric:
    name: str
    type: str
    labels: frozenset[str]

    def series_names(self) -> dict[str, frozenset[str]]:
        """Series names this metric family exposes, each with the labels it may carry."""
        if self.type == "histogram":
            return {
                f"{self.name}_bucket": self.labels | {"le"},
                f"{self.name}_sum": self.labels,
                f"{self.name}_count": self.labels,
            }
        return {self.name: self.labels}


def contract_metrics(path: Path = CONTRACTS) -> dict[str, ContractMetric]:
    """The metric table of docs/contracts.md section 4, keyed by metric name."""
    text = path.read_text(encoding="utf-8")
    match = re.search(r"^## 4\..*?$(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert match, "docs/contracts.md has no section 4"
    metrics: dict[str, ContractMetric] = {}
    for line in match.group(1).splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not cells[0].startswith("`mmrnet_"):
            continue
        name = cells[0].strip("`")
        kind = cells[1].split()[0]
        labels_text = re.sub(r"\([^)]*\)", "", cells[2])  # drop "(value, value)" lists
        labels = frozenset(re.findall(r"`([a-z_]+)`", labels_text))
        metrics[name] = ContractMetric(name, kind, labels)
    assert metrics, "no metrics parsed from docs/contracts.md section 4"
    return metrics


def allowed_series(
    extra: dict[str, frozenset[str]] | None = None,
) -> dict[str, frozenset[str] | None]:
    """Series name -> allowed label names (None: any), from the contract plus built-ins."""
    allowed: dict[str, frozenset[str] | None] = {}
    for metric in contract_metrics().values():
        for name, labels in metric.series_names().items():
            allowed[name] = labels | TARGET_LABELS
    for name in PROMETHEUS_BUILTIN:
        allowed[name] = None
    if extra:
        allowed.update(extra)
    return allowed


def _strip(expr: str) -> str:
    expr = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)
    expr = re.sub(r"'(?:[^'\\]|\\.)*'", "''", expr)
    expr = re.sub(r"`[^`]*`", "``", expr)
    return expr


def selectors(expr: str) -> list[tuple[str, frozenset[str]]]:
    """(series name, label names matched) for every vector selector in a PromQL expression."""
    text = _strip(expr)
    text = re.sub(r"\[[^\]]*\]", "", text)  # range and subquery durations
    text = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", text)
    found: list[tuple[str, frozenset[str]]] = []
    token = re.compile(r"[A-Za-z_:][A-Za-z0-9_:]*")
    pos = 0
    while (m := token.search(text, pos)) is not None:
        pos = m.end()
        name = m.group(0)
        before = text[m.start() - 1] if m.start() else " "
        if before.isdigit() or before == "." or before == "$":  # 5m, 1e3, $var
            continue
        rest = text[m.end() :].lstrip()
        if rest.startswith("(") or name.lower() in _KEYWORDS:  # function or aggregation
            continue
        labels: frozenset[str] = frozenset()
        if rest.startswith("{"):
            end = rest.index("}")
            labels = frozenset(
                re.findall(r"([A-Za-z_][A-Za-z0-9_]*)\s*(?:=~|!~|!=|=)", rest[1:end])
            )
            pos = m.end() + (len(text[m.end() :]) - len(rest)) + end + 1
        found.append((name, labels))
    # bare {__name__=...} or {label=...} selectors without a name are not used here
    return found


def metric_names(expr: str) -> set[str]:
    return {name for name, _ in selectors(expr)}


def check_expr(expr: str, allowed: dict[str, frozenset[str] | None]) -> list[str]:
    """Problems with one expression: unknown series, or labels the series does not have."""
    problems = []
    names = selectors(expr)
    if not names:
        problems.append(f"no metric selector found in {expr!r}")
    for name, labels in names:
        if name not in allowed:
            problems.append(f"{name} is not a metric the service exports (in {expr!r})")
            continue
        permitted = allowed[name]
        if permitted is not None and not labels <= permitted:
            problems.append(f"{name} has no label(s) {sorted(labels - permitted)} in {expr!r}")
    return problems


def grafana_to_promql(expr: str) -> str:
    """Replace Grafana's template variables so promtool can parse the expression."""
    expr = expr.replace("$__rate_interval", "1m").replace("$__interval", "1m")
    expr = expr.replace("$__range", "1h")
    return re.sub(r"\$\{?[A-Za-z_][A-Za-z0-9_]*\}?", ".*", expr)


def run_ok(argv: list[str], timeout: float = 60, **kwargs: Any) -> subprocess.CompletedProcess[str]:
    """Run a command and assert it exits 0, with the tail of its output as the message."""
    result = subprocess.run(
        argv, capture_output=True, text=True, timeout=timeout, check=False, **kwargs
    )
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    return result
