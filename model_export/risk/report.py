"""Markdown and figures for the pick-risk and silent-fault results (docs/study/)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any


def auroc_or_chance(row: Mapping[str, Any], key: str) -> float:
    """A sweep row's AUROC ``key``; None (one class of frames only, as for the clean row) reads
    as chance."""
    return 0.5 if row[key] is None else float(row[key])


def _f(v: float | None, fmt: str = ".2f") -> str:
    return "n/a" if v is None else format(v, fmt)


def _pair(r: dict[str, Any], kind: str) -> str:
    """``risk% / mc%`` of one measure (n/a for the risk policy without a risk model)."""
    return " / ".join(_f(r.get(f"{kind}_{p}"), ".0%") for p in ("risk", "mc"))


SWEEP_HEAD = """# Silent sensor faults

`{command}`

{scenes} scenes of `{data}`, each sent clean and under every fault below as PNG uploads through
the service's dataplane (health check, MC, pick risk and verdicts as served). AUROC: how well
a low image-level mask MC (overall, and the faulted modality's S_m) tells faulted frames from
clean ones, against a low mean detection confidence; 0.5 is chance. *Bad passed*: bad
detections (best mask IoU with ground truth < 0.5) that pick_safe still passes, under the
risk policy (per-object risk behind the frame guard) and under the MC policy (the service
defaults to `{policy}`); *good blocked*: the good detections each blocks, the price of its
caution. Faults marked * were held out of the pick
risk's fit (`mmrnet fit-risk` fits on a share of faulted frames of the other families). The
last column is not MC: a low edge sharpness of the RGB frame (`mmrnet_rgb_sharpness`, alert
`MMRNetRGBBlurred`), for the fault MC misses.

Clean: mask AP {clean_ap:.1f}; bad passed (risk / MC) {clean_pass}; good blocked {clean_block}.

| fault | severity | caught by health | mask AP | bad passed (risk / MC) \
| good blocked (risk / MC) | AUROC image MC | AUROC S_m of the faulted modality \
| AUROC confidence | AUROC RGB sharpness |
|---|---|---|---|---|---|---|---|---|---|
"""


VERDICT_HEAD = """
## What MC separates

At each family's strongest severity: the better of image MC and the faulted modality's S_m,
against mean confidence. *Separated*: AUROC at least {separates:.2f} above confidence.
*Harmless*: not separated, and the fault costs less than {harmless:.0f} mask AP there.
*Missed*: it costs the masks, and MC does not see it.

"""


def verdict_line(name: str, fault: dict[str, Any]) -> str:
    """One family's verdict (``sweep.verdict``) as a sentence, with its note."""
    v = fault["verdict"]
    at = f"at {v['severity']}"
    margin, cost, modality = v["margin_over_confidence"], v["mask_ap_cost"], fault["modality"]
    if v["kind"] == "separated":
        text = f"separated {at}: {v['signal']} {margin:+.2f} AUROC over confidence."
    elif v["kind"] == "harmless":
        costs = f"costs {cost:.1f} mask AP" if cost >= 0.05 else "costs no mask AP"
        text = (
            f"not separated ({margin:+.2f} {at}), but harmless to the masks: it {costs} there, "
            f"so the {modality}-only pass and the fused output hardly change and there is "
            "little disagreement to measure."
        )
    else:
        text = (
            f"**missed**: it costs {cost:.1f} mask AP {at}, yet {v['signal']} is only "
            f"{margin:+.2f} over confidence. S_m barely moves (AUROC "
            f"{_f(v['auroc_modality_mc'])}): the {modality}-only pass still agrees with the "
            "fused output, the two degrading together, and agreement is what MC measures."
        )
    note = fault.get("note", "")
    return f"- **{name}**: {text}" + (f" {note}" if note else "") + "\n"


def render_sweep(result: dict[str, Any], out: Path) -> None:
    """OUT.md (a table per fault and severity) and OUT.png (AUROC, MC against confidence)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clean = result["clean"]
    lines = [
        SWEEP_HEAD.format(
            command=result.get("command", ""),
            scenes=result["scenes"],
            data=result["data"],
            clean_ap=clean["mask_ap"],
            clean_pass=_pair(clean, "bad_passed"),
            clean_block=_pair(clean, "good_blocked"),
            policy=result["safety_policy"],
        )
    ]
    labels, mc_auc, sm_auc, conf_auc = [], [], [], []
    for name, fault in result["faults"].items():
        for severity, r in fault["severities"].items():
            held_out = "" if fault.get("in_risk_fit", True) else "*"
            lines.append(
                f"| {name}{held_out} | {severity} | {r['caught_by_health']:.0%} | "
                f"{r['mask_ap']:.1f} | {_pair(r, 'bad_passed')} | {_pair(r, 'good_blocked')} | "
                f"{_f(r['auroc_image_mc'])} | {_f(r['auroc_modality_mc'])} | "
                f"{_f(r['auroc_confidence'])} | {_f(r.get('auroc_rgb_sharpness'))} |\n"
            )
            labels.append(f"{name}\n{severity}")
            mc_auc.append(auroc_or_chance(r, "auroc_image_mc"))
            sm_auc.append(auroc_or_chance(r, "auroc_modality_mc"))
            conf_auc.append(auroc_or_chance(r, "auroc_confidence"))
    rule = result["verdict_rule"]
    lines.append(VERDICT_HEAD.format(separates=rule["separates"], harmless=rule["harmless_ap"]))
    lines += [verdict_line(name, fault) for name, fault in result["faults"].items()]
    out.with_suffix(".md").write_text("".join(lines))
    fig, ax = plt.subplots(figsize=(max(10, len(labels) * 0.45), 4.5))
    x = range(len(labels))
    width = 0.28
    ax.bar([i - width for i in x], mc_auc, width, label="image mask MC")
    ax.bar(list(x), sm_auc, width, label="S_m of the faulted modality")
    ax.bar([i + width for i in x], conf_auc, width, label="mean confidence")
    ax.axhline(0.5, color="grey", lw=0.8, ls="--")
    ax.set_xticks(list(x), labels, rotation=90, fontsize=7)
    ax.set_ylabel("AUROC: faulted vs clean frames")
    ax.set_ylim(0.3, 1.0)
    ax.legend(fontsize=8)
    ax.set_title("Silent faults: what flags a faulty frame")
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=100)
    plt.close(fig)
