"""Drop, settle and render one bin scene in a pybullet client (DIRECT mode, TinyRenderer).

Everything random about a scene is drawn from one ``numpy.random.Generator`` seeded from
``(seed, split, index)`` (a cell's: ``(seed, CELL_CODE, cell id, split, index)``): first its plan
(``plan.py``), then the image-space effects. The physics world is reset before each scene, so a
scene is the same whichever worker renders it and whatever it rendered before.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from model_export.sim.plan import CameraPlan, Drop, ScenePlan, WorldPlan
from model_export.sim.sensor import (
    ObjectLayer,
    busy_texture,
    compose_rgb,
    linearize_depth,
    sensor_depth,
)
from service.perception.geometry import GeometryParams, fit_plane, toward_camera

NEAR_M, FAR_M = 0.05, 3.0
MIN_VISIBLE_PX = 50  # objects with fewer visible pixels are not annotated
# The ground-truth normal is the plane of the visible surface within this radius: the disc of
# the service's default suction cup, so both normals describe the same patch size.
GT_NORMAL_RADIUS_M = GeometryParams().cup_radius_m
TIMESTEP_S = 1.0 / 120.0
MAX_SETTLE_STEPS = 240  # 2 s of simulated time at most
SETTLE_CHECK_EVERY = 15
SETTLE_LIN_VEL = 0.03  # m/s: below this for every object the pile is considered settled
SETTLE_ANG_VEL = 0.5  # rad/s


@dataclass
class SceneResult:
    """One rendered scene: images, annotations (without ids) and where the time went."""

    rgb: np.ndarray  # uint8[H, W, 3], RGB order
    depth_mm: np.ndarray  # uint16[H, W], 0 = invalid
    intrinsics: dict[str, float]
    camera_to_world: list[list[float]]  # 4x4, OpenCV camera axes (x right, y down, z forward)
    objects: list[dict[str, Any]]  # mask, material, kind, object_id, pose, visible centroid/normal
    timings: dict[str, float] = field(default_factory=dict)


class SceneSimulator:
    """Owns one pybullet client; renders scenes on demand. One per worker process."""

    def __init__(self, scratch_dir: str | None = None) -> None:
        """``scratch_dir`` holds the tray texture files; shared by workers, owned by the caller.

        Without one, a private folder is made and removed by :meth:`close`.
        """
        import pybullet_data

        p = _import_pybullet()
        self.p = p
        self.data_path = pybullet_data.getDataPath()
        self.client = p.connect(p.DIRECT)
        self._own_tmpdir = scratch_dir is None
        self.tmpdir = scratch_dir or tempfile.mkdtemp(prefix="mmrnet-sim-")

    def close(self) -> None:
        """Disconnect the client and remove the scratch folder if this simulator made it."""
        try:
            self.p.disconnect(physicsClientId=self.client)
        finally:
            if self._own_tmpdir:
                shutil.rmtree(self.tmpdir, ignore_errors=True)

    # -- world ----------------------------------------------------------------------------

    def _reset_world(self, world: WorldPlan) -> None:
        """Ground and container as ``world`` plans them."""
        p, c = self.p, self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(TIMESTEP_S, physicsClientId=c)
        # Fewer solver iterations than the default 50: a settling pile does not need precision.
        # Overlapping contact pairs in a fixed order (generator v3): otherwise the order depends
        # on what the world held before, and a worker's history leaks into a settling pile.
        p.setPhysicsEngineParameter(
            numSolverIterations=10, deterministicOverlappingPairs=1, physicsClientId=c
        )
        plane = p.loadURDF(
            os.path.join(self.data_path, "plane.urdf"), [0, 0, -0.001], physicsClientId=c
        )
        p.changeVisualShape(plane, -1, rgbaColor=[*world.floor_rgb, 1.0], physicsClientId=c)
        if world.floor_texture is not None:
            self._texture(plane, world.floor_texture)
        if world.container == "traybox":
            parts = [
                p.loadURDF(
                    os.path.join(self.data_path, "tray", "traybox.urdf"),
                    [0, 0, 0],
                    p.getQuaternionFromEuler([0, 0, world.yaw_rad]),
                    useFixedBase=True,
                    physicsClientId=c,
                )
            ]
        else:
            assert world.inner_half_m is not None and world.wall_height_m is not None
            parts = self._build_container(world.inner_half_m, world.wall_height_m, world.yaw_rad)
        for part in parts:
            p.changeVisualShape(part, -1, rgbaColor=[*world.tint_rgb, 1.0], physicsClientId=c)
        if world.container_texture is not None:
            self._texture(parts[0], world.container_texture)

    def _build_container(self, half: list[float], wall: float, yaw: float) -> list[int]:
        """A floor slab and four walls (fixed bodies) with inner half-size ``half``; floor first."""
        p, c = self.p, self.client
        t = 0.01  # slab thickness
        hx, hy = float(half[0]), float(half[1])
        slabs = [
            ([hx + t, hy + t, t / 2], [0.0, 0.0, -t / 2]),
            ([t / 2, hy + t, wall / 2], [hx + t / 2, 0.0, wall / 2]),
            ([t / 2, hy + t, wall / 2], [-hx - t / 2, 0.0, wall / 2]),
            ([hx, t / 2, wall / 2], [0.0, hy + t / 2, wall / 2]),
            ([hx, t / 2, wall / 2], [0.0, -hy - t / 2, wall / 2]),
        ]
        cy, sy = np.cos(yaw), np.sin(yaw)
        quat = p.getQuaternionFromEuler([0, 0, yaw])
        bodies = []
        for extents, (x, y, z) in slabs:
            bodies.append(
                p.createMultiBody(
                    baseMass=0.0,
                    baseCollisionShapeIndex=p.createCollisionShape(
                        p.GEOM_BOX, halfExtents=extents, physicsClientId=c
                    ),
                    baseVisualShapeIndex=p.createVisualShape(
                        p.GEOM_BOX, halfExtents=extents, physicsClientId=c
                    ),
                    basePosition=[cy * x - sy * y, sy * x + cy * y, z],
                    baseOrientation=quat,
                    physicsClientId=c,
                )
            )
        return bodies

    def _texture(self, body: int, k: int) -> None:
        tex_id = self.p.loadTexture(self._tray_texture(k), physicsClientId=self.client)
        self.p.changeVisualShape(body, -1, textureUniqueId=tex_id, physicsClientId=self.client)

    def _tray_texture(self, k: int) -> str:
        """Path of bank texture ``k``, written on first use.

        pybullet caches textures by file name across resetSimulation, so a name must always
        hold the same pixels: content depends on ``k`` alone, and the bank bounds the cache.
        """
        path = os.path.join(self.tmpdir, f"tray_texture_{k:02d}.png")
        if not os.path.exists(path):
            tex = busy_texture(np.random.default_rng([0x7EC, k]), 128, 128)
            # Written under a private name, then renamed: workers sharing the folder never
            # see a half-written file.
            tmp = os.path.join(self.tmpdir, f"tray_texture_{k:02d}.{os.getpid()}.png")
            cv2.imwrite(tmp, np.rint(tex[:, :, ::-1] * 255).astype(np.uint8))
            os.replace(tmp, path)
        return path

    def _drop_objects(self, drops: list[Drop]) -> list[dict[str, Any]]:
        """Create the planned objects above the container without overlap; return their specs."""
        p, c = self.p, self.client
        specs: list[dict[str, Any]] = []
        top = 0.03  # height of the highest object so far: new ones start above it
        for drop in drops:
            design, (x, y), quat = drop.design, drop.xy, drop.orientation_xyzw
            col, vis = self._shapes(design)
            body = p.createMultiBody(
                baseMass=design["mass"],
                baseCollisionShapeIndex=col,
                baseVisualShapeIndex=vis,
                basePosition=[x, y, 1.0],
                baseOrientation=quat,
                physicsClientId=c,
            )
            # Lift the new object just above everything dropped so far: no interpenetration,
            # and a short fall keeps the settle fast.
            lo, hi = p.getAABB(body, physicsClientId=c)
            z = top + 0.005 - (lo[2] - 1.0)
            p.resetBasePositionAndOrientation(body, [x, y, z], quat, physicsClientId=c)
            top = z + (hi[2] - 1.0)
            p.changeDynamics(body, -1, lateralFriction=drop.friction, physicsClientId=c)
            specs.append(
                {
                    "body": body,
                    "object_id": design["object_id"],
                    "kind": design["kind"],
                    "material": design["material"],
                    "params": design["params"],
                    "item": drop.item,
                }
            )
        return specs

    def _shapes(self, design: dict[str, Any]) -> tuple[int, int]:
        """pybullet collision and visual shapes of one designed object."""
        p, c = self.p, self.client
        look = {
            "rgbaColor": design["rgba"],
            "specularColor": design["specular"],
            "physicsClientId": c,
        }
        kind, size = design["kind"], design["size"]
        if kind in ("box", "flat"):
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=size, physicsClientId=c)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=size, **look)
        elif kind in ("can", "bottle"):
            geom = p.GEOM_CYLINDER if kind == "can" else p.GEOM_CAPSULE
            radius, length = size
            col = p.createCollisionShape(geom, radius=radius, height=length, physicsClientId=c)
            vis = p.createVisualShape(geom, radius=radius, length=length, **look)
        else:  # meshes: random_urdfs, or a stock mesh scaled into a pouch or a ring
            mesh = {
                "pouch": "sphere_smooth.obj",
                "ring": os.path.join("torus", "torus_textured.obj"),
            }.get(kind, os.path.join("random_urdfs", f"{design['object_id']:03d}",
                                     f"{design['object_id']:03d}.obj"))  # fmt: skip
            path = os.path.join(self.data_path, mesh)
            col = p.createCollisionShape(
                p.GEOM_MESH, fileName=path, meshScale=size, physicsClientId=c
            )
            vis = p.createVisualShape(p.GEOM_MESH, fileName=path, meshScale=size, **look)
        return col, vis

    def _settle(self, bodies: list[int]) -> int:
        """Step until every object is nearly still (or MAX_SETTLE_STEPS); return steps taken."""
        p, c = self.p, self.client
        for step in range(1, MAX_SETTLE_STEPS + 1):
            p.stepSimulation(physicsClientId=c)
            if step % SETTLE_CHECK_EVERY == 0:
                still = True
                for b in bodies:
                    lin, ang = p.getBaseVelocity(b, physicsClientId=c)
                    if np.linalg.norm(lin) > SETTLE_LIN_VEL or np.linalg.norm(ang) > SETTLE_ANG_VEL:
                        still = False
                        break
                if still:
                    return step
        return MAX_SETTLE_STEPS

    # -- camera ---------------------------------------------------------------------------

    def _camera(
        self, cam: CameraPlan, height: int, width: int
    ) -> tuple[list[float], list[float], dict[str, float]]:
        """View and projection matrices and the intrinsics of the planned camera."""
        view = self.p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=cam.target,
            distance=cam.distance_m,
            yaw=cam.yaw_deg,
            # Tilt from vertical; exactly -90 degrees of pitch is degenerate.
            pitch=-90.0 + cam.tilt_deg,
            roll=cam.roll_deg,
            upAxisIndex=2,
        )
        proj = self.p.computeProjectionMatrixFOV(cam.fov_deg, width / height, NEAR_M, FAR_M)
        fy = height / (2.0 * np.tan(np.radians(cam.fov_deg) / 2.0))
        # Square pixels, principal point at the image centre in the pixel-centre convention
        # (pixel (0, 0) is centred at 0, 0): that is how pybullet's projection maps NDC to pixels.
        intr = {"fx": float(fy), "fy": float(fy), "cx": (width - 1) / 2.0, "cy": (height - 1) / 2.0}
        return view, proj, intr

    def _render(
        self,
        height: int,
        width: int,
        view: list[float],
        proj: list[float],
        light: dict[str, Any],
        segmentation: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        p = self.p
        flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, zbuf, seg = p.getCameraImage(
            width,
            height,
            view,
            proj,
            renderer=p.ER_TINY_RENDERER,
            flags=flags,
            physicsClientId=self.client,
            **light,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
        depth = linearize_depth(np.asarray(zbuf, np.float32).reshape(height, width), NEAR_M, FAR_M)
        segm = np.asarray(seg, np.int32).reshape(height, width) if segmentation else None
        return rgb, depth, segm

    # -- one scene ------------------------------------------------------------------------

    def render(
        self, rng: np.random.Generator, plan: ScenePlan, height: int, width: int
    ) -> SceneResult:
        """Build, settle and render ``plan``; ``rng``, the generator that drew it, then draws the
        image-space effects. Deterministic in its inputs."""
        p, c = self.p, self.client
        t0 = time.perf_counter()
        self._reset_world(plan.world)
        specs = self._drop_objects(plan.drops)
        t1 = time.perf_counter()
        steps = self._settle([s["body"] for s in specs])
        t2 = time.perf_counter()
        view, proj, intr = self._camera(plan.camera, height, width)
        light = plan.light
        rgb, depth, seg = self._render(height, width, view, proj, light, segmentation=True)
        assert seg is not None
        layers: list[ObjectLayer] = []
        objects: list[dict[str, Any]] = []
        points = backproject(depth, intr)
        for s in specs:
            mask = seg == s["body"]
            if int(mask.sum()) < MIN_VISIBLE_PX:
                continue  # fully or almost fully occluded, or outside the view
            layers.append(ObjectLayer(mask=mask, material=s["material"], params=s["params"]))
            position, orientation = p.getBasePositionAndOrientation(s["body"], physicsClientId=c)
            objects.append(
                {
                    "mask": mask,
                    "material": s["material"],
                    "kind": s["kind"],
                    "object_id": s["object_id"],
                    # Ground truth for 3D pick geometry: the pose in the world frame and the
                    # centroid of the visible surface (exact depth, camera frame, metres).
                    "pose": {"position": list(position), "orientation_xyzw": list(orientation)},
                    "visible_centroid_m": points[mask].mean(axis=0).tolist(),
                    "visible_normal": visible_normal(points[mask]),
                    **({} if s["item"] is None else {"catalogue_item": s["item"]}),
                }
            )
        behind_rgb = behind_depth = None
        transparent = [s["body"] for s in specs if s["material"] == "transparent"]
        if any(layer.material == "transparent" for layer in layers):
            # Second render with the transparent objects moved out of view: what shows through.
            for b in transparent:
                p.resetBasePositionAndOrientation(b, [0, 0, -50], [0, 0, 0, 1], physicsClientId=c)
            behind_rgb, behind_depth, _ = self._render(
                height, width, view, proj, light, segmentation=False
            )
        t3 = time.perf_counter()
        final_rgb, highlights = compose_rgb(rng, rgb, behind_rgb, layers, plan.exposure_gain)
        sensor_params = {
            "noise_k": rng.uniform(0.8e-3, 2.0e-3),  # sigma = k z^2: ~0.5-1.3 mm at 0.8 m
            "edge_jump_m": rng.uniform(0.008, 0.02),
            "edge_drop": rng.uniform(0.3, 0.8),
            "speckle": rng.uniform(0.0005, 0.004),
            "fx": intr["fx"],
        }
        depth_mm = sensor_depth(rng, depth, behind_depth, layers, highlights, sensor_params)
        t4 = time.perf_counter()
        return SceneResult(
            rgb=final_rgb,
            depth_mm=depth_mm,
            intrinsics=intr,
            camera_to_world=camera_to_world(view),
            objects=objects,
            timings={
                "build": t1 - t0,
                "settle": t2 - t1,
                "render": t3 - t2,
                "sensor": t4 - t3,
                "settle_steps": float(steps),
            },
        )


def backproject(depth_m: np.ndarray, intr: dict[str, float]) -> np.ndarray:
    """Depth along the optical axis [H, W] -> camera-frame points [H, W, 3] (OpenCV axes)."""
    h, w = depth_m.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    z = depth_m.astype(np.float32)
    x = (u - intr["cx"]) * z / intr["fx"]
    y = (v - intr["cy"]) * z / intr["fy"]
    return np.stack([x, y, z], axis=-1)


def visible_normal(surface: np.ndarray) -> list[float] | None:
    """The ground-truth surface normal at the visible centroid: the plane through the visible
    points (exact depth, camera frame) within ``GT_NORMAL_RADIUS_M`` of the visible point
    nearest the centroid, oriented toward the camera. Uses no randomness (the scene's draws
    and images are unchanged by it). None when fewer than 3 points lie there."""
    pts = surface.astype(np.float64)
    centroid = pts.mean(axis=0)
    anchor = pts[int(np.argmin(((pts - centroid) ** 2).sum(axis=1)))]
    near = pts[((pts - anchor) ** 2).sum(axis=1) <= GT_NORMAL_RADIUS_M**2]
    if len(near) < 3:
        return None
    normal, _, _ = fit_plane(near)
    return toward_camera(normal, anchor).tolist()


def camera_to_world(view: list[float]) -> list[list[float]]:
    """pybullet's view matrix (column-major, OpenGL camera axes) -> camera-to-world 4x4 in
    OpenCV camera axes (x right, y down, z forward), the frame ``backproject`` points are in."""
    world_to_gl = np.asarray(view, np.float64).reshape(4, 4).T
    gl_to_cv = np.diag([1.0, -1.0, -1.0, 1.0])  # flip y and z
    world_to_cv = gl_to_cv @ world_to_gl
    return np.linalg.inv(world_to_cv).round(9).tolist()


def _import_pybullet() -> Any:
    """Import pybullet without its "pybullet build time" banner on stderr (once per worker)."""
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stderr.flush()
    saved, devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)  # the banner goes straight to fd 2 from C, not via sys.stderr
        import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    return pybullet
