"""How the study's report and figures format numbers and name rows (shared by both)."""

from __future__ import annotations

from collections.abc import Iterable

from model_export.study.result import StudyResult
from model_export.study.variants import BUNDLED, VARIANTS

MIN_BAD = 20  # fewer bad detections than this: AUROC and threshold are indicative
FIGURE = "\n![{alt}]({name})"


def fmt(v: float | None, scale: float = 1.0, digits: int = 1) -> str:
    return "n/a" if v is None else f"{v * scale:.{digits}f}"


def duration(seconds: float | None) -> str:
    if not seconds:
        return "n/a"
    h, rem = divmod(int(seconds), 3600)
    return f"{h}h{rem // 60:02d}m" if h else f"{rem // 60}m{rem % 60:02d}s"


def status(study: StudyResult, key: str) -> str:
    e = study.variants.get(key)
    if e is None:
        return "not trained"
    c = e.checkpoint
    return "" if c.complete else f" (partial: step {c.step} of {c.steps})"


def table_rows(study: StudyResult, comparison: tuple[str, ...]) -> list[str]:
    """The requested rows of a comparison table, then the bundled model as its extra row."""
    return [k for k in (*comparison, BUNDLED) if k in study.requested]


def row_label(study: StudyResult, key: str) -> str:
    """A table row's label; the bundled model's names the steps of its own schedule."""
    e = study.variants.get(key)
    if key != BUNDLED:
        return VARIANTS[key].label + ("" if e is None else status(study, key))
    return (
        f"{BUNDLED} (bundled)" if e is None else f"{BUNDLED} (bundled, {e.checkpoint.step} steps)"
    )


def tick(study: StudyResult, key: str) -> str:
    """A figure's x tick: the variant key, with the bundled model's schedule spelled out."""
    return row_label(study, key) if key == BUNDLED else key


def absent(key: str) -> str:
    """What a table cell says for a variant without a checkpoint."""
    return "no checkpoint" if key == BUNDLED else "not trained"


def figure(study: StudyResult, name: str, alt: str) -> str | None:
    return FIGURE.format(alt=alt, name=name) if name in study.figures else None


def after(block: str | None) -> str:
    """An optional block of lines (``figure``) as it follows a line inside a template."""
    return "" if block is None else "\n" + block


def lines(block: str | None) -> list[str]:
    return [] if block is None else block.split("\n")


def join_cells(cells: Iterable[str]) -> str:
    return " | ".join(cells)
