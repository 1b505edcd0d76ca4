// accelbridge live page: one WebSocket feed (/feed), one card per node. No libraries: everything
// is served by the bridge.
//
// What a frame costs, and why it stays small with 64 nodes (docs/decisions/web-round2.md):
// - a feed message only stores: the newest estimate, and a point of the trace every
//   WINDOW_S / TRACE_POINTS seconds into fixed-size typed arrays (no allocation per estimate);
// - each card has one canvas, the size it is shown at (no scaling by the compositor), drawn in one
//   pass over at most TRACE_POINTS points, on a copy of the static layer (plot frames) made once;
// - a card is drawn only when it changed, is on screen, and was last drawn PLOT_MS ago; at most
//   DRAWS_PER_FRAME cards a frame, least recently drawn first, so the work spreads over frames;
// - text is written only when it differs; the figures of each estimate go into a box of fixed
//   size (`contain: strict` in style.css), so a new figure lays out that box and nothing else;
//   the layout is never read;
// - cards off screen are skipped by the browser (`content-visibility: auto`) and by this script.
"use strict";
const WINDOW_S = 30;          // height and speed plots, and the top view's trace
const TRACE_POINTS = 300;     // per node: a point every 0.1 s over the window
const RESTS_KEPT = 50;
const RECONNECT_MAX_MS = 5000;
const PLOT_MS = 100;          // a card's canvas at most this often (10 Hz reads as smooth)
const TEXT_MS = 250;          // its figures at most this often: as fast as anyone reads them
const DRAWS_PER_FRAME = 3;    // cards drawn in one frame at most
// the canvas: the top view, then height and speed, in CSS pixels (style.css gives the same size)
const W = 320, TOP_H = 230, SERIES_H = 70, GAP = 6;
const H = TOP_H + 2 * (SERIES_H + GAP);
const HEIGHT_Y = TOP_H + GAP, SPEED_Y = HEIGHT_Y + SERIES_H + GAP;
const DPR = Math.max(1, Math.round(window.devicePixelRatio || 1));

const token = new URLSearchParams(location.hash.slice(1)).get("token");
const nodes = new Map();
const main = document.getElementById("nodes");
const linkEl = document.getElementById("link");
const summaryEl = document.getElementById("summary");
let commands = false;
let socket = null;
let retryMs = 250;
// frame intervals (ms) and the script's own time in each frame (ms), for `make bench`; bounded
const frames = [];
const work = [];
window.accelbridge = { frames, work, nodes };
function keep(list, v) { list.push(v); if (list.length > 4096) list.shift(); }

const byElement = new WeakMap();
const onScreen = new Set();
const seen = new IntersectionObserver((entries) => {
  for (const e of entries) {
    const n = byElement.get(e.target);
    if (!n) continue;
    if (e.isIntersecting) { onScreen.add(n); n.dirty = true; n.textDirty = true; } else onScreen.delete(n);
  }
});
const changed = new Set();  // nodes with a new estimate since the last frame (their data attributes)

// the static layer, made once and copied under every drawing: the three plots' panels
const staticLayer = (() => {
  const c = document.createElement("canvas");
  c.width = W * DPR; c.height = H * DPR;
  const g = c.getContext("2d");
  g.scale(DPR, DPR);
  g.fillStyle = "#fff"; g.fillRect(0, 0, W, H);  // the card's own colour (the canvas is opaque)
  g.fillStyle = "#fbfcfd"; g.strokeStyle = "#eaeef2";
  for (const [y, h] of [[0, TOP_H], [HEIGHT_Y, SERIES_H], [SPEED_Y, SERIES_H]]) {
    g.fillRect(0, y, W, h); g.strokeRect(0.5, y + 0.5, W - 1, h - 1);
  }
  return c;
})();

function el(tag, attrs, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

function setText(e, text) { if (e.textContent !== text) e.textContent = text; }

function card(id) {
  const sec = el("section", { class: "node", "data-node": String(id), "data-seq": "", "data-t": "" });
  const h = el("h2", {}, `node ${id}`);
  const st = el("span", { class: "state", "data-state": "" }, "?");
  h.append(st);
  // the figures that change with every estimate in a box of fixed size; the states (at most once
  // a second, and only when they differ) below it, free to grow
  const fast = el("dl", { class: "fast" }), slow = el("dl", { class: "slow" });
  const fields = {};
  for (const name of ["position", "std (1σ)", "speed", "calibration", "link", "counters"]) {
    const dl = ["calibration", "link", "counters"].includes(name) ? slow : fast;
    dl.append(el("dt", {}, name));
    fields[name] = el("dd", {}, "-");
    dl.append(fields[name]);
  }
  const canvas = el("canvas", { width: String(W * DPR), height: String(H * DPR) });
  sec.append(h, fast, slow, canvas);
  if (commands && token) {
    const box = el("div", { class: "cmd" });
    for (const name of ["stop", "start", "recalibrate"]) {
      const b = el("button", { type: "button" }, name);
      b.addEventListener("click", () => send({ type: "command", node: id, name, arg: "0", token }));
      box.append(b);
    }
    sec.append(box);
  }
  // in node order
  let after = null;
  for (const other of nodes.values()) if (other.id > id && (!after || other.id < after.id)) after = other;
  main.insertBefore(sec, after ? after.sec : null);
  main.dataset.count = String(nodes.size + 1);
  const f64 = () => new Float64Array(TRACE_POINTS);
  const n = {
    id, sec, st, fields, g: canvas.getContext("2d", { alpha: false }),
    // the trace: a ring of TRACE_POINTS points (time, position, speed, truth: NaN where none)
    t: f64(), x: f64(), y: f64(), z: f64(), v: f64(), tx: f64(), ty: f64(), tz: f64(), head: 0, count: 0,
    rests: [], lastRest: false, latest: null, dirty: true, textDirty: true, drawnAt: 0, textAt: 0,
  };
  nodes.set(id, n);
  byElement.set(sec, n);
  seen.observe(sec);
  return n;
}

function node(id) { return nodes.get(id) || card(id); }

function fmt(v, d = 3) { return v.map((x) => x.toFixed(d)).join(", "); }

function onEstimate(e) {
  const n = node(e.node);
  const last = n.count ? n.t[(n.head + TRACE_POINTS - 1) % TRACE_POINTS] : -Infinity;
  if (e.t - last >= WINDOW_S / TRACE_POINTS || e.t < last) {  // (backwards: a restarted bridge)
    const i = n.head, tr = e.truth;
    n.t[i] = e.t; n.x[i] = e.p[0]; n.y[i] = e.p[1]; n.z[i] = e.p[2];
    n.v[i] = Math.hypot(e.v[0], e.v[1], e.v[2]);
    n.tx[i] = tr ? tr[0] : NaN; n.ty[i] = tr ? tr[1] : NaN; n.tz[i] = tr ? tr[2] : NaN;
    n.head = (i + 1) % TRACE_POINTS;
    if (n.count < TRACE_POINTS) n.count++;
  }
  if (e.rest && !n.lastRest) {
    n.rests.push(e.p);
    if (n.rests.length > RESTS_KEPT) n.rests.shift();
  }
  n.lastRest = e.rest;
  n.latest = e;
  n.dirty = true;
  n.textDirty = true;
  changed.add(n);
}

// the latest estimate as data attributes (what the browser tests read), once a frame
function writeAttrs(n) {
  const e = n.latest, d = n.sec.dataset;
  d.seq = String(e.seq); d.t = String(e.t); d.kind = e.kind;
  d.x = String(e.p[0]); d.y = String(e.p[1]); d.z = String(e.p[2]); d.rest = String(e.rest);
  if (e.truth) { d.truthX = String(e.truth[0]); d.truthY = String(e.truth[1]); d.truthZ = String(e.truth[2]); }
}

function drawText(n) {
  const e = n.latest, speed = Math.hypot(e.v[0], e.v[1], e.v[2]);
  setText(n.fields["position"], fmt(e.p) + " m" + (e.truth ? `  (truth ${fmt(e.truth)})` : ""));
  setText(n.fields["std (1σ)"], fmt(e.std) + " m");
  setText(n.fields["speed"], speed.toFixed(3) + " m/s" + (e.rest ? "  at rest" : ""));
}

function onStates(s) {
  for (const [key, st] of Object.entries(s.nodes || {})) {
    const n = node(Number(key));
    setText(n.st, st.state);
    if (n.st.dataset.state !== st.state) { n.st.dataset.state = st.state; n.sec.dataset.state = st.state; }
    const cal = st.calibration;
    const shown = ["source", "at_rest", "tilt_deg", "noise_sd_mps2"];
    setText(n.fields["calibration"], cal ? shown.filter((k) => k in cal).map((k) => `${k} ${JSON.stringify(cal[k])}`).join(", ") : "none yet");
    const link = st.link || {};
    setText(n.fields["link"], `${link.source || "-"} ${link.connected ? "up" : "down"}` + (st.clock_ppm != null ? `, clock ${st.clock_ppm} ppm` : ""));
    const c = st.counters || {};
    setText(n.fields["counters"], Object.entries(c).filter(([, v]) => v).map(([k, v]) => `${k} ${v}`).join(", ") || "all zero");
  }
  const w = s.web || {};
  setText(summaryEl, `${Object.keys(s.nodes || {}).length} nodes, ${s.clients} viewers` + (w.web_updates_dropped ? `, ${w.web_updates_dropped} updates dropped` : ""));
}

function send(obj) { if (socket && socket.readyState === 1) socket.send(JSON.stringify(obj)); }

function connect() {
  linkEl.dataset.status = "connecting"; linkEl.textContent = "connecting";
  const ws = new WebSocket(`ws://${location.host}/feed`);
  socket = ws;
  ws.onopen = () => { retryMs = 250; linkEl.dataset.status = "live"; linkEl.textContent = "live"; };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "hello") { commands = msg.commands; if (msg.states) onStates(msg.states); return; }
    if (msg.type === "update") {
      for (const e of msg.estimates) onEstimate(e);
      if (msg.states) onStates(msg.states);
    }
  };
  ws.onclose = () => {
    linkEl.dataset.status = "disconnected"; linkEl.textContent = "disconnected, retrying";
    setTimeout(connect, retryMs);
    retryMs = Math.min(RECONNECT_MAX_MS, retryMs * 2);
  };
}

// the ring's indices, oldest first, within the window ending at the latest estimate
function inWindow(n) {
  const t1 = n.latest.t, out = [];
  for (let k = 0; k < n.count; k++) {
    const i = (n.head + TRACE_POINTS - n.count + k) % TRACE_POINTS;
    if (n.t[i] >= t1 - WINDOW_S && n.t[i] <= t1) out.push(i);
  }
  return out;
}

function path(g, idx, X, Y) {
  g.beginPath();
  let pen = false;
  for (const i of idx) {
    const px = X(i), py = Y(i);
    if (Number.isNaN(px) || Number.isNaN(py)) { pen = false; continue; }
    if (pen) g.lineTo(px, py); else { g.moveTo(px, py); pen = true; }
  }
  g.stroke();
}

// one pass over one canvas: the static layer, then the top view, height and speed
function draw(n) {
  const g = n.g, e = n.latest;
  g.setTransform(1, 0, 0, 1, 0, 0);
  g.drawImage(staticLayer, 0, 0);
  g.setTransform(DPR, 0, 0, DPR, 0, 0);
  if (!e) return;
  const idx = inWindow(n);
  g.lineWidth = 1;
  g.font = "10px sans-serif";
  // top view: a square scale that holds the trace, the truth and the 2-sigma ring
  let x0 = e.p[0] - 2 * e.std[0], x1 = e.p[0] + 2 * e.std[0], y0 = e.p[1] - 2 * e.std[1], y1 = e.p[1] + 2 * e.std[1];
  let z0 = e.p[2], z1 = e.p[2], v1 = 0;
  for (const i of idx) {
    const x = n.x[i], y = n.y[i], z = n.z[i], tx = n.tx[i], ty = n.ty[i], tz = n.tz[i];
    if (x < x0) x0 = x; if (x > x1) x1 = x; if (y < y0) y0 = y; if (y > y1) y1 = y;
    if (z < z0) z0 = z; if (z > z1) z1 = z; if (n.v[i] > v1) v1 = n.v[i];
    if (!Number.isNaN(tx)) { if (tx < x0) x0 = tx; if (tx > x1) x1 = tx; if (ty < y0) y0 = ty; if (ty > y1) y1 = ty; if (tz < z0) z0 = tz; if (tz > z1) z1 = tz; }
  }
  const span = Math.max(0.2, x1 - x0, y1 - y0) * 1.15, s = TOP_H / span;
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const PX = (x) => W / 2 + (x - cx) * s, PY = (y) => TOP_H / 2 - (y - cy) * s;
  g.save();
  g.beginPath(); g.rect(0, 0, W, TOP_H); g.clip();
  g.strokeStyle = "#eaeef2"; g.beginPath();
  g.moveTo(PX(0), 0); g.lineTo(PX(0), TOP_H); g.moveTo(0, PY(0)); g.lineTo(W, PY(0)); g.stroke();
  g.strokeStyle = "#afb8c1"; path(g, idx, (i) => PX(n.tx[i]), (i) => PY(n.ty[i]));
  g.strokeStyle = "#0969da"; path(g, idx, (i) => PX(n.x[i]), (i) => PY(n.y[i]));
  g.fillStyle = "#bf8700";
  for (const p of n.rests) g.fillRect(PX(p[0]) - 3, PY(p[1]) - 3, 6, 6);
  g.strokeStyle = "#cf222e"; g.beginPath();
  g.ellipse(PX(e.p[0]), PY(e.p[1]), Math.max(1, 2 * e.std[0] * s), Math.max(1, 2 * e.std[1] * s), 0, 0, 2 * Math.PI);
  g.stroke();
  g.fillStyle = "#cf222e"; g.beginPath(); g.arc(PX(e.p[0]), PY(e.p[1]), 3, 0, 2 * Math.PI); g.fill();
  g.restore();
  g.fillStyle = "#57606a"; g.fillText(`${span.toFixed(2)} m across`, 4, TOP_H - 4);
  // height and speed over the window
  const t0 = e.t - WINDOW_S, TX = (i) => ((n.t[i] - t0) / WINDOW_S) * W;
  const series = (top, lo, hi, value, truth, label, unit) => {
    if (hi - lo < 0.02) { const m = (hi + lo) / 2; lo = m - 0.01; hi = m + 0.01; }
    const VY = (v) => top + SERIES_H - 4 - ((v - lo) / (hi - lo)) * (SERIES_H - 14);
    if (truth) { g.strokeStyle = "#afb8c1"; path(g, idx, TX, (i) => VY(truth[i])); }
    g.strokeStyle = "#0969da"; path(g, idx, TX, (i) => VY(value[i]));
    g.fillStyle = "#57606a"; g.fillText(`${label} ${lo.toFixed(2)}..${hi.toFixed(2)} ${unit}, 30 s`, 4, top + 10);
  };
  series(HEIGHT_Y, z0, z1, n.z, n.tz, "height", "m");
  series(SPEED_Y, 0, v1, n.v, null, "speed", "m/s");
}

let last = 0;
function frame(now) {
  if (last) keep(frames, now - last);
  last = now;
  const t0 = performance.now();
  for (const n of changed) writeAttrs(n);
  changed.clear();
  // the cards on screen that changed and are due, least recently drawn first, a few a frame
  const due = [];
  for (const n of onScreen) if ((n.dirty || n.textDirty) && n.latest && now - n.drawnAt >= PLOT_MS) due.push(n);
  if (due.length > DRAWS_PER_FRAME) due.sort((a, b) => a.drawnAt - b.drawnAt);
  for (const n of due.slice(0, DRAWS_PER_FRAME)) {
    if (n.dirty) { n.dirty = false; draw(n); }
    n.drawnAt = now;
    if (n.textDirty && now - n.textAt >= TEXT_MS) { n.textDirty = false; n.textAt = now; drawText(n); }
  }
  keep(work, performance.now() - t0);
  requestAnimationFrame(frame);
}

connect();
requestAnimationFrame(frame);
