"""Training curves read metrics.jsonl of runs resumed from before the one condition vocabulary."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.contract import CONDITIONS


def test_curves_read_old_and_new_condition_keys(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    pytest.importorskip("matplotlib")
    from model_export.training.loop import plot_curves

    ap = {"box_ap": 1.0, "box_ap50": 2.0, "mask_ap": 3.0, "mask_ap50": 4.0}
    records = [{"step": s, "condition": "both", "loss": 2.0 / s} for s in range(1, 4)]
    records.append({"step": 3, "val": {k: ap for k in ("both", "rgb_off", "depth_off")}})
    records += [{"step": s, "condition": "fused", "loss": 2.0 / s} for s in range(4, 7)]
    records.append({"step": 6, "val": {c.value: ap for c in CONDITIONS}})
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    plot_curves(tmp_path)
    assert (tmp_path / "curves.png").stat().st_size > 0
