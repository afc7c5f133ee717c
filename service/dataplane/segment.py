"""The segment request's domain steps: upload bytes in, scored objects out. No HTTP.

Runs in the inference thread pool: decode, sensor health and preprocessing per modality (side
by side; the upload letterboxed into the model input), the condition from health, one model call
for every pass, the passes mapped back to the upload size through the same letterbox (padding
removed, uniform scale; masks pasted once, directly at the upload resolution, and RLE-encoded),
MC and the pick-risk evidence (the registered depth in each mask) in fused mode, each object's
pick-safety verdict, and the 3D stage (``geometry``): per object centroid, extent and suction
pick point from the registered depth, and the pick order.
"""

from __future__ import annotations

from service.contract import MODALITIES, Condition, Modality, unimodal
from service.dataplane.conditions import decide_condition
from service.dataplane.decode import rgb_size
from service.dataplane.errors import UnusableInputError
from service.dataplane.geometry import (
    NO_DEPTH,
    NO_INTRINSICS,
    crops_depth_evidence,
    geometry_params,
    mask_crops,
    object_geometries,
    pick_order,
    resolve_calibration,
)
from service.dataplane.inputs import depth_input, rgb_input, side_by_side
from service.dataplane.model import SegmentationModel
from service.dataplane.overlay import depth_background
from service.dataplane.postprocess import consistency, detections_at, object_mc
from service.dataplane.result import ObjectResult, SegmentParams, SegmentResult
from service.dataplane.safety import PickPolicy, decide_safety
from service.dataplane.timing import StageTimer
from service.perception.risk import RiskModel, risk_features
from service.settings import Settings


def pick_policy(
    params: SegmentParams, settings: Settings, risk_model: RiskModel | None
) -> PickPolicy:
    """The service's safety and degraded-mode policies with the request's MC thresholds."""
    return PickPolicy(
        safety_policy=settings.safety_policy,
        risk_threshold=risk_model.threshold if risk_model is not None else None,
        image_mc_threshold=risk_model.image_mc_threshold if risk_model is not None else None,
        mc_mask_threshold=params.mc_mask_threshold,
        mc_box_threshold=params.mc_box_threshold,
        degraded_policy=settings.degraded_policy,
        degraded_score_threshold=settings.degraded_score_threshold,
    )


def run_segment(
    model: SegmentationModel,
    settings: Settings,
    params: SegmentParams,
    rgb_bytes: bytes | None,
    depth_bytes: bytes | None,
    request_id: str,
    risk_model: RiskModel | None = None,
) -> SegmentResult:
    """Decode, check sensors, run the model's passes, score MC and risk, decide pick safety.

    ``risk_model`` gives every fused-mode object its calibrated pick risk; the "risk" safety
    policy needs it.

    Raises an ``InputError`` for input that cannot be used (``no_modality`` without either
    part, ``NoUsableModalityError`` when neither passes its checks).
    """
    if rgb_bytes is None and depth_bytes is None:
        raise UnusableInputError(
            "neither rgb nor depth was uploaded; send at least one", code="no_modality"
        )
    t = StageTimer()
    info = model.info

    # The RGB header gives the frame depth is registered to, before either is decoded.
    with t("decode"):
        frame = rgb_size(rgb_bytes, settings.max_pixels) if rgb_bytes is not None else None
    rgb, depth = side_by_side(
        lambda: rgb_input(rgb_bytes, frame, settings, info),
        lambda: depth_input(depth_bytes, frame, settings, params.depth_scale, info),
    )
    t.add_slowest(rgb=rgb.timer, depth=depth.timer)
    # Depth is registered to the RGB frame, so with both their letterboxes are the same.
    letterbox = rgb.letterbox if rgb.letterbox is not None else depth.letterbox
    assert letterbox is not None  # at least one part was uploaded and decoded
    width, height = letterbox.width, letterbox.height
    health = {Modality.RGB: rgb.health, Modality.DEPTH: depth.health}
    with t("geometry"):  # bad calibration is refused before the model runs
        calibration = resolve_calibration(params, settings, width, height)
    with t("preprocess"):  # the overlay's picture: the upload at the model size, unpadded
        if rgb.at_model_size is not None:
            background = letterbox.content(rgb.at_model_size)
        else:
            assert depth.at_model_size is not None
            background = depth_background(letterbox.content(depth.at_model_size))

    condition = decide_condition(health)
    fused_mode = condition is Condition.FUSED

    with t("inference"):
        out = model.run(rgb.model_input, depth.model_input, condition.presence)

    with t("postprocess"):
        thr = params.score_threshold
        fused = detections_at(out.passes[Condition.FUSED], thr, letterbox)
        uni = (
            {m: detections_at(out.passes[unimodal(m)], thr, letterbox) for m in MODALITIES}
            if fused_mode
            else {}
        )

    with t("consistency"):
        mc = consistency(fused, uni) if fused_mode else None
    gp = geometry_params(settings, info.preprocessing.depth_range, width, height)
    crops = None  # the fused masks on the 3D stage's grid, pasted once for risk and 3D
    with t("risk"):
        features = None
        if mc is not None:
            assert depth.registered is not None  # fused mode: depth passed its checks
            crops = mask_crops(out.passes[Condition.FUSED], fused.index, letterbox, gp)
            features = risk_features(
                scores=fused.scores,
                boxes=fused.boxes,
                areas=fused.areas,
                mask_confidence=fused.mask_confidence,
                mask_uncertainty=fused.mask_uncertainty,
                rles=fused.rles,
                mc=mc,
                depth=crops_depth_evidence(crops, depth.registered, gp),
                width=width,
                height=height,
            )
        risks = (
            risk_model.risk(features) if features is not None and risk_model is not None else None
        )
        policy = pick_policy(params, settings, risk_model)
        image_mc = mc.mask.image_mc if mc is not None else None
        objects = []
        for k in range(len(fused)):
            mc_k = object_mc(mc, k) if mc is not None else None
            score = float(fused.scores[k])
            risk = float(risks[k]) if risks is not None else None
            reasons = decide_safety(condition, score, mc_k, policy, risk, image_mc)
            objects.append(
                ObjectResult(
                    id=k,
                    score=score,
                    box=[round(float(v), 2) for v in fused.boxes[k]],
                    area=int(fused.areas[k]),
                    rle=fused.rles[k],
                    mc=mc_k,
                    risk=None if risk is None else round(risk, 4),
                    pick_safe=not reasons,
                    reasons=reasons,
                )
            )

    with t("geometry"):
        unavailable = None
        if not condition.presence[1] or depth.registered is None:
            unavailable = NO_DEPTH
        elif calibration is None:
            unavailable = NO_INTRINSICS
        else:
            if crops is None:
                crops = mask_crops(out.passes[Condition.FUSED], fused.index, letterbox, gp)
            for o, g in zip(
                objects,
                object_geometries(crops, depth.registered, calibration, gp),
                strict=True,
            ):
                o.geometry = g
        order = pick_order(objects, settings.pick_risk_band)

    return SegmentResult(
        request_id=request_id,
        model=info,
        mode=condition,
        width=width,
        height=height,
        health=health,
        params=params,
        policy=policy,
        objects=objects,
        unimodal=uni,
        mc=mc,
        risk_features=features,
        gate_weights=(
            letterbox.content(out.gate_weights, channels_first=True)
            if out.gate_weights is not None
            else None
        ),
        background=background,
        timer=t,
        calibration=calibration,
        geometry_unavailable=unavailable,
        pick_order=order,
        rgb_sharpness=rgb.sharpness,
    )
