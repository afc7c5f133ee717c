"""What a scene may vary: the camera, the container, the light and the objects of one domain.

A real installation differs from the next in camera mount (height, tilt, roll, lens), in the
container (shallow trays, deep totes, their colours), in the light and in what the bin holds.
The ``seen`` domain covers the ranges training draws from; the ``shifted`` domain lies outside
them on every axis a cell integrator changes (a higher and more tilted camera with a wider lens,
containers of other hues and proportions, coloured and dimmer light, other object kinds and
scales), so ``test-novel`` measures a real shift rather than other meshes of the same look.
"""

from __future__ import annotations

from dataclasses import dataclass

Range = tuple[float, float]

# Procedural object kinds besides the random_urdfs meshes ("mesh"). Each becomes a pybullet
# primitive or a scaled stock mesh in scene.py; "flat" items are what the "thin" material is.
OBJECT_KINDS: tuple[str, ...] = ("mesh", "box", "can", "pouch", "flat", "bottle", "ring")
# Annotation ``object_id`` of a procedural kind (random_urdfs ids are 0-999).
KIND_OBJECT_ID: dict[str, int] = {"box": 1000, "can": 1001, "pouch": 1002, "flat": 1003,
                                  "bottle": 1004, "ring": 1005}  # fmt: skip
# Containers: the stock pybullet tray, or one built from five slabs with drawn proportions.
CONTAINER_KINDS: tuple[str, ...] = ("traybox", "tray", "tote")


@dataclass(frozen=True)
class Domain:
    """Ranges every scene of a split draws from (uniform unless a field says otherwise)."""

    name: str
    camera_distance_m: Range  # optical centre to the container centre
    camera_tilt_deg: Range  # optical axis from vertical
    camera_roll_deg: Range  # magnitude; the sign is drawn
    fov_deg: Range  # vertical field of view
    containers: dict[str, float]  # kind -> probability
    container_half_m: Range  # inner half-size of a built container, per axis
    wall_height_m: dict[str, Range]  # built container kind -> wall height
    container_hue: Range  # hue band of containers (HSV, 0-1)
    container_textured: float  # probability of a busy texture on the container floor
    floor_textured: float  # probability of a busy texture on the ground around it
    light_elevation_deg: Range
    light_colour_drop: Range  # one colour channel of the light lowered by this much
    light_ambient: Range
    exposure_gain: Range  # image-space gain after rendering
    objects_per_scene: tuple[int, int]  # inclusive
    object_scale: Range  # uniform scale of a random_urdfs mesh
    kinds: dict[str, float]  # object kind -> probability
    cluster_prob: float  # probability that a scene holds a cluster of identical items


SEEN = Domain(
    name="seen",
    camera_distance_m=(0.55, 1.0),
    camera_tilt_deg=(0.5, 18.0),
    camera_roll_deg=(0.0, 8.0),
    fov_deg=(38.0, 52.0),
    containers={"traybox": 0.3, "tray": 0.3, "tote": 0.4},
    container_half_m=(0.14, 0.22),
    wall_height_m={"tray": (0.03, 0.07), "tote": (0.12, 0.2)},
    container_hue=(0.0, 0.55),
    container_textured=0.35,
    floor_textured=0.25,
    light_elevation_deg=(45.0, 85.0),
    light_colour_drop=(0.0, 0.2),
    light_ambient=(0.35, 0.65),
    exposure_gain=(0.85, 1.15),
    objects_per_scene=(3, 20),
    object_scale=(0.7, 1.4),
    kinds={"mesh": 0.5, "box": 0.2, "can": 0.15, "pouch": 0.15},
    cluster_prob=0.25,
)

SHIFTED = Domain(
    name="shifted",
    # Mounted higher behind a longer lens: similar framing, other perspective and pixel scale.
    camera_distance_m=(1.0, 1.15),
    camera_tilt_deg=(18.0, 26.0),
    camera_roll_deg=(8.0, 15.0),
    fov_deg=(30.0, 38.0),
    containers={"tray": 0.4, "tote": 0.6},
    container_half_m=(0.22, 0.26),
    wall_height_m={"tray": (0.07, 0.1), "tote": (0.2, 0.24)},
    container_hue=(0.55, 1.0),
    container_textured=0.5,
    floor_textured=0.5,
    light_elevation_deg=(25.0, 45.0),
    light_colour_drop=(0.2, 0.4),
    light_ambient=(0.2, 0.35),
    exposure_gain=(0.7, 0.85),
    objects_per_scene=(6, 24),
    object_scale=(1.4, 1.65),
    kinds={"mesh": 0.55, "bottle": 0.25, "ring": 0.2},
    cluster_prob=0.35,
)
