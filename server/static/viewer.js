// xrloc viewer: plain JavaScript and a canvas, no build step, no external resources.
// Draws the room, the receiver array, each tag with its 95 % uncertainty ellipse and trail, and
// (demo mode) the emulator's truth. Counters in the side panel double as a test hook. The stream
// comes through the browser client module (/client/xrloc.js), in the array frame.
import { XrlocClient, defaultUrl } from "/client/xrloc.js";

const TRAIL_S = 3.0;              // seconds of trail per tag: a few strides of a walking person
const STALE_S = 2.0;              // a tag not heard for this long is drawn faded
const CHI2_95_2D = 5.991;         // 95 % quantile of chi-square with 2 degrees of freedom
const GRID_M = 0.5;
const TRAIL_JUMP_M = 0.3;         // 30 cm between fixes 10-20 ms apart is no walk (15 m/s)

const state = {
  array: null, room: null, version: "",
  tags: new Map(),                 // id -> {fix, trail: [[t, x, y]], truth, color, lastSeen}
  counts: { messages: 0, fixes: 0, truth: 0, frames: 0, drawn: 0, renamed: 0 },
  fixTimes: [], msgLatencyUs: null, server: null,
  client: null,
};

const $ = (id) => document.getElementById(id);
// script errors are counted on <body data-errors> (a test hook, and a hint when debugging)
document.body.dataset.errors = "0";
window.addEventListener("error", () => { document.body.dataset.errors = String(Number(document.body.dataset.errors) + 1); });
const canvas = $("room");
const ctx = canvas.getContext("2d");

let colorsUsed = 0;
function nextColor() {
  // golden-angle hue steps keep any number of tags apart on the colour wheel
  const hue = (colorsUsed++ * 137.508 + 200) % 360;
  return `hsl(${hue.toFixed(0)}, 75%, 60%)`;
}

function tagEntry(id) {
  let t = state.tags.get(id);
  if (!t) {
    t = { fix: null, trail: [], truth: null, color: nextColor(), lastSeen: 0, err: null };
    state.tags.set(id, t);
  }
  return t;
}

// -- stream ---------------------------------------------------------------------------------------

function streamUrl() {
  const params = new URLSearchParams(location.search);
  const truth = params.get("truth") === "0" ? "0" : "1";   // the server ignores truth outside demo mode
  return `${defaultUrl()}?truth=${truth}`;
}

function connect() {
  const client = new XrlocClient(streamUrl(), { frame: "array" });
  state.client = client;
  window.xrloc = client;   // for the browser tests and the curious
  window.xrlocViewer = { state, handle };
  client.addEventListener("open", () => setConn("open"));
  client.addEventListener("close", () => setConn("closed"));
  client.addEventListener("message", (e) => handle(e.detail));
  client.connect();
}

function setConn(s) {
  document.body.dataset.ws = s;
  $("conn").textContent = s;
}

function handle(msg) {
  state.counts.messages++;
  const now = performance.now() / 1000;
  switch (msg.type) {
    case "hello":
      setConn("open");
      state.array = msg.array;
      state.room = msg.array.room;
      state.version = msg.version;
      $("version").textContent = `server ${msg.version}, ${msg.array.antennas.length} receivers`;
      for (const t of msg.tags) tagEntry(t.id);
      break;
    case "location": {
      const t = tagEntry(msg.tag);
      t.fix = msg;
      t.lastSeen = now;
      t.trail.push([now, msg.pos[0], msg.pos[1]]);
      while (t.trail.length && now - t.trail[0][0] > TRAIL_S) t.trail.shift();
      if (t.truth) t.err = Math.hypot(msg.pos[0] - t.truth.pos[0], msg.pos[1] - t.truth.pos[1]);
      state.counts.fixes++;
      state.fixTimes.push(now);
      if (typeof msg.latency_us === "number") state.msgLatencyUs = msg.latency_us;
      break;
    }
    case "truth":
      tagEntry(msg.tag).truth = msg;
      state.counts.truth++;
      break;
    case "status":
      state.server = msg;
      break;
    case "tag": {         // tag events; "identified": a waiting tag joined, its track goes on under its EUI-64
      if (msg.event !== "identified" || !msg.was) break;
      const old = state.tags.get(msg.was);
      if (old) {
        const t = tagEntry(msg.tag);
        t.fix = t.fix || old.fix;
        t.trail = old.trail.concat(t.trail);
        t.color = old.color;
        t.lastSeen = Math.max(t.lastSeen, old.lastSeen);
        state.tags.delete(msg.was);
      }
      state.counts.renamed++;
      break;
    }
    case "calibration":   // progress of a calibration session (docs/calibration.md)
      if (msg.text) { $("banner").textContent = msg.text; $("banner").hidden = false; }
      break;
  }
}

// -- drawing --------------------------------------------------------------------------------------

function transform() {
  const room = state.room || { min: [0, 0], max: [3, 3] };
  const ants = state.array ? state.array.antennas : [];
  let x0 = room.min[0], x1 = room.max[0], y0 = room.min[1], y1 = room.max[1];
  for (const a of ants) { x0 = Math.min(x0, a[0]); x1 = Math.max(x1, a[0]); y0 = Math.min(y0, a[1]); y1 = Math.max(y1, a[1]); }
  const pad = 30;
  const w = canvas.width, h = canvas.height;
  const s = Math.min((w - 2 * pad) / (x1 - x0), (h - 2 * pad) / (y1 - y0));
  const ox = (w - s * (x1 - x0)) / 2 - s * x0;
  const oy = (h + s * (y1 - y0)) / 2 + s * y0;     // y up on screen, the array wall at the bottom
  return { s, X: (x) => ox + s * x, Y: (y) => oy - s * y, room };
}

function drawEllipse(T, x, y, cov) {
  // eigen-decomposition of the symmetric 2x2 covariance
  const a = cov[0][0], b = cov[0][1], d = cov[1][1];
  const tr = (a + d) / 2, det = Math.sqrt(Math.max(((a - d) / 2) ** 2 + b * b, 0));
  const l1 = Math.max(tr + det, 0), l2 = Math.max(tr - det, 0);
  const ang = Math.atan2(l1 - a, b || 1e-30);
  const r1 = Math.sqrt(CHI2_95_2D * l1) * T.s, r2 = Math.sqrt(CHI2_95_2D * l2) * T.s;
  ctx.beginPath();
  ctx.ellipse(T.X(x), T.Y(y), Math.max(r1, 1), Math.max(r2, 1), -(b === 0 ? (a >= d ? 0 : Math.PI / 2) : ang), 0, 2 * Math.PI);
  ctx.stroke();
}

function draw() {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.floor(canvas.clientWidth * dpr), h = Math.floor(canvas.clientHeight * dpr);
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  ctx.clearRect(0, 0, w, h);
  const T = transform();
  const room = T.room;

  // grid and room outline
  ctx.strokeStyle = "#26303a";
  ctx.lineWidth = 1;
  for (let x = Math.ceil(room.min[0] / GRID_M) * GRID_M; x <= room.max[0] + 1e-9; x += GRID_M) {
    ctx.beginPath(); ctx.moveTo(T.X(x), T.Y(room.min[1])); ctx.lineTo(T.X(x), T.Y(room.max[1])); ctx.stroke();
  }
  for (let y = Math.ceil(room.min[1] / GRID_M) * GRID_M; y <= room.max[1] + 1e-9; y += GRID_M) {
    ctx.beginPath(); ctx.moveTo(T.X(room.min[0]), T.Y(y)); ctx.lineTo(T.X(room.max[0]), T.Y(y)); ctx.stroke();
  }
  ctx.strokeStyle = "#5a6a7a";
  ctx.lineWidth = 2;
  ctx.strokeRect(T.X(room.min[0]), T.Y(room.max[1]), T.s * (room.max[0] - room.min[0]), T.s * (room.max[1] - room.min[1]));
  // metre labels: x along the array wall, y into the room
  ctx.fillStyle = "#7d8a97";
  ctx.font = `${11 * dpr}px sans-serif`;
  ctx.textAlign = "center";
  for (let x = Math.ceil(room.min[0]); x <= room.max[0] + 1e-9; x += 1) ctx.fillText(`${x} m`, T.X(x), T.Y(room.min[1]) + 18 * dpr);
  ctx.textAlign = "right";
  for (let y = Math.ceil(room.min[1]); y <= room.max[1] + 1e-9; y += 1) ctx.fillText(`${y} m`, T.X(room.min[0]) - 6 * dpr, T.Y(y) + 4 * dpr);
  ctx.textAlign = "left";

  // the array
  if (state.array) {
    ctx.fillStyle = "#ffb347";
    for (const a of state.array.antennas) ctx.fillRect(T.X(a[0]) - 4, T.Y(a[1]) - 4, 8, 8);
  }

  const now = performance.now() / 1000;
  const opt = { truth: $("show-truth").checked, ellipse: $("show-ellipse").checked, trail: $("show-trail").checked };
  let drawn = 0;
  for (const [id, t] of state.tags) {
    if (opt.truth && t.truth) {
      ctx.strokeStyle = "#ffffff";
      ctx.lineWidth = 1.5;
      const x = T.X(t.truth.pos[0]), y = T.Y(t.truth.pos[1]);
      ctx.beginPath(); ctx.moveTo(x - 6, y); ctx.lineTo(x + 6, y); ctx.moveTo(x, y - 6); ctx.lineTo(x, y + 6); ctx.stroke();
    }
    if (!t.fix) continue;
    ctx.globalAlpha = now - t.lastSeen > STALE_S ? 0.35 : 1.0;
    ctx.strokeStyle = t.color;
    ctx.fillStyle = t.color;
    if (opt.trail && t.trail.length > 1) {
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      let px = null, py = null;
      for (const [, x, y] of t.trail) {
        // a jump (a filter re-seeding) is not a path the tag walked: lift the pen
        if (px === null || Math.hypot(x - px, y - py) > TRAIL_JUMP_M) ctx.moveTo(T.X(x), T.Y(y));
        else ctx.lineTo(T.X(x), T.Y(y));
        px = x; py = y;
      }
      ctx.stroke();
    }
    const [x, y] = t.fix.pos;
    if (opt.ellipse && t.fix.cov) { ctx.lineWidth = 1; drawEllipse(T, x, y, t.fix.cov); }
    ctx.beginPath(); ctx.arc(T.X(x), T.Y(y), 5, 0, 2 * Math.PI); ctx.fill();
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillText(id.length > 8 ? id.slice(-4) : id, T.X(x) + 8, T.Y(y) - 8);
    ctx.globalAlpha = 1.0;
    drawn++;
  }
  state.counts.drawn = drawn;
  state.counts.frames++;
  requestAnimationFrame(draw);
}

// -- panel ----------------------------------------------------------------------------------------

function fmt(v, unit, digits = 0) {
  return v === null || v === undefined ? "–" : `${Number(v).toFixed(digits)}${unit}`;
}

function panel() {
  const now = performance.now() / 1000;
  while (state.fixTimes.length && now - state.fixTimes[0] > 1.0) state.fixTimes.shift();
  const c = state.counts;
  $("stat-messages").textContent = c.messages;
  $("stat-fixes").textContent = c.fixes;
  $("stat-fix-rate").textContent = state.fixTimes.length;
  $("stat-truth").textContent = c.truth;
  $("stat-drawn").textContent = c.drawn;
  $("stat-frames").textContent = c.frames;
  const s = state.server;
  if (s) {
    $("srv-blinks").textContent = fmt(s.blinks_per_s, "", 0);
    $("srv-fixes").textContent = fmt(s.fixes_per_s, "", 0);
    $("srv-p50").textContent = fmt(s.latency_us_p50, " µs");
    $("srv-p99").textContent = fmt(s.latency_us_p99, " µs");
    $("srv-lag").textContent = fmt(s.loop_lag_ms_p99, " ms", 2);
    $("srv-rx").textContent = `${s.receivers_open} / ${s.receivers}`;
  }
  $("srv-msg-latency").textContent = fmt(state.msgLatencyUs, " µs");
  const body = $("tags").tBodies[0];
  const rows = [];
  for (const [id, t] of [...state.tags].sort()) {
    const f = t.fix;
    rows.push(`<tr data-tag="${id}"><td class="swatch"><span style="background:${t.color}"></span></td>` +
      `<td title="${id}">${id.length > 8 ? "…" + id.slice(-6) : id}</td><td>${f ? f.state : "–"}</td>` +
      `<td>${f ? f.pos[0].toFixed(2) + ", " + f.pos[1].toFixed(2) : "–"}</td>` +
      `<td>${t.err === null ? "–" : (100 * t.err).toFixed(1) + " cm"}</td></tr>`);
  }
  body.innerHTML = rows.join("");
}

fetch("/v1/array").then((r) => r.json()).then((a) => { if (!state.array) { state.array = a; state.room = a.room; } })
  .catch(() => {});
connect();
requestAnimationFrame(draw);
setInterval(panel, 250);
