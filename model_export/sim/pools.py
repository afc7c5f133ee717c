"""Object pools, splits, materials and image sizes: the constants every other sim module shares."""

from __future__ import annotations

import re

from model_export.sim.domain import KIND_OBJECT_ID, SEEN, SHIFTED, Domain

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

SPLITS: tuple[str, ...] = ("train", "val", "test", "val-novel", "test-novel")

# pybullet_data ships random_urdfs/000..999. The first 800 are "seen" objects (train/val/test);
# the last 200 are "novel" objects, halved between the two shifted splits, so a model (and
# anything fitted on val-novel) is judged on shapes it never saw.
POOLS: dict[str, range] = {
    "seen": range(0, 800),
    "novel-val": range(800, 900),
    "novel-test": range(900, 1000),
}
SPLIT_POOL: dict[str, str] = {
    "train": "seen",
    "val": "seen",
    "test": "seen",
    "val-novel": "novel-val",
    "test-novel": "novel-test",
}
# The seen splits draw cameras, containers, light and object kinds from the training ranges;
# the novel splits from the shifted ranges (model_export/sim/domain.py).
SPLIT_DOMAIN: dict[str, Domain] = {
    "train": SEEN,
    "val": SEEN,
    "test": SEEN,
    "val-novel": SHIFTED,
    "test-novel": SHIFTED,
}
# Mixed into every scene's seed so that the same --seed gives different scenes per split.
SPLIT_CODE: dict[str, int] = {"train": 0, "val": 1, "test": 2, "test-novel": 3, "val-novel": 4}

MIN_SIZE = (32, 32)
MAX_SIZE = (720, 1280)
DEFAULT_SIZE = (240, 320)


def pool_for_split(split: str) -> range:
    """The object ids (``random_urdfs/<id>``) that scenes of ``split`` draw from."""
    if split not in SPLIT_POOL:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    return POOLS[SPLIT_POOL[split]]


def domain_for_split(split: str) -> Domain:
    """The ranges scenes of ``split`` draw from."""
    pool_for_split(split)  # the same error for an unknown split
    return SPLIT_DOMAIN[split]


def object_ids_for_split(split: str) -> frozenset[int]:
    """Every annotation ``object_id`` a scene of ``split`` may hold.

    Mesh ids of its pool, plus the ids of the procedural kinds its domain draws, plus "flat"
    (thin items are a material, drawn in every split).
    """
    kinds = [k for k in domain_for_split(split).kinds if k != "mesh"] + ["flat"]
    return frozenset(pool_for_split(split)) | {KIND_OBJECT_ID[k] for k in kinds}


def pool_description(split: str) -> str:
    """Human-readable pool name recorded in ``info.object_pool``."""
    pool, domain = pool_for_split(split), domain_for_split(split)
    kinds = ", ".join(k for k in domain.kinds if k != "mesh")
    return (
        f"{SPLIT_POOL[split]}: pybullet_data/random_urdfs {pool.start:03d}-{pool.stop - 1:03d}"
        f" + {kinds}, flat; {domain.name} domain"
    )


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
