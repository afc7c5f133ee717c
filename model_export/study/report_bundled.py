"""The report's sections on the bundled model: Table C (MC by split and material), the
reliability of MC against confidence, the sensor faults and the gate heatmaps."""

from __future__ import annotations

from model_export.common.conditions import unimodal
from model_export.evaluation.metrics import GOOD_IOU
from model_export.study.faults import FAULTS
from model_export.study.labels import MIN_BAD, after, figure, fmt
from model_export.study.result import FaultRun, StudyResult, percent
from model_export.study.variants import BUNDLED, PAPER, SPLITS
from service.contract import CONDITIONS, Condition, Modality

NOT_MEASURED = "Not measured (the bundled default model or the test split is missing)."
TABLE_C = """\
## Table C (paper Tables 3-5): MC score of the bundled default model

### By split (paper Table 3)

| split | scenes | image MC box | image MC mask | object MC mask | paper box / mask |
|---|---|---|---|---|---|
{split_rows}{drop}{figure}

### By material (paper Tables 4-5): fused detections matched to ground truth \
(mask IoU >= {good_iou})

| split | material | objects | MC box | MC mask | {per_modality} | {gap} |
|---|---|---|---|---|---|---|---|
{material_rows}{extremes}
"""
NO_BUNDLED = """\
## Table C (paper Tables 3-5): MC score of the bundled default model

The bundled model has no checkpoint (`--checkpoint {bundled}=PATH`).
"""
SPLIT_ROW = "| {split} | {scenes} | {image_box} | {image_mask} | {mask} | {paper} |"
DROP = """

Mask MC on test-novel is {from_train:+.1f} points from train and {from_test:+.1f} from test \
(paper: -19.0 and -11.0)."""
MATERIAL_ROW = (
    "| {split} | {material} | {objects} | {box} | {mask} | {mask_rgb} | {mask_depth} | {gap} |"
)
EXTREMES = """

Lowest mask MC: {lowest} ({lowest_mc}); highest: {highest} ({highest_mc})."""
RELIABILITY = """\
## Reliability indicator: MC vs confidence

{body}
"""
RELIABILITY_BODY = """\
Fused detections (score >= {score_threshold}) are *bad* when their best mask IoU with ground \
truth is < {good_iou}. AUROC: probability that a random bad detection is ranked less \
trustworthy than a random good one (0.5 = chance). AURC: area under the risk-coverage curve \
(lower is better).

| split | detections | bad | AUROC 1 - MC mask | AUROC 1 - MC box | AUROC 1 - confidence \
| AURC MC mask | AURC confidence |
|---|---|---|---|---|---|---|---|
{rows}{verdict}{figures}"""
RELIABILITY_ROW = (
    "| {split} | {detections} | {bad} | {mc_mask} | {mc_box} | {confidence} | {aurc_mc} "
    "| {aurc_confidence} |"
)
VERDICT = """

On test, 1 - MC mask separates bad from good detections {word} than 1 - confidence: AUROC \
{mc:.3f} vs {confidence:.3f} ({diff:+.3f}){significance}."""
EXCLUDES_ZERO = " (the 95% bootstrap interval of the difference excludes 0)"
INCLUDES_ZERO = " (but the 95% bootstrap interval [{lo:+.3f}, {hi:+.3f}] includes 0)"
FEW_BAD = "\nOnly {bad} bad detections: indicative, not conclusive."
FAULTS_SECTION = """\
## Sensor faults (bundled default model)

{body}
"""
FAULTS_BODY = """\
The first {scenes} test scenes, each fault applied to the raw frame (stored size) before \
preprocessing. *Health on*: the service's `check_rgb` / `check_depth` \
(`service/perception/sensor_health.py`, default `HealthThresholds`) decide presence; a failed \
modality is zeroed with presence 0 and the image runs in degraded mode, where the service \
computes no MC (all objects are pick-unsafe under the default `degraded_policy`). *Health \
off*: presence is always [1, 1].

| fault | what | health | modes ({modes}) | box AP | mask AP | image MC box | image MC mask \
| flagged MC mask < {threshold} | health failures |
|---|---|---|---|---|---|---|---|---|---|
{rows}

What the health check buys (mask AP, health on minus off):

{gains}{figure}"""
FAULT_ROW = (
    "| {name} | {what} | {state} | {modes} | {box_ap} | {mask_ap} | {image_box} | {image_mask} "
    "| {flagged} | {failures} |"
)
GAIN = (
    "- {name}: {gain:+.1f} ({off:.1f} -> {on:.1f}{of_clean}); the check took a modality away "
    "in {degraded} of {scenes} scenes."
)
GATES = """\
## Gate heatmaps (paper Figure 1)

{body}
"""
GATES_BODY = """\
Fused-pass gate weight per modality at stride 8, averaged over channels, for the first \
{scenes} test scenes (yellow high, purple low). An absent modality is masked out of the gate \
softmax, so its weight is 0 by construction and the present one gets 1.

| condition | mean RGB gate | mean depth gate |
|---|---|---|
{rows}{lead}{figure}"""
GATE_ROW = "| {condition} | {rgb:.3f} | {depth:.3f} |"
LEAD = """

With both inputs the gates favour {lead} on average ({high:.2f} vs {low:.2f}): {relation} the \
paper, whose gates favour RGB with depth weighted at object edges."""
OUTCOMES = (*CONDITIONS, "rejected")  # how a faulted scene ran with the health check on
# Per-modality MC compares the fused pass with the pass of the condition that sees only it.
RGB_PASS, DEPTH_PASS = (unimodal(m).label for m in (Modality.RGB, Modality.DEPTH))


def table_c(study: StudyResult) -> str:
    d = study.variants.get(BUNDLED)
    if d is None:
        return NO_BUNDLED.format(bundled=BUNDLED)
    split_rows = []
    for split in SPLITS:
        s = d.splits.get(split)
        if s is None:
            continue
        p = PAPER["table3"].get(split)
        split_rows.append(
            SPLIT_ROW.format(
                split=split,
                scenes=s.num_scenes,
                image_box=fmt(s.mc.image_box, 100),
                image_mask=fmt(s.mc.image_mask, 100),
                mask=fmt(s.mc.mask, 100),
                paper="-" if p is None else f"{p[0]} / {p[1]}",
            )
        )
    vals = [study.mc(BUNDLED, s) for s in ("train", "test", "test-novel")]
    drop = ""
    if None not in vals:
        drop = DROP.format(from_train=vals[2] - vals[0], from_test=vals[2] - vals[1])
    material_rows = []
    for split in ("test", "test-novel"):
        s = d.splits.get(split)
        if s is None:
            continue
        for material, m in s.mc.by_material.items():
            gap = None if None in (m.mask_rgb, m.mask_depth) else m.mask_depth - m.mask_rgb
            material_rows.append(
                MATERIAL_ROW.format(
                    split=split,
                    material=material,
                    objects=m.objects,
                    **{k: fmt(getattr(m, k), 100) for k in ("box", "mask", "mask_rgb")},
                    mask_depth=fmt(m.mask_depth, 100),
                    gap=fmt(gap, 100),
                )
            )
    extremes = ""
    s = d.splits.get("test-novel") or d.splits.get("test")
    ranked = sorted(
        ((m, v) for m, v in (s.mc.by_material.items() if s else ()) if v.mask is not None),
        key=lambda mv: mv[1].mask,
    )
    if ranked:
        (lo, lo_m), (hi, hi_m) = ranked[0], ranked[-1]
        extremes = EXTREMES.format(
            lowest=lo, lowest_mc=fmt(lo_m.mask, 100), highest=hi, highest_mc=fmt(hi_m.mask, 100)
        )
    return TABLE_C.format(
        split_rows="\n".join(split_rows),
        drop=drop,
        figure=after(figure(study, "mc_by_split.png", "MC by split")),
        good_iou=GOOD_IOU,
        per_modality=f"mask MC {RGB_PASS} | mask MC {DEPTH_PASS}",
        gap=f"{DEPTH_PASS} - {RGB_PASS}",
        material_rows="\n".join(material_rows),
        extremes=extremes,
    )


def reliability(study: StudyResult) -> str:
    rel = study.reliability
    if rel is None or not rel.by_split:
        return RELIABILITY.format(body=NOT_MEASURED)
    rows = [
        RELIABILITY_ROW.format(
            split=split,
            detections=r.detections,
            bad=r.bad,
            **{k: fmt(r.auroc[k], 1, 3) for k in ("mc_mask", "mc_box", "confidence")},
            aurc_mc=fmt(r.aurc["mc_mask"], 1, 3),
            aurc_confidence=fmt(r.aurc["confidence"], 1, 3),
        )
        for split, r in rel.by_split.items()
    ]
    verdict = ""
    t = rel.by_split.get("test")
    if t and t.auroc["mc_mask"] is not None and t.auroc["confidence"] is not None:
        mc, confidence = t.auroc["mc_mask"], t.auroc["confidence"]
        diff = mc - confidence
        ci = t.auroc_diff_ci
        significance = ""
        if ci:
            excludes = ci[0] > 0 or ci[1] < 0
            significance = EXCLUDES_ZERO if excludes else INCLUDES_ZERO.format(lo=ci[0], hi=ci[1])
        verdict = VERDICT.format(
            word="better" if diff > 0 else "worse" if diff < 0 else "no better",
            mc=mc,
            confidence=confidence,
            diff=diff,
            significance=significance,
        )
        if t.bad < MIN_BAD:
            verdict += FEW_BAD.format(bad=t.bad)
    figures = after(figure(study, "risk_coverage.png", "risk-coverage")) + after(
        figure(study, "reliability_diagram.png", "reliability diagram")
    )
    body = RELIABILITY_BODY.format(
        score_threshold=study.score_threshold,
        good_iou=GOOD_IOU,
        rows="\n".join(rows),
        verdict=verdict,
        figures=figures,
    )
    return RELIABILITY.format(body=body)


def _fault_row(name: str, state: str, s: FaultRun) -> str:
    share = s.flagged_below_mc_threshold
    failures = ", ".join(f"{k} x{v}" for k, v in s.health_failures.items()) or "-"
    return FAULT_ROW.format(
        name=name,
        what=FAULTS[name].description if name in FAULTS else "clean frames",
        state=state,
        modes="/".join(str(s.modes.get(k, 0)) for k in OUTCOMES),
        box_ap=fmt(s.ap.box_ap),
        mask_ap=fmt(s.ap.mask_ap),
        image_box=fmt(s.image_mc_box, 100),
        image_mask=fmt(s.image_mc_mask, 100),
        flagged="n/a" if share is None else f"{100 * share:.1f}%",
        failures=failures if state == "on" else "-",
    )


def faults(study: StudyResult) -> str:
    if not study.faults:
        return FAULTS_SECTION.format(body=NOT_MEASURED)
    rel = study.reliability
    thr = None if rel is None else rel.threshold.mc_mask
    n = study.scenes.get("faults", 0)
    rows = [
        _fault_row(name, state, getattr(r, state))
        for name, r in study.faults.items()
        for state in ("off", "on")
    ]
    clean = study.faults["none"].off.ap.mask_ap if "none" in study.faults else None
    gains = []
    for name, r in study.faults.items():
        if name == "none":
            continue
        on, off = r.on.ap.mask_ap, r.off.ap.mask_ap
        of_clean = percent(on, clean)
        gains.append(
            GAIN.format(
                name=name,
                gain=on - off,
                off=off,
                on=on,
                of_clean="" if of_clean is None else f"; {of_clean:.0f}% of clean",
                degraded=sum(r.on.modes.get(k, 0) for k in OUTCOMES if k != Condition.FUSED),
                scenes=n,
            )
        )
    body = FAULTS_BODY.format(
        scenes=n,
        modes="/".join(c.label if isinstance(c, Condition) else c for c in OUTCOMES),
        threshold=fmt(thr, 1, 2),
        rows="\n".join(rows),
        gains="\n".join(gains),
        figure=after(figure(study, "faults.png", "faults")),
    )
    return FAULTS_SECTION.format(body=body)


def gates(study: StudyResult) -> str:
    g = study.gates
    if g is None or not g.summary:
        return GATES.format(
            body="Not measured (needs the gated bundled default model and the test split)."
        )
    rows = [
        GATE_ROW.format(condition=c.label, rgb=v.rgb, depth=v.depth) for c, v in g.summary.items()
    ]
    lead = ""
    both = g.summary.get(Condition.FUSED)
    if both:
        favoured = "RGB" if both.rgb > both.depth else "depth"
        lead = LEAD.format(
            lead=favoured,
            high=max(both.rgb, both.depth),
            low=min(both.rgb, both.depth),
            relation="as in" if favoured == "RGB" else "unlike",
        )
    body = GATES_BODY.format(
        scenes=g.scenes,
        rows="\n".join(rows),
        lead=lead,
        figure=after(figure(study, "gates.png", "gate heatmaps")),
    )
    return GATES.format(body=body)
