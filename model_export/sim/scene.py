"""Drop, settle and render one bin scene in a pybullet client (DIRECT mode, TinyRenderer).

Everything random about a scene is drawn from one ``numpy.random.Generator`` seeded from
``(seed, split, index)``, and the physics world is reset before each scene, so a scene is the same
whichever worker renders it and whatever it rendered before.
"""

from __future__ import annotations

import colorsys
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from model_export.sim.pools import MATERIAL_PROBS, MATERIALS, SPLIT_CODE, pool_for_split
from model_export.sim.sensor import (
    ObjectLayer,
    busy_texture,
    compose_rgb,
    linearize_depth,
    sensor_depth,
)

NEAR_M, FAR_M = 0.05, 3.0
MIN_VISIBLE_PX = 50  # objects with fewer visible pixels are not annotated
TIMESTEP_S = 1.0 / 120.0
MAX_SETTLE_STEPS = 240  # 2 s of simulated time at most
SETTLE_CHECK_EVERY = 15
SETTLE_LIN_VEL = 0.03  # m/s: below this for every object the pile is considered settled
SETTLE_ANG_VEL = 0.5  # rad/s
BASE_MESH_SCALE = 0.015  # the scale random_urdfs/*.urdf use for their meshes (~9 cm objects)
TEXTURE_BANK = 32  # distinct busy tray textures (tinted per scene, so the look varies more)
TRAY_HALF_INNER = 0.17  # objects are dropped over +-this (m) around the tray centre


def scene_rng(seed: int, split: str, index: int) -> np.random.Generator:
    """The generator every random choice of one scene comes from."""
    return np.random.default_rng([int(seed), SPLIT_CODE[split], int(index)])


@dataclass
class SceneResult:
    """One rendered scene: images, annotations (without ids) and where the time went."""

    rgb: np.ndarray  # uint8[H, W, 3], RGB order
    depth_mm: np.ndarray  # uint16[H, W], 0 = invalid
    intrinsics: dict[str, float]
    objects: list[dict[str, Any]]  # mask (bool[H, W]), material, object_id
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

    def _reset_world(self, rng: np.random.Generator) -> None:
        p, c = self.p, self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(TIMESTEP_S, physicsClientId=c)
        # Fewer solver iterations than the default 50: a settling pile does not need precision.
        p.setPhysicsEngineParameter(numSolverIterations=10, physicsClientId=c)
        plane = p.loadURDF(
            os.path.join(self.data_path, "plane.urdf"), [0, 0, -0.001], physicsClientId=c
        )
        floor = _random_colour(rng, sat=(0.0, 0.4), val=(0.2, 0.8))
        p.changeVisualShape(plane, -1, rgbaColor=[*floor, 1.0], physicsClientId=c)
        tray = p.loadURDF(
            os.path.join(self.data_path, "tray", "traybox.urdf"),
            [0, 0, 0],
            p.getQuaternionFromEuler([0, 0, rng.uniform(-0.3, 0.3)]),
            useFixedBase=True,
            physicsClientId=c,
        )
        tint = _random_colour(rng, sat=(0.0, 0.6), val=(0.5, 1.0))
        p.changeVisualShape(tray, -1, rgbaColor=[*tint, 1.0], physicsClientId=c)
        if rng.random() < 0.4:
            # A busy tray texture makes RGB alone harder; the tray mesh has UVs, objects don't.
            tex_id = p.loadTexture(
                self._tray_texture(int(rng.integers(0, TEXTURE_BANK))), physicsClientId=c
            )
            p.changeVisualShape(tray, -1, textureUniqueId=tex_id, physicsClientId=c)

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

    def _drop_objects(self, rng: np.random.Generator, split: str) -> list[dict[str, Any]]:
        """Create 3-20 objects above the tray without initial overlap; return their specs."""
        p, c = self.p, self.client
        pool = pool_for_split(split)
        n = int(rng.integers(3, 21))
        mats = list(MATERIAL_PROBS)
        probs = np.array([MATERIAL_PROBS[m] for m in mats])
        specs: list[dict[str, Any]] = []
        top = 0.03  # height of the highest object so far: new ones start above it
        for _ in range(n):
            object_id = int(pool[int(rng.integers(0, len(pool)))])
            material = mats[int(rng.choice(len(mats), p=probs / probs.sum()))]
            scale = BASE_MESH_SCALE * rng.uniform(0.7, 1.4) * rng.uniform(0.85, 1.15, 3)
            if material == "thin":
                scale[int(rng.integers(0, 3))] *= rng.uniform(0.08, 0.2)
            rgba, specular, params = _appearance(rng, material)
            mesh = os.path.join(
                self.data_path, "random_urdfs", f"{object_id:03d}", f"{object_id:03d}.obj"
            )
            col = p.createCollisionShape(
                p.GEOM_MESH, fileName=mesh, meshScale=scale.tolist(), physicsClientId=c
            )
            vis = p.createVisualShape(
                p.GEOM_MESH,
                fileName=mesh,
                meshScale=scale.tolist(),
                rgbaColor=rgba,
                specularColor=specular,
                physicsClientId=c,
            )
            xy = rng.uniform(-TRAY_HALF_INNER, TRAY_HALF_INNER, 2)
            quat = _random_quaternion(rng)
            body = p.createMultiBody(
                baseMass=0.05 + 0.1 * float(np.prod(scale / BASE_MESH_SCALE)),
                baseCollisionShapeIndex=col,
                baseVisualShapeIndex=vis,
                basePosition=[xy[0], xy[1], 1.0],
                baseOrientation=quat,
                physicsClientId=c,
            )
            # Lift the new object just above everything dropped so far: no interpenetration,
            # and a short fall keeps the settle fast.
            lo, hi = p.getAABB(body, physicsClientId=c)
            z = top + 0.005 - (lo[2] - 1.0)
            p.resetBasePositionAndOrientation(body, [xy[0], xy[1], z], quat, physicsClientId=c)
            top = z + (hi[2] - 1.0)
            p.changeDynamics(body, -1, lateralFriction=rng.uniform(0.4, 1.0), physicsClientId=c)
            specs.append(
                {"body": body, "object_id": object_id, "material": material, "params": params}
            )
        return specs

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
        self, rng: np.random.Generator, height: int, width: int
    ) -> tuple[list[float], list[float], dict[str, float], dict[str, Any]]:
        p = self.p
        target = [rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), 0.02]
        view = p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=target,
            distance=rng.uniform(0.62, 0.85),
            yaw=rng.uniform(0.0, 360.0),
            pitch=-90.0 + rng.uniform(1.0, 12.0),  # roughly top-down; exactly -90 is degenerate
            roll=0.0,
            upAxisIndex=2,
        )
        fov_v = rng.uniform(40.0, 50.0)
        proj = p.computeProjectionMatrixFOV(fov_v, width / height, NEAR_M, FAR_M)
        fy = height / (2.0 * np.tan(np.radians(fov_v) / 2.0))
        # Square pixels, principal point at the image centre in the pixel-centre convention
        # (pixel (0, 0) is centred at 0, 0): that is how pybullet's projection maps NDC to pixels.
        intr = {"fx": float(fy), "fy": float(fy), "cx": (width - 1) / 2.0, "cy": (height - 1) / 2.0}
        light_dir = [rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(1.0, 3.0)]
        light = {
            "lightDirection": light_dir,
            "lightColor": rng.uniform(0.8, 1.0, 3).tolist(),
            "lightDistance": 2.0,
            "lightAmbientCoeff": rng.uniform(0.35, 0.65),
            "lightDiffuseCoeff": rng.uniform(0.35, 0.65),
            "lightSpecularCoeff": rng.uniform(0.1, 0.5),
            "shadow": int(rng.random() < 0.5),
        }
        return view, proj, intr, light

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

    def render_scene(
        self, seed: int, split: str, index: int, height: int, width: int
    ) -> SceneResult:
        """Build, settle and render scene ``index`` of ``split``; deterministic in its inputs."""
        p, c = self.p, self.client
        rng = scene_rng(seed, split, index)
        t0 = time.perf_counter()
        self._reset_world(rng)
        specs = self._drop_objects(rng, split)
        t1 = time.perf_counter()
        steps = self._settle([s["body"] for s in specs])
        t2 = time.perf_counter()
        view, proj, intr, light = self._camera(rng, height, width)
        rgb, depth, seg = self._render(height, width, view, proj, light, segmentation=True)
        assert seg is not None
        layers: list[ObjectLayer] = []
        objects: list[dict[str, Any]] = []
        for s in specs:
            mask = seg == s["body"]
            if int(mask.sum()) < MIN_VISIBLE_PX:
                continue  # fully or almost fully occluded, or outside the view
            layers.append(ObjectLayer(mask=mask, material=s["material"], params=s["params"]))
            objects.append({"mask": mask, "material": s["material"], "object_id": s["object_id"]})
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
        final_rgb, highlights = compose_rgb(rng, rgb, behind_rgb, layers)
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
            objects=objects,
            timings={
                "build": t1 - t0,
                "settle": t2 - t1,
                "render": t3 - t2,
                "sensor": t4 - t3,
                "settle_steps": float(steps),
            },
        )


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


def _random_colour(
    rng: np.random.Generator,
    sat: tuple[float, float] = (0.3, 1.0),
    val: tuple[float, float] = (0.35, 1.0),
) -> list[float]:
    h, s, v = rng.random(), rng.uniform(*sat), rng.uniform(*val)
    return [float(x) for x in colorsys.hsv_to_rgb(h, s, v)]


def _random_quaternion(rng: np.random.Generator) -> list[float]:
    q = rng.standard_normal(4)
    return (q / np.linalg.norm(q)).tolist()


def _appearance(
    rng: np.random.Generator, material: str
) -> tuple[list[float], list[float], dict[str, float]]:
    """Render colour, specular colour and image-space parameters for one object."""
    assert material in MATERIALS
    params: dict[str, float] = {}
    specular = [0.1, 0.1, 0.1]
    if material == "dark":
        rgb = _random_colour(rng, sat=(0.0, 1.0), val=(0.0, 0.07))
    elif material == "transparent":
        rgb = _random_colour(rng, sat=(0.0, 0.3), val=(0.7, 1.0))
        params = {
            "alpha": rng.uniform(0.1, 0.3),
            "highlight": rng.uniform(0.3, 0.9),
            "hole_frac": rng.uniform(0.2, 0.6),
            "see_through_frac": rng.uniform(0.5, 0.95),
        }
    elif material == "specular":
        rgb = _random_colour(rng, sat=(0.0, 0.15), val=(0.55, 0.9))
        specular = [1.0, 1.0, 1.0]
        params = {
            "highlight": rng.uniform(0.8, 1.6),
            "hole_frac": rng.uniform(0.1, 0.4),
            "wrong_frac": rng.uniform(0.05, 0.25),
            "wrong_offset_m": rng.uniform(0.01, 0.05),
        }
    else:  # plain, textured (pattern applied in image space), thin (shape, not colour)
        rgb = _random_colour(rng)
    return [*rgb, 1.0], specular, params
