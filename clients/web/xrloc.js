// xrloc browser client: the location stream (protocol xrloc/1) for WebXR / three.js pages.
// An ES module with no dependencies, served by the daemon at /client/xrloc.js:
//
//   import { XrlocClient } from "/client/xrloc.js";
//   const xr = new XrlocClient(undefined, { frame: "webxr" });     // this page's server
//   xr.addEventListener("location", (e) => console.log(e.detail.tag, e.detail.pos));
//   xr.connect();
//   // each animation frame: where is the tag now, on the server's clock?
//   const p = xr.predict("70b3d5499a1c0001");
//
// Same shape as the Python and Unity clients: clock sync (NTP-style ping/pong, best of the recent
// round trips), engine frames, per-tag latest fix and prediction (at most 100 ms ahead), reconnect
// with capped back-off. Browsers cannot set WebSocket headers, so a stream token goes in the
// first message ({"type": "auth"}), not in the URL. Events: "open", "hello", "location",
// "message" (every message), "tag", "status", "error", "close".
"use strict";

export const FRAMES = ["array", "unity", "godot", "webxr", "unreal"];
export const PREDICT_MAX_S = 0.1;      // extrapolate at most 100 ms: beyond that a hand has turned
const CLOCK_WINDOW = 16;               // round trips kept for the offset estimate
const BURST_PINGS = 5;                 // right after connecting, 20 ms apart: a first offset at once
const BURST_GAP_MS = 20;
const RECONNECT_BASE_MS = 250;
const RECONNECT_MAX_MS = 10000;
const REPLY_TIMEOUT_MS = 5000;

/** ws(s)://<this page's host>/v1/stream */
export function defaultUrl() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  return `${proto}//${location.host}/v1/stream`;
}

/** Unix time in microseconds from the page's monotonic clock. */
export function unixMicros() {
  return (performance.timeOrigin + performance.now()) * 1000;
}

/** NTP-style offset (server minus client, us) from the lowest-RTT sample of the recent ones. */
export class ClockSync {
  constructor(window = CLOCK_WINDOW) { this.window = window; this.samples = []; this.count = 0; }
  add(t0, t1, t2, t3) {
    const s = { offsetUs: ((t1 - t0) + (t2 - t3)) / 2, rttUs: Math.max(0, (t3 - t0) - (t2 - t1)), clientUs: t3 };
    this.samples.push(s);
    if (this.samples.length > this.window) this.samples.shift();
    this.count++;
    return s;
  }
  get best() {
    let b = null;
    for (const s of this.samples) if (b === null || s.rttUs < b.rttUs) b = s;
    return b;
  }
  get offsetUs() { const b = this.best; return b ? b.offsetUs : null; }
  get rttUs() { const b = this.best; return b ? b.rttUs : null; }
  reset() { this.samples = []; }
}

/** Where a fix's tag is at server time tUs: moved on by its velocity, at most PREDICT_MAX_S. */
export function predictFix(fix, tUs) {
  const dt = Math.max(-PREDICT_MAX_S, Math.min(PREDICT_MAX_S, (tUs - fix.t_us) * 1e-6));
  const v = fix.vel || [0, 0, 0];
  return [fix.pos[0] + v[0] * dt, fix.pos[1] + v[1] * dt, fix.pos[2] + v[2] * dt];
}

export class XrlocClient extends EventTarget {
  constructor(url = defaultUrl(), options = {}) {
    super();
    this.url = url;
    this.token = options.token || null;
    this.frame = options.frame || "array";
    if (!FRAMES.includes(this.frame)) throw new Error(`unknown frame ${this.frame}; frames: ${FRAMES.join(", ")}`);
    this.tags = options.tags || null;
    this.types = options.types || null;
    this.maxRateHz = options.maxRateHz ?? null;
    this.reconnect = options.reconnect !== false;
    this.pingIntervalMs = options.pingIntervalMs || 1000;
    this.clock = options.clock || unixMicros;
    this.sync = new ClockSync();
    this.hello = null;
    this.lastError = null;
    this.connections = 0;
    this.received = 0;
    this._latest = new Map();
    this._replies = new Map();
    this._ids = 1;
    this._ws = null;
    this._open = false;
    this._closed = false;
    this._retryMs = RECONNECT_BASE_MS;
    this._timers = new Set();
  }

  /** Open the stream (and keep it open until close()). Returns this. */
  connect() {
    this._closed = false;
    this._dial();
    return this;
  }

  close() {
    this._closed = true;
    for (const t of this._timers) clearTimeout(t);
    this._timers.clear();
    if (this._ws) this._ws.close(1000, "bye");
  }

  get connected() { return this._open && this.hello !== null; }
  get clockOffsetUs() { return this.sync.offsetUs; }
  get clockRttUs() { return this.sync.rttUs; }

  /** Now on the server clock (us), null before the first pong. */
  serverTimeUs() {
    const off = this.sync.offsetUs;
    return off === null ? null : this.clock() + off;
  }

  latest(tag) { return this._latest.get(tag) || null; }
  tagsSeen() { return [...this._latest.keys()].sort(); }

  /** [x, y, z] of tag at server time tUs (default now), in the subscribed frame; null without a fix. */
  predict(tag, tUs = null) {
    const fix = this._latest.get(tag);
    if (!fix) return null;
    if (tUs === null) tUs = this.serverTimeUs();
    if (tUs === null) tUs = fix.t_us + (this.clock() - fix.receivedUs) + (fix.latency_us || 0);
    return predictFix(fix, tUs);
  }

  /** Change the subscription; resolves to the server's "subscribed" reply (kept for reconnects). */
  async subscribe({ tags, types, maxRateHz, frame } = {}) {
    const msg = { type: "subscribe" };
    if (tags !== undefined) msg.tags = tags;
    if (types !== undefined) msg.types = types;
    if (maxRateHz !== undefined) msg.max_rate_hz = maxRateHz;
    if (frame !== undefined) msg.frame = frame;
    const rep = await this.request(msg);
    if (rep.type === "error") throw new Error(`${rep.code}: ${rep.message}`);
    this.tags = rep.tags; this.types = rep.types; this.maxRateHz = rep.max_rate_hz; this.frame = rep.frame;
    return rep;
  }

  /** One clock-sync round trip now; resolves to the pong. */
  ping() { return this.request({ type: "ping", client_time_us: this.clock() }); }

  /** Send msg with a fresh id and resolve to the reply that carries it. */
  request(msg) {
    if (!this._open) return Promise.reject(new Error("not connected"));
    const id = this._ids++;
    return new Promise((resolve, reject) => {
      const timer = setTimeout(() => { this._replies.delete(id); reject(new Error("no reply")); }, REPLY_TIMEOUT_MS);
      this._replies.set(id, (m) => { clearTimeout(timer); resolve(m); });
      this._ws.send(JSON.stringify({ ...msg, id }));
    });
  }

  /** The URL with the subscription as query parameters (what a reconnect asks for). */
  streamUrl() {
    const u = new URL(this.url, location.href);
    u.searchParams.set("frame", this.frame);
    if (this.tags !== null) u.searchParams.set("tags", this.tags.join(","));
    if (this.types !== null) u.searchParams.set("types", this.types.join(","));
    if (this.maxRateHz !== null) u.searchParams.set("max_rate_hz", String(this.maxRateHz));
    return u.toString();
  }

  _later(fn, ms) {
    const t = setTimeout(() => { this._timers.delete(t); fn(); }, ms);
    this._timers.add(t);
  }

  _emit(type, detail) { this.dispatchEvent(new CustomEvent(type, { detail })); }

  _dial() {
    const ws = new WebSocket(this.streamUrl());
    this._ws = ws;
    ws.onopen = () => {
      this._open = true;
      if (this.token) ws.send(JSON.stringify({ type: "auth", token: this.token }));
      this._emit("open", null);
    };
    ws.onmessage = (ev) => {
      const now = this.clock();
      let doc;
      try { doc = JSON.parse(ev.data); } catch (e) { return; }
      for (const m of Array.isArray(doc) ? doc : [doc]) {
        if (m && typeof m.type === "string") this._dispatch(ws, m, now);
      }
    };
    ws.onclose = (ev) => {
      const wasOpen = this._open;
      this._open = false;
      this._ws = null;
      for (const resolve of this._replies.values()) resolve({ type: "error", code: "closed", message: "stream closed" });
      this._replies.clear();
      this._emit("close", { code: ev.code, reason: ev.reason });
      if (this._closed || !this.reconnect) return;
      if (wasOpen && this.hello) this._retryMs = RECONNECT_BASE_MS;
      const delay = this._retryMs * (0.8 + 0.4 * Math.random());
      this._retryMs = Math.min(this._retryMs * 2, RECONNECT_MAX_MS);
      this._later(() => this._dial(), delay);
    };
  }

  _dispatch(ws, m, now) {
    this.received++;
    switch (m.type) {
      case "location":
        m.receivedUs = now;
        this._latest.set(m.tag, m);
        this._emit("location", m);
        break;
      case "hello":
        if (this.hello && Math.abs(m.server_time_us - this.clock() - (this.sync.offsetUs || 0)) > 1e6) this.sync.reset();
        m.receivedUs = now;   // hello.server_time_us - receivedUs: a first offset, late by one trip
        this.hello = m;
        this.connections++;
        this._retryMs = RECONNECT_BASE_MS;
        this._emit("hello", m);
        this._pinger(ws);
        break;
      case "pong":
        if ([m.client_time_us, m.server_receive_us, m.server_send_us].every((t) => typeof t === "number")) {
          this.sync.add(m.client_time_us, m.server_receive_us, m.server_send_us, now);
        }
        break;
      case "error":
        this.lastError = m;
        this._emit("error", m);
        break;
      case "tag":
      case "status":
        this._emit(m.type, m);
        break;
    }
    if (m.id !== undefined && (m.type === "pong" || m.type === "subscribed" || m.type === "error")) {
      const resolve = this._replies.get(m.id);
      if (resolve) { this._replies.delete(m.id); resolve(m); }
    }
    this._emit("message", m);
  }

  _pinger(ws) {
    const ping = () => {
      if (this._ws !== ws || !this._open) return false;
      ws.send(JSON.stringify({ type: "ping", id: `sync${this._ids++}`, client_time_us: this.clock() }));
      return true;
    };
    let n = 0;
    const burst = () => {
      if (!ping()) return;
      if (++n < BURST_PINGS) this._later(burst, BURST_GAP_MS);
      else this._later(steady, this.pingIntervalMs);
    };
    const steady = () => { if (ping()) this._later(steady, this.pingIntervalMs); };
    burst();
  }
}
