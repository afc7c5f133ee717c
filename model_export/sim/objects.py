"""What one object of a scene is: kind, size, mass, material and look.

Drawn from the scene's generator without pybullet calls, so a cluster of identical items reuses
one design and ``scene.py`` only turns designs into bodies.
"""

from __future__ import annotations

import colorsys
from typing import Any

import numpy as np

from model_export.sim.domain import KIND_OBJECT_ID, Domain
from model_export.sim.pools import MATERIAL_PROBS, MATERIALS, pool_for_split

BASE_MESH_SCALE = 0.015  # the scale random_urdfs/*.urdf use for their meshes (~9 cm objects)


def random_colour(
    rng: np.random.Generator,
    sat: tuple[float, float] = (0.3, 1.0),
    val: tuple[float, float] = (0.35, 1.0),
) -> list[float]:
    h, s, v = rng.random(), rng.uniform(*sat), rng.uniform(*val)
    return [float(x) for x in colorsys.hsv_to_rgb(h, s, v)]


def random_quaternion(rng: np.random.Generator) -> list[float]:
    q = rng.standard_normal(4)
    return (q / np.linalg.norm(q)).tolist()


def design_object(rng: np.random.Generator, split: str, domain: Domain) -> dict[str, Any]:
    """Kind, size, mass, material and look of one object (no pybullet calls: clusters reuse it).

    Sizes are in metres (half extents for boxes, radius and length for cylinders, mesh scale
    otherwise); the domain's object scale stretches every kind alike.
    """
    mats = list(MATERIAL_PROBS)
    probs = np.array([MATERIAL_PROBS[m] for m in mats])
    material = mats[int(rng.choice(len(mats), p=probs / probs.sum()))]
    kinds = list(domain.kinds)
    kind_probs = np.array([domain.kinds[k] for k in kinds])
    kind = kinds[int(rng.choice(len(kinds), p=kind_probs / kind_probs.sum()))]
    scale = rng.uniform(*domain.object_scale)
    if material == "thin" and kind != "mesh":
        kind = "flat"  # envelopes, cards, flat-packed items
    if kind == "box" and material == "plain" and rng.random() < 0.5:
        material = "textured"  # printed cartons
    object_id = KIND_OBJECT_ID.get(kind, -1)
    if kind == "mesh":
        pool = pool_for_split(split)
        object_id = int(pool[int(rng.integers(0, len(pool)))])
        size = BASE_MESH_SCALE * scale * rng.uniform(0.85, 1.15, 3)
        if material == "thin":
            size[int(rng.integers(0, 3))] *= rng.uniform(0.08, 0.2)
        volume = 6e-4 * float(np.prod(size / BASE_MESH_SCALE))
    elif kind == "box":
        size = 0.5 * scale * rng.uniform(0.03, 0.1, 3)
        volume = 8 * float(np.prod(size))
    elif kind == "flat":
        size = 0.5 * scale * np.array([rng.uniform(0.05, 0.14), rng.uniform(0.04, 0.1), 0.0])
        size[2] = rng.uniform(0.0015, 0.005)
        volume = 8 * float(np.prod(size))
    elif kind in ("can", "bottle"):
        radius = scale * rng.uniform(0.018, 0.04)
        length = scale * rng.uniform(0.05, 0.13 if kind == "can" else 0.16)
        size = np.array([radius, length])
        volume = np.pi * radius**2 * length
    elif kind == "pouch":  # a soft bag: a flattened ellipsoid (the stock sphere has radius 1)
        size = scale * np.array([rng.uniform(0.03, 0.06), rng.uniform(0.025, 0.05), 0.0])
        size[2] = scale * rng.uniform(0.008, 0.02)
        volume = 4.2 * float(np.prod(size))
    else:  # ring: tape rolls and the like (the stock torus is 1.5 across, 0.5 thick)
        size = np.full(3, scale * rng.uniform(0.03, 0.05))
        size[1] *= rng.uniform(0.8, 2.0)
        volume = 0.8 * float(np.prod(size))
    rgba, specular, params = appearance(rng, material)
    return {
        "kind": kind,
        "object_id": object_id,
        "material": material,
        "size": [float(v) for v in size],
        "mass": float(np.clip(400.0 * volume, 0.02, 1.0)),
        "rgba": rgba,
        "specular": specular,
        "params": params,
    }


def appearance(
    rng: np.random.Generator, material: str
) -> tuple[list[float], list[float], dict[str, float]]:
    """Render colour, specular colour and image-space parameters for one object."""
    assert material in MATERIALS
    params: dict[str, float] = {}
    specular = [0.1, 0.1, 0.1]
    if material == "dark":
        rgb = random_colour(rng, sat=(0.0, 1.0), val=(0.0, 0.07))
    elif material == "transparent":
        rgb = random_colour(rng, sat=(0.0, 0.3), val=(0.7, 1.0))
        params = {
            "alpha": rng.uniform(0.1, 0.3),
            "highlight": rng.uniform(0.3, 0.9),
            "hole_frac": rng.uniform(0.2, 0.6),
            "see_through_frac": rng.uniform(0.5, 0.95),
        }
    elif material == "specular":
        rgb = random_colour(rng, sat=(0.0, 0.15), val=(0.55, 0.9))
        specular = [1.0, 1.0, 1.0]
        params = {
            "highlight": rng.uniform(0.8, 1.6),
            "hole_frac": rng.uniform(0.1, 0.4),
            "wrong_frac": rng.uniform(0.05, 0.25),
            "wrong_offset_m": rng.uniform(0.01, 0.05),
        }
    else:  # plain, textured (pattern applied in image space), thin (shape, not colour)
        rgb = random_colour(rng)
    return [*rgb, 1.0], specular, params
