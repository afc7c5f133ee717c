"""What one scene is before pybullet builds it: world, objects, camera and light, as numbers.

A split's scene draws its whole plan from its own generator, in the order the generator has
always drawn it (so every split's scenes stay byte-identical); a cell (``cell.py``) fixes most of
a plan once and lets each scene draw only the rest. No pybullet here: plans are cheap to test.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from typing import Any

import numpy as np

from model_export.sim.domain import Domain
from model_export.sim.objects import design_object, random_colour, random_quaternion
from model_export.sim.pools import SPLIT_CODE, domain_for_split

TEXTURE_BANK = 32  # distinct busy textures per domain (tinted per scene, so the look varies more)
TRAY_HALF_INNER = 0.17  # objects are dropped over +-this (m) around the stock tray's centre
CONTAINER_YAW_RAD = 0.3  # containers turn by up to this either way (~17 degrees)
TARGET_JITTER_M = 0.03  # the camera looks at the container centre +- this, per axis


@dataclass(frozen=True)
class WorldPlan:
    """The ground and the container: kind, proportions, pose and looks."""

    floor_rgb: list[float]
    floor_texture: int | None  # index into the busy-texture bank; None: plain
    container: str  # a CONTAINER_KINDS entry
    tint_rgb: list[float]
    yaw_rad: float
    inner_half_m: list[float] | None  # built containers only, per axis
    wall_height_m: float | None  # built containers only
    container_texture: int | None

    @property
    def drop_half_m(self) -> float:
        """Objects are dropped over +-this (m) around the container centre."""
        if self.inner_half_m is None:
            return TRAY_HALF_INNER
        return float(min(self.inner_half_m)) - 0.03


@dataclass(frozen=True)
class Drop:
    """One object: its design and where and how it is dropped."""

    design: dict[str, Any]  # objects.design_object's fields
    xy: list[float]
    orientation_xyzw: list[float]
    friction: float
    item: int | None = None  # the cell catalogue's item number; None outside cells


@dataclass(frozen=True)
class CameraPlan:
    """The camera pose around the container centre and its lens."""

    target: list[float]  # world point on the optical axis
    distance_m: float
    yaw_deg: float
    tilt_deg: float  # optical axis from vertical
    roll_deg: float  # signed
    fov_deg: float  # vertical


@dataclass(frozen=True)
class ScenePlan:
    """Everything pybullet needs to build, light and frame one scene."""

    world: WorldPlan
    drops: list[Drop]
    camera: CameraPlan
    light: dict[str, Any]  # getCameraImage's light arguments
    exposure_gain: tuple[float, float]  # the image gain is drawn from this (a point in a cell)


def draw_texture(rng: np.random.Generator, domain: Domain) -> int:
    """A busy texture's bank index; the shifted domain has its own half: patterns never trained."""
    offset = 0 if domain.name == "seen" else TEXTURE_BANK
    return offset + int(rng.integers(0, TEXTURE_BANK))


def draw_world(rng: np.random.Generator, domain: Domain) -> WorldPlan:
    """Ground, container and their looks from ``domain``'s ranges."""
    floor = random_colour(rng, sat=(0.0, 0.4), val=(0.2, 0.8))
    floor_texture = draw_texture(rng, domain) if rng.random() < domain.floor_textured else None
    kinds = list(domain.containers)
    probs = np.array([domain.containers[k] for k in kinds])
    kind = kinds[int(rng.choice(len(kinds), p=probs / probs.sum()))]
    hue = rng.uniform(*domain.container_hue)
    tint = [
        float(v) for v in colorsys.hsv_to_rgb(hue, rng.uniform(0.0, 0.7), rng.uniform(0.45, 1.0))
    ]
    yaw = rng.uniform(-CONTAINER_YAW_RAD, CONTAINER_YAW_RAD)
    half: list[float] | None = None
    wall: float | None = None
    if kind != "traybox":
        half = [float(v) for v in rng.uniform(*domain.container_half_m, 2)]
        wall = float(rng.uniform(*domain.wall_height_m[kind]))
    # A busy container floor makes RGB alone harder; the tray mesh and boxes have UVs.
    container_texture = (
        draw_texture(rng, domain) if rng.random() < domain.container_textured else None
    )
    return WorldPlan(floor, floor_texture, kind, tint, float(yaw), half, wall, container_texture)


def draw_designs(rng: np.random.Generator, split: str, domain: Domain) -> list[dict[str, Any]]:
    """The objects of one scene of ``split``.

    With ``domain.cluster_prob`` a run of 3-8 of them are identical items (same shape, size and
    look), as a bin of one product holds.
    """
    lo_n, hi_n = domain.objects_per_scene
    n = int(rng.integers(lo_n, hi_n + 1))
    designs = [design_object(rng, split, domain) for _ in range(n)]
    if n >= 4 and rng.random() < domain.cluster_prob:
        first = int(rng.integers(0, n - 2))
        for i in range(first + 1, min(n, first + int(rng.integers(3, 9)))):
            designs[i] = designs[first]
    return designs


def draw_drops(
    rng: np.random.Generator,
    designs: list[dict[str, Any]],
    drop_half_m: float,
    items: list[int] | None = None,
) -> list[Drop]:
    """Where each design is dropped (over +-``drop_half_m``), turned how, with what friction."""
    drops = []
    for k, design in enumerate(designs):
        xy = [float(v) for v in rng.uniform(-drop_half_m, drop_half_m, 2)]
        quat = random_quaternion(rng)
        friction = float(rng.uniform(0.4, 1.0))
        drops.append(Drop(design, xy, quat, friction, None if items is None else items[k]))
    return drops


def draw_target(rng: np.random.Generator) -> list[float]:
    """The point the camera looks at: the container centre, a little off."""
    return [rng.uniform(-TARGET_JITTER_M, TARGET_JITTER_M),
            rng.uniform(-TARGET_JITTER_M, TARGET_JITTER_M), 0.02]  # fmt: skip


def draw_camera(rng: np.random.Generator, domain: Domain) -> CameraPlan:
    """Camera pose and lens from ``domain``'s ranges, any yaw."""
    target = draw_target(rng)
    roll = float(rng.uniform(*domain.camera_roll_deg) * rng.choice([-1.0, 1.0]))
    distance = rng.uniform(*domain.camera_distance_m)
    yaw = rng.uniform(0.0, 360.0)
    tilt = rng.uniform(*domain.camera_tilt_deg)
    fov = rng.uniform(*domain.fov_deg)
    return CameraPlan(target, distance, yaw, tilt, roll, fov)


def draw_light(rng: np.random.Generator, domain: Domain) -> dict[str, Any]:
    """Light direction (elevation from ``domain``, any azimuth), colour cast and coefficients."""
    elevation = np.radians(rng.uniform(*domain.light_elevation_deg))
    azimuth = rng.uniform(0.0, 2.0 * np.pi)
    colour = rng.uniform(0.9, 1.0, 3)
    colour[int(rng.integers(0, 3))] -= rng.uniform(*domain.light_colour_drop)
    ambient = rng.uniform(*domain.light_ambient)
    return {
        "lightDirection": [
            float(np.cos(elevation) * np.cos(azimuth)),
            float(np.cos(elevation) * np.sin(azimuth)),
            float(np.sin(elevation)),
        ],
        "lightColor": colour.tolist(),
        "lightDistance": 2.0,
        "lightAmbientCoeff": ambient,
        "lightDiffuseCoeff": rng.uniform(0.35, 0.65),
        "lightSpecularCoeff": rng.uniform(0.1, 0.5),
        "shadow": int(rng.random() < 0.5),
    }


def plan_scene(rng: np.random.Generator, split: str, domain: Domain) -> ScenePlan:
    """A whole scene of ``split`` from ``domain``'s ranges."""
    world = draw_world(rng, domain)
    drops = draw_drops(rng, draw_designs(rng, split, domain), world.drop_half_m)
    camera = draw_camera(rng, domain)
    return ScenePlan(world, drops, camera, draw_light(rng, domain), domain.exposure_gain)


def split_scene(seed: int, split: str, index: int) -> tuple[np.random.Generator, ScenePlan]:
    """Scene ``index`` of ``split``: its plan, and the generator that drew it (the image-space
    effects draw on from there)."""
    rng = np.random.default_rng([int(seed), SPLIT_CODE[split], int(index)])
    return rng, plan_scene(rng, split, domain_for_split(split))
