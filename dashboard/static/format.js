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

// Modes as health: fused (both cameras, the consistency check runs) is the healthy state and
// reads green; each one-camera mode is degraded and reads in a warning tone, never alarm red.
export const MODE_COLOR = { fused: "#2e9e4f", rgb_only: "#e5a000", depth_only: "#c8641e" };

// Object verdicts, the same colours as the overlay's verdict view
// (service/dataplane/overlay_verdict.py, VERDICT_COLOUR).
export const VERDICT_COLOR = { safe: "#28b450", unsafe: "#e63232", degraded: "#f0a500" };

// The MMRNetUnsafeObjectRateHigh alert (docker/prometheus/alerts.yml): unsafe / objects over
// 10 minutes above this fires (with at least UNSAFE_ALERT_MIN_OBJECTS objects). The browser
// test checks these against the rule file.
export const UNSAFE_RATE_ALERT = 0.5;  // about 0.37 is normal at the bundled model's operating point
export const UNSAFE_ALERT_WINDOW_S = 600;
export const UNSAFE_ALERT_MIN_OBJECTS = 20;

/**
 * unsafe / objects over the alert's window, ending at the newest request (requests: summaries,
 * any order). Returns {rate, unsafe, objects} (rate null without objects).
 */
export function unsafeRate(requests, endTime = null) {
  const end = endTime ?? Math.max(...requests.map((r) => r.timestamp));
  let unsafe = 0;
  let objects = 0;
  for (const r of requests) {
    if (r.timestamp <= end && r.timestamp > end - UNSAFE_ALERT_WINDOW_S) {
      unsafe += r.n_unsafe;
      objects += r.n_objects;
    }
  }
  return { rate: objects ? unsafe / objects : null, unsafe, objects };
}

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
    case "image_mc_below_threshold":
      return `this frame's image MC is below ${fmtNumber(thresholds?.image_mc)}: ` +
        "a camera may be silently faulty, so nothing in it is picked";
    case "risk_above_threshold":
      return `risk ${fmtNumber(object.risk)} ≥ ${fmtNumber(thresholds?.risk)}: ` +
        "likely a bad detection";
    case "degraded_mode":
      return "only one camera available: no consistency check (degraded policy: unsafe)";
    case "degraded_low_score":
      return `only one camera available and score ${fmtNumber(object.score)} ` +
        "is below the degraded-mode score threshold";
    default:
      return reason;
  }
}

const PICK_UNAVAILABLE = {
  too_little_valid_depth: "too little valid depth under it",
  no_room_for_gripper: "the suction cup does not fit inside it",
  no_flat_patch: "no flat patch for the suction cup",
  no_depth: "no depth image",
  no_intrinsics: "no camera intrinsics (send intrinsics or set MMRNET_INTRINSICS)",
};

/** Why an object has no pick point, in words. */
export function pickText(reason) {
  return reason ? PICK_UNAVAILABLE[reason] || reason : "";
}
