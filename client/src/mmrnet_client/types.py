"""The service's answer as typed objects (field meanings: docs/api.md, ``POST /v1/segment``).

Vectors are numpy float64 arrays [3]; frames are the camera's (OpenCV axes: x right, y down,
z forward, metres) unless named ``robot``. Every mask is decoded to a bool array [H, W].
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from mmrnet_client.encoding import decode_rle

Verdict = Literal["safe", "unsafe", "degraded"]
Mode = Literal["fused", "rgb_only", "depth_only"]


def _vec(v: list[float] | None) -> np.ndarray | None:
    return None if v is None else np.asarray(v, np.float64)


@dataclass(frozen=True)
class PickPoint:
    """Where the suction cup goes; ``approach`` is the direction the tool travels (-normal)."""

    pixel: tuple[float, float]
    point_m: np.ndarray
    normal: np.ndarray  # unit, toward the camera
    approach: np.ndarray
    clearance_m: float
    flatness_mm: float

    @classmethod
    def of(cls, d: dict[str, Any] | None) -> PickPoint | None:
        if d is None:
            return None
        return cls(
            pixel=(float(d["pixel"][0]), float(d["pixel"][1])),
            point_m=np.asarray(d["point_m"], np.float64),
            normal=np.asarray(d["normal"], np.float64),
            approach=np.asarray(d["approach"], np.float64),
            clearance_m=float(d["clearance_m"]),
            flatness_mm=float(d["flatness_mm"]),
        )


@dataclass(frozen=True)
class RobotFrame:
    """The same geometry in the robot's base frame (a camera-to-robot transform was used)."""

    centroid_m: np.ndarray | None
    extent_m: np.ndarray | None
    pick_point_m: np.ndarray | None
    normal: np.ndarray | None
    approach: np.ndarray | None

    @classmethod
    def of(cls, d: dict[str, Any] | None) -> RobotFrame | None:
        if d is None:
            return None
        return cls(
            *(_vec(d[k]) for k in ("centroid_m", "extent_m", "pick_point_m", "normal", "approach"))
        )


@dataclass(frozen=True)
class ObjectGeometry:
    valid_depth_fraction: float
    centroid_m: np.ndarray | None
    extent_m: np.ndarray | None
    pick: PickPoint | None
    pick_unavailable: str | None  # why ``pick`` is None
    robot: RobotFrame | None

    @classmethod
    def of(cls, d: dict[str, Any] | None) -> ObjectGeometry | None:
        if d is None:
            return None
        return cls(
            valid_depth_fraction=float(d["valid_depth_fraction"]),
            centroid_m=_vec(d["centroid_m"]),
            extent_m=_vec(d["extent_m"]),
            pick=PickPoint.of(d["pick"]),
            pick_unavailable=d["pick_unavailable"],
            robot=RobotFrame.of(d["robot"]),
        )


@dataclass(frozen=True)
class DetectedObject:
    id: int
    score: float
    box: tuple[float, float, float, float]  # xyxy, uploaded pixels
    area: int
    mask: np.ndarray  # bool [H, W], uploaded size
    rle: dict[str, Any]  # the mask as sent (COCO compressed RLE)
    mc: dict[str, Any] | None  # box/mask MC, per modality; None outside fused mode
    risk: float | None
    pick_safe: bool
    reasons: list[str]
    verdict: Verdict
    geometry: ObjectGeometry | None

    @classmethod
    def of(cls, d: dict[str, Any]) -> DetectedObject:
        return cls(
            id=int(d["id"]),
            score=float(d["score"]),
            box=tuple(float(v) for v in d["box"]),  # type: ignore[arg-type]
            area=int(d["area"]),
            mask=decode_rle(d["mask"]),
            rle=d["mask"],
            mc=d.get("mc"),
            risk=d.get("risk"),
            pick_safe=bool(d["pick_safe"]),
            reasons=list(d["reasons"]),
            verdict=d.get("verdict", "safe" if d["pick_safe"] else "unsafe"),
            geometry=ObjectGeometry.of(d.get("geometry")),
        )


@dataclass(frozen=True)
class SegmentResult:
    request_id: str
    mode: Mode
    width: int
    height: int
    objects: list[DetectedObject]
    pick_order: list[int]  # object ids, first pick first
    n_unsafe: int
    health: dict[str, dict[str, Any]]
    image_mc: dict[str, Any] | None
    camera: dict[str, Any] | None  # the calibration the 3D used
    geometry_unavailable: str | None  # why no object has 3D (no_depth, no_intrinsics)
    timings_ms: dict[str, float]
    raw: dict[str, Any] = field(repr=False)  # the JSON as received

    @classmethod
    def of(cls, d: dict[str, Any]) -> SegmentResult:
        return cls(
            request_id=d["request_id"],
            mode=d["mode"],
            width=int(d["image"]["width"]),
            height=int(d["image"]["height"]),
            objects=[DetectedObject.of(o) for o in d["objects"]],
            pick_order=list(d.get("pick_order", [])),
            n_unsafe=int(d["n_unsafe"]),
            health=d["health"],
            image_mc=d.get("image_mc"),
            camera=d.get("camera"),
            geometry_unavailable=d.get("geometry_unavailable"),
            timings_ms=d.get("timings_ms", {}),
            raw=d,
        )

    def object(self, object_id: int) -> DetectedObject:
        return next(o for o in self.objects if o.id == object_id)

    @property
    def picks(self) -> list[DetectedObject]:
        """The objects of ``pick_order``, in that order."""
        return [self.object(i) for i in self.pick_order]

    @property
    def next_pick(self) -> DetectedObject | None:
        """``pick_order[0]``: what to pick now (None: nothing is safe to pick)."""
        return self.object(self.pick_order[0]) if self.pick_order else None
