"""Response shapes of the 3D per object (docs/api.md, "3D per object"): the pick point, the
robot frame, the calibration used. Vectors are rounded: metres to 0.1 mm, unit vectors to 1e-4.
"""

from __future__ import annotations

from typing import Literal, Self

import numpy as np
from pydantic import BaseModel

from service.dataplane.result import Calibration
from service.perception import geometry as geom


def _vec(a: np.ndarray | None, digits: int = 4) -> list[float] | None:
    """A 3-vector as a list, rounded (metres: 0.1 mm; unit vectors: 1e-4)."""
    return None if a is None else [round(float(v), digits) for v in a]


class PickPoint(BaseModel):
    """Where a suction cup goes, camera frame (OpenCV axes: x right, y down, z forward)."""

    pixel: list[float]  # [u, v] in uploaded pixels
    point_m: list[float]
    normal: list[float]  # unit, pointing from the surface toward the camera
    approach: list[float]  # unit, = -normal: the direction the tool travels to the point
    clearance_m: float  # from the cup's centre to the mask's outline
    flatness_mm: float  # RMS distance of the cup's disc from its plane


class RobotFrame(BaseModel):
    """The same in the robot's base frame (with a camera-to-robot transform)."""

    centroid_m: list[float] | None
    extent_m: list[float] | None  # axis-aligned in the robot's frame
    pick_point_m: list[float] | None
    normal: list[float] | None
    approach: list[float] | None


class ObjectGeometry(BaseModel):
    valid_depth_fraction: float  # mask pixels with valid depth
    centroid_m: list[float] | None  # visible surface, camera frame; null: too little depth
    extent_m: list[float] | None  # axis-aligned size of the visible points, camera frame
    pick: PickPoint | None
    pick_unavailable: str | None  # why pick is null
    robot: RobotFrame | None  # null without a camera-to-robot transform

    @classmethod
    def of(cls, g: geom.ObjectGeometry | None, to_robot: np.ndarray | None) -> Self | None:
        if g is None:
            return None
        p = g.pick
        robot = None
        if to_robot is not None:
            rot = to_robot[:3, :3]
            robot = RobotFrame(
                centroid_m=_vec(g.robot_centroid),
                extent_m=_vec(g.robot_extent),
                pick_point_m=_vec(geom.transform_points(to_robot, p.point)) if p else None,
                normal=_vec(rot @ p.normal) if p else None,
                approach=_vec(rot @ p.approach) if p else None,
            )
        return cls(
            valid_depth_fraction=round(g.valid_depth_fraction, 3),
            centroid_m=_vec(g.centroid),
            extent_m=_vec(g.extent),
            pick=(
                PickPoint(
                    pixel=[round(p.pixel[0], 1), round(p.pixel[1], 1)],
                    point_m=_vec(p.point) or [],
                    normal=_vec(p.normal) or [],
                    approach=_vec(p.approach) or [],
                    clearance_m=round(p.clearance_m, 4),
                    flatness_mm=round(p.flatness_m * 1000, 2),
                )
                if p is not None
                else None
            ),
            pick_unavailable=g.pick_unavailable,
            robot=robot,
        )


class CameraIntrinsics(BaseModel):
    fx: float
    fy: float
    cx: float
    cy: float


class Camera(BaseModel):
    """The calibration the 3D was computed with (intrinsics at the uploaded size)."""

    intrinsics: CameraIntrinsics
    intrinsics_source: Literal["request", "settings"]
    camera_to_robot: list[list[float]] | None
    camera_to_robot_source: Literal["request", "settings"] | None

    @classmethod
    def of(cls, c: Calibration | None) -> Self | None:
        if c is None:
            return None
        return cls(
            intrinsics=CameraIntrinsics(
                **{k: round(v, 4) for k, v in c.intrinsics.as_dict().items()}
            ),
            intrinsics_source=c.intrinsics_source,
            camera_to_robot=(
                c.camera_to_robot.round(9).tolist() if c.camera_to_robot is not None else None
            ),
            camera_to_robot_source=c.camera_to_robot_source,
        )
