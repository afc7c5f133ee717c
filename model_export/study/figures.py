"""The study's figures (matplotlib, imported when drawing): Tables A and B, MC by split,
faults, reliability and the gate heatmaps."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from model_export.study.labels import table_rows, tick
from model_export.study.result import GateMap, SplitReliability, StudyResult
from model_export.study.variants import BUNDLED, TABLE_A, TABLE_B, TABLE_B_CONDITIONS

SIGNALS = {"mc_mask": "MC mask", "confidence": "confidence"}


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_figures(study: StudyResult, gate_maps: list[GateMap], out: Path) -> list[str]:
    """Every figure the result has data for, into ``out``; their file names."""
    figures = plot_tables(study, out)
    test_rel = None if study.reliability is None else study.reliability.by_split.get("test")
    if test_rel and test_rel.detections:
        figures += plot_reliability(test_rel, out)
    if study.gates is not None and gate_maps:
        plot_gates(gate_maps, out / "gates.png")
        study.gates.figure = "gates.png"
        figures.append("gates.png")
    return figures


def plot_gates(maps: list[GateMap], path: Path) -> None:
    """Rows: scenes; columns: RGB, depth, then RGB / depth gate weight per condition."""
    plt = _plt()
    conditions = [c for c in TABLE_B_CONDITIONS if c in maps[0].gates]
    cols = 2 + 2 * len(conditions)
    fig, axes = plt.subplots(
        len(maps), cols, figsize=(2.0 * cols, 1.7 * len(maps)), squeeze=False, layout="constrained"
    )
    image = None
    for row, m in zip(axes, maps, strict=True):
        row[0].imshow(m.rgb)
        row[1].imshow(m.depth, cmap="gray")
        for c, condition in enumerate(conditions):
            gates = m.gates[condition]
            for j, name in enumerate(("RGB", "depth")):
                ax = row[2 + 2 * c + j]
                if gates is not None:
                    image = ax.imshow(gates[j], cmap="viridis", vmin=0, vmax=1)
                ax.set_title(f"{condition.label}: {name} gate", fontsize=7)
    axes[0, 0].set_title("RGB", fontsize=7)
    axes[0, 1].set_title("depth (preprocessed)", fontsize=7)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    if image is not None:
        fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.6, label="gate weight")
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_reliability(rel: SplitReliability, out: Path) -> list[str]:
    """risk_coverage.png and reliability_diagram.png for the test split."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 4))
    for kind, curve in rel.risk_coverage.items():
        ax.step(curve["coverage"], curve["risk"], where="post", label=SIGNALS[kind])
    ax.set(xlabel="coverage (kept fraction)", ylabel="risk (bad share of kept)", xlim=(0, 1))
    ax.set_title("risk-coverage, fused detections (test)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "risk_coverage.png", dpi=100)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for ax, kind in zip(axes, ("mc_mask", "confidence"), strict=True):
        bins = [b for b in rel.bins[kind] if b["count"]]
        centers = [(b["lo"] + b["hi"]) / 2 for b in bins]
        ax.bar(centers, [b["good_rate"] for b in bins], width=0.09, alpha=0.7, label="observed")
        ax.plot([0, 1], [0, 1], "k--", lw=1, label="ideal")
        for x, b in zip(centers, bins, strict=True):
            ax.annotate(str(b["count"]), (x, b["good_rate"]), ha="center", va="bottom", fontsize=7)
        ax.set(xlim=(0, 1), ylim=(0, 1.05), xlabel=SIGNALS[kind], ylabel="share of good detections")
        ax.set_title(f"reliability: {SIGNALS[kind]}")
        ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "reliability_diagram.png", dpi=100)
    plt.close(fig)
    return ["risk_coverage.png", "reliability_diagram.png"]


def _bars(
    plt: Any, size: tuple[float, float], groups: list[str], series: dict[str, list[float]]
) -> tuple[Any, Any]:
    """Grouped bars: one group per x tick, one bar per series."""
    fig, ax = plt.subplots(figsize=size)
    x = np.arange(len(groups))
    width = 0.8 / len(series)
    for i, (label, values) in enumerate(series.items()):
        ax.bar(x + (i - (len(series) - 1) / 2) * width, values, width, label=label)
    ax.set_xticks(x, groups)
    return fig, ax


def _save(plt: Any, fig: Any, ax: Any, path: Path) -> str:
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path.name


def plot_tables(study: StudyResult, out: Path) -> list[str]:
    """table_a.png (mask AP per variant), table_b.png (conditions), mc_by_split.png, faults.png."""
    plt = _plt()
    written = []
    keys = [k for k in table_rows(study, TABLE_A) if k in study.variants]
    if keys:
        series = {s: [study.ap(k, s) or 0 for k in keys] for s in ("test", "test-novel")}
        fig, ax = _bars(plt, (8, 3.5), [tick(study, k) for k in keys], series)
        ax.tick_params(axis="x", labelsize=8)
        ax.set(ylabel="mask AP", title="Table A: mask AP by variant")
        written.append(_save(plt, fig, ax, out / "table_a.png"))
    keys_b = [k for k in table_rows(study, TABLE_B) if study.split(k, "test") is not None]
    if keys_b:
        series = {
            c.label: [study.ap(k, "test", c) or 0 for k in keys_b] for c in TABLE_B_CONDITIONS
        }
        fig, ax = _bars(plt, (7, 3.5), [tick(study, k) for k in keys_b], series)
        ax.tick_params(axis="x", labelsize=8)
        ax.set(ylabel="mask AP (test)", title="Table B: input conditions")
        written.append(_save(plt, fig, ax, out / "table_b.png"))
    if BUNDLED in study.variants:
        splits = [s for s in ("train", "test", "test-novel") if study.split(BUNDLED, s)]
        series = {
            f"MC {k}": [study.mc(BUNDLED, s, k) or 0 for s in splits] for k in ("box", "mask")
        }
        fig, ax = _bars(plt, (5, 3.5), splits, series)
        ax.set(ylabel="image MC x100", title="MC by split")
        written.append(_save(plt, fig, ax, out / "mc_by_split.png"))
    if study.faults:
        names = list(study.faults)
        series = {
            f"health check {state}": [getattr(study.faults[n], state).ap.mask_ap for n in names]
            for state in ("off", "on")
        }
        fig, ax = _bars(plt, (9, 3.8), names, series)
        ax.set_xticklabels(names, rotation=30, ha="right")
        ax.set(ylabel="mask AP", title="default model under sensor faults (test subset)")
        written.append(_save(plt, fig, ax, out / "faults.png"))
    return written
