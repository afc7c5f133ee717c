"""What one ``mmrnet study`` run is asked to do: its command-line options, typed."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class StudyOptions:
    data_root: Path
    out: Path
    runs: Path | None
    checkpoints: tuple[str, ...]  # VARIANT=PATH
    variants: tuple[str, ...]
    train: bool
    train_profile: str | None
    train_steps: int | None
    time_budget_min: float | None
    seed: int | None
    limit: int | None
    train_scenes: int | None
    fault_scenes: int
    gate_scenes: int
    score_threshold: float
    threads: int
    command: str = "mmrnet study"

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> StudyOptions:
        return cls(
            data_root=args.data_root,
            out=args.out,
            runs=args.runs,
            checkpoints=tuple(args.checkpoint or ()),
            variants=tuple(args.variants),
            train=args.train,
            train_profile=args.train_profile,
            train_steps=args.train_steps,
            time_budget_min=args.time_budget,
            seed=args.seed,
            limit=args.limit,
            train_scenes=args.train_scenes,
            fault_scenes=args.fault_scenes,
            gate_scenes=args.gate_scenes,
            score_threshold=args.score_threshold,
            threads=args.threads,
            command=getattr(args, "command_line", "mmrnet study"),
        )

    def split_root(self, split: str) -> Path | None:
        """The folder of ``split`` under the data root, if it holds a dataset."""
        root = self.data_root / split
        return root if (root / "annotations.json").is_file() else None

    def split_limit(self, split: str) -> int | None:
        """Scenes evaluated on ``split`` (the train split's own bound, else --limit)."""
        if split == "train":
            return self.train_scenes or self.limit or 300
        return self.limit
