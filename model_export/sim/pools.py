"""Object pools, splits, materials and image sizes: the constants every other sim module shares."""

from __future__ import annotations

import re

# Material tags of the dataset contract (docs/contracts.md section 1), in contract order.
MATERIALS: tuple[str, ...] = ("plain", "dark", "transparent", "specular", "textured", "thin")

# How often each material is drawn for an object. Plain stays the largest class so that the
# hard materials are frequent enough to matter without dominating.
MATERIAL_PROBS: dict[str, float] = {
    "plain": 0.28,
    "dark": 0.15,
    "transparent": 0.13,
    "specular": 0.13,
    "textured": 0.18,
    "thin": 0.13,
}

SPLITS: tuple[str, ...] = ("train", "val", "test", "test-novel")

# pybullet_data ships random_urdfs/000..999. The first 800 are "seen" objects (train/val/test);
# the last 200 are "novel" objects that only test-novel uses, so a model is judged on shapes it
# never saw in training.
POOLS: dict[str, range] = {"seen": range(0, 800), "novel": range(800, 1000)}
SPLIT_POOL: dict[str, str] = {
    "train": "seen",
    "val": "seen",
    "test": "seen",
    "test-novel": "novel",
}
# Mixed into every scene's seed so that the same --seed gives different scenes per split.
SPLIT_CODE: dict[str, int] = {"train": 0, "val": 1, "test": 2, "test-novel": 3}

MIN_SIZE = (32, 32)
MAX_SIZE = (720, 1280)
DEFAULT_SIZE = (240, 320)


def pool_for_split(split: str) -> range:
    """The object ids (``random_urdfs/<id>``) that scenes of ``split`` draw from."""
    if split not in SPLIT_POOL:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    return POOLS[SPLIT_POOL[split]]


def pool_description(split: str) -> str:
    """Human-readable pool name recorded in ``info.object_pool``."""
    pool = pool_for_split(split)
    return f"{SPLIT_POOL[split]}: pybullet_data/random_urdfs {pool.start:03d}-{pool.stop - 1:03d}"


def parse_size(text: str) -> tuple[int, int]:
    """Parse ``HxW`` (e.g. ``240x320``) and check it is within MIN_SIZE..MAX_SIZE.

    Raises ValueError with a message that says what is allowed.
    """
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise ValueError(f"size {text!r} is not HEIGHTxWIDTH, e.g. 240x320")
    h, w = int(m.group(1)), int(m.group(2))
    check_size(h, w)
    return h, w


def check_size(height: int, width: int) -> None:
    """Raise ValueError unless MIN_SIZE <= (height, width) <= MAX_SIZE."""
    (hmin, wmin), (hmax, wmax) = MIN_SIZE, MAX_SIZE
    if not (hmin <= height <= hmax and wmin <= width <= wmax):
        raise ValueError(
            f"size {height}x{width} is out of range: height must be {hmin}..{hmax} and "
            f"width {wmin}..{wmax} pixels (largest {hmax}x{wmax})"
        )
