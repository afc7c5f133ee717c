"""The 3D stage: pick-point maths on exact synthetic surfaces, calibration parsing, the stage in
the dataplane (fake model), the pick order and the overlay's views."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from api_helpers import png_bytes
from test_dataplane import FakeModel, params, rgb_upload

from service.contract import Condition
from service.dataplane.errors import CalibrationError
from service.dataplane.geometry import (
    NO_DEPTH,
    NO_INTRINSICS,
    camera_to_robot_field,
    intrinsics_field,
    pick_order,
)
from service.dataplane.overlay import render_result
from service.dataplane.result import ObjectResult
from service.dataplane.segment import run_segment
from service.perception.geometry import (
    NO_FLAT_PATCH,
    NO_ROOM,
    TOO_LITTLE_DEPTH,
    GeometryParams,
    Intrinsics,
    ObjectGeometry,
    PickPoint,
    backproject,
    object_geometry,
    parse_intrinsics,
    parse_rigid_transform,
)
from service.settings import Settings

INTR = Intrinsics(500.0, 500.0, 319.5, 239.5)
H, W = 480, 640


def tilted_plane(slope: float = 0.3, z0: float = 0.8) -> np.ndarray:
    """Exact depth [H, W] of the plane z = z0 + slope * x, seen through ``INTR``."""
    u = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    return z0 / (1 - slope * (u - INTR.cx) / INTR.fx)


def ellipse_mask(centre=(300, 220), axes=(70, 50), angle=20) -> np.ndarray:
    m = np.zeros((H, W), np.uint8)
    cv2.ellipse(m, centre, axes, angle, 0, 360, 1, -1)
    return m.astype(bool)


def crop_of(mask: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
    ys, xs = np.nonzero(mask)
    x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
    return mask[y0:y1, x0:x1], depth[y0:y1, x0:x1].astype(np.float32), int(x0), int(y0)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(
        np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))
    )


# --- the maths on exact surfaces -------------------------------------------------------------


def test_plane_gives_its_centroid_normal_and_a_pick_point_inside() -> None:
    slope = 0.3
    z = tilted_plane(slope)
    mask = ellipse_mask()
    depth = np.where(mask, z, 1.2)
    # Flying pixels on the outline (halfway to the background) and a few holes inside.
    outline = mask & ~cv2.erode(mask.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
    depth[outline] = 0.5 * (depth[outline] + 1.2)
    depth[np.random.default_rng(0).random((H, W)) < 0.05] = 0.0
    g = object_geometry(*crop_of(mask, depth), INTR, GeometryParams(edge_px=2))

    ys, xs = np.nonzero(mask)
    truth = backproject(xs.astype(float), ys.astype(float), z[ys, xs], INTR).mean(axis=0)
    assert g.centroid is not None and np.linalg.norm(g.centroid - truth) < 0.002  # 2 mm
    assert 0.9 < g.valid_depth_fraction < 0.97  # the 5% holes
    assert g.pick is not None and g.pick_unavailable is None
    normal = np.array([slope, 0.0, -1.0])
    assert angle_deg(g.pick.normal, normal) < 0.5
    assert g.pick.normal[2] < 0  # toward the camera
    np.testing.assert_allclose(g.pick.approach, -g.pick.normal)
    u, v = (round(c) for c in g.pick.pixel)
    assert mask[v, u] and g.pick.clearance_m >= 0.01  # the cup fits
    assert abs(g.pick.point[2] - z[v, u]) < 1e-3  # on the surface
    assert g.pick.flatness_m < 1e-4
    assert g.extent is not None and (g.extent > 0).all()


def test_pick_point_prefers_the_flat_part_nearest_the_centroid() -> None:
    """A box seen with its top and a slanted side: the cup goes on a face, not on the edge."""
    mask = ellipse_mask(axes=(90, 60), angle=0)
    u = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    z = np.where(u < 300, 0.8, 0.8 + 0.8 * (u - 300) / INTR.fx * 0.8)  # a fold at u = 300
    g = object_geometry(*crop_of(mask, np.where(mask, z, 1.2)), INTR)
    assert g.pick is not None
    u_pick = g.pick.pixel[0]
    r_px = 0.01 * INTR.fx / 0.8
    assert abs(u_pick - 300) >= r_px - 1  # the disc does not straddle the fold


def test_too_little_valid_depth_is_no_pick_point_with_a_reason() -> None:
    mask = ellipse_mask()
    depth = np.where(mask, tilted_plane(), 1.2)
    depth[np.random.default_rng(1).random((H, W)) < 0.7] = 0.0  # 70% holes
    g = object_geometry(*crop_of(mask, depth), INTR)
    assert g.pick is None and g.pick_unavailable == TOO_LITTLE_DEPTH
    assert g.centroid is not None and g.valid_depth_fraction < 0.5  # still measured
    g = object_geometry(*crop_of(mask, np.zeros((H, W))), INTR)
    assert g.centroid is None and g.pick_unavailable == TOO_LITTLE_DEPTH
    assert g.valid_depth_fraction == 0.0


def test_no_room_and_no_flat_patch() -> None:
    small = ellipse_mask(axes=(6, 5))  # ~1.2 cm across at 0.8 m: no 1 cm-radius cup fits
    g = object_geometry(*crop_of(small, np.where(small, 0.8, 1.2)), INTR)
    assert g.pick is None and g.pick_unavailable == NO_ROOM and g.centroid is not None
    mask = ellipse_mask()
    rough = 0.8 + np.random.default_rng(2).normal(0, 0.01, (H, W))  # 1 cm noise
    g = object_geometry(*crop_of(mask, np.where(mask, rough, 1.2)), INTR)
    assert g.pick is None and g.pick_unavailable == NO_FLAT_PATCH


def test_robot_frame() -> None:
    t = parse_rigid_transform("[[0,-1,0,0.5],[1,0,0,0.1],[0,0,1,-0.2],[0,0,0,1]]")
    mask = ellipse_mask()
    g = object_geometry(*crop_of(mask, np.where(mask, 0.8, 1.2)), INTR, camera_to_robot=t)
    assert g.centroid is not None and g.robot_centroid is not None
    np.testing.assert_allclose(g.robot_centroid, t[:3, :3] @ g.centroid + t[:3, 3], atol=1e-9)
    assert g.extent is not None and g.robot_extent is not None
    np.testing.assert_allclose(g.robot_extent[[1, 0, 2]], g.extent, atol=1e-9)  # x, y swapped


# --- calibration -------------------------------------------------------------------------------


def test_intrinsics_formats_and_scaling() -> None:
    a = parse_intrinsics('{"fx": 500, "fy": 501, "cx": 319.5, "cy": 239.5}')
    assert (
        a
        == parse_intrinsics("500, 501, 319.5, 239.5")
        == parse_intrinsics([500, 501, 319.5, 239.5])
    )
    b = parse_intrinsics(
        {"fx": 500, "fy": 500, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}
    )
    half = b.at_size(320, 240)
    assert (half.fx, half.cx, half.cy) == (250, 159.5, 119.5)  # pixel-centre convention
    assert a.at_size(320, 240).fx == 500  # no calibrated size: used as given


@pytest.mark.parametrize(
    ("raw", "words"),
    [
        ('{"fx": 500, "fy": 500, "cx": 1}', "missing ['cy']"),
        ('{"fx": 500, "fy": 500, "cx": 1, "cy": 1, "k1": 0}', "unknown key(s) ['k1']"),
        ("500, 500, 1", "expected 4 numbers"),
        ('{"fx": -5, "fy": 500, "cx": 1, "cy": 1}', "must be in [1, 1e+06] pixels"),
        # Found by a schemathesis + hand-made attack: each of these was a 500 (float32
        # overflow in the 3D step, or OverflowError while parsing).
        ("1e-38, 1e-38, 159.5, 119.5", "must be in [1, 1e+06] pixels"),
        ('{"fx": ' + "9" * 400 + ', "fy": 1, "cx": 1, "cy": 1}', "integer of 400 digits"),
        ('{"fx": 500, "fy": 500, "cx": 1, "cy": 1, "width": 1e400, "height": 1}', "finite"),
        ('{"fx": 500, "fy": 500, "cx": 1, "cy": 1, "width": NaN, "height": 1}', "finite"),
        ('{"fx": 500, "fy": 500, "cx": 1, "cy": 1, "width": 64.5, "height": 48}', "whole number"),
        ('{"fx": 5', "not valid JSON"),
        ('{"fx": 500, "fy": 500, "cx": 1, "cy": 1, "width": 640}', "both width and height"),
    ],
)
def test_bad_intrinsics_name_the_field(raw: str, words: str) -> None:
    with pytest.raises(CalibrationError) as err:
        intrinsics_field(raw)
    assert err.value.code == "invalid_intrinsics" and err.value.field == "intrinsics"
    assert err.value.message.startswith("intrinsics: ") and words in err.value.message


@pytest.mark.parametrize(
    ("raw", "words"),
    [
        ("[[2,0,0,0],[0,2,0,0],[0,0,2,0],[0,0,0,1]]", "must be a rotation"),
        ("[[1,0,0,0],[0,1,0,0],[0,0,-1,0],[0,0,0,1]]", "must be a rotation"),  # a mirror
        ("[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,1,1]]", "last row"),
        ("[1, 2, 3]", "4x4"),
        ("[[1,0,0," + "9" * 400 + "],[0,1,0,0],[0,0,1,0],[0,0,0,1]]", "finite numbers"),
        ("[[1,0,0,1e303],[0,1,0,0],[0,0,1,0],[0,0,0,1]]", "within 1000 m"),  # null in JSON
        ("[[1,0,0,1500],[0,1,0,0],[0,0,1,0],[0,0,0,1]]", "metres expected"),
    ],
)
def test_bad_camera_to_robot_names_the_field(raw: str, words: str) -> None:
    with pytest.raises(CalibrationError) as err:
        camera_to_robot_field(raw)
    assert err.value.code == "invalid_camera_to_robot" and words in err.value.message
    assert len(camera_to_robot_field(" ".join(["1 0 0 0", "0 1 0 0", "0 0 1 0", "0 0 0 1"]))) == 4


def test_bad_calibration_defaults_are_refused_at_start_up() -> None:
    with pytest.raises(ValueError, match="MMRNET_INTRINSICS"):
        Settings(intrinsics={"fx": 1.0})
    with pytest.raises(ValueError, match="MMRNET_CAMERA_TO_ROBOT"):
        Settings(camera_to_robot=[[1.0, 0, 0]])


# --- the stage in the dataplane (fake model: two objects, the second not pick-safe) -----------

H_UP, W_UP = 48, 64
FAKE_INTR = '{"fx": 400, "fy": 400, "cx": 31.5, "cy": 23.5}'


def flat_depth() -> bytes:
    mm = np.full((H_UP, W_UP), 900, np.uint16)
    mm[4:20, 4:24] = 750  # object A (upload box [4, 4, 24, 20])
    mm[8:40, 32:56] = 780  # object B
    return png_bytes(mm)


def run(rgb: bytes | None, depth: bytes | None, settings: Settings | None = None, **kw):
    settings = settings or Settings(safety_policy="mc")
    return run_segment(FakeModel(), settings, params(**kw), rgb, depth, "req")


def test_fused_request_gets_3d_and_a_pick_order() -> None:
    r = run(rgb_upload(), flat_depth(), intrinsics=intrinsics_field(FAKE_INTR))
    assert r.mode is Condition.FUSED and r.geometry_unavailable is None
    assert r.calibration is not None and r.calibration.intrinsics_source == "request"
    a, b = r.objects
    assert a.pick_safe and not b.pick_safe and a.verdict == "safe" and b.verdict == "unsafe"
    assert a.geometry is not None and a.geometry.centroid is not None
    assert abs(a.geometry.centroid[2] - 0.75) < 0.002
    assert a.geometry.pick is not None
    np.testing.assert_allclose(a.geometry.pick.normal, [0, 0, -1], atol=1e-6)
    assert r.pick_order == [0]  # B is not pick-safe
    assert "geometry" in r.timings


def test_no_3d_without_depth_or_intrinsics() -> None:
    r = run(rgb_upload(), None, intrinsics=intrinsics_field(FAKE_INTR))
    assert r.mode is Condition.RGB_ONLY and r.geometry_unavailable == NO_DEPTH
    assert all(o.geometry is None for o in r.objects) and r.pick_order == []
    r = run(rgb_upload(), flat_depth())
    assert r.geometry_unavailable == NO_INTRINSICS and r.calibration is None
    # depth_only mode still measures 3D; the default intrinsics come from the settings.
    s = Settings(
        safety_policy="mc",
        degraded_policy="score",
        degraded_score_threshold=0.5,
        intrinsics={"fx": 800, "fy": 800, "cx": 63.5, "cy": 47.5, "width": 128, "height": 96},
    )
    r = run(None, flat_depth(), s)
    assert r.mode is Condition.DEPTH_ONLY and r.calibration is not None
    assert r.calibration.intrinsics_source == "settings"
    assert r.calibration.intrinsics.fx == 400 and r.calibration.intrinsics.cx == 31.5
    assert r.objects[0].geometry is not None and r.objects[0].verdict == "safe"


def test_calibration_that_does_not_fit_the_upload_is_refused() -> None:
    with pytest.raises(CalibrationError) as err:
        run(rgb_upload(), flat_depth(), intrinsics=intrinsics_field("400, 400, 320, 240"))
    assert err.value.code == "invalid_intrinsics" and "outside the 64x48 image" in err.value.message
    with pytest.raises(CalibrationError) as err:
        t = camera_to_robot_field("[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]")
        run(rgb_upload(), flat_depth(), camera_to_robot=t)
    assert err.value.code == "invalid_intrinsics" and "camera_to_robot needs" in err.value.message


def _obj(i: int, risk: float | None, z: float | None, safe: bool = True, clear: float = 0.02):
    pick = None
    if z is not None:
        pick = PickPoint((0.0, 0.0), np.array([0, 0, z]), np.array([0, 0, -1.0]), clear, 0.0, 0.01)
    g = ObjectGeometry(1.0, 100, np.zeros(3), np.zeros(3), pick, None if pick else NO_ROOM)
    return ObjectResult(i, 0.9, [0, 0, 1, 1], 1, {}, None, risk, safe, [] if safe else ["x"], g)


def test_pick_order_rule() -> None:
    objects = [
        _obj(0, 0.07, 0.70),  # band 1 (0.05-0.10)
        _obj(1, 0.01, 0.90),  # band 0, lowest
        _obj(2, 0.03, 0.80),  # band 0, higher up: before 1
        _obj(3, 0.00, 0.60, safe=False),  # not pick-safe: out
        _obj(4, 0.00, None),  # no pick point: out
        _obj(5, 0.02, 0.80, clear=0.03),  # band 0, as high as 2 with more room: before 2
    ]
    assert pick_order(objects, 0.05) == [5, 2, 1, 0]
    assert pick_order(objects, 1.0) == [0, 5, 2, 1]  # one band: top-most first
    no_risk = [_obj(0, None, 0.9), _obj(1, None, 0.8)]
    assert pick_order(no_risk, 0.05) == [1, 0]


def test_overlay_views() -> None:
    r = run(rgb_upload(), flat_depth(), intrinsics=intrinsics_field(FAKE_INTR))
    verdict, passes = render_result(r), render_result(r, view="passes")
    for png in (verdict, passes):
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (H_UP, W_UP, 3)
    assert verdict != passes
    with pytest.raises(ValueError, match="unknown overlay view"):
        render_result(r, view="nope")
