"""The overlay's ``verdict`` view: what a cell operator needs to see at a glance.

Objects are filled translucent in the colour of their verdict, so the image underneath stays
readable: safe green, unsafe red, degraded amber (one camera: the degraded-mode policy judged
it, not the multimodal check). Each object in the pick order gets its rank in a white badge at
its pick point, with the suction cup's footprint (a disc of the cup's radius on the fitted
plane, projected: its squash shows the surface's tilt) and the surface normal as an arrow.
Objects not picked are tagged with their id, and a legend in the emptiest corner says why.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from service.dataplane.overlay_masks import mask_contours, mask_crop, overlay_size
from service.dataplane.result import ObjectResult, SegmentResult, Verdict
from service.dataplane.safety import primary_reason
from service.perception.calibration import Intrinsics, project
from service.perception.geometry import PickPoint

Colour = tuple[int, int, int]  # RGB
Line = tuple[str, Colour | None]  # a legend line and its swatch (None: none)
VERDICT_COLOUR: dict[Verdict, Colour] = {
    "safe": (40, 180, 80),
    "unsafe": (230, 50, 50),
    "degraded": (240, 165, 0),
}
FILL_ALPHA = 0.42
NORMAL_ARROW_M = 0.04  # drawn length of the surface normal
FONT = cv2.FONT_HERSHEY_SIMPLEX
DARK, WHITE = (20, 24, 30), (255, 255, 255)
LEGEND_MAX_SHARE = 0.10  # of the overlay's area: the legend must not hide the scene it explains


def reason_text(o: ObjectResult, result: SegmentResult) -> str:
    """Why ``o`` is not picked, in a few words (its most severe reason)."""
    if o.pick_safe:
        g = o.geometry
        if g is None:
            return f"safe, no 3D ({result.geometry_unavailable or 'no depth'})"
        return f"safe, no pick point: {(g.pick_unavailable or '').replace('_', ' ')}"
    reason = primary_reason(o.reasons)
    pol, params = result.policy, result.params
    if reason == "image_mc_below_threshold" and result.mc is not None:
        image_mc = result.mc.mask.image_mc or 0.0
        return f"frame: image MC {image_mc:.2f} < {pol.image_mc_threshold:.2f}"
    if reason == "risk_above_threshold" and o.risk is not None:
        return f"risk {o.risk:.2f} >= {pol.risk_threshold:.2f}"
    if reason == "mc_mask_below_threshold" and o.mc is not None:
        return f"mask MC {o.mc.mask:.2f} < {params.mc_mask_threshold:.2f}"
    if reason == "mc_box_below_threshold" and o.mc is not None:
        return f"box MC {o.mc.box:.2f} < {params.mc_box_threshold:.2f}"
    if reason == "degraded_low_score":
        return f"one camera, score {o.score:.2f} < {pol.degraded_score_threshold:.2f}"
    if reason == "degraded_mode":
        return "one camera: no consistency check"
    return reason.replace("_", " ")


def _footprint(pick: PickPoint, intr: Intrinsics, s: tuple[float, float]) -> np.ndarray:
    """The cup's disc on the pick point's plane, projected: int32 polygon [16, 1, 2]."""
    n = pick.normal
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    t = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = pick.point + pick.radius_m * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)
    px = project(ring, intr) * s
    return np.round(px).astype(np.int32).reshape(-1, 1, 2)


def _text(
    img: np.ndarray, text: str, org: tuple[int, int], scale: float, colour: Colour, thick: int
) -> None:
    cv2.putText(img, text, org, FONT, scale, DARK, thick + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, FONT, scale, colour, thick, cv2.LINE_AA)


def _badge(img: np.ndarray, centre: tuple[int, int], label: str, scale: float, thick: int) -> None:
    (tw, th), _ = cv2.getTextSize(label, FONT, scale, thick)
    r = max(tw, th) // 2 + 3 * thick
    cv2.circle(img, centre, r + thick, DARK, -1, cv2.LINE_AA)
    cv2.circle(img, centre, r, WHITE, -1, cv2.LINE_AA)
    org = (centre[0] - tw // 2, centre[1] + th // 2)
    cv2.putText(img, label, org, FONT, scale, DARK, thick, cv2.LINE_AA)


def _draw_pick(
    img: np.ndarray,
    pick: PickPoint,
    intr: Intrinsics,
    s: tuple[float, float],
    label: str,
    scale: float,
    thin: int,
) -> None:
    """The cup's footprint and centre, the normal as an arrow, the rank in a badge beside."""
    p = (round(pick.pixel[0] * s[0]), round(pick.pixel[1] * s[1]))
    ring = _footprint(pick, intr, s)
    cv2.polylines(img, [ring], True, DARK, thin + 2, cv2.LINE_AA)
    cv2.polylines(img, [ring], True, WHITE, thin, cv2.LINE_AA)
    tip = project(pick.point + NORMAL_ARROW_M * pick.normal, intr) * s
    tip_px = (round(float(tip[0])), round(float(tip[1])))
    if abs(tip_px[0] - p[0]) + abs(tip_px[1] - p[1]) >= 3:
        cv2.arrowedLine(img, p, tip_px, DARK, thin + 2, cv2.LINE_AA, tipLength=0.3)
        cv2.arrowedLine(img, p, tip_px, (120, 220, 255), thin, cv2.LINE_AA, tipLength=0.3)
    cv2.circle(img, p, 2 * thin, DARK, -1, cv2.LINE_AA)
    cv2.circle(img, p, thin, WHITE, -1, cv2.LINE_AA)
    # The badge up and to the left, away from the arrow when it points that way.
    side = -1 if tip_px[0] >= p[0] else 1
    off = 9 * thin
    h, w = img.shape[:2]
    centre = (min(max(p[0] + side * off, off), w - off), min(max(p[1] - off, off), h - off))
    _badge(img, centre, label, scale, thin)


def _legend_corner(cover: np.ndarray, w: int, h: int) -> tuple[int, int]:
    """The top-left of a ``w`` x ``h`` box in the corner whose box covers the fewest object
    pixels (``cover`` bool, the drawn size)."""
    hh, ww = cover.shape
    m = 4
    corners = [(m, m), (ww - w - m, m), (m, hh - h - m), (ww - w - m, hh - h - m)]
    corners = [(max(0, x), max(0, y)) for x, y in corners]
    return min(corners, key=lambda c: int(cover[c[1] : c[1] + h, c[0] : c[0] + w].sum()))


def _picked(o: ObjectResult, result: SegmentResult, rank: dict[int, int]) -> PickPoint | None:
    """``o``'s pick point when it is drawn with its rank (in the pick order, with 3D)."""
    pick = o.geometry.pick if o.geometry is not None else None
    return pick if o.id in rank and result.calibration is not None else None


def legend_lines(result: SegmentResult) -> list[Line]:
    """What the legend says, most important first: the mode and how many objects are to be
    picked, then why each other object is not (one line per reason, its verdict's colour)."""
    rank = {obj_id: k + 1 for k, obj_id in enumerate(result.pick_order)}
    groups: dict[tuple[str, Verdict], list[int]] = {}
    for o in result.objects:
        if _picked(o, result, rank) is None:
            groups.setdefault((reason_text(o, result), o.verdict), []).append(o.id)
    lines: list[Line] = [(f"{result.mode.value}: {len(result.pick_order)} to pick", None)]
    for (why, verdict), ids in groups.items():  # one line per reason (degraded: one for all)
        shown = ",".join(map(str, ids[:6])) + ("..." if len(ids) > 6 else "")
        lines.append((f"{shown} {why}", VERDICT_COLOUR[verdict]))
    return lines


@dataclass(frozen=True)
class LegendLayout:
    """The legend as drawn: its lines (elided, the rest summed up) and its box in pixels."""

    lines: list[Line]
    width: int
    height: int
    line_h: int
    swatch: int
    pad: int


def legend_layout(
    lines: list[Line], out_w: int, out_h: int, scale: float, thick: int
) -> LegendLayout:
    """As many of ``lines`` as fit in ``LEGEND_MAX_SHARE`` of a ``out_w`` x ``out_h`` overlay,
    the first always kept and the rest summed up in a last ``+N more`` line, each elided to
    half the overlay's width. Nothing when not even two lines fit (a thumbnail)."""
    text_h = cv2.getTextSize("0", FONT, scale, thick)[0][1]
    line_h, pad = text_h + 4 * thick, 2 * thick
    swatch = line_h - 3 * thick
    room = out_w // 2 - swatch - 3 * pad  # for the text

    def text_w(text: str) -> int:
        return cv2.getTextSize(text, FONT, scale, thick)[0][0]

    def elided(text: str) -> str:
        if text_w(text) <= room:
            return text
        while len(text) > 1 and text_w(text + "..") > room:
            text = text[:-1]
        return text.rstrip(" ,") + ".."

    lines = [(elided(text), colour) for text, colour in lines]
    budget = LEGEND_MAX_SHARE * out_w * out_h
    for n in range(len(lines), 1, -1):
        more = len(lines) - n + 1
        kept = lines if more == 1 else [*lines[: n - 1], (f"+{more} more", None)]
        w = max(text_w(text) for text, _ in kept) + swatch + 3 * pad
        h = line_h * len(kept) + 2 * pad
        if w * h <= budget:
            return LegendLayout(kept, w, h, line_h, swatch, pad)
    return LegendLayout([], 0, 0, line_h, swatch, pad)


def _legend(
    img: np.ndarray, cover: np.ndarray, layout: LegendLayout, scale: float, thick: int
) -> None:
    """The layout's lines, each with its colour swatch, in a translucent dark box."""
    if not layout.lines:
        return
    x, y = _legend_corner(cover, layout.width, layout.height)
    box = img[y : y + layout.height, x : x + layout.width]
    box[:] = (0.35 * box + 0.65 * np.array(DARK)).astype(np.uint8)
    text_x = x + 2 * layout.pad + layout.swatch
    for i, (text, colour) in enumerate(layout.lines):
        top = y + layout.pad + i * layout.line_h
        if colour is not None:
            s_top = top + (layout.line_h - layout.swatch) // 2
            s_x = x + layout.pad
            cv2.rectangle(
                img, (s_x, s_top), (s_x + layout.swatch - 1, s_top + layout.swatch - 1), colour, -1
            )
        base = top + (layout.line_h + cv2.getTextSize(text, FONT, scale, thick)[0][1]) // 2
        cv2.putText(img, text, (text_x, base), FONT, scale, WHITE, thick, cv2.LINE_AA)


def render_verdicts(result: SegmentResult, max_side: int | None = None) -> bytes:
    """PNG bytes of the verdict view of ``result``, its longer side at most ``max_side``."""
    width, height = result.width, result.height
    out_w, out_h = overlay_size(width, height, max_side)
    sx, sy = out_w / width, out_h / height
    bg = result.background
    img = cv2.resize(bg, (out_w, out_h), interpolation=cv2.INTER_LINEAR)
    grey = img.mean(axis=2, keepdims=True)
    img = (0.65 * img + 0.35 * grey).astype(np.uint8)  # muted, so the fills read at once
    thin = max(1, round(min(out_w, out_h) / 480))
    scale = 0.36 * thin + 0.06 * (min(out_w, out_h) >= 360)

    crops = [mask_crop(o.rle, sx, sy, (out_w, out_h)) for o in result.objects]
    fill = img.copy()
    cover = np.zeros((out_h, out_w), bool)
    for o, (crop, x0, y0) in zip(result.objects, crops, strict=True):
        if crop.size:
            on = crop.astype(bool)
            fill[y0 : y0 + crop.shape[0], x0 : x0 + crop.shape[1]][on] = VERDICT_COLOUR[o.verdict]
            cover[y0 : y0 + crop.shape[0], x0 : x0 + crop.shape[1]] |= on
    img[cover] = ((1 - FILL_ALPHA) * img[cover] + FILL_ALPHA * fill[cover]).astype(np.uint8)
    for o, (crop, x0, y0) in zip(result.objects, crops, strict=True):
        cv2.drawContours(img, mask_contours(crop, x0, y0), -1, VERDICT_COLOUR[o.verdict], thin)

    rank = {obj_id: k + 1 for k, obj_id in enumerate(result.pick_order)}
    intr = result.calibration.intrinsics if result.calibration is not None else None
    for o, (crop, x0, y0) in zip(result.objects, crops, strict=True):
        pick = _picked(o, result, rank)
        if pick is not None and intr is not None:
            _draw_pick(img, pick, intr, (sx, sy), str(rank[o.id]), scale, thin)
        elif crop.size:  # the id at the mask's centre of mass, tied to the object
            ys, xs = np.nonzero(crop)
            org = (x0 + int(xs.mean()) - 4 * thin, y0 + int(ys.mean()) + 4 * thin)
            _text(img, f"{'X' if not o.pick_safe else ''}{o.id}", org, scale, WHITE, thin)
    size = 0.9 * scale  # the legend's text
    _legend(img, cover, legend_layout(legend_lines(result), out_w, out_h, size, thin), size, thin)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 RGB
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()
