"""The verdict overlay's legend explains the scene without hiding it: at most a tenth of the
image, the mode and pick count always first, the reasons that do not fit summed up."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from test_sample_scene_replay import REPLAY, replayed

import service.dataplane.overlay_verdict as overlay_verdict
from service.dataplane.overlay_verdict import (
    FONT,
    LEGEND_MAX_SHARE,
    VERDICT_COLOUR,
    legend_layout,
    legend_lines,
    render_verdicts,
)

# The legend's text size at the sizes the overlay is drawn at (render_verdicts' rule).
SIZES = {(320, 240): (0.324, 1), (640, 480): (0.378, 1), (1024, 768): (0.702, 2)}
MANY = [("fused: 3 to pick", None)] + [
    (f"{k},{k + 20},{k + 40} frame: image MC 0.41 < 0.53, and then some", VERDICT_COLOUR["unsafe"])
    for k in range(20)
]


@pytest.mark.parametrize("size", SIZES)
def test_many_long_reasons_stay_within_a_tenth_of_the_image(size: tuple[int, int]) -> None:
    (w, h), (scale, thick) = size, SIZES[size]
    layout = legend_layout(MANY, w, h, scale, thick)
    assert layout.width * layout.height <= LEGEND_MAX_SHARE * w * h
    assert layout.width <= w // 2
    assert layout.lines[0] == MANY[0] and layout.lines[-1][0].endswith(" more")
    kept = len(layout.lines) - 2  # reasons shown, besides the head and "+N more"
    assert kept >= 1 and layout.lines[-1][0] == f"+{len(MANY) - 1 - kept} more"
    for text, _ in layout.lines:
        assert cv2.getTextSize(text, FONT, scale, thick)[0][0] < layout.width


def test_lines_that_fit_are_all_shown_as_they_are() -> None:
    lines = [MANY[0], ("4 risk 0.15 >= 0.13", VERDICT_COLOUR["unsafe"])]
    assert legend_layout(lines, 320, 240, 0.324, 1).lines == lines


def test_a_thumbnail_has_no_legend() -> None:
    assert legend_layout(MANY, 64, 48, 0.324, 1).lines == []


@pytest.fixture(scope="module")
def sample_result():
    with np.load(REPLAY) as f:
        return replayed(dict(f), 1)


def test_the_sample_scenes_legend_says_why_each_object_is_not_picked(sample_result) -> None:
    lines = legend_lines(sample_result)
    assert lines[0] == (f"fused: {len(sample_result.pick_order)} to pick", None)
    listed = {int(i) for text, _ in lines[1:] for i in text.split(" ")[0].split(",")}
    assert listed == {o.id for o in sample_result.objects if o.id not in sample_result.pick_order}


def test_the_drawn_legend_of_the_sample_scene_covers_at_most_a_tenth(
    sample_result, monkeypatch
) -> None:
    """Every pixel the legend changes, on the 320x240 overlay as served."""
    drawn = cv2.imdecode(np.frombuffer(render_verdicts(sample_result), np.uint8), 1)
    monkeypatch.setattr(overlay_verdict, "LEGEND_MAX_SHARE", 0.0)  # no legend
    bare = cv2.imdecode(np.frombuffer(render_verdicts(sample_result), np.uint8), 1)
    ys, xs = np.nonzero((drawn != bare).any(axis=2))
    assert len(ys), "no legend drawn"
    area = (ys.max() - ys.min() + 1) * (xs.max() - xs.min() + 1)
    assert drawn.shape[:2] == (240, 320) and area <= LEGEND_MAX_SHARE * 320 * 240
