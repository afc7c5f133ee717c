"""3D geometry of detected objects from registered depth: what a robot cell picks by.

Pure numpy + OpenCV, shared by the service (``service/dataplane/geometry.py``) and the
simulator's ground truth (``model_export/sim``): the plane fit that defines a "surface normal"
is one implementation, so the ground-truth normal and the served one mean the same thing.
Frames and pixel conventions: ``service/perception/calibration.py``.

Per object (:func:`objects_geometry`), from the depth inside its mask:

- the share of mask pixels with valid depth;
- the visible-surface centroid and the axis-aligned extent of the visible points, robust to
  flying pixels and holes at the mask's edge (the outline is eroded and depths far from the
  object's median are dropped);
- a suction pick point: the centre of a disc of the cup's radius that lies inside the mask,
  whose points fit a plane within the flatness tolerance, nearest to the centroid (least torque
  on the cup); its normal points toward the camera. No such disc: no pick point, and a reason.

The cost is bounded per object (masks are sampled on a grid of at most ``grid_side`` pixels a
side, at most ``candidates`` cup positions are tried) and the plane fits of every candidate of
every object run as one batch: the 3D step's budget is a few percent of a request.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from service.perception.calibration import (
    Intrinsics,
    backproject,
    check_intrinsics_for,
    parse_intrinsics,
    parse_rigid_transform,
    project,
    transform_points,
)

__all__ = [
    "NO_FLAT_PATCH",
    "NO_ROOM",
    "TOO_LITTLE_DEPTH",
    "GeometryParams",
    "Intrinsics",
    "ObjectGeometry",
    "PickPoint",
    "backproject",
    "check_intrinsics_for",
    "fit_plane",
    "fit_planes",
    "grid_step",
    "object_geometry",
    "objects_geometry",
    "parse_intrinsics",
    "parse_rigid_transform",
    "project",
    "toward_camera",
    "transform_points",
]

# Reasons a pick point (or the whole 3D of an object) is missing; stable API values.
TOO_LITTLE_DEPTH = "too_little_valid_depth"
NO_ROOM = "no_room_for_gripper"
NO_FLAT_PATCH = "no_flat_patch"


@dataclass(frozen=True)
class GeometryParams:
    """How an object's 3D is measured (defaults: settings ``MMRNET_PICK_*``)."""

    depth_min_m: float = 0.05
    depth_max_m: float = 5.0
    cup_radius_m: float = 0.01  # suction cup: the disc that must fit and be flat
    flatness_m: float = 0.003  # plane-fit RMS of the cup's disc at most this
    min_valid_fraction: float = 0.5  # of mask pixels with valid depth, for a pick point
    min_patch_valid_fraction: float = 0.6  # of the cup's disc with valid depth
    min_points: int = 20  # valid points for a centroid at all
    edge_px: int = 1  # outline pixels dropped (flying pixels, mixed depths), upload pixels
    outlier_mads: float = 4.0  # depths beyond this many robust sigmas of the median dropped
    outlier_floor_m: float = 0.01  # ... but never closer than this to the median
    grid_side: int = 48  # masks are sampled on a grid of at most this many px per side
    candidates: int = 4  # cup positions tried per object


@dataclass(frozen=True)
class PickPoint:
    """Where a suction cup goes: camera frame, metres; ``normal`` unit, toward the camera."""

    pixel: tuple[float, float]  # (u, v) upload pixels
    point: np.ndarray  # [3]
    normal: np.ndarray  # [3]
    clearance_m: float  # distance from the cup's centre to the mask's outline
    flatness_m: float  # RMS distance of the disc's points from their plane
    radius_m: float  # the cup's radius the disc was measured with

    @property
    def approach(self) -> np.ndarray:
        """The direction the tool travels to reach the point (into the surface)."""
        return -self.normal


@dataclass(frozen=True)
class ObjectGeometry:
    """One object's 3D in the camera frame (and in the robot's when a transform was given)."""

    valid_depth_fraction: float
    n_points: int  # points behind centroid and extent (on the sampling grid)
    centroid: np.ndarray | None  # [3]; None: too little valid depth
    extent: np.ndarray | None  # [3] axis-aligned size of the visible points
    pick: PickPoint | None
    pick_unavailable: str | None  # why ``pick`` is None
    robot_centroid: np.ndarray | None = None  # the same in the robot's frame
    robot_extent: np.ndarray | None = None  # axis-aligned in the robot's frame


def fit_planes(
    points: np.ndarray, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares planes of K weighted point sets at once: ``points`` [K, N, 3], ``weights``
    [K, N] (0 = not part of the set). Returns (unit normals [K, 3], RMS distances of the points
    from their plane [K], weighted means [K, 3]). The normal is the covariance's eigenvector of
    the smallest eigenvalue (total least squares: no axis is special)."""
    w = weights.astype(np.float64)
    n = np.maximum(w.sum(axis=1), 1e-12)
    # Batched matmul, not einsum: ~10x faster for these shapes (einsum does not use BLAS).
    mean = np.matmul(w[:, None, :], points)[:, 0] / n[:, None]
    centred = (points - mean[:, None, :]) * np.sqrt(w)[:, :, None]
    cov = np.matmul(centred.transpose(0, 2, 1), centred) / n[:, None, None]
    values, vectors = np.linalg.eigh(cov)
    return vectors[:, :, 0], np.sqrt(np.maximum(values[:, 0], 0.0)), mean


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """One plane through ``points`` [N, 3] (N >= 3): (unit normal, RMS distance, mean)."""
    normals, rms, mean = fit_planes(points[None].astype(np.float64), np.ones((1, len(points))))
    return normals[0], float(rms[0]), mean[0]


def toward_camera(normals: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``normals`` flipped where needed so each points from its surface point toward the
    camera at the origin (``n . p < 0``)."""
    sign = np.where(np.sum(normals * points, axis=-1) > 0, -1.0, 1.0)
    return normals * sign[..., None]


def _median(a: np.ndarray) -> float:
    """The (upper) median: ``np.partition`` without ``np.median``'s wrapper cost."""
    k = len(a) // 2
    return float(np.partition(a, k)[k])


@lru_cache(maxsize=16)
def _square(size: int) -> np.ndarray:
    return np.ones((size, size), np.uint8)


@lru_cache(maxsize=256)
def _disc(radius_q: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column offsets of the grid pixels within ``radius_q / 4`` pixels (at least the
    3x3 cross); quantised to quarter pixels so the offsets are computed once per size."""
    radius = max(radius_q / 4, 1.0)
    r = math.ceil(radius)
    dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
    inside = (dx**2 + dy**2) <= radius**2
    return dy[inside], dx[inside]


@dataclass
class _Candidates:
    """One object measured up to its cup positions, waiting for the batched plane fits."""

    index: int
    base: ObjectGeometry  # centroid, extent etc.; pick to be filled
    u_px: np.ndarray  # [K] candidate pixels (upload)
    v_px: np.ndarray
    clearance_m: np.ndarray  # [K]
    points: np.ndarray  # [K, n_disc, 3]
    weight: np.ndarray  # [K, n_disc] bool
    disc_size: int


def grid_step(height: int, width: int, p: GeometryParams = GeometryParams()) -> int:
    """The sampling step of an object's crop: every ``s``-th pixel, at most ``p.grid_side`` a
    side."""
    return max(1, math.ceil(max(height, width) / p.grid_side))


def _measure(
    index: int,
    mask: np.ndarray,
    depth: np.ndarray,
    origin: tuple[int, int],
    step: int | None,
    intr: Intrinsics,
    p: GeometryParams,
    camera_to_robot: np.ndarray | None,
) -> ObjectGeometry | _Candidates:
    """Valid fraction, robust centroid and extent of one object, and its cup candidates.
    ``step`` None: ``mask`` is at full resolution; else already sampled every ``step``-th
    pixel (``mask[i, j]`` is upload pixel ``(x0 + j * step, y0 + i * step)``)."""
    x0, y0 = origin
    if step is None:
        s = grid_step(*mask.shape, p)
        m = np.ascontiguousarray(mask[::s, ::s])
    else:
        s, m = step, np.ascontiguousarray(mask)
    d = depth[::s, ::s]
    n_mask = int(np.count_nonzero(m))
    if n_mask == 0:
        return ObjectGeometry(0.0, 0, None, None, None, TOO_LITTLE_DEPTH)
    valid = m & (d >= p.depth_min_m) & (d <= p.depth_max_m)  # NaN compares False, no warning
    fraction = float(np.count_nonzero(valid)) / n_mask

    # Robust support: the outline eroded (flying pixels mix object and background depth),
    # then depths far from the object's median dropped (see-through, multipath, background).
    core = valid
    edge = p.edge_px // s
    if edge > 0:
        eroded = cv2.erode(m.view(np.uint8), _square(2 * edge + 1))
        core_e = valid & eroded.view(bool)
        if np.count_nonzero(core_e) >= p.min_points:
            core = core_e
    z = d[core]
    if len(z) < p.min_points:
        return ObjectGeometry(fraction, len(z), None, None, None, TOO_LITTLE_DEPTH)
    med = _median(z)
    tol = max(p.outlier_mads * 1.4826 * _median(np.abs(z - med)), p.outlier_floor_m)
    core = core & (np.abs(d - med) <= tol)  # on the map: the pick search uses it too
    vs, us = np.nonzero(core)
    n = len(vs)
    if n < p.min_points:
        return ObjectGeometry(fraction, n, None, None, None, TOO_LITTLE_DEPTH)
    z = d[vs, us]
    # Points as rows x, y, z ([3, n]: reductions along contiguous rows are ~7x faster than
    # along the first axis of an [n, 3] array).
    hh, ww = m.shape
    col = (np.arange(ww, dtype=np.float32) * s + (x0 - intr.cx)) / intr.fx  # (u - cx) / fx
    row = (np.arange(hh, dtype=np.float32) * s + (y0 - intr.cy)) / intr.fy
    pts = np.stack([col[us] * z, row[vs] * z, z])
    centroid = pts.mean(axis=1).astype(np.float64)
    extent = (pts.max(axis=1) - pts.min(axis=1)).astype(np.float64)
    robot_centroid = robot_extent = None
    if camera_to_robot is not None:
        in_robot = camera_to_robot[:3, :3] @ pts.astype(np.float64) + camera_to_robot[:3, 3:]
        robot_centroid = in_robot.mean(axis=1)
        robot_extent = in_robot.max(axis=1) - in_robot.min(axis=1)
    base = ObjectGeometry(fraction, n, centroid, extent, None, None, robot_centroid, robot_extent)
    if fraction < p.min_valid_fraction:
        return _with_reason(base, TOO_LITTLE_DEPTH)

    # Where the cup fits: the distance of each mask pixel to the outline (zero-padded: the
    # crop's border is outside the mask) at least the cup's radius, on supported depth.
    focal = 0.5 * (intr.fx + intr.fy)
    radius = p.cup_radius_m * focal / med / s  # grid pixels
    if radius > 0.5 * min(m.shape) + 1:  # wider than the mask's inscribed disc could be
        return _with_reason(base, NO_ROOM)
    r = max(1, math.ceil(max(radius, 1.0)))  # the discs' half-width: the maps are padded by it
    padded = cv2.copyMakeBorder(m.view(np.uint8), r, r, r, r, cv2.BORDER_CONSTANT, value=0)
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_5)
    core_p = cv2.copyMakeBorder(core.view(np.uint8), r, r, r, r, cv2.BORDER_CONSTANT, value=0)
    fits = (dist >= radius) & core_p.view(bool)
    if not fits.any():
        return _with_reason(base, NO_ROOM)
    # Candidates (padded grid coordinates): the centroid's own pixel when the cup fits there,
    # the most interior pixel, and the points of a grid one cup radius apart nearest the
    # centroid.
    cu0 = (centroid[0] * intr.fx / centroid[2] + intr.cx - x0) / s + r
    cv0 = (centroid[1] * intr.fy / centroid[2] + intr.cy - y0) / s + r
    step = max(1, round(radius))
    gv, gu = np.nonzero(fits[::step, ::step])
    gv, gu = gv * step, gu * step
    k = min(p.candidates - 2, len(gv))
    if k < len(gv):
        near = np.argpartition((gu - cu0) ** 2 + (gv - cv0) ** 2, k - 1)[:k] if k else []
        gv, gu = gv[near], gu[near]
    best_in = int(np.argmax(dist * fits))  # the most interior pixel where the cup fits
    cand_v = [best_in // fits.shape[1], *gv.tolist()]
    cand_u = [best_in % fits.shape[1], *gu.tolist()]
    iv, iu = round(cv0), round(cu0)
    if 0 <= iv < fits.shape[0] and 0 <= iu < fits.shape[1] and fits[iv, iu]:
        cand_v.append(iv)
        cand_u.append(iu)
    cv_, cu = np.array(cand_v), np.array(cand_u)

    # Each candidate's disc of grid pixels (the padding keeps every index inside);
    # unsupported pixels weigh 0.
    dy, dx = _disc(round(4 * radius))
    rows = cv_[:, None] + dy[None]
    cols = cu[:, None] + dx[None]
    weight = core_p.view(bool)[rows, cols]
    d_p = cv2.copyMakeBorder(np.ascontiguousarray(d), r, r, r, r, cv2.BORDER_CONSTANT, value=0)
    zd = np.where(weight, d_p[rows, cols], 0.0)
    return _Candidates(
        index=index,
        base=base,
        u_px=((cu - r) * s + x0).astype(np.float64),
        v_px=((cv_ - r) * s + y0).astype(np.float64),
        clearance_m=dist[cv_, cu] * s * med / focal,
        points=backproject((cols - r) * s + x0, (rows - r) * s + y0, zd, intr),
        weight=weight,
        disc_size=len(dy),
    )


def _with_pick(g: ObjectGeometry, pick: PickPoint | None, reason: str | None) -> ObjectGeometry:
    """``g`` with its pick point or the reason there is none (``dataclasses.replace`` costs
    ~10x more, 20 times a request)."""
    return ObjectGeometry(
        g.valid_depth_fraction, g.n_points, g.centroid, g.extent, pick, reason,
        g.robot_centroid, g.robot_extent,
    )  # fmt: skip


def _with_reason(g: ObjectGeometry, reason: str) -> ObjectGeometry:
    return _with_pick(g, None, reason)


def _choose(
    pending: list[_Candidates], intr: Intrinsics, p: GeometryParams
) -> list[ObjectGeometry]:
    """Fit the discs of every candidate of every object as one batch, then give each object
    its flat, well-supported candidate nearest its centroid (or the reason there is none)."""
    sizes = [len(c.u_px) for c in pending]
    width = max(c.points.shape[1] for c in pending)
    pts = np.zeros((sum(sizes), width, 3))
    weight = np.zeros((sum(sizes), width), bool)
    at = 0
    for c, k in zip(pending, sizes, strict=True):
        pts[at : at + k, : c.points.shape[1]] = c.points
        weight[at : at + k, : c.weight.shape[1]] = c.weight
        at += k
    normals, rms, means = fit_planes(pts, weight)
    normals = toward_camera(normals, means)
    u = np.concatenate([c.u_px for c in pending])
    v = np.concatenate([c.v_px for c in pending])
    # The cup's centre: where the ray through the candidate pixel meets the disc's plane.
    rays = backproject(u, v, np.ones(len(u)), intr)
    denom = np.sum(normals * rays, axis=1)
    hits = np.abs(denom) > 1e-6
    t = np.divide(np.sum(normals * means, axis=1), denom, out=np.zeros_like(denom), where=hits)
    at_pixel = np.where((hits & (t > 0))[:, None], rays * t[:, None], means)
    patch_valid = weight.sum(axis=1) / np.repeat([c.disc_size for c in pending], sizes)
    enough = patch_valid >= p.min_patch_valid_fraction
    ok = enough & (rms <= p.flatness_m)

    # Per object, its good candidate nearest its centroid: one sort of all candidates by
    # (object, distance, not good), then the first of each object's run.
    owner = np.repeat(np.arange(len(pending)), sizes)
    centroids = np.array([c.base.centroid for c in pending])
    dist_c = np.linalg.norm(at_pixel - centroids[owner], axis=1)
    order = np.lexsort((dist_c, ~ok, owner))
    first = order[np.searchsorted(owner[order], np.arange(len(pending)))]
    clearance = np.concatenate([c.clearance_m for c in pending])
    any_enough = np.logical_or.reduceat(enough, np.cumsum([0, *sizes[:-1]]))
    is_ok, jj = ok[first].tolist(), first.tolist()
    out = []
    for i, c in enumerate(pending):
        if not is_ok[i]:
            out.append(_with_reason(c.base, NO_FLAT_PATCH if any_enough[i] else TOO_LITTLE_DEPTH))
            continue
        j = jj[i]
        pick = PickPoint(
            pixel=(float(u[j]), float(v[j])),
            point=at_pixel[j],
            normal=normals[j],
            clearance_m=float(clearance[j]),
            flatness_m=float(rms[j]),
            radius_m=p.cup_radius_m,
        )
        out.append(_with_pick(c.base, pick, None))
    return out


def objects_geometry(
    objects: Sequence[tuple[np.ndarray, np.ndarray, int, int, int | None]],
    intr: Intrinsics,
    p: GeometryParams = GeometryParams(),
    camera_to_robot: np.ndarray | None = None,
) -> list[ObjectGeometry]:
    """The 3D of each object ``(mask, depth, x0, y0, step)``: ``depth`` float32 [h, w] metres
    is the registered depth over the object's crop at upload pixel (``x0``, ``y0``) (0/NaN/out
    of range: invalid); ``mask`` bool is the object over the same crop, [h, w] with ``step``
    None, else sampled every ``grid_step``-th pixel (a mask pasted straight at that step costs
    that much less); ``intr`` at the upload size."""
    out: list[ObjectGeometry | None] = [None] * len(objects)
    pending: list[_Candidates] = []
    for i, (mask, depth, x0, y0, step) in enumerate(objects):
        g = _measure(i, mask, depth, (x0, y0), step, intr, p, camera_to_robot)
        if isinstance(g, _Candidates):
            pending.append(g)
        else:
            out[i] = g
    if pending:
        for c, g in zip(pending, _choose(pending, intr, p), strict=True):
            out[c.index] = g
    return [g for g in out if g is not None]


def object_geometry(
    mask: np.ndarray,
    depth: np.ndarray,
    x0: int,
    y0: int,
    intr: Intrinsics,
    p: GeometryParams = GeometryParams(),
    camera_to_robot: np.ndarray | None = None,
) -> ObjectGeometry:
    """The 3D of one object (see :func:`objects_geometry`)."""
    return objects_geometry([(mask, depth, x0, y0, None)], intr, p, camera_to_robot)[0]
