"""A simulated cell: one camera mount, one container, its light and its own product catalogue.

A real installation fixes most of what a split's scenes vary: the camera hangs on one mount,
the bin is one kind of tote, the lamps do not move, the exposure is set once and the bin holds
the site's own products. ``draw_cell`` draws all that once, from the shifted domain, seeded
only by ``(seed, CELL_CODE, cell id)``; each of the cell's scenes then draws, from its own
generator, which catalogue items lie in the bin and how many, how they fall, and a small jitter
of the mount and the tote (re-seated totes, play in the mount). The jitter is kept inside the
domain's ranges: a cell's scenes lie in the shifted domain.

The split (val-novel or test-novel) names the object pool the catalogue's meshes come from;
the cell id alone names the mount, tote and light, so one id in both splits is one cell
holding other products.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from model_export.sim.domain import Domain
from model_export.sim.objects import design_object
from model_export.sim.plan import (
    CONTAINER_YAW_RAD,
    CameraPlan,
    ScenePlan,
    WorldPlan,
    draw_drops,
    draw_light,
    draw_target,
    draw_world,
)
from model_export.sim.pools import SPLIT_CODE, domain_for_split

CELL_CODE = 0xCE11  # mixed into a cell's seeds; no split code is this large
CELL_SPLITS: tuple[str, ...] = ("val-novel", "test-novel")  # the shifted domain's splits
CATALOGUE_SIZE = (4, 16)  # inclusive: product designs in one cell's catalogue
PRODUCTS_PER_SCENE = (1, 4)  # inclusive: distinct catalogue items in one bin
# Per-scene jitter (either way) around the cell's fixed mount and tote.
JITTER: dict[str, float] = {
    "distance_m": 0.01,
    "tilt_deg": 0.5,
    "roll_deg": 0.5,
    "yaw_deg": 2.0,
    "fov_deg": 0.2,  # refocus, calibration spread
    "container_yaw_rad": 0.05,  # ~3 degrees: a tote re-seated by hand
}


@dataclass(frozen=True)
class Mount:
    """A cell's camera: pose around the container centre and lens (the centre of its jitter)."""

    distance_m: float
    tilt_deg: float
    roll_deg: float  # signed
    yaw_deg: float
    fov_deg: float


@dataclass(frozen=True)
class Cell:
    """What a cell integrator fixes; scenes draw the rest (``scene``)."""

    id: int
    seed: int
    split: str  # whose object pool the catalogue's meshes come from
    mount: Mount
    world: WorldPlan  # ground, container kind, size and looks; its yaw is jittered per scene
    light: dict[str, Any]  # getCameraImage's light arguments
    exposure_gain: float
    catalogue: tuple[dict[str, Any], ...]  # objects.design_object's fields, one per product

    @property
    def domain(self) -> Domain:
        return domain_for_split(self.split)

    def scene(self, index: int) -> tuple[np.random.Generator, ScenePlan]:
        """Scene ``index`` of this cell: its plan, and the generator that drew it (the
        image-space effects draw on from there)."""
        rng = np.random.default_rng(
            [self.seed, CELL_CODE, self.id, SPLIT_CODE[self.split], int(index)]
        )
        lo_n, hi_n = self.domain.objects_per_scene
        n = int(rng.integers(lo_n, hi_n + 1))
        k = int(rng.integers(PRODUCTS_PER_SCENE[0],
                             min(PRODUCTS_PER_SCENE[1], len(self.catalogue)) + 1))  # fmt: skip
        products = rng.choice(len(self.catalogue), size=k, replace=False)
        items = [int(v) for v in rng.choice(products, size=n)]
        world = replace(self.world, yaw_rad=self.world.yaw_rad + _jitter(rng, "container_yaw_rad"))
        drops = draw_drops(rng, [self.catalogue[i] for i in items], world.drop_half_m, items)
        m = self.mount
        camera = CameraPlan(
            target=draw_target(rng),
            distance_m=m.distance_m + _jitter(rng, "distance_m"),
            yaw_deg=m.yaw_deg + _jitter(rng, "yaw_deg"),
            tilt_deg=m.tilt_deg + _jitter(rng, "tilt_deg"),
            roll_deg=m.roll_deg + _jitter(rng, "roll_deg"),
            fov_deg=m.fov_deg + _jitter(rng, "fov_deg"),
        )
        gain = (self.exposure_gain, self.exposure_gain)
        return rng, ScenePlan(world, drops, camera, self.light, gain)

    def record(self) -> dict[str, Any]:
        """The cell's fixed parameters, JSON-ready (``info.cell`` of its dataset)."""
        w, light = self.world, self.light
        return _rounded(
            {
                "id": self.id,
                "mount": asdict(self.mount),
                "mount_jitter": JITTER,
                "container": {
                    "kind": w.container,
                    "inner_half_m": w.inner_half_m,
                    "wall_height_m": w.wall_height_m,
                    "yaw_deg": float(np.degrees(w.yaw_rad)),
                    "tint_rgb": w.tint_rgb,
                    "texture": w.container_texture,
                },
                "ground": {"rgb": w.floor_rgb, "texture": w.floor_texture},
                "light": {
                    "direction": light["lightDirection"],
                    "colour": light["lightColor"],
                    "ambient": light["lightAmbientCoeff"],
                    "diffuse": light["lightDiffuseCoeff"],
                    "specular": light["lightSpecularCoeff"],
                    "shadow": bool(light["shadow"]),
                },
                "exposure_gain": self.exposure_gain,
                "products_per_scene": list(PRODUCTS_PER_SCENE),
                "catalogue": [{"item": i, **d} for i, d in enumerate(self.catalogue)],
            }
        )


def draw_cell(seed: int, split: str, cell_id: int) -> Cell:
    """Cell ``cell_id``: mount, container, light, exposure and catalogue drawn once from
    ``default_rng([seed, CELL_CODE, cell_id])`` within ``split``'s (shifted) domain.

    Raises ValueError for a split outside CELL_SPLITS or a negative id.
    """
    if split not in CELL_SPLITS:
        raise ValueError(
            f"a cell is drawn from the shifted domain: use --split {' or '.join(CELL_SPLITS)} "
            f"(the split picks the object pool of its catalogue), not {split!r}"
        )
    if cell_id < 0:
        raise ValueError(f"--cell must be 0 or more, not {cell_id}")
    domain = domain_for_split(split)
    rng = np.random.default_rng([int(seed), CELL_CODE, int(cell_id)])
    roll = _inside(rng, domain.camera_roll_deg, "roll_deg") * float(rng.choice([-1.0, 1.0]))
    mount = Mount(
        distance_m=_inside(rng, domain.camera_distance_m, "distance_m"),
        tilt_deg=_inside(rng, domain.camera_tilt_deg, "tilt_deg"),
        roll_deg=roll,
        yaw_deg=float(rng.uniform(0.0, 360.0)),
        fov_deg=_inside(rng, domain.fov_deg, "fov_deg"),
    )
    world = draw_world(rng, domain)
    yaw_range = (-CONTAINER_YAW_RAD, CONTAINER_YAW_RAD)
    world = replace(world, yaw_rad=_inside(rng, yaw_range, "container_yaw_rad"))
    light = draw_light(rng, domain)
    gain = float(rng.uniform(*domain.exposure_gain))
    n = int(rng.integers(CATALOGUE_SIZE[0], CATALOGUE_SIZE[1] + 1))
    catalogue = tuple(_product(rng, design_object(rng, split, domain)) for _ in range(n))
    return Cell(int(cell_id), int(seed), split, mount, world, light, gain, catalogue)


def _product(rng: np.random.Generator, design: dict[str, Any]) -> dict[str, Any]:
    """A catalogue product: ``design``, a textured one with its own print in every scene."""
    if design["material"] != "textured":
        return design
    return {**design, "params": {**design["params"], "print_seed": int(rng.integers(2**31))}}


def _inside(rng: np.random.Generator, bounds: tuple[float, float], jitter: str) -> float:
    """A fixed value whose per-scene jitter cannot leave ``bounds``."""
    j = JITTER[jitter]
    return float(rng.uniform(bounds[0] + j, bounds[1] - j))


def _jitter(rng: np.random.Generator, name: str) -> float:
    return float(rng.uniform(-JITTER[name], JITTER[name]))


def _rounded(obj: Any) -> Any:
    """Floats to 6 digits, recursively: the record is for people and diffs, not for rebuilding."""
    if isinstance(obj, float):
        return round(obj, 6)
    if isinstance(obj, dict):
        return {k: _rounded(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_rounded(v) for v in obj]
    return obj
