"""The study's runs: a checkpoint per variant, and training the missing comparison variants
through the training API (torch).

Every comparison variant trains on the schedule of an existing comparison run (the first of
``SCHEDULE_REFERENCE``), with the same data, size and seed, unless the study's ``--train-*``
options say otherwise; the bundled model is never trained here (its model card records how it
was). Each run records, as its command, the ``mmrnet train`` command line that makes the same
run.
"""

from __future__ import annotations

import shlex
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from model_export.checkpoint.meta import is_complete, read_meta
from model_export.study.options import StudyOptions
from model_export.study.variants import BUNDLED, SCHEDULE_REFERENCE, VARIANTS, Variant
from model_export.training.loop import Trainer
from model_export.training.schedule import SIZE, TrainSettings, train_settings

BUSY_RUN_S = 900  # a checkpoint newer than this may belong to a running job: do not resume it


def find_checkpoints(options: StudyOptions) -> dict[str, Path | None]:
    """variant key -> last.pt path (explicit --checkpoint first, then --runs/KEY/last.pt)."""
    explicit: dict[str, Path] = {}
    for item in options.checkpoints:
        key, sep, path = item.partition("=")
        if not sep or key not in VARIANTS:
            raise SystemExit(f"--checkpoint expects VARIANT=PATH with VARIANT in {list(VARIANTS)}")
        explicit[key] = Path(path)
    found: dict[str, Path | None] = {}
    for key in options.variants:
        path = explicit.get(key) or (options.runs / key / "last.pt" if options.runs else None)
        found[key] = path if path is not None and path.is_file() else None
        if key in explicit and found[key] is None:
            raise SystemExit(f"--checkpoint {key}={explicit[key]}: no such file")
    return found


@dataclass(frozen=True)
class TrainingPlan:
    """One comparison variant's training run, as ``mmrnet train`` would be asked for it."""

    variant: Variant
    data: Path
    val: Path | None
    out: Path
    profile: str
    size: tuple[int, int]
    seed: int
    threads: int
    steps: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    limit: int | None = None
    time_budget_s: float | None = None

    def argv(self) -> list[str]:
        """The ``mmrnet train`` arguments of this run (the command it records)."""
        argv = ["train", "--data", str(self.data), "--out", str(self.out)]
        if self.val is not None:
            argv += ["--val", str(self.val)]
        argv += ["--profile", self.profile, "--size", f"{self.size[0]}x{self.size[1]}"]
        argv += ["--seed", str(self.seed), "--threads", str(self.threads), "--resume"]
        if self.steps:
            argv += ["--steps", str(self.steps)]
        for flag, value in (
            ("--batch-size", self.batch_size),
            ("--lr", self.lr),
            ("--limit", self.limit),
        ):
            if value is not None:
                argv += [flag, str(value)]
        if self.time_budget_s:
            argv += ["--time-budget", f"{self.time_budget_s / 60:g}"]
        return argv + list(self.variant.train_args)

    def settings(self) -> TrainSettings:
        return train_settings(
            data=self.data,
            val=self.val,
            out=self.out,
            variant=self.variant.variant,
            profile=self.profile,
            steps=self.steps,
            batch_size=self.batch_size,
            lr=self.lr,
            dynamic_ensemble=self.variant.trains_with_dynamic_ensemble,
            size=self.size,
            seed=self.seed,
            threads=self.threads,
            resume=True,
            limit=self.limit,
            time_budget_s=self.time_budget_s,
            command=shlex.join(["mmrnet", *self.argv()]),
        )


def training_plan(
    key: str, options: StudyOptions, reference: dict[str, Any] | None
) -> TrainingPlan:
    """How to train ``key``: the schedule of ``reference`` (settings of an existing run, so all
    variants share it) unless the study's --train-* options say otherwise."""
    assert options.runs is not None
    ref = reference or {}
    own_schedule = bool(options.train_profile)  # its own profile: not the reference schedule
    size = ref.get("size") or SIZE
    budget_s = (
        options.time_budget_min * 60
        if options.time_budget_min
        else ref.get("time_budget_s")
        if not own_schedule
        else None
    )
    return TrainingPlan(
        variant=VARIANTS[key],
        data=options.data_root / "train",
        val=options.split_root("val"),
        out=options.runs / key,
        profile=options.train_profile or ref.get("profile") or "cpu",
        size=(int(size[0]), int(size[1])),
        seed=options.seed if options.seed is not None else ref.get("seed", 0),
        threads=options.threads,
        steps=options.train_steps or (None if own_schedule else ref.get("steps")),
        batch_size=None if own_schedule else ref.get("batch_size"),
        lr=None if own_schedule else ref.get("lr"),
        limit=None if own_schedule else ref.get("limit"),
        time_budget_s=budget_s or None,
    )


def train_missing(
    options: StudyOptions, checkpoints: dict[str, Path | None]
) -> dict[str, list[str]]:
    """Train (or resume) every comparison variant without a complete checkpoint; updates
    ``checkpoints`` and returns each trained run's ``mmrnet train`` arguments."""
    comparison = {k: p for k, p in checkpoints.items() if k != BUNDLED}
    metas = {k: read_meta(p) for k, p in comparison.items() if p is not None}
    reference = next((metas[k].get("settings") for k in SCHEDULE_REFERENCE if k in metas), None)
    commands = {}
    for key, path in comparison.items():
        if path is not None and is_complete(metas[key]):
            continue
        if options.runs is None or (path is not None and path != options.runs / key / "last.pt"):
            continue  # an explicit, partial checkpoint elsewhere: evaluate it as it is
        if path is not None and time.time() - path.stat().st_mtime < BUSY_RUN_S:
            print(f"[study] {key}: {path} was written in the last {BUSY_RUN_S // 60} min; "
                  "a training run seems active, not resuming it", flush=True)  # fmt: skip
            continue
        plan = training_plan(key, options, reference)
        print(f"[study] training {key}: mmrnet {' '.join(plan.argv())}", flush=True)
        Trainer(plan.settings()).fit()
        commands[key] = plan.argv()
        checkpoints[key] = plan.out / "last.pt"
    return commands
