"""The training schedule and settings: what ``mmrnet train`` and the study ask the loop for.

No torch here, so the command line (``mmrnet train --help``) and the study's planning read
the profiles without it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

SIZE = (240, 320)  # a model's input HxW unless a profile or --size says otherwise


@dataclass(frozen=True)
class Profile:
    """A training schedule: how long, how big, how often to validate and checkpoint."""

    steps: int
    batch_size: int
    lr: float
    warmup: int
    val_every: int
    val_scenes: int
    checkpoint_every: int
    loader_workers: int
    ema_decay: float = 0.999  # of the weight EMA that validation reports and export ships
    size: tuple[int, int] = SIZE


PROFILES = {
    # Sized for this project's 2-core CPU machines: 1.05-1.6 s/step at 240x320 (the default
    # model's segments; the CPU model decides, see model_export/common/machine.py).
    "cpu": Profile(8000, 2, 3e-4, 300, 1000, 40, 100, 1),
    "gpu": Profile(30000, 8, 6e-4, 1000, 2000, 100, 500, 6),
    # A warm-started model on a cell's few hundred labelled frames (docs/cell.md), validated
    # often on the cell's held-out frames: recipe E, whose input (1.5x the bundled model's side)
    # is what the cell's thin objects lacked: +7.5 and +8.0 fused mask AP in two runs on
    # simulated cell 1's held-out frames, nothing of `test` forgotten, 29 minutes on 2 cores.
    # Its EMA forgets faster: at 0.999, 30% of the EMA after 1,200 steps would still be the
    # warm start, which held a cell's held-out fused mask AP 1-2.5 points under the raw weights'
    # until the rate had decayed (run A, docs/cell.md).
    "finetune": Profile(1200, 2, 4e-4, 50, 100, 50, 100, 1, ema_decay=0.995, size=(360, 480)),
    # A few iterations on tiny scenes: what CI runs.
    "tiny": Profile(6, 2, 3e-4, 2, 3, 2, 3, 0),
}
# Dynamic-ensemble draw probabilities, in the order of service.contract.CONDITIONS.
CONDITION_PROBS = (1 / 3, 1 / 3, 1 / 3)
TRUNK = "efficientnet_lite0"  # a fresh model's trunk (model.config.TRUNKS)
# The parts of a model that training can keep at their warm start's weights (``--freeze``),
# each the prefix of its parameters' names.
FREEZABLE = {
    "rgb_trunk": "backbones.rgb",
    "depth_trunk": "backbones.depth",
    "fusion": "fusion",
    "fpn": "fpn",
    "rpn": "rpn",
    "roi_heads": "roi_heads",
}


@dataclass
class TrainSettings:
    data: Path
    val: Path | None
    out: Path
    variant: str
    profile: str
    schedule: Profile
    dynamic_ensemble: bool
    condition_probs: tuple[float, float, float]
    size: tuple[int, int]
    seed: int
    threads: int
    resume: bool
    limit: int | None
    time_budget_s: float | None
    command: str
    init_from: Path | None = None
    trunk: str = TRUNK
    replay: Path | None = None  # scenes mixed in (fine-tuning: what the model already knew)
    replay_fraction: float = 0.5
    # Trunk training choices over the preset's or the warm start's config (None: keep theirs).
    trunk_norm: str | None = None
    freeze_depth_trunk: bool | None = None
    freeze: tuple[str, ...] = ()  # FREEZABLE parts not trained in this segment

    def config_overrides(self) -> dict[str, Any]:
        """The ``ModelConfig`` fields these settings set, whatever the model starts from."""
        fields = {"trunk_norm": self.trunk_norm, "freeze_depth_trunk": self.freeze_depth_trunk}
        return {k: v for k, v in fields.items() if v is not None}

    def record(self) -> dict[str, Any]:
        """Flat, JSON-ready settings (schedule fields at top level) for run.json and checkpoints."""
        fields = {k: v for k, v in asdict(self).items() if k != "schedule"}
        fields["init_from"] = str(self.init_from) if self.init_from else None
        fields["replay"] = str(self.replay) if self.replay else None
        fields.update(asdict(self.schedule))
        return {k: str(v) if isinstance(v, Path) else v for k, v in fields.items()}


def train_settings(
    *,
    data: Path,
    out: Path,
    command: str,
    variant: str = "gated",
    val: Path | None = None,
    profile: str = "cpu",
    steps: int | None = None,
    batch_size: int | None = None,
    lr: float | None = None,
    dynamic_ensemble: bool = True,
    condition_probs: tuple[float, float, float] = CONDITION_PROBS,
    size: tuple[int, int] | None = None,
    seed: int = 0,
    threads: int = 2,
    resume: bool = False,
    limit: int | None = None,
    time_budget_s: float | None = None,
    init_from: Path | None = None,
    ema_decay: float | None = None,
    trunk: str = TRUNK,
    replay: Path | None = None,
    replay_fraction: float = 0.5,
    trunk_norm: str | None = None,
    freeze_depth_trunk: bool | None = None,
    freeze: tuple[str, ...] = (),
) -> TrainSettings:
    """Settings on ``profile``'s schedule, its steps, batch size, peak rate, EMA decay and
    input size overridden where given (warm-up then at most a tenth of the steps).
    ``command``: the ``mmrnet train`` command line that asks for them, recorded in the run and
    the model card."""
    base = PROFILES[profile]
    steps = steps or base.steps
    schedule = replace(
        base,
        steps=steps,
        batch_size=batch_size or base.batch_size,
        lr=lr or base.lr,
        warmup=min(base.warmup, max(steps // 10, 1)),
        ema_decay=ema_decay or base.ema_decay,
    )
    return TrainSettings(
        data=data,
        val=val,
        out=out,
        variant=variant,
        profile=profile,
        schedule=schedule,
        dynamic_ensemble=dynamic_ensemble,
        condition_probs=condition_probs,
        size=size or base.size,
        seed=seed,
        threads=threads,
        resume=resume,
        limit=limit,
        time_budget_s=time_budget_s,
        command=command,
        init_from=init_from,
        trunk=trunk,
        replay=replay,
        replay_fraction=replay_fraction,
        trunk_norm=trunk_norm,
        freeze_depth_trunk=freeze_depth_trunk,
        freeze=tuple(freeze),
    )


def cosine_lr(step: int, warmup: int, progress: float, peak: float) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 2% at ``progress`` = 1."""
    if step < warmup:
        return peak * (step + 1) / warmup
    return peak * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))
