"""The training loop behind ``mmrnet train`` and the study (torch): dynamic ensemble, weight
EMA, validation, checkpoints with their schedule segments, warm starts.

Every iteration draws one input condition (``service.contract.Condition``: fused, RGB only,
depth only) and trains with the other modality absent: its input is zeroed and its presence
is 0 (paper, Methodology 3.1). The schedule and settings are ``training.schedule``'s; under
``torchrun`` every process is one rank of a DDP run (``training.distributed``).
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Iterator
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import (
    ConcatDataset,
    DataLoader,
    DistributedSampler,
    RandomSampler,
    WeightedRandomSampler,
)

from model_export.checkpoint.weights import load_init_weights
from model_export.common.conditions import by_condition
from model_export.common.machine import hardware_description
from model_export.data.augment import Augmenter
from model_export.data.dataset import BinPickingDataset, Sample, dataset_info, training_presence
from model_export.evaluation.metrics import evaluate_ap
from model_export.evaluation.predict import TorchPredictor
from model_export.model import ModelConfig, build_model, model_config
from model_export.training import distributed
from model_export.training.schedule import FREEZABLE, TrainSettings, cosine_lr
from service.contract import CONDITIONS, Condition


def pad_to(a: np.ndarray, height: int, width: int) -> np.ndarray:
    """``a`` [..., h, w] zero-padded at the bottom and right to [..., height, width]."""
    pad = [(0, 0)] * (a.ndim - 2) + [(0, height - a.shape[-2]), (0, width - a.shape[-1])]
    return np.pad(a, pad) if any(p for _, p in pad) else a


def collate(
    samples: list[Sample],
) -> tuple[torch.Tensor, torch.Tensor, list[dict[str, torch.Tensor]]]:
    """A batch of samples, padded to the largest (zeros: normalised RGB's mean, no depth, no
    mask), as torchvision batches images of several sizes; boxes keep their coordinates."""
    height = max(s.rgb.shape[-2] for s in samples)
    width = max(s.rgb.shape[-1] for s in samples)
    samples = [
        replace(
            s,
            rgb=pad_to(s.rgb, height, width),
            depth=pad_to(s.depth, height, width),
            masks=pad_to(s.masks, height, width),
        )
        for s in samples
    ]
    rgb = torch.from_numpy(np.stack([s.rgb for s in samples]))
    depth = torch.from_numpy(np.stack([s.depth for s in samples]))
    targets = [
        {
            "boxes": torch.from_numpy(s.boxes),
            "labels": torch.ones(len(s.boxes), dtype=torch.int64),
            "masks": torch.from_numpy(s.masks),
            "image_id": torch.tensor(s.image_id),
            # Per-sample facts beside the targets (the model ignores keys it does not know).
            "depth_usable": torch.tensor(s.depth_usable),
        }
        for s in samples
    ]
    return rgb, depth, targets


def batch_presence(condition: Condition, depth_usable: torch.Tensor) -> torch.Tensor:
    """The ``presence`` input [B, 2] of a batch drawn under ``condition``."""
    return torch.tensor([training_presence(condition, bool(u)) for u in depth_usable])


class ChunkedWeightedSampler(WeightedRandomSampler):
    """``WeightedRandomSampler`` with replacement whose draws are made a chunk at a time: its
    own ``__iter__`` draws all ``num_samples`` at once (8 GB for the 10**9 of an endless run)."""

    CHUNK = 4096

    def __iter__(self) -> Iterator[int]:
        left = self.num_samples
        while left > 0:
            n = min(self.CHUNK, left)
            yield from torch.multinomial(self.weights, n, True, generator=self.generator).tolist()
            left -= n


def replay_mix(
    data: torch.utils.data.Dataset, replay: torch.utils.data.Dataset, fraction: float
) -> tuple[torch.utils.data.Dataset, WeightedRandomSampler]:
    """``data`` and ``replay`` as one dataset, and an endless sampler that draws a ``replay``
    scene with probability ``fraction`` (each set's scenes uniformly within it)."""
    n, m = len(data), len(replay)
    weights = torch.cat([torch.full((n,), (1 - fraction) / n), torch.full((m,), fraction / m)])
    sampler = ChunkedWeightedSampler(weights.double(), num_samples=10**9, replacement=True)
    return ConcatDataset([data, replay]), sampler


class AugmentedView(torch.utils.data.Dataset):
    """A dataset whose augmentation RNG is seeded per (epoch-free) item draw and worker."""

    def __init__(
        self,
        root: Path,
        size: tuple[int, int],
        seed: int,
        limit: int | None,
        short_side: int | None = None,
    ) -> None:
        self.base = BinPickingDataset(root, size, limit=limit, short_side=short_side)
        self.seed = seed
        self.draws = 0

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> Sample:
        self.draws += 1
        info = torch.utils.data.get_worker_info()
        worker = info.id if info else 0
        rng = np.random.default_rng((self.seed, worker, index, self.draws))
        self.base.augmenter = Augmenter(rng)
        return self.base[index]


class Trainer:
    def __init__(self, settings: TrainSettings) -> None:
        self.s = settings
        self.world = distributed.join()
        self.rank, self.device = self.world.rank, self.world.device
        torch.set_num_threads(settings.threads)
        random.seed(settings.seed + self.rank)
        np.random.seed(settings.seed + self.rank)
        torch.manual_seed(settings.seed)
        # Earlier segments of this model's schedule (across runs and machines), then this one.
        self.prior_segments: list[dict[str, Any]] = []
        # The runs this segment was resumed from: (their command, the step they stopped at).
        self.resumes: list[dict[str, Any]] = []
        if settings.init_from is not None:
            state_dict, config, metadata = load_init_weights(settings.init_from)
            # The warm start's architecture, at this run's input size. A dynamic input is an
            # export's choice (0.4.3 is 0.4.2's weights so exported): training feeds the input
            # its trunk's preset has, as the warm start was trained.
            self.config = ModelConfig(
                **{
                    **config,
                    "input_height": settings.size[0],
                    "input_width": settings.size[1],
                    "dynamic_input": ModelConfig(**config).pretrained,
                    **settings.config_overrides(),
                }
            )
            self.model = build_model(self.config).to(self.device)
            self.model.load_state_dict(state_dict)
            self.prior_segments = list(metadata.get("segments", []))
            print(
                f"initialised from {settings.init_from} "
                f"({len(self.prior_segments)} earlier segments)",
                flush=True,
            )
        else:
            self.config = replace(
                model_config(settings.variant, settings.trunk, settings.size),
                **settings.config_overrides(),
            )
            self.model = build_model(self.config, imagenet=True).to(self.device)
        # Weight EMA: what validation reports and export ships (detectors trained from
        # scratch gain from it; the log keeps the raw weights' AP beside it).
        self.ema = torch.optim.swa_utils.AveragedModel(
            self.model,
            multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(settings.schedule.ema_decay),
            use_buffers=True,
        )
        frozen_prefixes = tuple(FREEZABLE[part] + "." for part in settings.freeze)
        for name, parameter in self.model.named_parameters():
            if name.startswith(frozen_prefixes):
                parameter.requires_grad_(False)
        self.optimizer = torch.optim.AdamW(
            [p for p in self.model.parameters() if p.requires_grad],
            lr=settings.schedule.lr,
            weight_decay=1e-4,
        )
        self.step = 0
        self.elapsed_s = 0.0
        self.segment_start_step, self.segment_start_elapsed = 0, 0.0
        # The run seed alone (not the rank): every rank draws the same condition each step.
        # (seed, 0, 7) is what rank 0, and so every single-process run, always used.
        self.condition_rng = np.random.default_rng((settings.seed, 0, 7))
        settings.out.mkdir(parents=True, exist_ok=True)
        if settings.resume and (settings.out / "last.pt").exists():
            self._load(settings.out / "last.pt")
        self.ddp_model = (
            torch.nn.parallel.DistributedDataParallel(
                self.model,
                device_ids=[self.world.local_rank] if self.device.type == "cuda" else None,
            )
            if self.world.distributed
            else self.model
        )

    # -- conditions -----------------------------------------------------------------------
    def draw_condition(self) -> Condition:
        """This step's condition: drawn (dynamic ensemble), else the one the variant sees."""
        if not self.s.dynamic_ensemble or self.config.variant in ("rgb", "depth"):
            fixed = {"rgb": Condition.RGB_ONLY, "depth": Condition.DEPTH_ONLY}
            return fixed.get(self.config.variant, Condition.FUSED)
        probs = np.asarray(self.s.condition_probs, dtype=np.float64)
        return Condition(str(self.condition_rng.choice(list(CONDITIONS), p=probs / probs.sum())))

    def progress(self) -> float:
        """Fraction of training done: by steps, or by the time budget if that ends first.

        Driving the schedule by both lets a run on a slow or busy machine finish its
        learning-rate decay within the budget instead of stopping at a high rate.
        """
        by_steps = self.step / self.s.schedule.steps
        if not self.s.time_budget_s:
            return by_steps
        return max(by_steps, self.elapsed_s / self.s.time_budget_s)

    # -- loop ---------------------------------------------------------------------------
    def fit(self) -> None:
        self._fit()
        # Not on an error: a rank stuck in a collective can hang nccl's teardown.
        distributed.leave(self.world)

    def _fit(self) -> None:
        from tqdm import tqdm

        s, sch = self.s, self.s.schedule
        short_side = self.config.short_side
        data = AugmentedView(s.data, s.size, s.seed + self.step, s.limit, short_side)
        if s.replay is not None and self.world.distributed:
            raise ValueError("--replay is not supported under torchrun yet")
        if self.world.distributed:
            sampler = DistributedSampler(data, seed=s.seed + self.step)
        elif s.replay is not None:
            # A fine-tune replays the scenes the model was trained on, so it does not forget.
            replay = AugmentedView(s.replay, s.size, s.seed + self.step + 1, None, short_side)
            data, sampler = replay_mix(data, replay, s.replay_fraction)
        else:
            sampler = RandomSampler(data, replacement=True, num_samples=10**9)
        loader = DataLoader(
            data,
            batch_size=sch.batch_size,
            sampler=sampler,
            collate_fn=collate,
            num_workers=sch.loader_workers,
            persistent_workers=sch.loader_workers > 0,
            drop_last=True,
        )
        val = (
            BinPickingDataset(s.val, s.size, limit=sch.val_scenes, short_side=short_side)
            if s.val
            else None
        )
        self._write_run_info(len(data))
        bar = tqdm(
            total=sch.steps, initial=self.step, desc=f"train {s.variant}", disable=self.rank != 0
        )
        self.model.train()
        started = time.monotonic()
        base_elapsed = self.elapsed_s
        batches = distributed.batches(loader)
        while self.step < sch.steps:
            rgb, depth, targets = next(batches)
            condition = self.draw_condition()
            losses = self._train_step(rgb, depth, targets, condition)
            self.ema.update_parameters(self.model)
            self.step += 1
            # Rank 0's clock: a time budget sets the learning rate and the last step.
            self.elapsed_s = base_elapsed + time.monotonic() - started
            if s.time_budget_s:  # it then sets the rate and the last step: one clock for all
                self.elapsed_s = self.world.shared(self.elapsed_s)
            bar.update(1)
            bar.set_postfix(loss=f"{losses['loss']:.3f}", cond=condition[:5])
            scenes = [int(t["image_id"]) for t in targets]
            self._log({"step": self.step, "condition": condition, "scenes": scenes, **losses})
            if val is not None and (self.step % sch.val_every == 0 or self.step == sch.steps):
                self._validate(val)
            if self.step % sch.checkpoint_every == 0 or self.step == sch.steps:
                self._save()
            if s.time_budget_s and self.elapsed_s >= s.time_budget_s:
                if val is not None:
                    self._validate(val)
                self._save()
                bar.write(f"time budget reached at step {self.step}")
                break
        bar.close()
        if self.rank == 0:
            plot_curves(s.out)

    def _train_step(
        self,
        rgb: torch.Tensor,
        depth: torch.Tensor,
        targets: list[dict[str, torch.Tensor]],
        condition: Condition,
    ) -> dict[str, float]:
        lr = cosine_lr(self.step, self.s.schedule.warmup, self.progress(), self.s.schedule.lr)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        presence = batch_presence(condition, torch.stack([t["depth_usable"] for t in targets]))
        rgb, depth, presence = (t.to(self.device) for t in (rgb, depth, presence))
        targets = [{k: v.to(self.device) for k, v in t.items()} for t in targets]
        _, losses = self.ddp_model(rgb, depth, presence, targets)
        loss = sum(losses.values())
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss at step {self.step}: {losses}")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 5.0)
        self.optimizer.step()
        return {
            "loss": float(loss.detach()),
            "lr": lr,
            **{k: float(v.detach()) for k, v in losses.items()},
        }

    def _validate(self, val: BinPickingDataset) -> None:
        """Validation AP of the EMA weights (``val``, what export ships) and the raw ones."""
        if self.rank != 0:
            return
        record: dict[str, Any] = {"step": self.step}
        for key, model in (("val", self.ema.module), ("val_raw", self.model)):
            model.eval()
            predictor = TorchPredictor(model, conditions=(Condition.FUSED,))
            with torch.no_grad():
                record[key] = {c: asdict(evaluate_ap(predictor, val, c)) for c in CONDITIONS}
        self.model.train()
        self._log(record)
        for key in ("val", "val_raw"):
            summary = ", ".join(f"{c} mask AP {r['mask_ap']:.1f}" for c, r in record[key].items())
            print(f"\n[{key} @ {self.step}] {summary}", flush=True)

    # -- persistence --------------------------------------------------------------------
    def _log(self, record: dict[str, Any]) -> None:
        """Rank 0 logs to ``metrics.jsonl``, rank R > 0 its own steps to ``metrics.rankR.jsonl``."""
        name = "metrics.jsonl" if self.rank == 0 else f"metrics.rank{self.rank}.jsonl"
        with open(self.s.out / name, "a") as f:
            f.write(json.dumps(record) + "\n")

    def _write_run_info(self, num_scenes: int) -> None:
        if self.rank != 0:
            return
        info = {
            "command": self.s.command,
            "data": {
                "train": dataset_info(self.s.data),
                "val": dataset_info(self.s.val) if self.s.val else None,
            },
            "settings": self.s.record(),
            "model": self.config.to_dict(),
            "train_scenes": num_scenes,
            "hardware": hardware_description(self.device),
            "world_size": self.world.size,
        }
        (self.s.out / "run.json").write_text(json.dumps(info, indent=2))

    def _save(self) -> None:
        self._check_in_sync()
        if self.rank != 0:
            return
        state = {
            "model": self.model.state_dict(),
            "ema": self.ema.module.state_dict(),
            "segments": self.segments(),
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "elapsed_s": self.elapsed_s,
            "config": self.config.to_dict(),
            "settings": self.s.record(),
            "condition_rng": self.condition_rng.bit_generator.state,
            "hardware": hardware_description(self.device),
        }
        tmp = self.s.out / "last.pt.tmp"
        torch.save(state, tmp)
        tmp.replace(self.s.out / "last.pt")

    def _check_in_sync(self) -> None:
        """Every rank must hold the same weights and condition generator: DDP keeps the weights
        equal even when the ranks train them on different conditions. Rank 0 logs the weight
        digests; a divergence stops the run."""
        if not self.world.distributed:
            return
        weights = distributed.weights_digest(self.model.state_dict())
        states = self.world.gather((weights, self.condition_rng.bit_generator.state))
        digests = [digest for digest, _ in states]
        if self.rank == 0:
            self._log({"step": self.step, "weights_sha256": digests})
        if any(state != states[0] for state in states):
            raise RuntimeError(
                f"ranks diverged by step {self.step}: weights {digests}, condition generators "
                f"{[rng['state'] for _, rng in states]}"
            )

    def segments(self) -> list[dict[str, Any]]:
        """Every segment of this model's schedule so far: earlier runs', then this run's."""
        data = dataset_info(self.s.data)
        current = {
            "command": self.s.command,
            "init_from": str(self.s.init_from) if self.s.init_from else None,
            "data": data.get("path"),
            "data_seed": data.get("seed"),
            "data_generator": data.get("generator"),
            "train_scenes": data.get("num_scenes"),
            "replay": (
                {"data": str(self.s.replay), "fraction": self.s.replay_fraction}
                if self.s.replay
                else None
            ),
            "frozen": list(self.s.freeze),
            "steps": self.step - self.segment_start_step,
            "batch_size": self.s.schedule.batch_size,
            "peak_lr": self.s.schedule.lr,
            "wall_time_s": round(self.elapsed_s - self.segment_start_elapsed),
            "hardware": hardware_description(self.device),
            "world_size": self.world.size,
            "resumes": self.resumes,
        }
        return [*self.prior_segments, current]

    def _load(self, path: Path) -> None:
        state = torch.load(path, map_location=self.device, weights_only=False)
        self.model.load_state_dict(state["model"])
        if "ema" in state:
            self.ema.module.load_state_dict(state["ema"])
        self.prior_segments = list(state.get("segments", [{}])[:-1])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = state["step"]
        self.elapsed_s = state["elapsed_s"]
        current = state.get("segments", [{}])[-1]
        # A resumed run may change the schedule (--steps, --time-budget): keep what ran before.
        self.resumes = [
            *current.get("resumes", []),
            {"command": current.get("command"), "step": self.step},
        ]
        self.segment_start_step = self.step - current.get("steps", self.step)
        self.segment_start_elapsed = self.elapsed_s - current.get("wall_time_s", self.elapsed_s)
        self.condition_rng.bit_generator.state = state["condition_rng"]
        print(f"resumed from {path} at step {self.step}", flush=True)


def plot_curves(run_dir: Path) -> None:
    """metrics.jsonl -> curves.png: training loss and validation mask AP per condition."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    train = [r for r in records if "loss" in r]
    val = [r for r in records if "val" in r]
    fig, (ax_loss, ax_ap) = plt.subplots(1, 2, figsize=(11, 4))
    steps = np.array([r["step"] for r in train])
    loss = np.array([r["loss"] for r in train])
    window = max(1, len(loss) // 100)
    smooth = np.convolve(loss, np.ones(window) / window, mode="valid")
    ax_loss.plot(steps[window - 1 :], smooth)
    ax_loss.set(xlabel="step", ylabel="training loss (smoothed)", title="loss")
    # Runs resumed from before the contract logged the old condition keys.
    val_ap = [by_condition(r["val"]) for r in val]
    for condition in CONDITIONS:
        ax_ap.plot(
            [r["step"] for r in val],
            [ap[condition]["mask_ap"] for ap in val_ap],
            marker="o",
            label=condition.label,
        )
    ax_ap.set(xlabel="step", ylabel="val mask AP", title="validation")
    ax_ap.legend()
    fig.tight_layout()
    fig.savefig(run_dir / "curves.png", dpi=100)
    plt.close(fig)
