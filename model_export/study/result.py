"""The study's result, typed: what ``mmrnet study`` measured, what ``study.json`` holds and
what the report and figures are rendered from.

``StudyResult.to_json`` writes the file; ``StudyResult.from_json`` reads it back, including
files from before the one condition vocabulary (their ``both`` / ``rgb_off`` / ``depth_off``
keys are read as ``fused`` / ``depth_only`` / ``rgb_only``: ``model_export.common.conditions``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, TypedDict

from model_export.checkpoint.meta import RunInfo
from model_export.common.plain import OMIT_NONE, from_plain, to_plain
from model_export.evaluation.metrics import APScores, SplitSummary
from service.contract import Condition


class Curve(TypedDict):
    """A risk-coverage curve: ascending coverage, the risk and the threshold of each point."""

    coverage: list[float]
    risk: list[float]
    threshold: list[float]


class Bin(TypedDict):
    """One bin of a reliability diagram."""

    lo: float
    hi: float
    count: int
    mean_signal: float | None
    good_rate: float | None


class FlagStats(TypedDict, total=False):
    """What flagging ``values < threshold`` does to bad and good detections."""

    threshold: float | None
    bad: int
    good: int
    bad_caught: float | None
    good_lost: float | None
    flagged: float | None


@dataclass
class VariantResult:
    """One variant's checkpoint and what it measured per split."""

    checkpoint: RunInfo
    warnings: list[str] = field(default_factory=list)
    splits: dict[str, SplitSummary] = field(default_factory=dict)
    eval_wall_s: float = 0.0


@dataclass
class SplitReliability:
    """How well 1 - MC and 1 - confidence find the bad fused detections of one split.

    Signals (keys): ``mc_mask``, ``mc_box`` (AUROC only) and ``confidence``.
    """

    detections: int
    bad: int
    auroc: dict[str, float | None]
    auroc_diff_ci: tuple[float, float] | None  # AUROC MC mask - confidence, 95% bootstrap
    risk_coverage: dict[str, Curve]
    aurc: dict[str, float | None]
    bins: dict[str, list[Bin]]


@dataclass
class Thresholds:
    """The pick-unsafe thresholds chosen on the validation split (None: none chosen)."""

    mc_mask: float | None = None
    confidence: float | None = None


@dataclass
class Count:
    detections: int
    bad: int


@dataclass
class Reliability:
    """Reliability on test and test-novel, the thresholds chosen on the shifted validation split
    and what they flag on test and test-novel."""

    rule: str
    by_split: dict[str, SplitReliability] = field(default_factory=dict)
    threshold: Thresholds = field(default_factory=Thresholds)
    # split -> "mc_mask" / "confidence" -> what that signal's threshold flags there
    flags: dict[str, dict[str, FlagStats]] = field(default_factory=dict)
    chosen_on: Count | None = field(default=None, metadata=OMIT_NONE)


@dataclass
class FaultRun:
    """The bundled model on faulted scenes, with the health check on or off."""

    ap: APScores
    image_mc_box: float | None
    image_mc_mask: float | None
    modes: dict[str, int]  # a Condition's value, or "rejected": scenes
    health_failures: dict[str, int]  # "modality:reason": scenes
    mc_scored_objects: int
    flagged_below_mc_threshold: float | None


@dataclass
class FaultResult:
    on: FaultRun
    off: FaultRun


@dataclass
class GateMeans:
    rgb: float
    depth: float


@dataclass
class Gates:
    """Mean fused-pass gate weights per condition over the first test scenes."""

    summary: dict[Condition, GateMeans]
    scenes: int
    figure: str | None = field(default=None, metadata=OMIT_NONE)


@dataclass
class Claim:
    """One of the paper's statements, the numbers we measured for it and a verdict."""

    id: str
    claim: str
    paper: str
    ours: str
    criterion: str
    verdict: str  # "matches", "differs" or "not measurable"


@dataclass
class StudyResult:
    """Everything the study measured, in the order ``study.json`` lists it."""

    command: str = "mmrnet study"
    generated: str = ""
    hardware: str = ""
    threads: int = 0
    score_threshold: float = 0.5
    service_default_mc_mask: float | None = None
    requested: list[str] = field(default_factory=list)
    variants: dict[str, VariantResult] = field(default_factory=dict)
    trained_now: dict[str, list[str]] = field(default_factory=dict)  # key -> `mmrnet train` argv
    reliability: Reliability | None = field(default=None, metadata=OMIT_NONE)
    fault_scenes: int | None = field(default=None, metadata=OMIT_NONE)
    faults: dict[str, FaultResult] | None = field(default=None, metadata=OMIT_NONE)
    gates: Gates | None = field(default=None, metadata=OMIT_NONE)
    scenes: dict[str, int] = field(default_factory=dict)  # per split, and "faults"
    claims: list[Claim] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return to_plain(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> StudyResult:
        return from_plain(cls, data)

    # -- the numbers claims and tables read ------------------------------------------------
    def split(self, key: str, split: str) -> SplitSummary | None:
        v = self.variants.get(key)
        return None if v is None else v.splits.get(split)

    def ap(
        self, key: str, split: str, condition: Condition = Condition.FUSED, kind: str = "mask"
    ) -> float | None:
        """AP (x100) of ``key`` on ``split`` under ``condition``; None if not measured."""
        s = self.split(key, split)
        return None if s is None else getattr(s.ap[condition], f"{kind}_ap")

    def mc(self, key: str, split: str, kind: str = "mask") -> float | None:
        """Image MC (x100) of ``key`` on ``split``; None if not measured."""
        s = self.split(key, split)
        m = None if s is None else getattr(s.mc, f"image_{kind}")
        return None if m is None else 100 * m

    def kept(self, key: str, condition: Condition) -> float | None:
        """Test mask AP of ``key`` under a unimodal ``condition`` as a % of its fused AP."""
        return percent(self.ap(key, "test", condition), self.ap(key, "test"))


def percent(part: float | None, whole: float | None) -> float | None:
    if part is None or whole is None or whole <= 0:
        return None
    return 100.0 * part / whole


@dataclass
class GateMap:
    """The fused pass's gate weights [2, h, w] of one scene per condition, with its inputs
    (for the gate figure; not kept in study.json)."""

    image_id: int
    rgb: Any  # uint8 [H, W, 3] as stored
    depth: Any  # float32 [H, W] preprocessed
    gates: dict[Condition, Any]  # float32 [2, h, w], or None for a model without gates
