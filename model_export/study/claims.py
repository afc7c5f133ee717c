"""The paper's statements checked against our numbers.

Claims about the method (A, B) compare runs of the common schedule only (``gated`` with
dynamic ensemble, ``gated_nodel`` without); claims about the shipped model (C, R) use the
bundled one. The paper words the missing-modality claims by the modality switched off.
"""

from __future__ import annotations

from model_export.study.result import Claim, StudyResult, percent
from model_export.study.variants import BUNDLED, VARIANTS
from service.contract import Condition

MISSING = "missing inputs (variant not trained or split absent)"
RGB_OFF, DEPTH_OFF = Condition.DEPTH_ONLY, Condition.RGB_ONLY


def _claim(
    cid: str, text: str, paper: str, ours: str | None, ok: bool | None, criterion: str
) -> Claim:
    verdict = "not measurable" if ok is None else ("matches" if ok else "differs")
    return Claim(cid, text, paper, ours or MISSING, criterion, verdict)


def claims(study: StudyResult) -> list[Claim]:
    """Each of the paper's statements, the numbers we measured for it and a verdict.

    Claims about the method (A, B) compare runs of the common schedule only (``gated`` with
    dynamic ensemble, ``gated_nodel`` without); claims about the shipped model (C, R) use the
    bundled one.
    """
    out = []
    g, r, d = (study.ap(k, "test") for k in ("gated_nodel", "rgb", "depth"))
    out.append(
        _claim(
            "A1",
            "Gated fusion beats each single modality (test mask AP)",
            "80.3 vs RGB 78.9, depth 72.0",
            None if None in (g, r, d) else f"{g:.1f} vs RGB {r:.1f}, depth {d:.1f}",
            None if None in (g, r, d) else g > max(r, d),
            "gated > max(RGB, depth)",
        )
    )
    out.append(
        _claim(
            "A2",
            "RGB beats depth on seen objects (test mask AP)",
            "78.9 vs 72.0",
            None if None in (r, d) else f"{r:.1f} vs {d:.1f}",
            None if None in (r, d) else r > d,
            "RGB > depth",
        )
    )
    rn, dn = study.ap("rgb", "test-novel"), study.ap("depth", "test-novel")
    ok = None if None in (r, d, rn, dn) else (rn - dn) < (r - d)
    out.append(
        _claim(
            "A3",
            "Depth closes the gap to RGB on novel objects",
            "RGB - depth mask AP: 6.9 (test) -> 0.6 (test-novel)",
            None if ok is None else f"{r - d:+.1f} (test) -> {rn - dn:+.1f} (test-novel)",
            ok,
            "gap on test-novel < gap on test",
        )
    )
    for cid, key, paper in (
        ("B1", "gated_nodel", "0.3 of 80.3 (0.4%)"),
        ("B2", "concat", "0.0 of 78.8 (0%)"),
    ):
        both, off = study.ap(key, "test"), study.ap(key, "test", RGB_OFF)
        ratio = percent(off, both)
        out.append(
            _claim(
                cid,
                f"Without dynamic ensemble, {VARIANTS[key].label} collapses with RGB off",
                paper,
                None
                if ratio is None
                else f"RGB-off mask AP {off:.1f} of {both:.1f} ({ratio:.0f}%)",
                None if ratio is None else ratio < 10,
                "RGB-off mask AP < 10% of fused",
            )
        )
    both, off = study.ap("gated", "test"), study.ap("gated", "test", RGB_OFF)
    ratio = percent(off, both)
    base = study.kept("gated_nodel", RGB_OFF)
    out.append(
        _claim(
            "B3",
            "With dynamic ensemble, RGB off keeps most of the fused mask AP",
            "69.6 of 80.2 (87%)",
            None
            if ratio is None
            else f"{off:.1f} of {both:.1f} ({ratio:.0f}%)"
            + ("" if base is None else f"; without dynamic ensemble {base:.0f}%"),
            None if ratio is None else ratio >= 50 and (base is None or ratio > base),
            ">= 50% of fused, and above the model without dynamic ensemble (if trained)",
        )
    )
    off = study.ap("gated", "test", DEPTH_OFF)
    ratio = percent(off, both)
    out.append(
        _claim(
            "B4",
            "With dynamic ensemble, depth off costs little",
            "79.3 of 80.2 (99%)",
            None if ratio is None else f"{off:.1f} of {both:.1f} ({ratio:.0f}%)",
            None if ratio is None else ratio >= 80,
            "depth-off mask AP >= 80% of fused",
        )
    )
    m_de, m_no = study.mc("gated", "test"), study.mc("gated_nodel", "test")
    out.append(
        _claim(
            "B5",
            "Dynamic ensemble raises the MC score",
            "mask MC 84.7 vs 36.7",
            None if None in (m_de, m_no) else f"mask MC {m_de:.1f} vs {m_no:.1f}",
            None if None in (m_de, m_no) else m_de > m_no,
            "image mask MC with > without dynamic ensemble",
        )
    )
    a_de, a_no = study.ap("gated", "test"), study.ap("gated_nodel", "test")
    out.append(
        _claim(
            "B6",
            "Dynamic ensemble costs little fused AP",
            "mask AP 80.2 vs 80.3 (-0.1)",
            None if None in (a_de, a_no) else f"{a_de:.1f} vs {a_no:.1f} ({a_de - a_no:+.1f})",
            None if None in (a_de, a_no) else a_de - a_no >= -2.0,
            "fused mask AP drops by at most 2 points",
        )
    )
    for kind in ("box", "mask"):
        vals = [study.mc(BUNDLED, s, kind) for s in ("train", "test", "test-novel")]
        ok = None if None in vals else vals[0] > vals[1] > vals[2]
        paper = {"box": "91.4 > 82.9 > 73.4", "mask": "92.7 > 84.7 > 73.7"}[kind]
        out.append(
            _claim(
                f"C1-{kind}",
                f"{kind} MC falls from train to test to test-novel",
                paper,
                None if ok is None else " / ".join(f"{v:.1f}" for v in vals),
                ok,
                "train > test > test-novel",
            )
        )
    novel = study.split(BUNDLED, "test-novel")
    by_mat = {} if novel is None else novel.mc.by_material
    for material, worse in (("transparent", "depth"), ("specular", "depth"), ("dark", "rgb")):
        m = by_mat.get(material)
        rgb_mc = None if m is None else m.mask_rgb
        dep_mc = None if m is None else m.mask_depth
        ok = None
        ours = None
        if rgb_mc is not None and dep_mc is not None:
            ok = dep_mc < rgb_mc if worse == "depth" else rgb_mc < dep_mc
            ours = f"RGB-only {100 * rgb_mc:.1f}, depth-only {100 * dep_mc:.1f} ({m.objects} obj.)"
        out.append(
            _claim(
                f"C2-{material}",
                f"A sensor-corrupting material shows as lower {worse}-only MC ({material})",
                "eyeglasses: RGB-only 69.6, depth-only 58.0",
                ours,
                ok,
                f"{worse}-only mask MC < the other (test-novel)",
            )
        )
    rel = None if study.reliability is None else study.reliability.by_split.get("test")
    a_mc = rel.auroc["mc_mask"] if rel else None
    a_cf = rel.auroc["confidence"] if rel else None
    ci = rel.auroc_diff_ci if rel else None
    ours = None
    if a_mc is not None and a_cf is not None:
        ours = f"AUROC {a_mc:.3f} (1 - MC) vs {a_cf:.3f} (1 - confidence)"
        if ci:
            ours += f"; difference 95% CI [{ci[0]:+.3f}, {ci[1]:+.3f}]"
    out.append(
        _claim(
            "R1",
            "MC is a better indicator of bad detections than confidence",
            "shown qualitatively (confidence ~0.999 on poor detections)",
            ours,
            None if ours is None else a_mc > a_cf,
            "AUROC of 1 - MC mask > AUROC of 1 - confidence (test)",
        )
    )
    return out
