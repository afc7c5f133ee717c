// Image consistency per camera: each camera's mask S_m (how well its own pass agrees with the
// fused output, `image_mc.mask_per_modality` of /v1/requests) per request, with a running
// median. A camera that is silently wrong passes its health check but leaves its usual S_m
// level; clean levels differ by camera, so each is compared with its own window median (the
// same rule as the Prometheus alert MMRNetCameraSilentFault, there against a day).
// Own module and section so the request view and overlays can change without touching it.

import { fmtNumber, fmtTime, median, MODE_COLOR } from "./format.js";

const RUNNING = 10; // fused requests in the running median
const DROP_RATIO = 0.8; // recent median below this share of the window's: say so
const CAMERAS = [
  { key: "rgb", label: "RGB", color: MODE_COLOR.rgb_only },
  { key: "depth", label: "depth", color: MODE_COLOR.depth_only },
];

function dataset(label, color, extra) {
  return { label, data: [], borderColor: color, backgroundColor: color, spanGaps: true, ...extra };
}

/** S_m of one camera for a request summary, or null (not fused, no objects, older server). */
function smOf(request, camera) {
  const value = request.image_mc?.mask_per_modality?.[camera];
  return value === undefined ? null : value;
}

function runningMedian(values) {
  const out = [];
  const recent = [];
  for (const v of values) {
    if (v !== null) {
      recent.push(v);
      if (recent.length > RUNNING) recent.shift();
    }
    out.push(v === null || recent.length === 0 ? null : median(recent));
  }
  return out;
}

function note(requests) {
  const latest = requests[requests.length - 1];
  const parts = [];
  let warn = false;
  for (const cam of CAMERAS) {
    const values = requests.map((r) => smOf(r, cam.key)).filter((v) => v !== null);
    if (values.length === 0) continue;
    const recent = median(values.slice(-RUNNING));
    const all = median(values);
    const healthy = latest?.health?.[cam.key]?.status === "ok";
    if (values.length > RUNNING && healthy && all > 0 && recent < DROP_RATIO * all) {
      warn = true;
      parts.push(`${cam.label} ${fmtNumber(recent)} is ${Math.round((100 * recent) / all)}% ` +
        `of its window median ${fmtNumber(all)} while its health check passes: ` +
        "check that camera (alert MMRNetCameraSilentFault)");
    } else {
      parts.push(`${cam.label} ${fmtNumber(recent)} (window ${fmtNumber(all)})`);
    }
  }
  const text = parts.length
    ? `median of the last ${RUNNING} fused requests: ${parts.join(" · ")}`
    : "no fused request with objects in the window";
  return { text, warn };
}

/** The per-camera chart; ``update(requests)`` takes summaries, oldest first. */
export function createCameraChart() {
  const { Chart } = window;
  const chart = new Chart(document.getElementById("chart-cameras"), {
    type: "line",
    data: {
      datasets: [
        ...CAMERAS.map((c) => dataset(`${c.label} S_m`, c.color,
          { showLine: false, pointRadius: 2, borderWidth: 1 })),
        ...CAMERAS.map((c) => dataset(`${c.label} running median`, c.color,
          { pointRadius: 0, borderWidth: 2 })),
      ],
    },
    options: {
      scales: {
        x: { type: "linear", ticks: { callback: (value) => fmtTime(value), maxTicksLimit: 6 } },
        y: { min: 0, max: 1, title: { display: true, text: "mask S_m" } },
      },
      plugins: { tooltip: { callbacks: { title: (items) => fmtTime(items[0].parsed.x) } } },
    },
  });
  const noteEl = document.getElementById("cameras-note");

  return {
    chart,
    update(requests) {
      CAMERAS.forEach((cam, i) => {
        const values = requests.map((r) => smOf(r, cam.key));
        const running = runningMedian(values);
        chart.data.datasets[i].data = requests.map((r, k) => ({ x: r.timestamp, y: values[k] }));
        chart.data.datasets[CAMERAS.length + i].data =
          requests.map((r, k) => ({ x: r.timestamp, y: running[k] }));
      });
      chart.update("none");
      const { text, warn } = note(requests);
      noteEl.textContent = text;
      // Inline, so this module needs no rule in the shared style.css.
      noteEl.style.color = warn ? "var(--error)" : "";
      noteEl.style.fontWeight = warn ? "600" : "";
    },
  };
}
