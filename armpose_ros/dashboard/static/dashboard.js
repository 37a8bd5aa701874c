// The dashboard page: state and live view pushed over one WebSocket; nothing here writes to the robot or the node.
// Every text that comes from a message is put in the page with textContent (never as markup).
"use strict";

const LABEL = { OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE", UNCHECKED: "NOT CHECKED" };
let windowS = 60;
let lastUpdates = -1;
let liveUrl = null;
const charts = {};  // joint -> {plot, data: [t, disc, warn, error]}

function el(tag, attrs = {}, text = null) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== null) e.textContent = text;
  return e;
}

function fmt(v, digits) {
  return (v === null || v === undefined || !Number.isFinite(v)) ? "\u2013" : v.toFixed(digits);
}

function clockText(t) {
  return new Date(t * 1000).toLocaleTimeString([], { hour12: false });
}

// --- joints ---------------------------------------------------------------------------------
const JOINT_FIELDS = ["joint", "level", "encoder", "estimate", "discrepancy", "thresholds", "confidence", "coverage",
                      "status"];

function jointRow(name) {
  const tbody = document.querySelector("#joint-table tbody");
  for (const tr of tbody.rows) if (tr.dataset.joint === name) return tr;
  const tr = el("tr");
  tr.dataset.joint = name;
  for (const f of JOINT_FIELDS) {
    const td = el("td", { "data-field": f });
    if (!["joint", "level", "status"].includes(f)) td.className = "num";
    tr.appendChild(td);
  }
  tbody.appendChild(tr);
  return tr;
}

function setCell(tr, field, text) {
  tr.querySelector(`td[data-field="${field}"]`).textContent = text;
}

function showJoints(joints, gone) {
  for (const j of joints) {
    const tr = jointRow(j.joint);
    const display = gone ? "STALE" : j.display;
    tr.className = `row-${display}`;
    tr.dataset.level = display;
    tr.dataset.stamp = j.image_stamp_s === null ? "" : String(j.image_stamp_s);  // which image the row is of
    setCell(tr, "joint", j.joint);
    const lv = tr.querySelector('td[data-field="level"]');
    lv.replaceChildren(el("span", { class: `level level-${display}` }, LABEL[display] || display));
    setCell(tr, "encoder", fmt(j.encoder_deg, 2));
    setCell(tr, "estimate", fmt(j.estimate_deg, 2));
    setCell(tr, "discrepancy", fmt(j.discrepancy_deg, 2));
    setCell(tr, "thresholds", `${fmt(j.warn_deg, 1)} / ${fmt(j.error_deg, 1)}`);
    setCell(tr, "confidence", fmt(j.confidence_pct, 1));
    setCell(tr, "coverage", `${fmt(j.coverage_warn_pct, 0)} / ${fmt(j.coverage_error_pct, 0)}`);
    const status = tr.querySelector('td[data-field="status"]');
    status.replaceChildren();
    if (j.note) status.appendChild(el("strong", {}, j.note + ": "));
    status.appendChild(document.createTextNode(gone ? "estimator gone; last: " + j.message : j.message));
  }
}

// --- pipeline -------------------------------------------------------------------------------
function showPipeline(msg) {
  const p = msg.pipeline || {};
  const gone = msg.estimator_gone;
  const lvl = document.getElementById("pipeline-level");
  const level = gone || !msg.pipeline ? "STALE" : p.level;
  lvl.className = `level level-${level}`;
  lvl.textContent = gone ? "GONE" : level;
  document.getElementById("pipeline-message").textContent = p.message || "";
  const noEncoder = p.state === "no_encoder";  // the pipeline's state key, not its message
  const rows = [
    ["state", p.state || "\u2013"],
    ["image rate (Hz)", fmt(p.image_rate_hz, 1)],
    ["joint_states rate (Hz)", fmt(p.joint_states_rate_hz, 1)],
    ["processing rate (Hz)", fmt(p.processing_rate_hz, 1)],
    ["latency p50 / p99 (ms)", `${fmt(p.latency_p50_ms, 1)} / ${fmt(p.latency_p99_ms, 1)}`],
    ["frames processed", fmt(p.frames_processed, 0)],
    ["frames dropped while busy", fmt(p.frames_dropped, 0)],
    ["frames lost in transport", fmt(p.frames_lost, 0)],
    ["encoder data", noEncoder ? "STALE (no joint_states)" : "fresh"],
    ["camera images", p.state === "no_images" ? "STALE (no images)" : "fresh"],
    ["last diagnostics (s ago)", fmt(msg.diagnostics_age_s, 1)],
    ["live view image (s ago)", fmt(msg.image_age_s, 1)],
    ["model", p.model || "\u2013"],
  ];
  for (const [k, v] of Object.entries(p.problems || {})) rows.push([`problem: ${k}`, v]);
  const tbody = document.querySelector("#pipeline-table tbody");
  tbody.replaceChildren(...rows.map(([k, v]) => {
    const tr = el("tr");
    tr.dataset.key = k;
    tr.append(el("td", {}, k), el("td", {}, v));
    return tr;
  }));
}

// --- alarms ---------------------------------------------------------------------------------
function showAlarms(alarms) {
  const tbody = document.querySelector("#alarm-table tbody");
  tbody.replaceChildren(...alarms.map((a) => {
    const tr = el("tr", { class: a.active ? "active" : "" });
    tr.dataset.joint = a.joint;
    tr.dataset.level = a.level;
    const lv = el("td");
    lv.appendChild(el("span", { class: `level level-${a.level}` }, a.level));
    tr.append(el("td", {}, clockText(a.start)), el("td", {}, a.joint), lv, el("td", {}, a.message),
              el("td", { class: "num" }, fmt(a.duration_s, 1) + (a.active ? " (active)" : "")));
    return tr;
  }));
}

// --- charts ---------------------------------------------------------------------------------
function chartFor(joint) {
  if (charts[joint]) return charts[joint];
  const box = el("div", { class: "chart" });
  box.dataset.joint = joint;
  box.appendChild(el("h3", {}, joint));
  document.getElementById("charts").appendChild(box);
  const data = [[], [], [], []];
  const width = Math.max(380, Math.min(560, box.clientWidth || 420));
  const opts = {
    width, height: 150,
    scales: { x: { time: true }, y: { range: (u, min, max) => [0, Math.max(1, max * 1.1)] } },
    axes: [{}, { label: "deg", size: 50 }],
    series: [{},
      { label: "|discrepancy| (deg)", stroke: "#0969da", width: 2, spanGaps: false },
      { label: "WARN (deg)", stroke: "#bf8700", dash: [6, 4] },
      { label: "ERROR (deg)", stroke: "#d1242f", dash: [6, 4] }],
    legend: { show: true },
  };
  const plot = new uPlot(opts, data, box);
  charts[joint] = { plot, data };
  return charts[joint];
}

function trim(c, now) {
  const since = now - windowS;
  let k = 0;
  while (k < c.data[0].length && c.data[0][k] < since) k++;
  if (k) for (const a of c.data) a.splice(0, k);
}

function setHistory(msg) {
  for (const [joint, pts] of Object.entries(msg.joints)) {
    const c = chartFor(joint);
    c.data = [pts.map((p) => p[0]), pts.map((p) => p[1]), pts.map((p) => p[2]), pts.map((p) => p[3])];
    c.plot.setData(c.data);
  }
}

function addPoints(msg) {
  for (const j of msg.joints) {
    const c = chartFor(j.joint);
    c.data[0].push(msg.t);
    c.data[1].push(j.discrepancy_deg === null ? null : Math.abs(j.discrepancy_deg));
    c.data[2].push(j.warn_deg);
    c.data[3].push(j.error_deg);
    trim(c, msg.now);
    c.plot.setData(c.data);
  }
}

document.getElementById("window").addEventListener("change", async (ev) => {
  windowS = Number(ev.target.value);
  const r = await fetch(`api/history?seconds=${windowS}`, { credentials: "same-origin" });  // once, on request
  if (r.ok) setHistory(await r.json());
});

// --- the connection -------------------------------------------------------------------------
function showBanner(text) {
  const b = document.getElementById("banner");
  b.textContent = text;
  b.hidden = !text;
}

function onState(msg) {
  document.getElementById("clock").textContent = clockText(msg.now);
  showBanner(msg.banner);
  showJoints(msg.joints, msg.estimator_gone);
  showPipeline(msg);
  if (msg.alarms) showAlarms(msg.alarms);
  if (msg.updates !== lastUpdates && msg.t !== null) {
    if (lastUpdates >= 0) addPoints(msg);
    lastUpdates = msg.updates;
  }
  document.getElementById("live-note").textContent = msg.image_stale
    ? (msg.image_age_s === null ? "no image yet" : `no image for ${fmt(msg.image_age_s, 1)} s`) : "";
  document.body.dataset.updates = String(msg.updates);
}

// --- live view: the camera's image and, drawn here, the skeletons of the same stamp ---------------
const SKELETON = { estimate: "#00dcff", encoder: "#ffffff" };  // camera cyan, encoder white (the legend's)
let pendingOverlay = null;  // the overlay message that comes just before its frame

function drawSkeleton(ctx, pts, edges, colour, sx, sy, dx, dy) {
  ctx.strokeStyle = colour;
  ctx.fillStyle = colour;
  ctx.lineWidth = 2;
  for (const [a, b] of edges) {
    const p = pts[a], q = pts[b];
    if (!p || !q) continue;
    ctx.beginPath();
    ctx.moveTo(dx + p[0] * sx, dy + p[1] * sy);
    ctx.lineTo(dx + q[0] * sx, dy + q[1] * sy);
    ctx.stroke();
  }
  for (const p of pts) {
    if (!p) continue;
    ctx.beginPath();
    ctx.arc(dx + p[0] * sx, dy + p[1] * sy, 3, 0, 2 * Math.PI);
    ctx.fill();
  }
}

function drawOverlay(ov) {
  const canvas = document.getElementById("live-overlay");
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, w, h);
  if (!ov || !ov.edges || !ov.width) { canvas.dataset.drawn = "0"; return; }
  const s = Math.min(w / ov.width, h / ov.height);  // the image is shown contained, centred
  const dx = (w - ov.width * s) / 2, dy = (h - ov.height * s) / 2;
  let drawn = 0;
  for (const key of ["encoder", "estimate"]) {
    if (ov[key]) { drawSkeleton(ctx, ov[key], ov.edges, SKELETON[key], s, s, dx, dy); drawn += 1; }
  }
  canvas.dataset.drawn = String(drawn);
  canvas.dataset.stamp = String(ov.stamp);
}

function onFrame(blob) {
  const img = document.getElementById("live-image");
  const url = URL.createObjectURL(new Blob([blob], { type: "image/jpeg" }));
  const ov = pendingOverlay;
  pendingOverlay = null;
  img.onload = () => drawOverlay(ov);  // on the image it belongs to, once shown
  img.src = url;
  if (liveUrl) URL.revokeObjectURL(liveUrl);
  liveUrl = url;
  document.body.dataset.frames = String(Number(document.body.dataset.frames || 0) + 1);
}

function connect() {
  const conn = document.getElementById("connection");
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { conn.textContent = "connected"; conn.className = "conn-up"; };
  ws.onmessage = (ev) => {
    if (typeof ev.data !== "string") return onFrame(ev.data);
    const msg = JSON.parse(ev.data);
    if (msg.type === "history") setHistory(msg);
    else if (msg.type === "state") onState(msg);
    else if (msg.type === "overlay") pendingOverlay = msg;
  };
  ws.onclose = () => {
    conn.textContent = "disconnected: retrying"; conn.className = "conn-down";
    showBanner("the dashboard server is not reachable: the page shows the last state it received");
    setTimeout(connect, 1000);
  };
}

window.addEventListener("DOMContentLoaded", connect);
