"""The study's Markdown report, rendered from a :class:`StudyResult` section by section.

Each section is a string template; the functions below only compute the values that fill it
(cells, rows, optional sentences), so the wording lives in the templates and the numbers in
the result. A section is its lines joined by newlines; the report joins the sections.
"""

from __future__ import annotations

from collections import Counter

from model_export.evaluation.metrics import SHIFTED_VAL
from model_export.study.labels import (
    MIN_BAD,
    absent,
    duration,
    figure,
    fmt,
    join_cells,
    lines,
    row_label,
    status,
    table_rows,
)
from model_export.study.report_bundled import faults, gates, reliability, table_c
from model_export.study.result import StudyResult
from model_export.study.variants import (
    BUNDLED,
    BUNDLED_CARD,
    PAPER,
    TABLE_A,
    TABLE_B,
    TABLE_B_CONDITIONS,
    VARIANTS,
)
from service.contract import Condition

UNIMODAL = tuple(c for c in TABLE_B_CONDITIONS if c is not Condition.FUSED)  # RGB off, depth off

HEADER = """\
# MMRNet study on the simulated bin-picking data

Reproduces the protocol of the paper (../shared/paper/mmrnet.tex, Tables 1-5 and Figure 1) on \
this project's simulated RGB-D data. Every number below was measured by `mmrnet study` from the \
checkpoints listed under *Runs*; the paper's numbers (MetaGraspNet real data, ResNet-50, \
ImageNet-pretrained) are shown for reference only.

Tables A and B compare runs trained on one common schedule (see *Runs*). The bundled service \
model `{bundled}` has its own, longer schedule (the command in its model card, {card}): it \
appears there only as an extra, labelled row, and it is the model measured in Table C, the \
reliability analysis, the threshold, the sensor faults and the gate heatmaps.

Generated {generated} by `{command}` on {hardware} in {wall}.

## Pick-unsafe threshold
"""
THRESHOLD = """\
**Recommended default `mc_mask_threshold` = {threshold:.2f}** (the service currently defaults \
to {service_default:.2f}; the lead engineer sets the service default from this value).

Rule: {rule}. Chosen on {detections} detections of {split} ({bad} bad), the split the pick \
risk's operating point is chosen on by the same rule (models/mmrnet_default.json, `pick_risk`).

| flagging below the threshold | split | bad detections flagged | good detections flagged | all \
fused detections flagged |
|---|---|---|---|---|
{rows}"""
FLAG_ROW = (
    "| {signal} < {threshold:.2f} | {split} ({bad} bad, {good} good) | {caught}% | {lost}% "
    "| {flagged}% |"
)
SIGNALS = {"mc_mask": "MC mask", "confidence": "confidence"}
INDICATIVE = """

*Only {bad} bad detections to choose on: the threshold is indicative; regenerate on more \
scenes before relying on it.*"""
NO_THRESHOLD = "**No threshold chosen**: {why}."
SUMMARY = """
## Summary: where our results match the paper

| | claim | paper | ours | criterion | verdict |
|---|---|---|---|---|---|
{rows}

Of {checks} checks, {matches} match the paper, {differs} differ and {unmeasurable} cannot be \
measured yet (missing variants or splits).

## Runs

| variant | paper name | checkpoint | steps | wall time | hardware | training command |
|---|---|---|---|---|---|---|
{runs}"""
CLAIM_ROW = "| {id} | {claim} | {paper} | {ours} | {criterion} | **{verdict}** |"
RUN_ROW = "| {key} | {paper_name} | `{path}`{status} | {step} | {wall} | {hardware} | `{command}` |"
RUN_WARNING = "|  | **warning** | {warning} | | | | |"
RUN_MISSING = (
    "| {key} | {paper_name} | {absent} | | | | `mmrnet train {train_args} ...` "
    "(or `mmrnet study --train`) |"
)
RUN_BUNDLED_MISSING = (
    "| {key} | {paper_name} | {absent} | | | | the command in {card} "
    "(`mmrnet study --train` does not train it); pass `--checkpoint {key}=PATH` |"
)
TABLE_A_HEADER = """
Scenes evaluated per split: {scenes}. AP is COCO AP@[.5:.95] x100 (pycocotools), \
class-agnostic; MC uses fused detections with score >= {score_threshold} (the service's rule) \
and is x100. Image MC is the mean over images of the per-image MC, as in the paper.

## Table A (paper Table 1): modality fusion

| variant | test box AP | test mask AP | test-novel box AP | test-novel mask AP | paper test \
box/mask | paper novel box/mask |
|---|---|---|---|---|---|---|"""
TABLE_A_ROW = "| {label} | {cells} | {paper_test} | {paper_novel} |"
TABLE_B_HEADER = """
## Table B (paper Table 2): dynamic ensemble and missing modalities (test)

| variant | box AP | box MC | mask AP | mask MC | {unimodal} |
|---|---|---|---|---|{rules}"""
TABLE_B_ROW = "| {label} | {cells} |"
PAPER_ROW = "| *paper: {paper_name}* | {cells} |"
BUNDLED_NOTE = """
*{label}*: the bundled service model on its own schedule, shown for what that schedule buys; \
the rows above it share one schedule{steps}, see *Runs*."""
RETENTION = "- {label}: {parts} ({fused:.1f})."
RETAINED = "{condition} mask AP is {ratio:.0f}% of fused"
DOMINANT = """\
In our data {strong} is the stronger single modality (test mask AP {strong}-only \
{strong_ap:.1f} vs {weak}-only {weak_ap:.1f}; the paper's RGB is), so the loss that hurts the \
fusions trained without dynamic ensemble is {strong} off: they keep {concat:.0f}% (concat) and \
{gated_nodel:.0f}% (gated) of their fused mask AP, against {gated:.0f}% with dynamic ensemble. \
That is the paper's RGB-off collapse with the roles of the modalities swapped."""
REGENERATE = """\
## Regenerate

See [README.md](README.md). This report: `{command}` (study wall time {wall}).
"""


def render_report(study: StudyResult) -> str:
    """The Markdown report, entirely from the measured ``study``."""
    sections = [
        HEADER.format(
            bundled=BUNDLED,
            card=BUNDLED_CARD,
            generated=study.generated,
            command=study.command,
            hardware=study.hardware,
            wall=duration(study.wall_s),
        ),
        threshold_section(study),
        summary_section(study),
        TABLE_A_HEADER.format(
            scenes=", ".join(f"{k} {v}" for k, v in study.scenes.items()),
            score_threshold=study.score_threshold,
        ),
        "\n".join(table_a_rows(study)),
        bundled_note(study),
        figure(study, "table_a.png", "mask AP by variant"),
        TABLE_B_HEADER.format(
            unimodal=" | ".join(f"{c.label} {k} AP" for c in UNIMODAL for k in ("box", "mask")),
            rules="---|" * 2 * len(UNIMODAL),
        ),
        "\n".join(table_b_rows(study)),
        bundled_note(study),
        "\n".join(["", *retention(study), *lines(figure(study, "table_b.png", "conditions")), ""]),
        table_c(study),
        reliability(study),
        faults(study),
        gates(study),
        REGENERATE.format(command=study.command, wall=duration(study.wall_s)),
    ]
    return "\n".join(s for s in sections if s is not None)


# -- sections -------------------------------------------------------------------------------
def threshold_section(study: StudyResult) -> str:
    rel = study.reliability
    thr = None if rel is None else rel.threshold.mc_mask
    if rel is None or thr is None or rel.chosen_on is None:
        why = (
            f"the bundled model `{BUNDLED}` is not available"
            if BUNDLED not in study.variants
            else f"no {SHIFTED_VAL} split, no bad detection on it, or no threshold <= 1 reaches "
            "the target"
        )
        return NO_THRESHOLD.format(why=why)
    rows = [
        FLAG_ROW.format(
            signal=SIGNALS[kind],
            threshold=stats["threshold"],
            split=split,
            bad=stats.get("bad", 0),
            good=stats.get("good", 0),
            caught=fmt(stats.get("bad_caught"), 100),
            lost=fmt(stats.get("good_lost"), 100),
            flagged=fmt(stats.get("flagged"), 100),
        )
        for kind in SIGNALS
        for split, by_signal in rel.flags.items()
        if (stats := by_signal.get(kind)) and stats.get("threshold") is not None
    ]
    text = THRESHOLD.format(
        threshold=thr,
        service_default=study.service_default_mc_mask,
        rule=rel.rule,
        detections=rel.chosen_on.detections,
        split=SHIFTED_VAL,
        bad=rel.chosen_on.bad,
        rows="\n".join(rows),
    )
    if rel.chosen_on.bad < MIN_BAD:
        text += INDICATIVE.format(bad=rel.chosen_on.bad)
    return text


def summary_section(study: StudyResult) -> str:
    verdicts = Counter(c.verdict for c in study.claims)
    return SUMMARY.format(
        rows="\n".join(CLAIM_ROW.format(**vars(c)) for c in study.claims),
        checks=len(study.claims),
        matches=verdicts["matches"],
        differs=verdicts["differs"],
        unmeasurable=verdicts["not measurable"],
        runs="\n".join(run_rows(study)),
    )


def run_rows(study: StudyResult) -> list[str]:
    rows = []
    for key, v in VARIANTS.items():
        if key not in study.requested:
            continue
        e = study.variants.get(key)
        names = {"key": key, "paper_name": v.paper_name, "absent": absent(key)}
        if e is None and key == BUNDLED:
            rows.append(RUN_BUNDLED_MISSING.format(**names, card=BUNDLED_CARD))
        elif e is None:
            rows.append(RUN_MISSING.format(**names, train_args=" ".join(v.train_args)))
        else:
            c = e.checkpoint
            rows.append(
                RUN_ROW.format(
                    **names,
                    path=c.path,
                    status=status(study, key),
                    step=c.step,
                    wall=duration(c.elapsed_s),
                    hardware=c.hardware,
                    command=c.command,
                )
            )
            rows += [RUN_WARNING.format(warning=w) for w in e.warnings]
    return rows


def table_a_rows(study: StudyResult) -> list[str]:
    rows = []
    for key in table_rows(study, TABLE_A):
        p = PAPER["table1"].get(key)
        paper = ("-", "-")
        if p:
            paper = tuple(f"{p[s][0]} / {p[s][1]}" for s in ("test", "test-novel"))
        if key in study.variants:
            splits = ("test", "test-novel")
            cells = [fmt(study.ap(key, s, kind=k)) for s in splits for k in ("box", "mask")]
        else:
            cells = [absent(key)] * 4
        label = row_label(study, key)
        rows.append(
            TABLE_A_ROW.format(
                label=label, cells=join_cells(cells), paper_test=paper[0], paper_novel=paper[1]
            )
        )
    return rows


def table_b_rows(study: StudyResult) -> list[str]:
    rows = []
    for key in table_rows(study, TABLE_B):
        if study.split(key, "test") is None:
            cells = [absent(key)] * 8
        else:
            cells = [
                fmt(study.ap(key, "test", kind="box")),
                fmt(study.mc(key, "test", "box")),
                fmt(study.ap(key, "test")),
                fmt(study.mc(key, "test", "mask")),
                *(fmt(study.ap(key, "test", c, k)) for c in UNIMODAL for k in ("box", "mask")),
            ]
        rows.append(TABLE_B_ROW.format(label=row_label(study, key), cells=join_cells(cells)))
        p = PAPER["table2"].get(key)
        if p is not None:
            rows.append(
                PAPER_ROW.format(paper_name=VARIANTS[key].paper_name, cells=join_cells(map(str, p)))
            )
    return rows


def bundled_note(study: StudyResult) -> str | None:
    """The sentence under Tables A/B that sets the bundled row apart from the comparison."""
    if BUNDLED not in study.requested:
        return None
    steps = sorted({e.checkpoint.step for k, e in study.variants.items() if k != BUNDLED})
    at = f" (step {', '.join(map(str, steps))})" if steps else ""
    return BUNDLED_NOTE.format(label=row_label(study, BUNDLED), steps=at)


def retention(study: StudyResult) -> list[str]:
    """Per Table B row: each unimodal condition's mask AP as a share of the fused one."""
    out = []
    for key in table_rows(study, TABLE_B):
        fused = study.ap(key, "test")
        if fused is None:
            continue
        parts = [
            RETAINED.format(condition=c.label, ratio=ratio)
            for c in UNIMODAL
            if (ratio := study.kept(key, c)) is not None
        ]
        if parts:
            out.append(
                RETENTION.format(label=row_label(study, key), parts="; ".join(parts), fused=fused)
            )
    return [*out, *_dominant_modality_sentence(study)]


def _dominant_modality_sentence(study: StudyResult) -> list[str]:
    """Which modality carries our data, and so which one's loss the no-ensemble fusions feel.

    The paper's collapse is with RGB off because RGB is its stronger modality; the test is
    the same with the roles read from our own single-modality baselines (Table A).
    """
    rgb, depth = study.ap("rgb", "test"), study.ap("depth", "test")
    if rgb is None or depth is None:
        return []
    if depth > rgb:
        (strong, strong_ap), (weak, weak_ap) = ("depth", depth), ("RGB", rgb)
        off = Condition.RGB_ONLY  # depth off
    else:
        (strong, strong_ap), (weak, weak_ap) = ("RGB", rgb), ("depth", depth)
        off = Condition.DEPTH_ONLY  # RGB off
    kept = {key: study.kept(key, off) for key in TABLE_B}
    if any(v is None for v in kept.values()):
        return []
    text = DOMINANT.format(strong=strong, strong_ap=strong_ap, weak=weak, weak_ap=weak_ap, **kept)
    return ["", text]
