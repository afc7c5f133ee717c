"""What the study compares: its variants, tables and splits, and the paper's numbers."""

from __future__ import annotations

from dataclasses import dataclass

from model_export.evaluation.metrics import SHIFTED_VAL
from service.contract import Condition

SPLITS = ("train", "val", SHIFTED_VAL, "test", "test-novel")
REPORTED = ("test", "test-novel")  # where thresholds chosen on SHIFTED_VAL are measured
FUSIONS = ("concat", "gated")  # the variants with both backbones


@dataclass(frozen=True)
class Variant:
    """One model of the study and how the training makes it."""

    key: str
    label: str
    paper_name: str
    variant: str  # ModelConfig.variant
    dynamic_ensemble: bool
    trained_by_study: bool = True

    @property
    def trains_with_dynamic_ensemble(self) -> bool:
        """The run's ``dynamic_ensemble`` setting (single-modality variants keep the default:
        they see one condition whatever it says)."""
        return self.dynamic_ensemble or self.variant not in FUSIONS

    @property
    def train_args(self) -> tuple[str, ...]:
        """The ``mmrnet train`` options that make it (none: the study never trains it)."""
        if not self.trained_by_study:
            return ()
        ablation = () if self.trains_with_dynamic_ensemble else ("--no-dynamic-ensemble",)
        return ("--variant", self.variant, *ablation)


VARIANTS: dict[str, Variant] = {
    v.key: v
    for v in (
        Variant("rgb", "RGB only", "Baseline-RGB", "rgb", False),
        Variant("depth", "depth only", "Baseline-Depth", "depth", False),
        Variant("concat", "concat fusion (UOAIS-style)", "Baseline-Fusion", "concat", False),
        Variant("gated_nodel", "gated (MSG) fusion", "MSG Fusion", "gated", False),
        Variant(
            "gated",
            "gated + dynamic ensemble",
            "MSG Fusion + dynamic ensemble",
            "gated",
            True,
        ),
        Variant(
            "default",
            "bundled service model (gated + dynamic ensemble, its own longer schedule)",
            "MSG Fusion + dynamic ensemble",
            "gated",
            True,
            trained_by_study=False,  # its model card has the command
        ),
    )
}
# The bundled service model: trained by the command in its model card, never by --train, and
# not on the comparison schedule, so Tables A/B show it only as an extra, labelled row.
BUNDLED = "default"
BUNDLED_CARD = "models/mmrnet_default.json"
TABLE_A = ("rgb", "depth", "concat", "gated_nodel", "gated")
TABLE_B = ("concat", "gated_nodel", "gated")
# --train copies the schedule of the first of these that exists (never the bundled model's)
SCHEDULE_REFERENCE = ("gated", "gated_nodel", "concat", "rgb", "depth")
# The conditions in the paper's Table 2 order: both inputs, RGB off, depth off.
TABLE_B_CONDITIONS = (Condition.FUSED, Condition.DEPTH_ONLY, Condition.RGB_ONLY)

# Reference values from ../shared/paper/mmrnet.tex (MetaGraspNet real data), shown beside ours.
PAPER = {
    "table1": {  # class-agnostic (box AP, mask AP) on test and test-novel
        "rgb": {"test": (83.6, 78.9), "test-novel": (29.7, 32.7)},
        "depth": {"test": (77.2, 72.0), "test-novel": (32.3, 32.1)},
        "concat": {"test": (82.8, 78.8), "test-novel": (28.7, 33.1)},
        "gated_nodel": {"test": (84.5, 80.3), "test-novel": (30.8, 35.0)},
    },
    "table2": {  # box AP, box MC, mask AP, mask MC, RGB off box/mask AP, depth off box/mask AP
        "concat": (82.8, 43.0, 78.8, 41.0, 0.0, 0.0, 75.2, 68.6),
        "gated_nodel": (84.5, 39.1, 80.3, 36.7, 0.6, 0.3, 78.1, 74.3),
        "gated": (84.9, 82.9, 80.2, 84.7, 76.6, 69.6, 84.0, 79.3),
    },
    "table3": {"train": (91.4, 92.7), "test": (82.9, 84.7), "test-novel": (73.4, 73.7)},
}
