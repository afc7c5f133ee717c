"""The 3D stage of a segment request: what a robot cell picks by, and in which order.

Runs after pick safety, in fused and depth_only modes (no depth: no 3D), when intrinsics come
with the request or from the settings. Per object, from the registered depth inside its mask
(pasted again from the model's box-frame probabilities, exactly as its RLE was, so nothing is
decoded): the valid-depth fraction, the visible centroid and extent, and a suction pick point
with its normal and approach vector (``service/perception/geometry.py``, the maths shared with
the simulator's ground truth). Then ``pick_order``: the pick-safe objects with a pick point,
ranked by the rule in docs/api.md ("pick_order").
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from service.dataplane.errors import CalibrationError
from service.dataplane.result import Calibration, ObjectResult, SegmentParams
from service.inference.session import PassOutput
from service.perception.calibration import (
    Intrinsics,
    check_intrinsics_for,
    parse_intrinsics,
    parse_rigid_transform,
)
from service.perception.depth_evidence import DepthEvidence, depth_evidence
from service.perception.geometry import (
    GeometryParams,
    ObjectGeometry,
    grid_step,
    objects_geometry,
)
from service.perception.letterbox import Letterbox
from service.perception.masks import paste_mask, paste_window
from service.perception.preprocess import DepthRange
from service.settings import Settings

# Why a whole request has no 3D (``geometry_unavailable``); stable API values.
NO_DEPTH = "no_depth"
NO_INTRINSICS = "no_intrinsics"

# An object's mask sampled at its grid step over its paste window: (mask, window's x0, y0,
# the window's (height, width), step).
Crop = tuple[np.ndarray, int, int, tuple[int, int], int]


def intrinsics_field(raw: str) -> Intrinsics:
    """The ``intrinsics`` form field, parsed (422 ``invalid_intrinsics`` saying why)."""
    try:
        return parse_intrinsics(raw)
    except ValueError as exc:
        raise CalibrationError("intrinsics", str(exc)) from None


def camera_to_robot_field(raw: str) -> tuple[tuple[float, ...], ...]:
    """The ``camera_to_robot`` form field, parsed and checked rigid (422
    ``invalid_camera_to_robot`` saying why)."""
    try:
        m = parse_rigid_transform(raw)
    except ValueError as exc:
        raise CalibrationError("camera_to_robot", str(exc)) from None
    return tuple(tuple(float(v) for v in row) for row in m)


def resolve_calibration(
    params: SegmentParams, settings: Settings, width: int, height: int
) -> Calibration | None:
    """The request's intrinsics (else the settings' default) at the ``width`` x ``height``
    upload, and its camera-to-robot transform (else the settings'); None without intrinsics.

    Raises ``CalibrationError`` naming the field when the intrinsics cannot describe this
    upload, or when a camera-to-robot transform comes without any intrinsics to use it with.
    """
    intr, source = params.intrinsics, "request"
    if intr is None and settings.intrinsics is not None:
        intr, source = parse_intrinsics(settings.intrinsics), "settings"  # checked at start-up
    transform, t_source = params.camera_to_robot, "request"
    if transform is None and settings.camera_to_robot is not None:
        transform, t_source = tuple(map(tuple, settings.camera_to_robot)), "settings"
    if intr is None:
        if params.camera_to_robot is not None:
            raise CalibrationError(
                "intrinsics",
                "camera_to_robot needs camera intrinsics: send the intrinsics field too "
                "(or set MMRNET_INTRINSICS)",
            )
        return None
    try:
        check_intrinsics_for(intr, width, height, settings.aspect_tolerance)
    except ValueError as exc:
        where = "" if source == "request" else " (the default from MMRNET_INTRINSICS)"
        raise CalibrationError("intrinsics", f"{exc}{where}") from None
    return Calibration(
        intrinsics=intr.at_size(width, height),
        intrinsics_source=source,  # type: ignore[arg-type]
        camera_to_robot=np.asarray(transform, np.float64) if transform is not None else None,
        camera_to_robot_source=t_source if transform is not None else None,  # type: ignore[arg-type]
    )


def geometry_params(
    settings: Settings, depth_range: DepthRange, width: int, height: int
) -> GeometryParams:
    """The measurement's knobs for an upload of this size (the outline dropped grows with the
    resolution: flying pixels span more pixels in a larger image of the same scene); valid
    depth is ``depth_range``, the model's (what its health check and preprocessing use)."""
    return GeometryParams(
        depth_min_m=depth_range.min_m,
        depth_max_m=depth_range.max_m,
        cup_radius_m=settings.pick_cup_radius_m,
        flatness_m=settings.pick_flatness_mm / 1000,
        min_valid_fraction=settings.pick_min_valid_fraction,
        edge_px=max(1, round(min(width, height) / 240)),
    )


def mask_crops(
    pass_output: PassOutput, index: np.ndarray, letterbox: Letterbox, params: GeometryParams
) -> list[Crop]:
    """The masks of the detections ``detections_at`` kept (``Detections.index``: their rows in
    ``pass_output``), over their paste windows, sampled at each object's grid step: the same
    pasting as their RLEs (``rle.masks_to_rles``, boxes out of ``letterbox`` alike), so the 3D
    uses the served masks, at the pixels it measures."""
    boxes = letterbox.to_content(pass_output.boxes[index])
    scale, width, height = letterbox.scale, letterbox.width, letterbox.height
    crops: list[Crop] = []
    for box, prob in zip(boxes, pass_output.masks[index], strict=True):
        window = paste_window(box, height, width, scale)
        ix0, iy0, ix1, iy1 = window
        step = grid_step(iy1 - iy0, ix1 - ix0, params)
        mask = paste_mask(box, prob, window, scale=scale, step=step)
        crops.append((mask, ix0, iy0, (iy1 - iy0, ix1 - ix0), step))
    return crops


def object_geometries(
    crops: Sequence[Crop], depth: np.ndarray, calibration: Calibration, params: GeometryParams
) -> list[ObjectGeometry]:
    """Each object's 3D from ``depth`` (float32 [H, W] metres at the upload size), all objects
    in one batch (their plane fits run together)."""
    items = [
        (mask, depth[y0 : y0 + h, x0 : x0 + w], x0, y0, step)
        for mask, x0, y0, (h, w), step in crops
    ]
    return objects_geometry(items, calibration.intrinsics, params, calibration.camera_to_robot)


def crops_depth_evidence(
    crops: Sequence[Crop], depth: np.ndarray, params: GeometryParams
) -> DepthEvidence:
    """Each object's depth evidence for the risk model, on the samples its 3D uses."""
    items = [
        (mask, depth[y0 : y0 + h : step, x0 : x0 + w : step])
        for mask, x0, y0, (h, w), step in crops
    ]
    return depth_evidence(items, params.depth_min_m, params.depth_max_m)


def pick_order(objects: Sequence[ObjectResult], risk_band: float) -> list[int]:
    """Ids of the objects to pick, first pick first (docs/api.md, "pick_order").

    Only pick-safe objects with a pick point take part. Least risky first, in bands of
    ``risk_band`` (risks within a band count as equal: the calibration is not finer than
    that); within a band, top-most first (the pick point nearest the camera along its optical
    axis: for a camera looking into the bin, the object on top, which nothing else lies on);
    then the larger clearance (more room around the cup); then the lower id.
    """

    def key(o: ObjectResult) -> tuple[int, float, float, int]:
        assert o.geometry is not None and o.geometry.pick is not None
        band = math.floor(o.risk / risk_band) if o.risk is not None else 0
        pick = o.geometry.pick
        return band, round(float(pick.point[2]), 4), -pick.clearance_m, o.id

    eligible = [o for o in objects if o.pick_safe and o.geometry and o.geometry.pick]
    return [o.id for o in sorted(eligible, key=key)]
