// The dashboard's charts: Chart.js (vendored, global `Chart`) plus the matrix controller of
// chartjs-chart-matrix for the gate heatmaps. Each chart is built once and fed new data.

import {
  fmtTime, MODE_COLOR, MODE_LABEL, percentile, UNSAFE_RATE_ALERT, unsafeRate,
} from "./format.js";

const { Chart } = window;
Chart.defaults.animation = false; // live data: redraw at once, no tweening
Chart.defaults.maintainAspectRatio = false;
Chart.defaults.font.size = 11;
Chart.defaults.color = "#46505c";

const timeAxis = {
  type: "linear",
  ticks: { callback: (value) => fmtTime(value), maxTicksLimit: 6 },
};

function line(label, color, extra = {}) {
  return {
    label, data: [], borderColor: color, backgroundColor: color, borderWidth: 2,
    pointRadius: 2, spanGaps: false, ...extra,
  };
}

function thresholdLine(label) {
  return line(label, "#8a94a0", { borderDash: [6, 4], borderWidth: 1, pointRadius: 0 });
}

/** Builds the four time charts and returns an object that feeds them request summaries. */
export function createTimeCharts() {
  const mc = new Chart(document.getElementById("chart-mc"), {
    type: "line",
    data: {
      datasets: [line("box MC", "#3c6fd1"), line("mask MC", "#e0393e"),
        thresholdLine("mask threshold")],
    },
    options: {
      scales: { x: timeAxis, y: { min: 0, max: 1, title: { display: true, text: "MC" } } },
      plugins: { tooltip: { callbacks: { title: (items) => fmtTime(items[0].parsed.x) } } },
    },
  });

  // Per request (bars, coloured by mode), the alert's 10-minute rate and its threshold.
  const unsafe = new Chart(document.getElementById("chart-unsafe"), {
    type: "bar",
    data: { datasets: [
      { label: "per request", data: [], backgroundColor: [], barThickness: 6, order: 3 },
      line("10-min rate (the alert's)", "#1d232b", { type: "line", pointRadius: 0, order: 1 }),
      line(`alert above ${Math.round(UNSAFE_RATE_ALERT * 100)}%`, "#e63232",
        { type: "line", borderDash: [6, 4], borderWidth: 1.5, pointRadius: 0, order: 2 }),
    ] },
    options: {
      scales: {
        x: timeAxis,
        y: { min: 0, max: 1, ticks: { callback: (v) => `${Math.round(v * 100)}%` } },
      },
      plugins: { legend: { labels: { boxHeight: 2, filter: (item) => item.datasetIndex > 0 } } },
    },
  });

  const latency = new Chart(document.getElementById("chart-latency"), {
    type: "line",
    data: {
      datasets: [
        line("request (ms)", "#3c6fd1", { showLine: false, pointRadius: 3 }),
        line("p50", "#2e9e4f", { pointRadius: 0, borderWidth: 1 }),
        line("p95", "#e5b300", { pointRadius: 0, borderWidth: 1 }),
        line("p99", "#e0393e", { pointRadius: 0, borderWidth: 1 }),
      ],
    },
    options: {
      scales: { x: timeAxis, y: { beginAtZero: true, title: { display: true, text: "ms" } } },
    },
  });

  const modes = Object.keys(MODE_LABEL);
  const rate = new Chart(document.getElementById("chart-rate"), {
    type: "bar",
    data: {
      labels: [],
      datasets: modes.map((m) => ({ label: MODE_LABEL[m], data: [],
        backgroundColor: MODE_COLOR[m] })),
    },
    options: {
      scales: {
        x: { stacked: true, ticks: { maxTicksLimit: 6 } },
        y: { stacked: true, beginAtZero: true, title: { display: true, text: "requests / min" } },
      },
    },
  });

  return {
    charts: { mc, unsafe, latency, rate },

    /** requests: summaries, oldest first. thresholds: from /v1/model (may be null). */
    update(requests, thresholds) {
      const t = requests.map((r) => r.timestamp);
      const span = t.length ? [t[0], t[t.length - 1]] : [0, 1];

      const mcOf = (kind) => requests.map((r) => ({ x: r.timestamp, y: r.image_mc ? r.image_mc[kind] : null }));
      mc.data.datasets[0].data = mcOf("box");
      mc.data.datasets[1].data = mcOf("mask");
      const mcThreshold = thresholds?.mc_mask;
      mc.data.datasets[2].data = mcThreshold === undefined ? []
        : span.map((x) => ({ x, y: mcThreshold }));
      mc.update("none");

      const withObjects = requests.filter((r) => r.n_objects > 0);
      unsafe.data.datasets[0].data = withObjects.map((r) => ({ x: r.timestamp, y: r.n_unsafe / r.n_objects }));
      unsafe.data.datasets[0].backgroundColor = withObjects.map((r) => MODE_COLOR[r.mode]);
      unsafe.data.datasets[1].data = withObjects.map((r) => (
        { x: r.timestamp, y: unsafeRate(requests, r.timestamp).rate }));
      unsafe.data.datasets[2].data = span.map((x) => ({ x, y: UNSAFE_RATE_ALERT }));
      unsafe.update("none");

      const ms = requests.map((r) => r.latency_ms);
      latency.data.datasets[0].data = requests.map((r) => ({ x: r.timestamp, y: r.latency_ms }));
      [50, 95, 99].forEach((p, i) => {
        const value = percentile(ms, p);
        latency.data.datasets[i + 1].data = value === null ? [] : span.map((x) => ({ x, y: value }));
      });
      latency.update("none");

      // Requests per minute in up to 20 equal time buckets, stacked by mode.
      const buckets = Math.min(20, Math.max(1, requests.length));
      const width = Math.max(1, (span[1] - span[0]) / buckets);
      const counts = modes.map(() => new Array(buckets).fill(0));
      for (const r of requests) {
        const b = Math.min(buckets - 1, Math.floor((r.timestamp - span[0]) / width));
        counts[modes.indexOf(r.mode)][b] += 1;
      }
      rate.data.labels = counts[0].map((_, b) => fmtTime(span[0] + (b + 0.5) * width));
      rate.data.datasets.forEach((ds, i) => { ds.data = counts[i].map((c) => (c * 60) / width); });
      rate.update("none");
    },
  };
}

function gateColor(base) {
  return (ctx) => {
    const v = ctx.raw?.v ?? 0;
    return `rgba(${base}, ${0.08 + 0.92 * v})`;
  };
}

function gateChart(canvas, label, base) {
  return new Chart(canvas, {
    type: "matrix",
    data: { datasets: [{
      label, data: [], backgroundColor: gateColor(base), borderWidth: 0,
      width: ({ chart }) => (chart.chartArea || {}).width / (chart.$cols || 1),
      height: ({ chart }) => (chart.chartArea || {}).height / (chart.$rows || 1),
    }] },
    options: {
      plugins: {
        legend: { display: false },
        title: { display: true, text: label },
        tooltip: { callbacks: {
          title: () => label,
          label: (item) => `row ${item.raw.y}, col ${item.raw.x}: ${item.raw.v.toFixed(3)}`,
        } },
      },
      scales: {
        x: { type: "linear", offset: false, min: -0.5, max: 0.5, display: false },
        y: { type: "linear", offset: false, min: -0.5, max: 0.5, reverse: true, display: false },
      },
    },
  });
}

/** The two gate heatmaps (RGB, depth) for one request's gate_weights [2][h][w]. */
export function createGateCharts() {
  const rgb = gateChart(document.getElementById("gate-rgb"), "RGB weight", "224, 57, 62");
  const depth = gateChart(document.getElementById("gate-depth"), "depth weight", "46, 158, 79");
  return {
    charts: { rgb, depth },
    update(gateWeights) {
      [rgb, depth].forEach((chart, m) => {
        const grid = gateWeights[m];
        const rows = grid.length;
        const cols = rows ? grid[0].length : 0;
        const data = [];
        let sum = 0;
        grid.forEach((row, y) => row.forEach((v, x) => { data.push({ x, y, v }); sum += v; }));
        chart.$rows = rows;
        chart.$cols = cols;
        chart.options.scales.x.max = cols - 0.5;
        chart.options.scales.y.max = rows - 0.5;
        const name = m === 0 ? "RGB" : "depth";
        chart.options.plugins.title.text = `${name} weight (mean ${(sum / Math.max(1, data.length)).toFixed(2)})`;
        chart.data.datasets[0].data = data;
        chart.update("none");
      });
    },
  };
}
