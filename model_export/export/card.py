"""Provenance and the model card: where a model's data, schedule and numbers come from.

The card (``models/<name>.json``, rendered beside it as ``.md``) is written by ``mmrnet export``
and given its evaluation by ``mmrnet eval --card``. Its ``training`` names the command, data,
hardware and every schedule segment behind the weights (``training.segments``, from the
checkpoint; ``steps`` and ``wall_time_s`` are their totals). Cards from before segments were
recorded describe one segment (:func:`card_segments`), and their ``evaluation`` may use the
old condition keys (``model_export.common.conditions``): both still render.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from model_export.checkpoint.meta import card_segments, is_complete, is_weights_file, segments_of
from model_export.common.plain import from_plain
from model_export.evaluation.metrics import EvalReport
from model_export.evaluation.shapes import ShapeRow, render
from model_export.model.config import ModelConfig
from model_export.quantization.gate import GATE_SPLIT, quality_gate
from model_export.training.cli import settings_of_command
from service.contract import CONDITIONS, Condition
from service.inference.provenance import file_sha256

if TYPE_CHECKING:  # torch: the card is read and rendered without it
    from model_export.model import MMRNet

CARD = """\
# Model card: {name} {version}

- Variant: `{variant}` (dynamic ensemble: {dynamic_ensemble}), {parameters_m} M parameters, \
ONNX opset {onnx_opset}, {size_mib} MiB
- Input: {input}, backbone {trunk}, x2
- Passes: {passes}
- Training command: `{command}`
- Data: {data}; {train_scenes} training scenes
- Steps: {steps} x batch {batch_size}, seed {seed}, wall time {hours:.2f} h on {hardware}{snapshot}
- sha256: `{sha256}`
- onnxruntime vs eager torch: {parity}

## Training segments

{segments}

## Evaluation (`mmrnet eval`)

{evaluation}

## Pick risk (`mmrnet fit-risk`)

{pick_risk}

## 3D pick points (`mmrnet geometry-eval`)

{geometry_3d}

## Camera shapes (`mmrnet eval-shapes`)

{input_shapes}
{quantization}"""
SNAPSHOT = " (a snapshot: the run's schedule was not finished)"
SEGMENTS = """\
| segment | steps | batch | peak lr | data (seed) | wall time | hardware | command |
|---|---|---|---|---|---|---|---|
{rows}

Total: {steps} steps in {hours:.2f} h."""
SEGMENT_ROW = (
    "| {index} | {steps} | {batch_size} | {peak_lr} | {data} (seed {data_seed}) | {hours:.2f} h "
    "| {hardware} | {command} |"
)
EVALUATION = """\
Command: `{command}`

{splits}"""
SPLIT = """\
### {split} ({num_scenes} scenes)

| condition | box AP | mask AP |
|---|---|---|
{rows}{mc}"""
AP_ROW = "| {label} | {box_ap:.1f} | {mask_ap:.1f} |"
IMAGE_MC = "\n\nImage MC score: box {image_box:.3f}, mask {image_mask:.3f}"
GEOMETRY = """\
Against the simulator's ground truth on {data} ({scenes} scenes, {annotations} objects; fused \
detections matched at mask IoU >= {match_iou}). Centroid: the visible surface's, in mm; normal: \
the pick point's surface normal against the true one, in degrees.

| objects | matched | with pick point | centroid error median / p90 | normal error median / p90 |
|---|---|---|---|---|
{rows}"""
GEOMETRY_ROW = (
    "| {name} | {matched} | {with_pick_point} | {c_med:.1f} / {c_p90:.1f} mm "
    "| {n_med:.1f} / {n_p90:.1f} deg |"
)
QUANTIZATION = """
## Quantization (`mmrnet quantize`)

Command: `{command}`

INT8 (QDQ) of `{source}` (sha256 `{source_sha256}`): {op_types} quantized, weights per \
channel; activation ranges ({method}) from {calibration} in every input condition. Kept in \
float by name: {float_nodes}.

| split | condition | mask AP float | mask AP int8 | change |
|---|---|---|---|---|
{rows}

Quality gate on `{gate_split}`: **{verdict}**: {reason}.
"""
QUANTIZATION_ROW = "| {split} | {label} | {float_ap:.1f} | {int8_ap:.1f} | {change:+.1f} |"
QUANTIZATION_MC_ROW = (
    "| {split} | image MC (mask) | {float_mc:.3f} | {int8_mc:.3f} | {change:+.3f} |"
)
PICK_RISK = """\
Command: `{command}`

`{file}`: unsafe at risk >= {threshold:.3f}{guard}, chosen by the rule "{rule}".
On the fit split ({fit_detections} detections, {fit_bad:.0%} bad), out of fold, it flags \
{fit_caught:.0%} of bad and {fit_good:.0%} of good detections{fit_frames}. A detection is bad when \
its best mask IoU with ground truth is below 0.5.

| split | detections (bad) | AUROC risk | AUROC confidence | AUROC mask MC | risk gain [95% CI] \
| bad flagged | good flagged | frames guarded | MC policy: bad / good flagged | ECE |
|---|---|---|---|---|---|---|---|---|---|---|
{rows}"""
PICK_RISK_ROW = (
    "| {split} | {detections} ({bad:.0%}) | {risk:.3f} | {confidence:.3f} | {mc:.3f} | "
    "{gain:+.3f} [{lo:+.3f}, {hi:+.3f}] vs {baseline} | {caught:.0%} | {good:.0%} | {guarded} | "
    "{mc_caught:.0%} / {mc_good:.0%} | {ece:.3f} |"
)


def model_card(
    model: MMRNet,
    meta: dict[str, Any],
    checkpoint: Path,
    out: Path,
    name: str,
    version: str,
    conditions: tuple[Condition, ...],
    opset: int,
) -> dict[str, Any]:
    """The card of ``out``, exported (ONNX ``opset``) from ``model``, read from ``checkpoint``
    with metadata ``meta``."""
    run_file = checkpoint.parent / "run.json"
    run_info = json.loads(run_file.read_text()) if run_file.exists() else {}
    settings = meta.get("settings", {})
    segments = segments_of(meta, run_info)
    if is_weights_file(meta):
        run_info, settings = _last_segment_run(segments[-1])
        meta = {**meta, "hardware": segments[-1].get("hardware")}
    return {
        "name": name,
        "version": version,
        "file": out.name,
        "sha256": file_sha256(out),
        "size_mib": round(out.stat().st_size / 2**20, 2),
        "variant": model.config.variant,
        "dynamic_ensemble": settings.get("dynamic_ensemble"),
        "model": model.config.to_dict(),
        "parameters_m": round(sum(p.numel() for p in model.parameters()) / 1e6, 2),
        # The graph's passes by their ONNX prefixes (its output names).
        "passes": [c.onnx_prefix for c in conditions],
        "onnx_opset": opset,
        "training": {
            "command": run_info.get("command"),
            "data": run_info.get("data", {}),
            "train_scenes": run_info.get("train_scenes"),
            "steps": sum(s.get("steps") or 0 for s in segments),
            "batch_size": settings.get("batch_size"),
            "seed": settings.get("seed"),
            "wall_time_s": sum(s.get("wall_time_s") or 0 for s in segments),
            "complete": is_complete(meta),
            "hardware": meta.get("hardware"),
            "segments": segments,
        },
        "evaluation": {},
    }


def _last_segment_run(last: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The run info and settings a card names, from the last segment behind a weights file; its
    command line is its settings (parsed by train's own parser)."""
    train = {k: last.get(f) for k, f in (("path", "data"), ("seed", "data_seed"))}
    run_info = {
        "command": last.get("command"),
        "data": {"train": train | {"generator": last.get("data_generator")}},
        "train_scenes": last.get("train_scenes"),
    }
    ran = settings_of_command(last.get("command") or "")
    settings = {
        "batch_size": last.get("batch_size"),
        "seed": ran.seed if ran else None,
        "dynamic_ensemble": not ran.no_dynamic_ensemble if ran else None,
    }
    return run_info, settings


def write_card(card: dict[str, Any], path: Path) -> None:
    """Write the card JSON and its rendered Markdown beside it."""
    path.write_text(json.dumps(card, indent=2) + "\n")
    path.with_suffix(".md").write_text(render_card(card))


def render_card(card: dict[str, Any]) -> str:
    t, m = card["training"], card["model"]
    return CARD.format(
        **{k: card[k] for k in ("name", "version", "variant", "dynamic_ensemble", "sha256")},
        **{k: card[k] for k in ("parameters_m", "onnx_opset", "size_mib")},
        input=_input_md(m),
        trunk=ModelConfig(**m).trunk_label,
        passes=", ".join(card["passes"]),
        command=t["command"],
        data=_data_md(t["data"]),
        train_scenes=t["train_scenes"],
        steps=t["steps"],
        batch_size=t["batch_size"],
        seed=t["seed"],
        hours=(t["wall_time_s"] or 0) / 3600,
        hardware=t["hardware"],
        snapshot="" if t.get("complete", True) else SNAPSHOT,
        parity=json.dumps(card.get("onnx_parity")),
        segments=_segments_md(card_segments(card)),
        evaluation=_evaluation_md(card.get("evaluation") or {}),
        pick_risk=_pick_risk_md(card.get("pick_risk")),
        geometry_3d=_geometry_md(card.get("geometry_3d")),
        input_shapes=_input_shapes_md(card.get("input_shapes")),
        quantization=_quantization_md(card),
    )


def _data_md(data: dict[str, Any]) -> str:
    """Each split the run read, in one line: its path and the generator's record (a cell's full
    definition stays in the JSON card)."""

    def split_md(role: str, info: dict[str, Any]) -> str:
        facts = [
            f"{info['num_scenes']} scenes" if "num_scenes" in info else None,
            f"split {info['split']}" if "split" in info else None,
            f"seed {info['seed']}" if "seed" in info else None,
            f"{info['height']}x{info['width']}" if "height" in info else None,
            f"cell {info['cell']['id']}" if isinstance(info.get("cell"), dict) else None,
            f"subset of `{info['subset_of']}`" if "subset_of" in info else None,
            info.get("generator"),
        ]
        return f"{role} `{info.get('path')}` ({', '.join(f for f in facts if f)})"

    return "; ".join(split_md(role, info) for role, info in data.items() if isinstance(info, dict))


def _input_md(m: dict[str, Any]) -> str:
    if m.get("dynamic_input"):
        short = min(m["input_height"], m["input_width"])
        return f"any shape, short side {short} (trained), padded to a multiple of 16"
    return f"{m['input_height']}x{m['input_width']}"


def _input_shapes_md(record: dict[str, Any] | None) -> str:
    if not record:
        return "Not measured (a fixed-input model is letterboxed into its input)."
    rows = render([ShapeRow(**r) for r in record["rows"]])
    return (
        f"Command: `{record['command']}` on {record['cpu']}, {record['threads']} threads.\n\n{rows}"
    )


def _geometry_md(g: dict[str, Any] | None) -> str:
    if not g:
        return "Not measured yet."
    groups = {"all": g["overall"], **g.get("by_material", {})}
    rows = "\n".join(
        GEOMETRY_ROW.format(
            name=name,
            matched=r["matched"],
            with_pick_point=r["with_pick_point"],
            c_med=r["centroid_mm"]["median"],
            c_p90=r["centroid_mm"]["p90"],
            n_med=r["normal_deg"]["median"],
            n_p90=r["normal_deg"]["p90"],
        )
        for name, r in groups.items()
        if r.get("matched")
    )
    return GEOMETRY.format(
        data=", ".join(f"`{d}`" for d in g["data"]),
        scenes=g["scenes"],
        annotations=g["annotations"],
        match_iou=g["match_iou"],
        rows=rows,
    )


def _quantization_md(card: dict[str, Any]) -> str:
    q = card.get("quantization")
    if not q:
        return ""
    float_splits = (q["float_evaluation"] or {}).get("splits", {})
    int8_splits = (card.get("evaluation") or {}).get("splits", {})
    rows = []
    for split in (s for s in int8_splits if s in float_splits):
        f, i = float_splits[split], int8_splits[split]
        for c in CONDITIONS:
            if c.value in f["ap"] and c.value in i["ap"]:
                fa, ia = f["ap"][c.value]["mask_ap"], i["ap"][c.value]["mask_ap"]
                rows.append(
                    QUANTIZATION_ROW.format(
                        split=split, label=c.label, float_ap=fa, int8_ap=ia, change=ia - fa
                    )
                )
        fm, im = f["mc"].get("image_mask"), i["mc"].get("image_mask")
        if fm is not None and im is not None:
            rows.append(
                QUANTIZATION_MC_ROW.format(split=split, float_mc=fm, int8_mc=im, change=im - fm)
            )
    gate_split = q.get("gate_split", GATE_SPLIT)
    gate = quality_gate(q["float_evaluation"] or {}, card.get("evaluation") or {}, gate_split)
    return QUANTIZATION.format(
        command=q["command"],
        source=q["source"]["file"],
        source_sha256=q["source"]["sha256"],
        op_types=", ".join(q["op_types"]),
        method=q["method"],
        calibration=", ".join(f"{n} scenes of `{d}`" for d, n in q["calibration"].items()),
        float_nodes=", ".join(f"`{p}`" for p in q["float_nodes"]) or "nothing beyond the default",
        rows="\n".join(rows) or "| - | not evaluated yet | | | |",
        gate_split=gate_split,
        verdict="not measured" if gate is None else ("passed" if gate.passed else "failed"),
        reason=gate.reason if gate else "evaluate the model with `mmrnet eval --card`",
    )


def _pick_risk_md(risk: dict[str, Any] | None) -> str:
    if not risk:
        return "Not fitted yet."
    rows = []
    for split, r in risk["splits"].items():
        gain = r["gain_over_best_baseline"]
        rows.append(
            PICK_RISK_ROW.format(
                split=split,
                detections=r["detections"],
                bad=r["bad_share"],
                risk=r["auroc"]["risk"],
                confidence=r["auroc"]["confidence"],
                mc=r["auroc"]["mc_mask"],
                gain=gain["gain"],
                lo=gain["ci95"][0],
                hi=gain["ci95"][1],
                baseline=gain["baseline"],
                caught=r["at_operating_point"]["bad_flagged"],
                good=r["at_operating_point"]["good_flagged"],
                mc_caught=r["mc_policy_at_threshold"]["bad_flagged"],
                mc_good=r["mc_policy_at_threshold"]["good_flagged"],
                ece=r["ece"],
                guarded="-" if r.get("frames_guarded") is None else f"{r['frames_guarded']:.0%}",
            )
        )
    fit = risk["fit"]
    oof = fit["out_of_fold_at_operating_point"]
    overall = oof.get("all", oof)  # cards before 0.4.3 fitted on clean frames only
    frames = [
        f"{k} frames {oof[k]['bad_flagged']:.0%} / {oof[k]['good_flagged']:.0%}"
        for k in ("clean", "faulted")
        if k in oof
    ]
    return PICK_RISK.format(
        command=risk["command"],
        file=risk["file"],
        threshold=risk["threshold"],
        guard=(
            ""
            if risk.get("image_mc_threshold") is None
            else f" or in a frame whose image mask MC is below {risk['image_mc_threshold']:.3f} "
            "(the frame guard)"
        ),
        rule=risk["rule"],
        fit_detections=fit["detections"],
        fit_bad=fit["bad_share"],
        fit_caught=overall["bad_flagged"],
        fit_good=overall["good_flagged"],
        fit_frames=f" ({'; '.join(frames)})" if frames else "",
        rows="\n".join(rows),
    )


def _segments_md(segments: list[dict[str, Any]]) -> str:
    if not segments:
        return "Not recorded."
    rows = "\n".join(
        SEGMENT_ROW.format(
            index=i,
            **{k: _cell(s.get(k)) for k in ("steps", "batch_size", "peak_lr", "data", "data_seed")},
            hours=(s.get("wall_time_s") or 0) / 3600,
            hardware=_cell(s.get("hardware")),
            command=_commands_cell(s),
        )
        for i, s in enumerate(segments, 1)
    )
    steps = sum(s.get("steps") or 0 for s in segments)
    hours = sum(s.get("wall_time_s") or 0 for s in segments) / 3600
    return SEGMENTS.format(rows=rows, steps=steps, hours=hours)


def _commands_cell(segment: dict[str, Any]) -> str:
    """A segment's command, after those of the runs it was resumed from (up to their step)."""
    earlier = [f"`{r['command']}` (to step {r['step']}), then " for r in segment.get("resumes", [])]
    return "".join(earlier) + f"`{segment.get('command')}`"


def _cell(value: Any) -> Any:
    """A table cell: ``-`` where a segment (an older one) did not record the value."""
    return "-" if value is None else value


def _evaluation_md(evaluation: dict[str, Any]) -> str:
    if not evaluation:
        return "Not evaluated yet."
    report = from_plain(EvalReport, evaluation)
    splits = []
    for split, result in report.splits.items():
        rows = "\n".join(
            AP_ROW.format(label=c.label, box_ap=result.ap[c].box_ap, mask_ap=result.ap[c].mask_ap)
            for c in CONDITIONS
            if c in result.ap
        )
        mc = result.mc
        image = "" if mc.image_mask is None else IMAGE_MC.format(**vars(mc))
        splits.append(SPLIT.format(split=split, num_scenes=result.num_scenes, rows=rows, mc=image))
    return EVALUATION.format(command=report.command, splits="\n\n".join(splits))
