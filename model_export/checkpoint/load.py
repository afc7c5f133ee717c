"""A trained model from its checkpoint (torch)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from model_export.checkpoint.meta import TEST_TIME_FIELDS, metadata, read_checkpoint
from model_export.checkpoint.weights import FORMAT as WEIGHTS_FORMAT
from model_export.model import MMRNet, ModelConfig, build_model


def load_checkpoint(
    path: str | Path, test_time: dict[str, Any] | None = None
) -> tuple[MMRNet, dict[str, Any]]:
    """A trained model (eval mode, CPU; its EMA weights if it has them) and its metadata.

    ``path`` may also be a committed weights file (``models/*.weights.pt``), whose metadata
    holds the schedule's segments. ``test_time`` overrides inference-only settings
    (``TEST_TIME_FIELDS``), e.g. fewer proposals for a faster exported model.
    """
    state = read_checkpoint(path)
    if state.get("format") == WEIGHTS_FORMAT:
        weights = {
            k: v.float() if v.is_floating_point() else v for k, v in state["state_dict"].items()
        }
        state = {"model": weights, "config": state["config"], **state["metadata"]}
    overrides = {k: v for k, v in (test_time or {}).items() if v is not None}
    unknown = set(overrides) - set(TEST_TIME_FIELDS)
    if unknown:
        raise ValueError(f"not inference-only settings: {sorted(unknown)}")
    model = build_model(ModelConfig(**{**state["config"], **overrides}))
    # The EMA weights where the run kept them: those are what validation measured.
    model.load_state_dict(state.get("ema", state["model"]))
    return model.eval(), metadata(state)
