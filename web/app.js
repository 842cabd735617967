// orchard-servo operator dashboard: plain browser JavaScript, no build step, no CDN.
// Talks to the server's REST API (/api/v1), its state WebSocket (/api/v1/stream) and its
// binary video WebSocket (/api/v1/video); plots with plotly.js served by the server.
"use strict";

const IMAGE_W = 640, IMAGE_H = 480;
const PLOT_WINDOW_S = 30, PLOT_PERIOD_MS = 100, HEARTBEAT_MS = 200, STALE_S = 1.0;
const $ = (id) => document.getElementById(id);

const state = {
  token: sessionStorage.getItem("orchard-token") || "",
  me: null, status: null, statusByImage: new Map(), holdsLease: false,
  lastStreamAt: 0, lastVideoAt: 0, clockOffset: null, jobId: null,
  series: { t: [], e: [[], [], [], [], []], norm: [], v: [[], [], [], [], [], []] },
  lastSampleT: null, plotsReady: false,
  logs: [], stream: null, video: null, decision: null,
};
// what the browser tests read: frames shown and capture-to-display latency (ms)
window.orchardMetrics = { framesShown: 0, latenciesMs: [], lastStatus: null };

function api(path, options = {}) {
  const headers = { Authorization: `Bearer ${state.token}`, ...(options.headers || {}) };
  if (options.body !== undefined) headers["Content-Type"] = "application/json";
  return fetch(`/api/v1${path}`, { ...options, headers });
}

async function apiJson(path, options) {
  const response = await api(path, options);
  const body = await response.json().catch(() => ({}));
  if (!response.ok) {
    const message = `${options?.method || "GET"} ${path}: ${body.detail || response.status}`;
    addLog({ level: "WARNING", message, t_s: null });
    throw new Error(message);
  }
  return body;
}

// ----- sign-in ---------------------------------------------------------------------------

async function signIn(token) {
  state.token = token;
  const response = await api("/me");
  if (!response.ok) {
    $("signin-error").textContent = response.status === 401 ? "unknown or revoked token" : `error ${response.status}`;
    return false;
  }
  state.me = await response.json();
  sessionStorage.setItem("orchard-token", token);
  $("signin").hidden = true;
  $("main").hidden = false;
  $("who").textContent = `${state.me.label} (${state.me.role})`;
  for (const element of document.querySelectorAll("[data-needs]")) {
    element.hidden = !state.me.permissions.includes(element.dataset.needs);
  }
  $("start").hidden = !state.me.permissions.includes("jobs");
  $("abort").hidden = !state.me.permissions.includes("jobs");
  setUpPlots();
  connectStream();
  connectVideo();
  loadLogs();
  loadRuns();
  return true;
}

$("signin-form").addEventListener("submit", (event) => {
  event.preventDefault();
  signIn($("token").value.trim());
});
$("signout").addEventListener("click", () => {
  sessionStorage.removeItem("orchard-token");
  location.reload();
});

// ----- state stream ----------------------------------------------------------------------

function wsUrl(path) {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  return `${scheme}://${location.host}/api/v1${path}?token=${encodeURIComponent(state.token)}`;
}

function connectStream() {
  const ws = new WebSocket(wsUrl("/stream"));
  state.stream = ws;
  ws.onmessage = (event) => {
    state.lastStreamAt = performance.now();
    const message = JSON.parse(event.data);
    if (message.type === "snapshot") onStatus(message.status);
    else if (message.type === "log") addLog(message.log);
    else if (message.type === "event" && message.event.type === "job") onJobEvent(message.event);
  };
  ws.onclose = () => setTimeout(connectStream, 1000);
}

function onStatus(status) {
  state.status = status;
  window.orchardMetrics.lastStatus = status;
  const offset = performance.now() / 1000 - status.t_s;
  state.clockOffset = state.clockOffset === null ? offset : Math.min(state.clockOffset, offset);
  if (status.camera.image_seq !== null) {
    state.statusByImage.set(status.camera.image_seq, status);
    if (state.statusByImage.size > 120) state.statusByImage.delete(state.statusByImage.keys().next().value);
  }
  $("engine-state").textContent = status.engine_state;
  $("engine-reason").textContent = status.engine_reason;
  $("banner").className = `banner state-${status.engine_state}`;
  const holder = status.lease.holder;
  state.holdsLease = Boolean(holder && state.me && holder.token_id === state.me.token_id);
  $("lease-holder").textContent = holder ? `lease: ${holder.label} (${holder.role})` : "lease: free";
  $("confirm").disabled = status.engine_state !== "AWAITING_CONFIRMATION";
  if (status.active_job !== state.jobId && status.active_job) {
    state.jobId = status.active_job;
    resetSeries();
  }
  recordSeries(status);
}

function onJobEvent(event) {
  // the run's record and figure are written as it ends: look twice
  if (["failed", "canceled", "succeeded"].includes(event.state)) {
    setTimeout(loadRuns, 1500);
    setTimeout(loadRuns, 6000);
  }
}

setInterval(() => {
  if (state.holdsLease && state.stream && state.stream.readyState === WebSocket.OPEN) {
    state.stream.send(JSON.stringify({ type: "heartbeat" }));
  }
}, HEARTBEAT_MS);

// ----- health ----------------------------------------------------------------------------

function showAge(id, seconds) {
  const element = $(id);
  element.textContent = seconds === null || seconds === undefined ? "—" : `${seconds.toFixed(1)} s`;
  element.classList.toggle("stale", seconds === null || seconds > STALE_S);
}

setInterval(() => {
  if (!state.me) return;
  const now = performance.now();
  const streamAge = state.lastStreamAt ? (now - state.lastStreamAt) / 1000 : null;
  showAge("age-stream", streamAge);
  showAge("age-video", state.lastVideoAt ? (now - state.lastVideoAt) / 1000 : null);
  const status = state.status;
  const extra = streamAge || 0;
  showAge("age-arm", status && status.robot.state_age_s !== null ? status.robot.state_age_s + extra : null);
  showAge("age-camera", status && status.camera.frame_age_s !== null ? status.camera.frame_age_s + extra : null);
  if (streamAge === null || streamAge > STALE_S) {
    $("banner").classList.add("stale");
    $("engine-reason").textContent = `no news from the server for ${(streamAge || 0).toFixed(1)} s`;
  }
}, 250);

// ----- video and overlays ----------------------------------------------------------------

function connectVideo() {
  const ws = new WebSocket(wsUrl("/video"));
  ws.binaryType = "arraybuffer";
  state.video = ws;
  let drawing = false;
  ws.onmessage = async (event) => {
    if (drawing) return; // latest wins: skip frames while one is being drawn
    drawing = true;
    try {
      const view = new DataView(event.data);
      const length = view.getUint32(0);
      const header = JSON.parse(new TextDecoder().decode(new Uint8Array(event.data, 4, length)));
      const jpeg = new Blob([new Uint8Array(event.data, 4 + length)], { type: "image/jpeg" });
      const bitmap = await createImageBitmap(jpeg);
      drawFrame(bitmap, header);
    } finally {
      drawing = false;
    }
  };
  ws.onclose = () => setTimeout(connectVideo, 1000);
}

function statusForImage(seq) {
  if (state.statusByImage.has(seq)) return state.statusByImage.get(seq);
  let best = null;
  for (const [imageSeq, status] of state.statusByImage) if (imageSeq <= seq) best = status;
  return best;
}

function drawFrame(bitmap, header) {
  const canvas = $("camera");
  const ctx = canvas.getContext("2d");
  ctx.drawImage(bitmap, 0, 0, IMAGE_W, IMAGE_H);
  const status = statusForImage(header.seq);
  if (status) drawOverlays(ctx, status);
  state.lastVideoAt = performance.now();
  window.orchardMetrics.framesShown += 1;
  if (state.clockOffset !== null) {
    const latency = performance.now() - (header.stamp_s + state.clockOffset) * 1000;
    const latencies = window.orchardMetrics.latenciesMs;
    latencies.push(latency);
    if (latencies.length > 2000) latencies.shift();
  }
}

function ellipseOf(features) {
  const [x, y, n20, n11, n02] = features;
  const a = 4 * n20, b = 4 * n11, c = 4 * n02;
  const mean = (a + c) / 2, diff = Math.sqrt(((a - c) / 2) ** 2 + b * b);
  return { x, y, major: Math.sqrt(Math.max(mean + diff, 0)), minor: Math.sqrt(Math.max(mean - diff, 0)),
           angle: 0.5 * Math.atan2(2 * b, a - c) };
}

function strokeEllipse(ctx, features, colour, width) {
  const e = ellipseOf(features);
  ctx.beginPath();
  ctx.ellipse(e.x, e.y, e.major, e.minor, e.angle, 0, 2 * Math.PI);
  ctx.strokeStyle = colour;
  ctx.lineWidth = width;
  ctx.stroke();
}

function drawOverlays(ctx, status) {
  if ($("show-decision").checked) drawDecision(ctx);
  ctx.font = "bold 15px system-ui";
  for (const c of status.candidates || []) {
    ctx.beginPath();
    ctx.arc(c.x, c.y, c.r, 0, 2 * Math.PI);
    ctx.strokeStyle = "#e0b000";
    ctx.lineWidth = 1.5;
    ctx.setLineDash([5, 4]);
    ctx.stroke();
    ctx.setLineDash([]);
    ctx.fillStyle = "#ffd000";
    ctx.fillText(String(c.id), c.x - 4, c.y - c.r - 4);
  }
  if ($("show-roi").checked && status.roi_px) {
    const [x, y, r] = status.roi_px;
    ctx.beginPath();
    ctx.arc(x, y, r, 0, 2 * Math.PI);
    ctx.strokeStyle = "rgba(0, 160, 255, 0.8)";
    ctx.lineWidth = 1;
    ctx.stroke();
  }
  if (status.desired_features_px) strokeEllipse(ctx, status.desired_features_px, "#ff1010", 2.5);
  if (status.features_px) strokeEllipse(ctx, status.features_px, "#00e000", 2.5);
}

// ----- decision matrix overlay ------------------------------------------------------------

const DECISION_PERIOD_MS = 500;

// D / T as a heat map: transparent where there is no evidence, more opaque orange as D grows,
// solid red where D > T (an apple there would be selected).
function decisionImage(decision) {
  const image = new ImageData(decision.cols, decision.rows);
  decision.values.forEach((row, r) => row.forEach((value, c) => {
    const i = 4 * (r * decision.cols + c);
    const above = value >= 1;
    image.data[i] = 255;
    image.data[i + 1] = above ? 40 : 160;
    image.data[i + 2] = 0;
    image.data[i + 3] = Math.round(200 * Math.min(value, 1));
  }));
  return createImageBitmap(image);
}

async function loadDecision() {
  if (!state.me || !$("show-decision").checked) return;
  // polled: a failed poll (engine not ticking yet, connection lost) only hides the overlay
  const response = await api("/decision").catch(() => null);
  const decision = response && response.ok ? await response.json() : null;
  state.decision = decision && decision.rows ? { ...decision, bitmap: await decisionImage(decision) } : null;
}

setInterval(loadDecision, DECISION_PERIOD_MS);
$("show-decision").addEventListener("change", loadDecision);

function drawDecision(ctx) {
  const decision = state.decision;
  if (!decision) return;
  ctx.save();
  ctx.imageSmoothingEnabled = true;
  ctx.drawImage(decision.bitmap, 0, 0, decision.cols * decision.cell_px, decision.rows * decision.cell_px);
  ctx.restore();
}

function imagePoint(event) {
  const rect = $("camera").getBoundingClientRect();
  const scale = Math.min(rect.width / IMAGE_W, rect.height / IMAGE_H);
  const left = rect.left + (rect.width - IMAGE_W * scale) / 2;
  const top = rect.top + (rect.height - IMAGE_H * scale) / 2;
  return { u: (event.clientX - left) / scale, v: (event.clientY - top) / scale };
}

$("camera").addEventListener("click", async (event) => {
  if (!state.me || !state.me.permissions.includes("select")) return;
  const { u, v } = imagePoint(event);
  if (u < 0 || v < 0 || u >= IMAGE_W || v >= IMAGE_H) return;
  // The tapped point, not a candidate id: the server selects the candidate under the point in
  // its own latest list (ids index a list the server renews every frame).
  const body = { u_px: u, v_px: v };
  await apiJson("/target", { method: "POST", body: JSON.stringify(body) }).catch(() => {});
});

// ----- commands --------------------------------------------------------------------------

async function stop() {
  if (state.stream && state.stream.readyState === WebSocket.OPEN) {
    state.stream.send(JSON.stringify({ type: "stop" }));
  }
  await api("/stop", { method: "POST" });
}

$("stop").addEventListener("click", stop);
document.addEventListener("keydown", (event) => {
  const typing = ["INPUT", "SELECT", "TEXTAREA"].includes(document.activeElement?.tagName);
  if (event.key === "Escape" || (event.key === " " && !typing)) {
    event.preventDefault();
    if (state.me) stop();
  }
});

$("lease-take").addEventListener("click", async () => {
  const holder = state.status?.lease.holder;
  const takeOver = Boolean(holder && holder.token_id !== state.me.token_id);
  if (takeOver && !confirm(`Take control from ${holder.label}?`)) return;
  await apiJson("/lease", { method: "POST", body: JSON.stringify({ take_over: takeOver }) }).catch(() => {});
});
$("lease-release").addEventListener("click", () => apiJson("/lease", { method: "DELETE" }).catch(() => {}));

$("start").addEventListener("click", async () => {
  if (!state.holdsLease) {
    await apiJson("/lease", { method: "POST", body: JSON.stringify({ take_over: false }) }).catch(() => {});
  }
  const body = {
    inspection_distance_m: Number($("distance").value),
    require_confirmation: $("confirm-first").checked,
  };
  await apiJson("/jobs", { method: "POST", body: JSON.stringify(body) }).catch(() => {});
});
$("confirm").addEventListener("click", () => apiJson("/target/confirm", { method: "POST" }).catch(() => {}));
$("abort").addEventListener("click", () => {
  const job = state.status?.active_job;
  if (job) apiJson(`/jobs/${job}/cancel`, { method: "POST" }).catch(() => {});
});

$("theme").addEventListener("click", () => {
  const root = document.documentElement;
  const dark = root.dataset.theme !== "dark";
  root.dataset.theme = dark ? "dark" : "day";
  $("theme").textContent = dark ? "Daylight theme" : "Dark theme";
});

// ----- 3D view (viser, served by the same server at /viser/) ------------------------------

function showTab(threeD) {
  $("plots-body").hidden = threeD;
  $("view3d").hidden = !threeD;
  $("tab-plots").setAttribute("aria-selected", String(!threeD));
  $("tab-3d").setAttribute("aria-selected", String(threeD));
  if (threeD && !$("view3d").src) $("view3d").src = "/viser/";
}
$("tab-plots").addEventListener("click", () => showTab(false));
$("tab-3d").addEventListener("click", () => showTab(true));

// ----- plots -----------------------------------------------------------------------------

const ERROR_NAMES = ["x_g", "y_g", "n20", "n11", "n02"];
const VELOCITY_NAMES = ["vx", "vy", "vz", "wx", "wy", "wz"];

const PLOT_SAMPLE_S = 0.1, PLOT_POINTS = Math.round(PLOT_WINDOW_S / PLOT_SAMPLE_S);

function emptyPending() {
  return { t: [], e: [[], [], [], [], []], norm: [], v: [[], [], [], [], [], []] };
}

function resetSeries() {
  state.series = emptyPending();
  state.lastSampleT = null;
  if (window.Plotly && state.plotsReady) drawEmptyPlots();
}

function recordSeries(status) {
  // one sample per PLOT_SAMPLE_S (10 Hz); the plots only get what is new since their last draw
  if (state.lastSampleT !== null && status.t_s - state.lastSampleT < PLOT_SAMPLE_S) return;
  state.lastSampleT = status.t_s;
  const s = state.series;
  s.t.push(status.t_s);
  for (let i = 0; i < 5; i++) s.e[i].push(status.error ? status.error[i] : null);
  s.norm.push(status.error_norm);
  for (let i = 0; i < 6; i++) s.v[i].push(status.v_cam[i]);
}

const plotLayout = (title, yTitle) => ({
  title: { text: title, font: { size: 13 } }, margin: { l: 48, r: 8, t: 24, b: 28 },
  xaxis: { title: { text: "t (s)" } }, yaxis: { title: { text: yTitle } },
  legend: { orientation: "h", x: 1, xanchor: "right", y: 1.15, font: { size: 10 } },
  paper_bgcolor: "rgba(0,0,0,0)", plot_bgcolor: "rgba(0,0,0,0)",
  font: { color: getComputedStyle(document.body).color },
});

function drawEmptyPlots() {
  const errors = ERROR_NAMES.map((name) => ({ x: [], y: [], name, mode: "lines" }));
  errors.push({ x: [], y: [], name: "sum of squares", mode: "lines", line: { dash: "dash", color: "#888" } });
  const velocities = VELOCITY_NAMES.map((name) => ({ x: [], y: [], name, mode: "lines" }));
  const config = { displayModeBar: false, responsive: true };
  Plotly.react("plot-error", errors, plotLayout("feature error", "normalised"), config);
  Plotly.react("plot-velocity", velocities, plotLayout("camera velocity", "m/s, rad/s"), config);
}

function setUpPlots() {
  if (!window.Plotly) return;
  drawEmptyPlots();
  state.plotsReady = true;
  setInterval(updatePlots, PLOT_PERIOD_MS);
}

function updatePlots() {
  // extendTraces appends the new samples only: redrawing whole arrays ten times a second
  // would take the browser's main thread from the video
  const s = state.series;
  if (!s.t.length) return;
  state.series = emptyPending();
  const times = (n) => Array.from({ length: n }, () => s.t);
  Plotly.extendTraces("plot-error", { x: times(6), y: [...s.e, s.norm] }, [0, 1, 2, 3, 4, 5], PLOT_POINTS);
  Plotly.extendTraces("plot-velocity", { x: times(6), y: s.v }, [0, 1, 2, 3, 4, 5], PLOT_POINTS);
}

// ----- logs ------------------------------------------------------------------------------

async function loadLogs() {
  const page = await apiJson("/logs?limit=200").catch(() => null);
  if (!page) return;
  state.logs = page.logs.reverse().map((l) => ({ level: l.level, message: l.message, t_s: l.t_s }));
  renderLogs();
}

function addLog(entry) {
  state.logs.push({ level: entry.level, message: entry.message, t_s: entry.t_s });
  if (state.logs.length > 1000) state.logs.shift();
  renderLogs();
}

function renderLogs() {
  const level = $("log-level").value;
  const order = { INFO: 1, WARNING: 2, ERROR: 3 };
  const query = $("log-search").value.toLowerCase();
  const list = $("log-lines");
  list.replaceChildren();
  const shown = state.logs.filter((l) => (!level || (order[l.level] || 0) >= order[level])
    && (!query || l.message.toLowerCase().includes(query)));
  for (const line of shown.slice(-200).reverse()) {
    const item = document.createElement("li");
    item.className = line.level;
    const time = line.t_s === null || line.t_s === undefined ? "" : `${line.t_s.toFixed(2)} `;
    item.textContent = `${time}${line.level} ${line.message}`;
    list.appendChild(item);
  }
}
$("log-level").addEventListener("change", renderLogs);
$("log-search").addEventListener("input", renderLogs);

// ----- runs and replay -------------------------------------------------------------------

async function loadRuns() {
  const body = await apiJson("/runs?limit=20").catch(() => null);
  if (!body) return;
  const list = $("run-list");
  list.replaceChildren();
  for (const run of body.runs) {
    const item = document.createElement("li");
    const button = document.createElement("button");
    const when = new Date(run.started * 1000).toLocaleTimeString();
    button.textContent = `${when} ${run.state} ${run.summary.time_to_converge_s != null ? run.summary.time_to_converge_s.toFixed(1) + " s" : ""}`;
    button.addEventListener("click", () => showRun(run));
    item.appendChild(button);
    list.appendChild(item);
  }
}

async function blobUrl(path) {
  const response = await api(path);
  return response.ok ? URL.createObjectURL(await response.blob()) : null;
}

async function showRun(run) {
  const detail = $("run-detail");
  detail.replaceChildren();
  const summary = document.createElement("pre");
  summary.textContent = JSON.stringify(run.summary, null, 1);
  detail.appendChild(summary);
  const figure = await blobUrl(`/runs/${run.id}/figure`);
  if (figure) {
    const image = document.createElement("img");
    image.src = figure;
    image.alt = "run figure";
    detail.appendChild(image);
  }
  const series = await apiJson(`/runs/${run.id}/series`).catch(() => null);
  if (!series || !series.replay.length) return;
  const canvas = document.createElement("canvas");
  canvas.width = IMAGE_W; canvas.height = IMAGE_H; canvas.style.width = "100%";
  const slider = document.createElement("input");
  slider.type = "range"; slider.min = 0; slider.max = series.replay.length - 1; slider.value = 0;
  slider.setAttribute("aria-label", "replay position");
  const plot = document.createElement("div");
  plot.id = "replay-plot";
  plot.style.height = "180px";
  detail.append(slider, canvas, plot);
  const t = series.series.t_s;
  const norm = series.series.error_norm;
  const vz = series.series.v_cam.map((v) => v[2]);
  const cursor = (x) => [{ type: "line", x0: x, x1: x, yref: "paper", y0: 0, y1: 1,
                           line: { color: "#d00", width: 2 } }];
  if (window.Plotly) {
    Plotly.newPlot(plot, [
      { x: t, y: norm, name: "sum of squared errors", mode: "lines" },
      { x: t, y: vz, name: "vz (m/s)", mode: "lines", yaxis: "y2" },
    ], { ...plotLayout("replay", "error"), yaxis2: { overlaying: "y", side: "right" },
         shapes: cursor(series.replay[0].t_s) }, { displayModeBar: false, responsive: true });
  }
  const draw = async () => {
    const frame = series.replay[Number(slider.value)];
    if (window.Plotly) Plotly.relayout(plot, { shapes: cursor(frame.t_s) });
    const url = await blobUrl(`/runs/${run.id}/frames/${frame.file}`);
    if (!url) return;
    const bitmap = await createImageBitmap(await (await fetch(url)).blob());
    const ctx = canvas.getContext("2d");
    ctx.drawImage(bitmap, 0, 0, IMAGE_W, IMAGE_H);
    if (frame.desired_px) strokeEllipse(ctx, frame.desired_px, "#ff1010", 2.5);
    if (frame.observed_px) strokeEllipse(ctx, frame.observed_px, "#00e000", 2.5);
    ctx.fillStyle = "#fff"; ctx.font = "bold 16px system-ui";
    ctx.fillText(`t = ${frame.t_s.toFixed(2)} s  ${frame.tracker_state}`, 8, 20);
  };
  slider.addEventListener("input", draw);
  draw();
}

if (state.token) signIn(state.token);
