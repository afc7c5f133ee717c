"""Camera models in numpy: the depth sensor and image-space material appearance.

pybullet's TinyRenderer draws opaque, untextured meshes (the random_urdfs meshes carry no UVs),
so transparency, specular highlights and busy textures are composed here in image space from the
renderer's buffers. The depth sensor model turns the exact z-buffer into what an active RGB-D
camera reports: noisy, quantised, with holes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Valid working range of the simulated depth camera (metres); outside it the camera reports 0.
DEPTH_MIN_M = 0.15
DEPTH_MAX_M = 2.0


def linearize_depth(zbuf: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL z-buffer in [0, 1] -> metric depth along the optical axis (metres, float32).

    Pixels that hit nothing (zbuf == 1, the far plane) become +inf.
    """
    z = np.asarray(zbuf, dtype=np.float64)
    depth = far * near / (far - (far - near) * z)
    depth[z >= 1.0] = np.inf
    return depth.astype(np.float32)


def smooth_noise(rng: np.random.Generator, height: int, width: int, cell: int) -> np.ndarray:
    """Blobby noise in [0, 1] with features about ``cell`` pixels wide.

    Thresholding it gives clumped holes, as real sensors drop out in patches, not single pixels.
    """
    gh, gw = max(2, height // cell + 2), max(2, width // cell + 2)
    coarse = rng.random((gh, gw), dtype=np.float32)
    return cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC).clip(0.0, 1.0)


@dataclass
class ObjectLayer:
    """One visible object as the image-space effects need it."""

    mask: np.ndarray  # bool[H, W], visible pixels
    material: str
    params: dict[str, float]  # per-object random parameters drawn in scene.py


def busy_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A random busy colour pattern, float32[H, W, 3] in [0, 1]: stripes, checks or blobs."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    kind = int(rng.integers(0, 3))
    c1, c2 = rng.random(3, dtype=np.float32), rng.random(3, dtype=np.float32)
    if kind == 0:  # stripes at a random angle and period
        ang = rng.uniform(0, np.pi)
        period = rng.uniform(3.0, 9.0)
        t = (np.cos(ang) * xx + np.sin(ang) * yy) / period
        sel = (np.floor(t) % 2).astype(np.float32)[..., None]
    elif kind == 1:  # checkerboard
        period = rng.uniform(3.0, 8.0)
        sel = ((np.floor(xx / period) + np.floor(yy / period)) % 2).astype(np.float32)[..., None]
    else:  # colourful blobs
        sel = smooth_noise(rng, height, width, int(rng.integers(3, 8)))[..., None]
        c3 = rng.random(3, dtype=np.float32)
        return np.where(sel > 0.5, c1, np.where(sel > 0.3, c2, c3)).astype(np.float32)
    return (sel * c1 + (1.0 - sel) * c2).astype(np.float32)


def _bbox(mask: np.ndarray) -> tuple[slice, slice]:
    ys, xs = np.nonzero(mask)
    return slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1)


def compose_rgb(
    rng: np.random.Generator,
    rgb: np.ndarray,
    behind_rgb: np.ndarray | None,
    layers: list[ObjectLayer],
    gain_range: tuple[float, float] = (0.85, 1.15),
) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Apply material appearance and camera noise to the rendered RGB.

    ``rgb`` is the full render, ``behind_rgb`` a render with the transparent objects removed
    (what shows through them). Returns the final uint8 image and, per layer index, the specular
    highlight intensity map (float32 in [0, 1], cropped to nothing outside the mask) so the depth
    model can punch holes where the highlight saturates.
    """
    out = rgb.astype(np.float32) / 255.0
    highlights: dict[int, np.ndarray] = {}
    h, w = out.shape[:2]
    for k, layer in enumerate(layers):
        m = layer.mask
        if not m.any():
            continue
        ys, xs = _bbox(m)
        mb = m[ys, xs]
        region = out[ys, xs]
        if layer.material == "textured":
            # A cell's product has one print ("print_seed"); elsewhere each object gets its own.
            seed = layer.params.get("print_seed")
            tex_rng = rng if seed is None else np.random.default_rng(int(seed))
            tex = busy_texture(tex_rng, mb.shape[0], mb.shape[1])
            # Multiply keeps the renderer's shading on top of the pattern.
            shade = region.mean(axis=2, keepdims=True) / max(float(region[mb].mean()), 1e-3)
            region[mb] = np.clip(tex * shade * 0.8, 0, 1)[mb]
        elif layer.material == "transparent" and behind_rgb is not None:
            alpha = layer.params["alpha"]
            behind = behind_rgb[ys, xs].astype(np.float32) / 255.0
            # Fresnel-like bright rim: glass shows its outline more than its interior.
            rim = cv2.morphologyEx(mb.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3)))
            rim = rim.astype(bool) & mb
            mixed = (1.0 - alpha) * behind + alpha * region
            mixed[rim] = np.clip(mixed[rim] * 1.15 + 0.08, 0, 1)
            region[mb] = mixed[mb]
        if layer.material in ("specular", "transparent"):
            hl = _highlights(rng, mb, layer.params["highlight"])
            region += hl[..., None] * (1.0 - region)  # screen blend: washes out towards white
            full = np.zeros((h, w), np.float32)
            full[ys, xs] = hl
            highlights[k] = full
        out[ys, xs] = region
    gain = rng.uniform(*gain_range)  # exposure
    noise_sigma = rng.uniform(0.5, 3.0) / 255.0
    out = out * gain + rng.normal(0.0, noise_sigma, out.shape).astype(np.float32)
    return np.rint(np.clip(out, 0.0, 1.0) * 255.0).astype(np.uint8), highlights


def _highlights(rng: np.random.Generator, mask: np.ndarray, strength: float) -> np.ndarray:
    """1-3 Gaussian highlight blobs inside ``mask`` (float32 in [0, 1], zero outside)."""
    hh, ww = mask.shape
    ys, xs = np.nonzero(mask)
    yy, xx = np.mgrid[0:hh, 0:ww].astype(np.float32)
    out = np.zeros((hh, ww), np.float32)
    for _ in range(int(rng.integers(1, 4))):
        i = int(rng.integers(0, len(ys)))
        sigma = max(1.5, rng.uniform(0.08, 0.25) * min(hh, ww))
        out += np.exp(-((yy - ys[i]) ** 2 + (xx - xs[i]) ** 2) / (2 * sigma**2))
    return (np.clip(out * strength, 0, 1) * mask).astype(np.float32)


def sensor_depth(
    rng: np.random.Generator,
    depth_m: np.ndarray,
    behind_depth_m: np.ndarray | None,
    layers: list[ObjectLayer],
    highlights: dict[int, np.ndarray],
    params: dict[str, float],
) -> np.ndarray:
    """Exact metric depth -> what the simulated sensor reports, uint16 millimetres, 0 = invalid.

    Effects, in this order: transparent surfaces (holes, or see-through to what lies behind),
    specular surfaces (holes where the highlight saturates and in patches, multipath offsets),
    axial noise growing with z^2, dropouts at depth discontinuities, random speckle dropouts,
    the working range, quantisation to millimetres.
    """
    h, w = depth_m.shape
    z = depth_m.astype(np.float32).copy()
    invalid = ~np.isfinite(z)
    hole_field = smooth_noise(rng, h, w, 6)
    alt_field = smooth_noise(rng, h, w, 10)
    for k, layer in enumerate(layers):
        m = layer.mask
        if not m.any():
            continue
        if layer.material == "transparent":
            holes = m & (hole_field < layer.params["hole_frac"])
            invalid |= holes
            if behind_depth_m is not None:
                # Infrared passes through glass: the sensor sees the surface behind it.
                through = m & ~holes & (alt_field < layer.params["see_through_frac"])
                z[through] = behind_depth_m[through]
                invalid |= through & ~np.isfinite(behind_depth_m)
        elif layer.material == "specular":
            hl = highlights.get(k)
            if hl is not None:
                invalid |= m & (hl > 0.7)  # saturated highlight: no IR return
            invalid |= m & (hole_field < layer.params["hole_frac"])
            # Multipath: the reflected ray travels further, so the reading is too deep.
            wrong = m & (alt_field < layer.params["wrong_frac"])
            z[wrong] += layer.params["wrong_offset_m"]
    finite = np.isfinite(z)
    zf = np.where(finite, z, 0.0).astype(np.float32)
    sigma = params["noise_k"] * zf * zf
    z = zf + rng.standard_normal((h, w), dtype=np.float32) * sigma
    # Depth discontinuities: local max - min of the exact depth, far side included.
    zc = np.where(finite, depth_m, DEPTH_MAX_M).astype(np.float32)
    # The dropout band widens with resolution so it covers the same angle at any image size.
    r = 1 + w // 640
    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    jump = cv2.dilate(zc, kernel) - cv2.erode(zc, kernel)
    # A true discontinuity, not a steep slope: allow up to ~70 degrees of slope over the
    # window (3 x its width in pixel footprints z / fx) on top of the jump threshold.
    slope_tol = 3.0 * (2 * r) * zc / params["fx"]
    edges = jump > params["edge_jump_m"] + slope_tol
    invalid |= edges & (rng.random((h, w), dtype=np.float32) < params["edge_drop"])
    invalid |= rng.random((h, w), dtype=np.float32) < params["speckle"]
    invalid |= ~finite | (z < DEPTH_MIN_M) | (z >= DEPTH_MAX_M)
    mm = np.rint(z * 1000.0)
    mm[invalid] = 0
    return np.clip(mm, 0, 65535).astype(np.uint16)
