// MMRNet reliability dashboard: polls the service's request window (docs/api.md) and renders
// KPIs, sensor health, charts, the gallery and the selected request.

import { api, AuthRequired, hasApiKey, setApiKey } from "./api.js";
import { createCameraChart } from "./cameras.js";
import { createGateCharts, createTimeCharts } from "./charts.js";
import {
  renderDetail, renderGallery, renderHealth, renderKpis, setStatus, showBanner,
} from "./views.js";

const GALLERY_SIZE = 24; // thumbnails shown; the charts use the whole window

const state = {
  requests: [], // summaries, newest first
  windowSize: null,
  model: null,
  selectedId: null,
  detail: null,
  polls: 0,
  thumbnails: new Map(), // request id -> object URL of its overlay (verdict view)
  debugOverlays: new Map(), // request id -> object URL of its per-pass overlay
  view: "verdict", // the detail's overlay view: "verdict" or "passes"
  timer: null,
};

const timeCharts = createTimeCharts();
const gateCharts = createGateCharts();
const cameraChart = createCameraChart();
// For tests and for poking around in the browser console.
window.mmrnetDashboard = {
  state, charts: { ...timeCharts.charts, ...gateCharts.charts, cameras: cameraChart.chart },
};

function interval() {
  return Number(document.getElementById("interval").value);
}

function limit() {
  return Number(document.getElementById("limit").value);
}

async function loadModel() {
  try {
    state.model = await api.model();
    const m = state.model;
    document.getElementById("model").textContent =
      `model ${m.name} ${m.version} (${m.variant}), input ${m.input_width}×${m.input_height}`;
  } catch (err) {
    if (err instanceof AuthRequired) throw err;
    document.getElementById("model").textContent = `model: unavailable (${err.message})`;
  }
}

/** The selected request's overlay in the chosen view, each fetched once. */
async function overlaySrc(id) {
  const cache = state.view === "verdict" ? state.thumbnails : state.debugOverlays;
  let src = cache.get(id);
  if (!src) {
    src = await api.overlayUrl(id, state.view);
    cache.set(id, src);
  }
  return src;
}

async function select(id) {
  state.selectedId = id;
  try {
    const detail = await api.request(id);
    if (state.selectedId !== id) return; // another card was clicked meanwhile
    state.detail = detail;
    const src = await overlaySrc(id);
    if (state.selectedId !== id) return;
    const gates = renderDetail(detail, src);
    if (gates) gateCharts.update(gates);
  } catch (err) {
    showBanner(`request ${id}: ${err.message}`);
  }
  render();
}

function render() {
  renderKpis(state.requests, state.windowSize);
  renderHealth(state.requests);
  const oldestFirst = [...state.requests].reverse();
  timeCharts.update(oldestFirst, state.model?.thresholds);
  cameraChart.update(oldestFirst);
  renderGallery(state.requests.slice(0, GALLERY_SIZE), state.selectedId, state.thumbnails, api.overlayUrl, select);
}

async function poll() {
  try {
    if (!state.model) await loadModel();
    const data = await api.requests(limit());
    state.requests = data.requests;
    state.windowSize = data.window_size;
    state.polls += 1;
    showBanner("");
    setStatus(state.model?.ready === false ? "model not ready" : "live", state.model?.ready === false ? "warn" : "ok");
    document.getElementById("updated").textContent = `updated ${new Date().toLocaleTimeString([], { hour12: false })}`;
    render();
    const ids = new Set(state.requests.map((r) => r.id));
    for (const [id, url] of state.debugOverlays) {
      if (!ids.has(id)) { URL.revokeObjectURL(url); state.debugOverlays.delete(id); }
    }
    if (state.selectedId && !ids.has(state.selectedId)) state.selectedId = null;
    if (!state.selectedId && state.requests.length) await select(state.requests[0].id);
  } catch (err) {
    if (err instanceof AuthRequired) {
      document.getElementById("keyform").hidden = false;
      document.getElementById("keyerror").hidden = !hasApiKey(); // a key was sent: wrong one
      setStatus("API key needed", "warn");
      document.getElementById("apikey").focus();
    } else {
      setStatus("offline", "error");
      showBanner(`cannot reach the service: ${err.message}`);
    }
  } finally {
    schedule();
  }
}

function schedule() {
  clearTimeout(state.timer);
  const ms = interval();
  if (ms > 0) state.timer = setTimeout(poll, ms);
}

document.getElementById("interval").addEventListener("change", () => { schedule(); });
for (const radio of document.querySelectorAll("input[name=overlay-view]")) {
  radio.addEventListener("change", async () => {
    state.view = radio.value;
    if (!state.selectedId) return;
    try {
      document.getElementById("detail-img").src = await overlaySrc(state.selectedId);
    } catch (err) {
      showBanner(`overlay: ${err.message}`);
    }
  });
}
document.getElementById("limit").addEventListener("change", () => { clearTimeout(state.timer); poll(); });
document.getElementById("keyform").addEventListener("submit", (event) => {
  event.preventDefault();
  setApiKey(document.getElementById("apikey").value.trim());
  document.getElementById("keyform").hidden = true;
  state.model = null;
  clearTimeout(state.timer);
  poll();
});

poll();
