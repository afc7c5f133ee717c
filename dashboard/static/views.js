// DOM rendering of the dashboard: KPIs, sensor health, gallery, request detail.

import {
  fmtNumber, fmtPercent, fmtTime, healthText, median, MODE_LABEL, percentile, pickText,
  UNSAFE_ALERT_MIN_OBJECTS, UNSAFE_RATE_ALERT, unsafeRate, unsafeText,
} from "./format.js";

const $ = (id) => document.getElementById(id);

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (key === "class") node.className = value;
    else if (key === "dataset") Object.assign(node.dataset, value);
    else node.setAttribute(key, value);
  }
  node.append(...children.filter((c) => c !== null && c !== undefined));
  return node;
}

/** requests: summaries, newest first. */
export function renderKpis(requests, windowSize) {
  const n = requests.length;
  $("kpi-count").textContent = `${n}`;
  if (n >= 2) {
    const spanS = requests[0].timestamp - requests[n - 1].timestamp;
    $("kpi-rate").textContent = spanS > 0
      ? `${((n - 1) / spanS * 60).toFixed(1)} / min over ${Math.round(spanS)} s (window ${windowSize})`
      : `window ${windowSize}`;
  } else {
    $("kpi-rate").textContent = `window ${windowSize}`;
  }
  const ms = requests.map((r) => r.latency_ms);
  $("kpi-latency").textContent = n
    ? [50, 95, 99].map((p) => fmtNumber(percentile(ms, p), 0)).join(" / ")
    : "–";

  // The same quantity as the MMRNetUnsafeObjectRateHigh alert, against its threshold.
  const { rate, unsafe, objects } = n ? unsafeRate(requests) : { rate: null, unsafe: 0, objects: 0 };
  const alarm = rate !== null && rate > UNSAFE_RATE_ALERT && objects >= UNSAFE_ALERT_MIN_OBJECTS;
  const near = rate !== null && rate > 0.8 * UNSAFE_RATE_ALERT;
  $("kpi-unsafe").textContent = rate === null ? "–" : fmtPercent(rate);
  $("kpi-unsafe").className = `kpi-value level-${alarm ? "error" : near ? "warn" : "ok"}`;
  $("kpi-unsafe-sub").textContent =
    `${unsafe} of ${objects} objects · alert above ${fmtPercent(UNSAFE_RATE_ALERT)}` +
    (alarm ? " (over)" : "");

  const fused = requests.filter((r) => r.image_mc);
  $("kpi-mc").textContent = fused.length
    ? `${fmtNumber(median(fused.map((r) => r.image_mc.box)))} / ${fmtNumber(median(fused.map((r) => r.image_mc.mask)))}`
    : "–";

  const latest = requests[0];
  $("kpi-mode").textContent = latest ? MODE_LABEL[latest.mode] : "–";
  $("kpi-mode").className = `kpi-value mode-${latest ? latest.mode : "none"}`;
  const degraded = requests.filter((r) => r.mode !== "fused").length;
  $("kpi-mode-sub").textContent = n ? `${degraded} of ${n} degraded` : "–";
}

/** Per modality: state of the latest request, failures in the window, last failure. */
export function renderHealth(requests) {
  const box = $("health");
  box.replaceChildren();
  for (const modality of ["rgb", "depth"]) {
    const name = modality === "rgb" ? "RGB camera" : "Depth camera";
    const latest = requests[0]?.health?.[modality];
    const failures = requests.filter((r) => r.health?.[modality]?.status !== "ok");
    const last = failures[0];
    const state = latest ? latest.status : "unknown";
    box.append(el("div", { class: `sensor sensor-${state}`, dataset: { modality, state } },
      el("div", { class: "sensor-name" }, name),
      el("div", { class: "sensor-state" }, state === "ok" ? "OK" : state.toUpperCase()),
      el("div", { class: "muted" },
        `${failures.length} of ${requests.length} recent requests without it`),
      el("div", { class: "sensor-last" }, last
        ? `last failure ${fmtTime(last.timestamp)}: ${last.health[modality].reason} — ` +
          healthText(last.health[modality].reason)
        : "no failure in the window")));
  }
}

/**
 * The gallery: one card per request (newest first). overlayUrl(id) resolves to an image URL;
 * thumbnails are cached by id in `cache` so each overlay is fetched once.
 */
export function renderGallery(requests, selectedId, cache, overlayUrl, onSelect) {
  const gallery = $("gallery");
  $("gallery-empty").hidden = requests.length > 0;
  const keep = new Set(requests.map((r) => r.id));
  for (const card of [...gallery.querySelectorAll(".card")]) {
    if (!keep.has(card.dataset.id)) card.remove();
  }
  for (const [id, url] of cache) {
    if (!keep.has(id)) { URL.revokeObjectURL(url); cache.delete(id); }
  }
  let previous = null;
  for (const r of requests) {
    let card = gallery.querySelector(`.card[data-id="${CSS.escape(r.id)}"]`);
    if (!card) {
      const img = el("img", { alt: `overlay of request ${r.id}`, loading: "lazy" });
      card = el("button", { class: "card", type: "button", dataset: { id: r.id }, "data-testid": "gallery-card" },
        el("div", { class: "thumb" }, img),
        el("div", { class: "card-meta" },
          el("span", { class: `badge mode-${r.mode}` }, MODE_LABEL[r.mode]),
          el("span", {}, fmtTime(r.timestamp))),
        el("div", { class: "card-meta muted" },
          el("span", {}, `${r.n_objects} obj`),
          el("span", { class: r.n_unsafe ? "unsafe" : "" }, `${r.n_unsafe} unsafe`),
          el("span", {}, r.image_mc ? `MC ${fmtNumber(r.image_mc.mask)}` : "MC n/a")));
      card.addEventListener("click", () => onSelect(r.id));
      if (cache.has(r.id)) img.src = cache.get(r.id);
      else {
        overlayUrl(r.id).then((url) => { cache.set(r.id, url); img.src = url; })
          .catch(() => { img.alt = "overlay unavailable"; });
      }
    }
    card.classList.toggle("selected", r.id === selectedId);
    // keep the DOM order equal to the list order (newest first)
    if (previous === null ? gallery.firstElementChild !== card : previous.nextElementSibling !== card) {
      if (previous === null) gallery.prepend(card); else previous.after(card);
    }
    previous = card;
  }
}

/**
 * A table cell with an MC score below the request's threshold marked: in alarm red when the
 * MC thresholds decide pick safety (policy "mc"), only muted-bold under the risk policy.
 */
function mcCell(value, threshold, decides = true) {
  const low = value !== null && value !== undefined && threshold !== undefined && value < threshold;
  return el("td", { class: low ? (decides ? "low" : "low-info") : "" }, fmtNumber(value));
}

/** The request's pick order and the calibration its 3D used, in one line. */
function pickSummary(detail) {
  const order = detail.pick_order || [];
  if (detail.geometry_unavailable) {
    return `no 3D: ${pickText(detail.geometry_unavailable)}; pick order empty`;
  }
  const cam = detail.camera;
  const calib = cam
    ? `intrinsics from the ${cam.intrinsics_source} (fx ${fmtNumber(cam.intrinsics.fx, 1)}), ` +
      (cam.camera_to_robot ? `robot frame from the ${cam.camera_to_robot_source}` : "no robot frame")
    : "";
  return `pick order: ${order.length ? order.join(" → ") : "nothing safe to pick"} · ${calib}`;
}

/** The pick point cell: camera-frame point and the tilt of its normal from the view axis. */
function pickCell(o, detail) {
  const g = o.geometry;
  if (!g) return detail.geometry_unavailable ? "–" : "";
  if (!g.pick) return el("span", { class: "muted" }, pickText(g.pick_unavailable));
  const [x, y, z] = g.pick.point_m;
  const tilt = Math.acos(Math.min(1, Math.abs(g.pick.normal[2]))) * 180 / Math.PI;
  return `${fmtNumber(x, 3)}, ${fmtNumber(y, 3)}, ${fmtNumber(z, 3)} · ${tilt.toFixed(0)}°`;
}

/** The selected request: overlay, meta, objects table. Returns its gate weights (or null). */
export function renderDetail(detail, overlaySrc) {
  $("detail").hidden = false;
  $("detail-id").textContent = detail.id;
  if (overlaySrc) $("detail-img").src = overlaySrc;
  const health = ["rgb", "depth"].map((m) => {
    const h = detail.health[m];
    return `${m}: ${h.status}${h.reason && h.status !== "missing" ? ` (${h.reason}${h.detail ? `: ${h.detail}` : ""})` : ""}`;
  });
  const timings = Object.entries(detail.timings_ms || {})
    .map(([stage, ms]) => `${stage} ${fmtNumber(ms, 1)}`).join(", ");
  const imageMc = detail.image_mc
    ? `box ${fmtNumber(detail.image_mc.box)}, mask ${fmtNumber(detail.image_mc.mask)}`
    : "n/a (one modality)";
  $("detail-meta").replaceChildren(
    el("div", {}, `${fmtTime(detail.timestamp)} · ${detail.endpoint} · ${MODE_LABEL[detail.mode]} · ` +
      `${detail.image.width}×${detail.image.height} · ${fmtNumber(detail.latency_ms, 1)} ms`),
    el("div", {}, `image MC: ${imageMc}`),
    el("div", {}, `health: ${health.join("; ")}`),
    el("div", {}, `model ${detail.model.name} ${detail.model.version} (${detail.model.variant}); ` +
      `safety policy ${detail.thresholds.safety_policy}` +
      (detail.thresholds.risk !== null && detail.thresholds.risk !== undefined
        ? ` (unsafe at risk ≥ ${fmtNumber(detail.thresholds.risk)})` : "") +
      `; thresholds score ${detail.thresholds.score}, MC mask ${detail.thresholds.mc_mask}, ` +
      `MC box ${detail.thresholds.mc_box}, degraded policy ${detail.thresholds.degraded_policy}`),
    el("div", { "data-testid": "detail-pick" }, pickSummary(detail)),
    el("div", {}, `timings (ms): ${timings}`));

  const body = $("objects-body");
  body.replaceChildren();
  const tb = detail.thresholds?.mc_box;
  const tm = detail.thresholds?.mc_mask;
  const byMc = detail.thresholds?.safety_policy !== "risk";
  const order = detail.pick_order || [];
  for (const o of detail.objects) {
    const mc = o.mc || {};
    const why = o.reasons.length
      ? el("ul", {}, ...o.reasons.map((r) => el("li", {}, unsafeText(r, o, detail.thresholds))))
      : "";
    const rank = order.indexOf(o.id);
    const verdict = o.verdict || (o.pick_safe ? "safe" : "unsafe");
    const row = el("tr", {
      class: `${o.pick_safe ? "" : "row-unsafe"} row-${verdict}`,
      "data-testid": "object-row", dataset: { verdict, id: `${o.id}` },
    },
    el("td", {}, `${o.id}`), el("td", {}, fmtNumber(o.score)), el("td", {}, fmtNumber(o.risk)),
    mcCell(mc.box, tb, byMc), mcCell(mc.box_per_modality?.rgb, tb, byMc),
    mcCell(mc.box_per_modality?.depth, tb, byMc),
    mcCell(mc.mask, tm, byMc), mcCell(mc.mask_per_modality?.rgb, tm, byMc),
    mcCell(mc.mask_per_modality?.depth, tm, byMc),
    el("td", {}, el("span", { class: `verdict verdict-${verdict}` }, verdict)),
    el("td", { class: "why" }, why),
    el("td", { "data-testid": "pick-rank" }, rank >= 0 ? el("span", { class: "rank" }, `${rank + 1}`) : ""),
    el("td", { class: "pick-point" }, pickCell(o, detail)),
    el("td", {}, o.geometry ? fmtPercent(o.geometry.valid_depth_fraction) : "–"));
    body.append(row);
  }
  if (detail.objects.length === 0) {
    body.append(el("tr", {}, el("td", { colspan: "14", class: "muted" }, "no object detected")));
  }
  const hasGates = Array.isArray(detail.gate_weights) && detail.gate_weights.length === 2;
  $("gates").hidden = !hasGates;
  $("gates-none").hidden = hasGates;
  return hasGates ? detail.gate_weights : null;
}

export function showBanner(text) {
  const banner = $("banner");
  banner.hidden = !text;
  banner.textContent = text || "";
}

export function setStatus(text, kind) {
  const status = $("status");
  status.textContent = text;
  status.className = `pill pill-${kind}`;
}
