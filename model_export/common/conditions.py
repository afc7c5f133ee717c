"""The contract's conditions on the model side, and the one map from the words used before them.

Everything in ``model_export`` names a model pass, a dynamic-ensemble draw, an AP column or a
JSON key by :class:`service.contract.Condition`: its value (``fused``, ``rgb_only``,
``depth_only``) as the key, its ``label`` for display. Files written before the contract used
other words, and are still read through :func:`condition_of`:

- evaluation results (``eval.json``, a model card's ``evaluation``, ``study.json``; the
  committed ``models/mmrnet_default.json`` and ``docs/study/study.json`` are such files) keyed
  conditions by the modality switched *off*: ``both``, ``rgb_off`` (= depth only),
  ``depth_off`` (= RGB only), the words of the paper's Table 2 (``LEGACY_CONDITION_KEYS``);
- training's ``metrics.jsonl`` used ``both`` for the fused draw (the others were already
  ``rgb_only`` / ``depth_only``);
- the model and the ONNX session name the passes by their ONNX prefix, ``fused`` / ``rgb`` /
  ``depth`` (``Condition.onnx_prefix``, the graph's wire names, which stay).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TypeVar

from service.contract import CONDITIONS, Condition, Modality

V = TypeVar("V")

# Old results keys -> conditions. "rgb_off" is the depth-only condition, "depth_off" the RGB-only.
LEGACY_CONDITION_KEYS: Mapping[str, Condition] = {
    "both": Condition.FUSED,
    "rgb_off": Condition.DEPTH_ONLY,
    "depth_off": Condition.RGB_ONLY,
}
_BY_KEY: dict[str, Condition] = {
    **{c.onnx_prefix: c for c in CONDITIONS},
    **LEGACY_CONDITION_KEYS,
    **{c.value: c for c in CONDITIONS},
}


def condition_of(key: str) -> Condition:
    """The condition ``key`` names: a condition value, an old results key or an ONNX prefix."""
    try:
        return _BY_KEY[key]
    except KeyError:
        raise KeyError(f"{key!r} names no condition ({', '.join(CONDITIONS)})") from None


def by_condition(mapping: Mapping[str, V]) -> dict[Condition, V]:
    """``mapping`` re-keyed by condition (old keys accepted), in its own order."""
    return {condition_of(k): v for k, v in mapping.items()}


def unimodal(modality: Modality) -> Condition:
    """The condition that sees only ``modality``: its pass is that modality's in the MC score."""
    return next(c for c in CONDITIONS if c.modalities == (modality,))
