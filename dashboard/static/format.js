// Formatting and small statistics shared by the dashboard views. No DOM access here.

/** Nearest-rank percentile of a list of numbers (p in [0, 100]); null for an empty list. */
export function percentile(values, p) {
  if (values.length === 0) return null;
  const sorted = [...values].sort((a, b) => a - b);
  const rank = Math.ceil((p / 100) * sorted.length);
  return sorted[Math.min(sorted.length - 1, Math.max(0, rank - 1))];
}

export function median(values) {
  return percentile(values, 50);
}

export function fmtNumber(value, digits = 2) {
  return value === null || value === undefined || Number.isNaN(value)
    ? "–"
    : Number(value).toFixed(digits);
}

export function fmtPercent(value) {
  return value === null || value === undefined ? "–" : `${(value * 100).toFixed(1)}%`;
}

export function fmtTime(seconds) {
  return new Date(seconds * 1000).toLocaleTimeString([], { hour12: false });
}

// Keys: the request's `mode`, a condition of the model contract (service/contract.py:
// fused, rgb_only, depth_only); labels: the words of its Condition.label, shortened.
export const MODE_LABEL = { fused: "fused", rgb_only: "RGB only", depth_only: "depth only" };

// The paper's colour convention, also used by the overlays: fused red, RGB yellow, depth green.
export const MODE_COLOR = { fused: "#e0393e", rgb_only: "#e5b300", depth_only: "#2e9e4f" };

const HEALTH_REASON = {
  missing: "not uploaded",
  rgb_black: "RGB frame is black: camera off, covered or no light",
  rgb_saturated: "RGB frame is saturated: overexposed or lamp glare",
  rgb_constant: "RGB frame is flat: frozen or disconnected stream",
  depth_empty: "depth image has no valid pixel",
  depth_mostly_invalid: "most depth pixels are invalid: dirty window, out of range or IR interference",
  depth_constant: "depth image is flat: frozen stream or blocked sensor",
  depth_unusable: "depth image could not be used",
};

export function healthText(reason) {
  return reason ? HEALTH_REASON[reason] || reason : "";
}

/** Why an object is not pick-safe, in words an operator can act on. */
export function unsafeText(reason, object, thresholds) {
  const mc = object.mc || {};
  switch (reason) {
    case "mc_mask_below_threshold":
      return `mask MC ${fmtNumber(mc.mask)} < ${fmtNumber(thresholds?.mc_mask)}: ` +
        "RGB and depth disagree on this object's outline";
    case "mc_box_below_threshold":
      return `box MC ${fmtNumber(mc.box)} < ${fmtNumber(thresholds?.mc_box)}: ` +
        "RGB and depth disagree on where this object is";
    case "degraded_mode":
      return "only one camera available: no consistency check (degraded policy: unsafe)";
    case "degraded_low_score":
      return `only one camera available and score ${fmtNumber(object.score)} ` +
        "is below the degraded-mode score threshold";
    default:
      return reason;
  }
}
