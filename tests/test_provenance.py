"""The service refuses a model card or a risk model that describes another model file."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest


@pytest.fixture
def model_copy(model_path: Path, tmp_path: Path) -> Path:
    """The bundled model with its card and risk model, in a folder the test may change."""
    for suffix in (".onnx", ".json", ".risk.json"):
        source = model_path.with_name(model_path.stem + suffix)
        shutil.copy(source, tmp_path / f"m{suffix}")
    return tmp_path / "m.onnx"


def test_v1_model_reports_the_cards_figures(
    make_client: Callable[..., Any], model_copy: Path
) -> None:
    card = json.loads(model_copy.with_suffix(".json").read_text())
    body = make_client(model_path=model_copy).get("/v1/model").json()
    assert body["ready"] and body["card"]["version"] == card["version"]
    assert body["card"]["training_steps"] == card["training"]["steps"]
    assert body["card"]["mask_ap"], "the card's evaluation is reported"
    assert body["thresholds"]["safety_policy"] == "risk"  # the default
    assert 0 < body["thresholds"]["risk"] < 1


def test_a_card_of_another_file_refuses_the_start(
    make_client: Callable[..., Any], model_copy: Path
) -> None:
    card_path = model_copy.with_suffix(".json")
    card = json.loads(card_path.read_text())
    card["sha256"] = "0" * 64
    card_path.write_text(json.dumps(card))
    client = make_client(model_path=model_copy)
    assert client.get("/healthz").status_code == 200
    ready = client.get("/readyz")
    assert ready.status_code == 503 and "model card" in ready.text


def test_a_risk_model_of_another_file_refuses_the_start(
    make_client: Callable[..., Any], model_copy: Path
) -> None:
    risk_path = model_copy.with_name("m.risk.json")
    risk = json.loads(risk_path.read_text())
    risk["meta"]["model_sha256"] = "0" * 64
    risk_path.write_text(json.dumps(risk))
    ready = make_client(model_path=model_copy, safety_policy="risk").get("/readyz")
    assert ready.status_code == 503 and "refit it" in ready.text
    # Under the MC policy the risk file is still checked: a wrong one is never half-used.
    ready = make_client(model_path=model_copy, safety_policy="mc").get("/readyz")
    assert ready.status_code == 503


def test_the_risk_policy_needs_a_risk_model(
    make_client: Callable[..., Any], model_copy: Path
) -> None:
    model_copy.with_name("m.risk.json").unlink()
    ready = make_client(model_path=model_copy, safety_policy="risk").get("/readyz")
    assert ready.status_code == 503 and "MMRNET_SAFETY_POLICY" in ready.text
    client = make_client(model_path=model_copy, safety_policy="mc")
    assert client.get("/readyz").status_code == 200
    assert client.get("/v1/model").json()["thresholds"]["risk"] is None
