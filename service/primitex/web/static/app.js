/* Primitex status page: the session list and a session's live view (curves, previews, errors).
 *
 * Plain JavaScript, no framework, no build step, no outside network. Reads the REST API and the event
 * stream of docs/api.md from the page's own origin. With a server token the page is opened as
 * /?token=TOKEN: the token is kept in sessionStorage and sent as a bearer header on fetch, and as the
 * `token` query parameter where a browser cannot set headers (EventSource, <img>).
 */
"use strict";

const TOKEN_PARAM = "token";
const TOKEN_KEY = "primitex.token";
const LIST_REFRESH_MS = 2000;
const SESSION_REFRESH_MS = 3000;
const PREVIEW_MIN_MS = 1500;
const MAIN_VIEW = "main"; // the first camera's view: its previews are GET .../preview/KIND.png without ?view=
const PREVIEW_TEXT = {
  overlay: ["Plate with the solved mesh", "The mesh drawn over the plate: its outline, eyes and mouth should sit on the face."],
  pyramid: ["Primitex pyramid", "The plate projected into the rig's texture at each solve level."],
};
const LEVEL_COLORS = ["#5aa9ff", "#5be3b4", "#f3b74f", "#ff7bd5", "#b48bff", "#ff9f5a"];
const STATE_WORDS = {
  idle: "Idle", queued: "Waiting", solving: "Solving", done: "Done", failed: "Failed",
  cancelled: "Cancelled", interrupted: "Interrupted",
};
const EVENT_TYPES = ["session.created", "session.updated", "solve.queued", "solve.started", "frame",
  "solve.finished", "solve.interrupted", "keys"];

/* ---- small DOM helpers ---------------------------------------------------------------------------- */
function h(tag, attrs, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") el.className = v;
    else if (k === "text") el.textContent = v;
    else if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else el.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}
const SVG_NS = "http://www.w3.org/2000/svg";
function s(tag, attrs) {
  const el = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs || {})) el.setAttribute(k, v);
  return el;
}
function clear(el) { while (el.firstChild) el.removeChild(el.firstChild); return el; }

/* ---- API ------------------------------------------------------------------------------------------ */
class ApiError extends Error {
  constructor(status, detail, path) { super(detail); this.status = status; this.detail = detail; this.path = path; }
}

const api = {
  token: null,
  init() {
    const params = new URLSearchParams(location.search);
    const given = params.get(TOKEN_PARAM);
    if (given) sessionStorage.setItem(TOKEN_KEY, given);
    this.token = sessionStorage.getItem(TOKEN_KEY);
    this.linkDocs();
  },
  setToken(t) {
    this.token = t || null;
    if (t) sessionStorage.setItem(TOKEN_KEY, t); else sessionStorage.removeItem(TOKEN_KEY);
    this.linkDocs();
  },
  /** The API docs' URL: /docs needs the token too, and a link cannot send a header, so it goes in the query. */
  docsUrl() { return this.url("/docs", null, true); },
  linkDocs() {
    for (const a of document.querySelectorAll("a[data-docs]")) a.setAttribute("href", this.docsUrl());
  },
  /** A same-origin URL with query parameters (and the token, for requests that cannot carry headers). */
  url(path, params, withToken) {
    const u = new URL(path, location.origin);
    for (const [k, v] of Object.entries(params || {})) if (v !== null && v !== undefined) u.searchParams.set(k, v);
    if (withToken && this.token) u.searchParams.set(TOKEN_PARAM, this.token);
    return u.pathname + u.search;
  },
  async get(path, params) {
    const headers = { Accept: "application/json" };
    if (this.token) headers.Authorization = "Bearer " + this.token;
    let resp;
    try {
      resp = await fetch(this.url(path, params), { headers, cache: "no-store" });
    } catch (e) {
      throw new ApiError(0, "network", path);
    }
    if (!resp.ok) {
      let detail = resp.statusText;
      try {
        const body = await resp.json();
        if (typeof body.detail === "string") detail = body.detail;
        else if (Array.isArray(body.detail)) detail = body.detail.map((d) => d.msg || JSON.stringify(d)).join("; ");
      } catch (e) { /* not JSON */ }
      throw new ApiError(resp.status, detail, path);
    }
    return resp.json();
  },
};

/** What went wrong, in plain words. */
function plainError(err, what) {
  if (!(err instanceof ApiError)) return `Something went wrong in the page: ${err && err.message ? err.message : err}`;
  switch (err.status) {
    case 0: return "Cannot reach the Primitex server. Is it still running? The page keeps trying.";
    case 401: return "This server needs an access token. Paste it below, or open the page as /?token=YOUR_TOKEN.";
    case 403: return `The server refused: ${err.detail}`;
    case 404: return what ? `There is no ${what} (it may have been deleted).` : `Not found: ${err.detail}`;
    case 503: return "The server is starting up or shutting down. The page keeps trying.";
    default: return `The server answered ${err.status}: ${err.detail}`;
  }
}

function tokenForm(onDone) {
  const input = h("input", { type: "password", placeholder: "access token", autocomplete: "off",
    "aria-label": "access token" });
  return h("form", {
    onsubmit: (e) => { e.preventDefault(); api.setToken(input.value.trim()); onDone(); },
  }, input, h("button", { type: "submit", text: "Use token" }));
}

function errorBox(err, what, retry) {
  const box = h("div", { class: "alert error", role: "alert", "data-error": err.status ?? "" },
    h("p", { text: plainError(err, what) }));
  if (err instanceof ApiError && err.status === 401) box.append(tokenForm(retry));
  return box;
}

/* ---- formatting ----------------------------------------------------------------------------------- */
function stateBadge(state) {
  return h("span", { class: `badge ${state}`, "data-state": state, text: STATE_WORDS[state] || state });
}

function progressBar(state, solved, total) {
  const pct = total > 0 ? Math.min(100, (100 * solved) / total) : (state === "done" ? 100 : 0);
  const fill = h("span", { style: `width:${pct.toFixed(1)}%` });
  const bar = h("div", { class: `bar ${state}`, role: "progressbar", "aria-valuemin": "0",
    "aria-valuemax": String(total || 0), "aria-valuenow": String(solved || 0) }, fill);
  const count = h("span", { class: "count", text: total > 0 ? `${solved} / ${total} frames` : "no solve yet" });
  return h("div", { class: "progress", "data-solved": String(solved || 0), "data-total": String(total || 0) },
    bar, count);
}

function updateProgress(el, state, solved, total) {
  const fresh = progressBar(state, solved, total);
  el.replaceWith(fresh);
  return fresh;
}

function ago(iso) {
  if (!iso) return "";
  const t = Date.parse(iso);
  if (Number.isNaN(t)) return iso;
  const sec = Math.max(0, (Date.now() - t) / 1000);
  if (sec < 45) return "just now";
  if (sec < 90) return "a minute ago";
  if (sec < 3600) return `${Math.round(sec / 60)} minutes ago`;
  if (sec < 5400) return "an hour ago";
  if (sec < 86400) return `${Math.round(sec / 3600)} hours ago`;
  return new Date(t).toLocaleString();
}

function duration(sec) {
  if (!Number.isFinite(sec) || sec < 0) return "";
  if (sec < 60) return `${Math.max(1, Math.round(sec))} s`;
  if (sec < 3600) return `${Math.round(sec / 60)} min`;
  return `${(sec / 3600).toFixed(1)} h`;
}

function fmt(v) {
  if (v === null || v === undefined || !Number.isFinite(v)) return "–";
  const a = Math.abs(v);
  if (a !== 0 && (a < 1e-3 || a >= 1e5)) return v.toExponential(2);
  if (a >= 100) return v.toFixed(1);
  return v.toFixed(3);
}

/** Frame numbers of a range string as the CLI takes them: 1001-1100, 1001-1100x2, 1001,1005,1010-1020. */
function parseFrames(spec) {
  if (!spec || typeof spec !== "string") return [];
  const out = new Set();
  for (const part of spec.split(",")) {
    const m = part.trim().match(/^(-?\d+)(?:-(-?\d+)(?:x(\d+))?)?$/);
    if (!m) continue;
    const a = parseInt(m[1], 10);
    const b = m[2] !== undefined ? parseInt(m[2], 10) : a;
    const step = m[3] !== undefined ? Math.max(1, parseInt(m[3], 10)) : 1;
    for (let f = a; f <= b && out.size < 200000; f += step) out.add(f);
  }
  return [...out].sort((x, y) => x - y);
}

function levelsOf(stats) {
  const names = new Set(Object.keys((stats && stats.cost) || {}));
  for (const k of Object.keys((stats && stats.valid_fraction) || {})) names.add(k);
  return [...names].map(Number).filter(Number.isFinite).sort((a, b) => a - b);
}

/* ---- charts --------------------------------------------------------------------------------------- */
/** A line chart in SVG: frames along x, one or more series, key markers, a cursor that follows the mouse. */
class Chart {
  constructor(height, opts) {
    this.height = height;
    this.opts = Object.assign({ yZero: false, ticks: true, pad: 0.08 }, opts || {});
    this.el = h("div", { class: "chart" });
    this.svg = s("svg", { height: String(height), role: "img" });
    this.el.append(this.svg);
    this.series = [];
    this.keys = [];
    this.xDomain = null;
    this.points = 0;
    this.onHover = null;
    this._geom = null;
    this.svg.addEventListener("mousemove", (e) => this._hover(e));
    this.svg.addEventListener("mouseleave", () => this.onHover && this.onHover(null));
  }

  /** series: [{points: [[frame, value], ...] sorted, color}], keys: [[frame, value]], xDomain: [lo, hi]. */
  set(series, keys, xDomain) {
    this.series = series;
    this.keys = keys || [];
    this.xDomain = xDomain;
    this.points = series.reduce((n, sr) => n + sr.points.length, 0);
    this.el.dataset.points = String(this.points);
  }

  render() {
    const svg = clear(this.svg);
    const width = Math.max(120, this.svg.clientWidth || this.el.clientWidth || 240);
    const height = this.height;
    svg.setAttribute("viewBox", `0 0 ${width} ${height}`);
    const left = this.opts.ticks ? 42 : this.opts.range ? 46 : 4, right = 6, top = 6, bottom = this.opts.ticks ? 16 : 4;
    const all = this.series.flatMap((sr) => sr.points).concat(this.keys);
    let [x0, x1] = this.xDomain || [0, 1];
    if (all.length) {
      x0 = Math.min(x0, ...all.map((p) => p[0]));
      x1 = Math.max(x1, ...all.map((p) => p[0]));
    }
    if (x1 <= x0) { x0 -= 1; x1 += 1; }
    let y0 = Infinity, y1 = -Infinity;
    for (const p of all) { if (Number.isFinite(p[1])) { y0 = Math.min(y0, p[1]); y1 = Math.max(y1, p[1]); } }
    if (!Number.isFinite(y0)) { y0 = 0; y1 = 1; }
    const dataLo = y0, dataHi = y1;
    if (this.opts.yZero) y0 = Math.min(0, y0);
    const span = y1 - y0;
    if (span < 1e-6) { const c = (y0 + y1) / 2, half = Math.max(Math.abs(c) * 0.05, 0.05); y0 = c - half; y1 = c + half; }
    else { y1 += span * this.opts.pad; if (!this.opts.yZero || y0 < 0) y0 -= span * this.opts.pad; }
    const X = (f) => left + ((f - x0) / (x1 - x0)) * (width - left - right);
    const Y = (v) => top + (1 - (v - y0) / (y1 - y0)) * (height - top - bottom);
    this._geom = { X, x0, x1, left, right, width, top, bottom, height };

    // grid and ticks
    const digits = Math.max(0, Math.min(4, Math.ceil(-Math.log10(y1 - y0)) + 1));
    for (const v of this.opts.ticks && all.length ? [y0, (y0 + y1) / 2, y1] : []) {
      svg.append(s("line", { class: "grid", x1: left, x2: width - right, y1: Y(v), y2: Y(v) }));
      if (this.opts.ticks) {
        const t = s("text", { class: "tick", x: left - 5, y: Y(v) + 3, "text-anchor": "end" });
        t.textContent = Math.abs(v) >= 1e5 ? v.toExponential(1) : v.toFixed(digits);
        svg.append(t);
      }
    }
    if (this.opts.ticks) {
      for (const f of [x0, x1]) {
        const t = s("text", { class: "tick", x: X(f), y: height - 3, "text-anchor": f === x0 ? "start" : "end" });
        t.textContent = String(Math.round(f));
        svg.append(t);
      }
    }
    svg.append(s("line", { class: "axis", x1: left, x2: width - right, y1: height - bottom, y2: height - bottom }));
    if (this.opts.range && all.length) {
      // the data's range at the left: enough to tell a twitch from a big move
      for (const v of dataHi - dataLo > 1e-9 ? [dataHi, dataLo] : [dataHi]) {
        svg.append(s("line", { class: "grid", x1: left, x2: width - right, y1: Y(v), y2: Y(v) }));
        const t = s("text", { class: "tick range", x: left - 8, y: Y(v) + 3, "text-anchor": "end" });
        t.textContent = fmt(v);
        svg.append(t);
      }
    }

    // curves: broken where frames are missing
    const step = this.opts.step || 1;
    for (const sr of this.series) {
      let d = "", prev = null;
      for (const [f, v] of sr.points) {
        if (!Number.isFinite(v)) { prev = null; continue; }
        d += (prev !== null && f - prev <= step * 1.5 ? "L" : "M") + X(f).toFixed(1) + " " + Y(v).toFixed(1);
        prev = f;
      }
      if (d) svg.append(s("path", { class: "curve", d, stroke: sr.color }));
      const lone = sr.points.length <= 16;
      for (const [i, [f, v]] of sr.points.entries()) {
        const last = i === sr.points.length - 1;
        if (!Number.isFinite(v) || !(lone || last)) continue;
        svg.append(s("circle", { class: "dot", cx: X(f), cy: Y(v), r: last ? 3 : 1.8, fill: sr.color }));
      }
    }
    for (const [f, v] of this.keys) {
      const cx = X(f), cy = Y(v), r = 4.2;
      svg.append(s("path", { class: "keymark", d: `M${cx} ${cy - r}L${cx + r} ${cy}L${cx} ${cy + r}L${cx - r} ${cy}Z` }));
    }
    this.cursor = s("line", { class: "cursor", y1: top, y2: height - bottom, visibility: "hidden" });
    svg.append(this.cursor);
    if (this._cursorFrame !== undefined) this.showCursor(this._cursorFrame);
  }

  showCursor(frame) {
    this._cursorFrame = frame;
    if (!this.cursor || !this._geom) return;
    if (frame === null || frame === undefined) { this.cursor.setAttribute("visibility", "hidden"); return; }
    const x = this._geom.X(frame);
    this.cursor.setAttribute("x1", x);
    this.cursor.setAttribute("x2", x);
    this.cursor.setAttribute("visibility", "visible");
  }

  _hover(e) {
    if (!this._geom || !this.onHover) return;
    const r = this.svg.getBoundingClientRect();
    const g = this._geom;
    const px = ((e.clientX - r.left) / r.width) * g.width;
    const f = g.x0 + ((px - g.left) / (g.width - g.left - g.right)) * (g.x1 - g.x0);
    this.onHover(Math.round(Math.min(g.x1, Math.max(g.x0, f))));
  }
}

/* ---- views ---------------------------------------------------------------------------------------- */
const app = {
  root: null,
  view: null,
  start() {
    api.init();
    this.root = document.getElementById("app");
    const legacy = new URLSearchParams(location.search).get("session");
    if (legacy && !location.hash) location.hash = `#/sessions/${encodeURIComponent(legacy)}`;
    window.addEventListener("hashchange", () => this.route());
    this.route();
    this.health();
    setInterval(() => this.health(), 10000);
  },
  route() {
    if (this.view) this.view.stop();
    const m = location.hash.match(/^#\/sessions\/([^/?#]+)/);
    this.view = m ? new SessionView(decodeURIComponent(m[1])) : new ListView();
    clear(this.root).append(this.view.el);
    this.view.start();
  },
  async health() {
    const el = document.getElementById("server");
    try {
      const resp = await fetch("/health", { cache: "no-store" });
      const body = await resp.json();
      if (!resp.ok) throw new Error(body.detail || resp.statusText);
      el.className = "server ok";
      const w = body.workers === 1 ? "1 worker" : `${body.workers} workers`;
      el.textContent = `server ${body.version || ""} · ${w} · ${body.backend || ""}`;
    } catch (e) {
      el.className = "server bad";
      el.textContent = "server unreachable";
    }
  },
};

function crumbs(name) {
  const el = clear(document.getElementById("crumbs"));
  if (name) el.append(h("a", { href: "#/", text: "Sessions" }), h("span", { text: "/" }), h("span", { class: "here", text: name }));
  document.title = name ? `${name} · Primitex` : "Primitex";
}

class ListView {
  constructor() {
    this.el = h("section", { class: "panel", id: "sessions" });
    this.timer = null;
    this.stopped = false;
  }
  start() {
    crumbs(null);
    this.el.append(h("div", { class: "panel-head" }, h("h1", { text: "Sessions" }),
      this.stamp = h("span", { class: "muted", text: "loading…" })));
    this.body = h("div");
    this.el.append(this.body);
    this.refresh();
  }
  stop() { this.stopped = true; clearTimeout(this.timer); }
  async refresh() {
    if (this.stopped) return;
    if (!document.hidden) {
      try {
        const data = await api.get("/v1/sessions");
        this.show(data.sessions || []);
        this.stamp.textContent = `${(data.sessions || []).length} · updated ${new Date().toLocaleTimeString()}`;
      } catch (err) {
        clear(this.body).append(errorBox(err, null, () => this.refresh()));
        this.stamp.textContent = "";
      }
    }
    if (!this.stopped) this.timer = setTimeout(() => this.refresh(), LIST_REFRESH_MS);
  }
  show(sessions) {
    if (!sessions.length) {
      clear(this.body).append(h("p", { class: "empty" }, "No sessions yet. Create one with ",
        h("code", { text: "primitex_client" }), " or ", h("code", { text: "POST /v1/sessions" }),
        " (see the ", h("a", { href: api.docsUrl(), "data-docs": "", text: "API docs" }), ")."));
      return;
    }
    const rows = sessions.map((ss) => {
      const p = ss.progress || {};
      const href = `#/sessions/${encodeURIComponent(ss.name || ss.id)}`;
      const frames = ss.plates && ss.plates.count ? `${ss.plates.count}` : "–";
      return h("tr", { class: "row", "data-session": ss.name, "data-state": ss.state,
        onclick: (e) => { if (e.target.tagName !== "A") location.hash = href; } },
      h("td", { class: "name" }, h("a", { href, text: ss.name })),
      h("td", {}, stateBadge(ss.state)),
      h("td", { class: "progress-cell" }, progressBar(ss.state, p.solved || 0, p.total || 0)),
      h("td", { class: "num", text: frames }),
      h("td", { class: "num", text: (ss.keys || []).length ? (ss.keys || []).join(", ") : "none" }),
      h("td", { class: "created muted", title: ss.created || "", text: ago(ss.created) }),
      h("td", { class: "err", text: ss.error ? ss.error : "" }));
    });
    const table = h("table", { class: "sessions" },
      h("thead", {}, h("tr", {}, ["Session", "State", "Progress", "Plates", "Keys", "Created"].map((t) => h("th", { text: t })),
        h("th", { class: "err", text: "Problem" }))),
      h("tbody", {}, rows));
    clear(this.body).append(table);
  }
}

class SessionView {
  constructor(ref) {
    this.ref = ref;
    this.el = h("div", { class: "session-view", "data-session": ref });
    this.session = null;
    this.frames = new Map(); // frame -> {params, stats, solve, time}
    this.keys = new Map(); // frame -> params
    this.lastId = 0;
    this.solveEvents = new Map(); // solve id -> {state, error, solved, total, ...}
    this.currentSolve = null;
    this.frameTimes = []; // [time ms, solve] of frame events, for the time-left estimate
    this.latestFrame = null;
    this.es = null;
    this.timers = [];
    this.stopped = false;
    this.dirty = false;
    this.hoverFrame = null;
    this.previewAt = 0;
    this.previewTimer = null;
    this.views = new Map(); // view name -> {overlay, pyramid, row}: the other views' previews (X-Primitex-Views)
  }

  start() {
    crumbs(this.ref);
    this.load();
    window.addEventListener("resize", this._onResize = () => this.schedule());
  }

  stop() {
    this.stopped = true;
    if (this.es) this.es.close();
    for (const t of this.timers) clearTimeout(t);
    clearTimeout(this.previewTimer);
    window.removeEventListener("resize", this._onResize);
  }

  isActive() { return ["queued", "solving"].includes(this.session && this.session.state); }

  later(fn, ms) { const t = setTimeout(fn, ms); this.timers.push(t); return t; }

  async load() {
    try {
      this.session = await api.get(`/v1/sessions/${encodeURIComponent(this.ref)}`);
    } catch (err) {
      clear(this.el).append(errorBox(err, `session “${this.ref}”`, () => this.load()));
      if (err.status !== 404 && err.status !== 401) this.later(() => this.load(), SESSION_REFRESH_MS);
      return;
    }
    try {
      const keys = await api.get(`/v1/sessions/${encodeURIComponent(this.ref)}/keys`);
      for (const [f, p] of Object.entries(keys || {})) this.keys.set(Number(f), p);
    } catch (err) { /* keys are optional decoration */ }
    this.build();
    this.connect();
    this.pollSession();
  }

  /* ---- layout ---- */
  build() {
    const ss = this.session;
    this.params = (ss.rig && ss.rig.params) || [];
    this.plateFrames = parseFrames(ss.plates && ss.plates.frames);
    const diffs = this.plateFrames.slice(1).map((f, i) => f - this.plateFrames[i]).filter((d) => d > 0);
    this.step = diffs.length ? Math.min(...diffs) : 1;

    this.head = h("section", { class: "panel session-head" });
    this.alerts = h("div", { class: "alerts" });
    this.overlay = this.previewFigure("overlay", MAIN_VIEW);
    this.pyramid = this.previewFigure("pyramid", MAIN_VIEW);
    this.viewsBox = h("div", { class: "view-previews" });
    this.costChart = new Chart(150, { yZero: true, step: this.step });
    this.costChart.onHover = (f) => this.hover(f);
    this.costValue = h("span", { class: "value" });
    this.costLegend = h("div", { class: "legend" });
    const costPanel = h("section", { class: "panel", id: "cost" },
      h("div", { class: "chart-head" }, h("h2", { text: "Cost per frame" }), this.costLegend, this.costValue),
      h("div", { class: "cost-chart" }, this.costChart.el),
      h("p", { class: "muted", style: "font-size:12px;margin:6px 0 0" },
        "How far each solved frame's texture is from its neighbour's, per level (lower is better; a spike marks a frame to check)."));
    this.controlCharts = new Map();
    const grid = h("div", { class: "controls", id: "controls" });
    for (const name of this.params) {
      const chart = new Chart(70, { ticks: false, range: true, step: this.step });
      chart.onHover = (f) => this.hover(f);
      const value = h("span", { class: "value" });
      const box = h("div", { class: "control", "data-control": name },
        h("header", {}, h("span", { class: "name", title: name, text: name }), value), chart.el);
      this.controlCharts.set(name, { chart, value, box });
      grid.append(box);
    }
    const controlsPanel = h("section", { class: "panel" },
      h("div", { class: "chart-head" }, h("h2", { text: `Controls (${this.params.length})` }),
        h("div", { class: "legend" }, h("span", {}, h("span", { class: "swatch key" }), "key"),
          h("span", {}, h("span", { class: "swatch line", style: "background:var(--accent)" }), "solved")),
        this.hoverLabel = h("span", { class: "value muted" })),
      grid);
    this.solvesBox = h("section", { class: "panel", id: "solves" });
    clear(this.el).append(this.head, this.alerts,
      h("div", { class: "previews panel-row", "data-view": MAIN_VIEW }, this.overlay.el, this.pyramid.el),
      this.viewsBox,
      h("div", { style: "height:16px" }), costPanel, controlsPanel, this.solvesBox);
    this.renderHead();
    this.renderAlerts();
    this.refreshSolves();
    this.schedule();
    this.refreshPreviews(true);
  }

  /** One preview figure: `kind` (overlay or pyramid) of `view`; the main view's have ids preview-KIND. */
  previewFigure(kind, view) {
    const [title, hint] = PREVIEW_TEXT[kind];
    const img = h("img", { alt: view === MAIN_VIEW ? title : `${title} (view ${view})`, hidden: true, "data-kind": kind });
    const placeholder = h("div", { class: "placeholder", text: "No preview yet: it appears after the first solved frame." });
    const caption = h("span", { class: "muted" });
    const label = h("span", { class: "view-name", text: view, hidden: view === MAIN_VIEW });
    const extra = h("div", {});
    const el = h("figure", { class: `preview ${kind}`, id: view === MAIN_VIEW ? `preview-${kind}` : null, "data-view": view },
      h("figcaption", {}, h("h2", {}, title, label), caption),
      h("div", { class: "frame" }, img, placeholder), extra,
      h("div", { class: "muted", style: "font-size:12px", text: hint }));
    return { el, img, placeholder, caption, label, extra, view, loaded: false };
  }

  /** Match the view rows to the views the service has previews of (X-Primitex-Views: main first). */
  syncViews(listed) {
    const names = listed.split(",").map((n) => n.trim()).filter((n) => n && n !== MAIN_VIEW);
    for (const [name, v] of this.views) {
      if (!names.includes(name)) { v.row.remove(); this.views.delete(name); }
    }
    const fresh = [];
    for (const name of names) {
      if (this.views.has(name)) continue;
      const v = { overlay: this.previewFigure("overlay", name), pyramid: this.previewFigure("pyramid", name) };
      v.row = h("div", { class: "previews panel-row", "data-view": name }, v.overlay.el, v.pyramid.el);
      this.views.set(name, v);
      fresh.push(v.overlay, v.pyramid);
    }
    for (const name of names) this.viewsBox.append(this.views.get(name).row); // in the service's order
    // the main view is labelled too once there are several
    for (const fig of [this.overlay, this.pyramid]) fig.label.hidden = names.length === 0;
    if (fresh.length) {
      this.renderPyramidLevels();
      for (const fig of fresh) this.loadPreview(fig, this.previewAt);
    }
  }

  previewFigures() {
    const out = [this.overlay, this.pyramid];
    for (const v of this.views.values()) out.push(v.overlay, v.pyramid);
    return out;
  }

  renderHead() {
    const ss = this.session;
    const p = ss.progress || {};
    const live = this.liveEl || (this.liveEl = h("span", { class: "live", text: "connecting…" }));
    const eta = this.eta();
    const facts = [
      ["controls", String(this.params.length)],
      ["plates", ss.plates && ss.plates.count ? `${ss.plates.count} (${ss.plates.frames})` : "none yet"],
      ["keys", (ss.keys || []).length ? ss.keys.join(", ") : "none yet"],
      ["camera", ss.camera && ss.camera.resolution ? ss.camera.resolution.join("×") : "–"],
      ["mask", ss.mask ? "yes" : "no"],
      ["created", ago(ss.created)],
    ];
    if (eta) facts.unshift(["time left", eta]);
    clear(this.head).append(
      h("div", { class: "title" }, h("h1", { text: ss.name }), stateBadge(ss.state)), live,
      this.progressEl = progressBar(ss.state, p.solved || 0, p.total || 0),
      h("div", { class: "facts" }, facts.map(([k, v]) => h("span", {}, `${k} `, h("b", { text: v })))));
  }

  setLive(state) {
    if (!this.liveEl) return;
    const words = { on: "● live", off: "reconnecting…", closed: "stream closed" };
    this.liveEl.className = `live ${state === "on" ? "on" : "off"}`;
    this.liveEl.textContent = words[state] || state;
  }

  eta() {
    const ss = this.session;
    if (!ss || !["solving", "queued"].includes(ss.state)) return "";
    const p = ss.progress || {};
    const recent = this.frameTimes.filter((t) => t[1] === this.currentSolve).slice(-20);
    if (recent.length < 2 || !(p.total > p.solved)) return "";
    const rate = (recent.length - 1) / ((recent[recent.length - 1][0] - recent[0][0]) / 1000);
    if (!(rate > 0)) return "";
    return `about ${duration((p.total - p.solved) / rate)}`;
  }

  renderAlerts() {
    const ss = this.session;
    const box = clear(this.alerts);
    const last = this.currentSolve !== null ? this.solveEvents.get(this.currentSolve) : null;
    if (ss.state === "failed" || (last && last.state === "failed")) {
      const why = (last && last.error) || ss.error || "no reason was given";
      box.append(h("div", { class: "alert error", role: "alert", "data-error": "solve" },
        h("strong", { text: "The solve failed." }), h("p", { text: why }),
        h("p", { class: "muted", text: ((ss.progress || {}).solved > 0 ? "Frames solved before the failure are kept; fix "
          + "the problem and start the solve again." : "Fix the problem and start the solve again.") })));
    } else if (ss.error) {
      box.append(h("div", { class: "alert error", role: "alert", "data-error": "session" },
        h("strong", { text: "Problem" }), h("p", { text: ss.error })));
    }
    if (ss.state === "cancelled" || (last && last.state === "cancelled")) {
      const n = last && Number.isFinite(last.solved) ? last.solved : (ss.progress || {}).solved;
      box.append(h("div", { class: "alert info" }, h("strong", { text: "The solve was cancelled." }),
        h("p", { text: `${n ?? 0} solved frames are kept; starting the solve again goes on from them.` })));
    }
    if (ss.state === "interrupted" || (last && last.state === "interrupted")) {
      box.append(h("div", { class: "alert warn" }, h("strong", { text: "The server stopped during this solve." }),
        h("p", { text: "Solved frames are kept. Starting the solve again (or restarting the server) resumes it." })));
    }
    const kc = this.keyCheck;
    if (kc && (kc.warnings || []).length) {
      box.append(h("div", { class: "alert warn key-check" }, h("strong", { text: "Keys do not line up with their plates, or could not be checked." }),
        h("ul", {}, ...kc.warnings.map((w) => h("li", { text: w })))));
    } else if (kc && kc.refined_camera) {
      box.append(h("div", { class: "alert info key-check" },
        h("strong", { text: "The camera was refined from the keys" }),
        h("p", { text: "The frames are solved through it; it is in the result JSON ('camera')." })));
    }
    const warned = [...this.frames.entries()].filter(([, fr]) => (fr.stats && fr.stats.warnings || []).length);
    if (warned.length) {
      const items = warned.slice(-30).map(([f, fr]) => h("li", {}, h("b", { text: `frame ${f}: ` }), fr.stats.warnings.join(" ")));
      box.append(h("div", { class: "alert warn" }, h("details", { class: "warnings" },
        h("summary", { text: `${warned.length} frame${warned.length === 1 ? "" : "s"} solved with warnings` }),
        h("ul", {}, items))));
    }
  }

  async refreshSolves() {
    try {
      const data = await api.get(`/v1/sessions/${encodeURIComponent(this.ref)}/solves`);
      this.showSolves(data.solves || []);
    } catch (err) { /* the list of solves is secondary; the stream and the session say the rest */ }
  }

  showSolves(solves) {
    const box = clear(this.solvesBox);
    box.append(h("div", { class: "panel-head" }, h("h2", { text: "Solves" })));
    if (!solves.length) { box.append(h("p", { class: "notice", text: "No solve started yet." })); return; }
    const rows = [...solves].sort((a, b) => b.id - a.id).map((sv) => h("tr", { "data-solve": sv.id },
      h("td", { text: `#${sv.id}` }), h("td", {}, stateBadge(sv.state === "running" ? "solving" : sv.state)),
      h("td", { text: sv.frames }), h("td", { text: `${sv.solved} / ${sv.total}` + (sv.kept ? ` (+${sv.kept} kept)` : "") }),
      h("td", { text: sv.started ? ago(sv.started) : "–" }),
      h("td", { text: sv.started && sv.finished ? duration((Date.parse(sv.finished) - Date.parse(sv.started)) / 1000) : "" }),
      h("td", { class: "err", text: sv.error || "" })));
    box.append(h("table", { class: "solves" }, h("thead", {}, h("tr", {},
      ["Solve", "State", "Frames", "Solved", "Started", "Took", ""].map((t) => h("th", { text: t })))),
    h("tbody", {}, rows)));
  }

  pollSession() {
    if (this.stopped) return;
    this.later(async () => {
      if (!document.hidden) { await this.reloadSession(); if (this.isActive()) this.refreshSolves(); }
      this.pollSession();
    }, SESSION_REFRESH_MS);
  }

  async reloadSession() {
    try {
      this.session = await api.get(`/v1/sessions/${encodeURIComponent(this.ref)}`);
      const pf = parseFrames(this.session.plates && this.session.plates.frames);
      if (pf.length !== this.plateFrames.length) { this.plateFrames = pf; this.schedule(); }
      this.renderHead();
      this.renderAlerts();
    } catch (err) {
      if (err.status === 404) {
        this.stop();
        clear(this.el).append(errorBox(err, `session “${this.ref}”`, () => app.route()));
      }
    }
  }

  /* ---- events ---- */
  connect() {
    if (this.stopped) return;
    const url = api.url(`/v1/sessions/${encodeURIComponent(this.ref)}/events`, { after: this.lastId || 0 }, true);
    const es = new EventSource(url);
    this.es = es;
    es.onopen = () => this.setLive("on");
    es.onerror = () => {
      if (es.readyState === EventSource.CLOSED) {
        // the server refused the stream (401/404...) or it ended: try again later from the last event
        this.setLive("closed");
        this.later(() => { if (this.es === es) this.connect(); }, 3000);
      } else {
        this.setLive("off");
      }
    };
    const handler = (e) => this.onEvent(e);
    for (const t of EVENT_TYPES) es.addEventListener(t, handler);
    es.onmessage = handler; // events without a type, should any come
  }

  onEvent(e) {
    let ev;
    try { ev = JSON.parse(e.data); } catch (err) { return; }
    const id = Number(ev.id ?? e.lastEventId);
    if (Number.isFinite(id)) {
      if (id <= this.lastId) return; // already seen (a resumed stream)
      this.lastId = id;
    }
    const d = ev.data || {};
    const type = ev.type || e.type;
    const ss = this.session;
    ss.progress = ss.progress || {};
    if (type === "frame") {
      this.frames.set(Number(d.frame), { params: d.params || {}, stats: d.stats || {}, solve: d.solve, id });
      this.latestFrame = Number(d.frame);
      this.currentSolve = d.solve ?? this.currentSolve;
      const t = Date.parse(ev.time);
      this.frameTimes.push([Number.isNaN(t) ? Date.now() : t, d.solve]);
      if (this.frameTimes.length > 200) this.frameTimes.shift();
      if (Number.isFinite(d.solved) && !(d.solve < (ss.progress.solve_id || 0))) {
        if (d.solve !== ss.progress.solve_id) ss.progress.solved = 0;
        ss.progress.solve_id = d.solve;
        ss.progress.solved = Math.max(ss.progress.solved || 0, d.solved);
        if (Number.isFinite(d.total)) ss.progress.total = d.total;
      }
      if (d.stats && d.stats.warnings && d.stats.warnings.length) this.alertsDirty = true;
      this.schedule();
      this.refreshPreviews(false);
      this.progressEl = updateProgress(this.progressEl, ss.state, ss.progress.solved || 0, ss.progress.total || 0);
    } else if (type === "keys") {
      this.keyCheck = d;
      this.alertsDirty = true;
      this.schedule();
    } else if (type.startsWith("solve.")) {
      const prev = this.solveEvents.get(d.solve) || {};
      const stateOf = { "solve.queued": "queued", "solve.started": "running", "solve.interrupted": "interrupted" };
      this.solveEvents.set(d.solve, Object.assign(prev, d, { state: d.state || stateOf[type] }));
      this.currentSolve = d.solve ?? this.currentSolve;
      if (type === "solve.finished") this.refreshPreviews(true);
      this.reloadSession();
      this.refreshSolves();
    } else if (type === "session.updated") {
      if (d.what === "key") {
        api.get(`/v1/sessions/${encodeURIComponent(this.ref)}/keys`).then((keys) => {
          this.keys = new Map(Object.entries(keys || {}).map(([f, p]) => [Number(f), p]));
          this.schedule();
        }).catch(() => {});
      }
      this.reloadSession();
    }
  }

  /* ---- drawing ---- */
  schedule() {
    if (this.dirty || this.stopped) return;
    this.dirty = true;
    requestAnimationFrame(() => { this.dirty = false; this.draw(); });
  }

  draw() {
    if (!this.costChart) return;
    const solved = [...this.frames.keys()].sort((a, b) => a - b);
    const keyFrames = [...this.keys.keys()].sort((a, b) => a - b);
    const pf = this.plateFrames;
    const domain = pf.length ? [pf[0], pf[pf.length - 1]] : null;

    // cost: one line per level
    const levels = new Set();
    for (const f of solved) for (const l of levelsOf(this.frames.get(f).stats)) levels.add(l);
    const lv = [...levels].sort((a, b) => a - b);
    this.levels = lv;
    const costSeries = lv.map((l, i) => ({
      name: l, color: LEVEL_COLORS[i % LEVEL_COLORS.length],
      points: solved.map((f) => [f, Number((this.frames.get(f).stats.cost || {})[String(l)])])
        .filter((p) => Number.isFinite(p[1])),
    }));
    this.costChart.set(costSeries, [], domain);
    this.costChart.render();
    clear(this.costLegend).append(...costSeries.map((sr) => h("span", {},
      h("span", { class: "swatch line", style: `background:${sr.color}` }), `level ${sr.name}²`)));
    if (!costSeries.length) this.costLegend.append(h("span", { text: "waiting for the first solved frame" }));

    // controls: solved frames and keys together, keys marked
    for (const [name, c] of this.controlCharts) {
      const pts = new Map();
      for (const f of solved) pts.set(f, Number(this.frames.get(f).params[name]));
      const keyPts = [];
      for (const f of keyFrames) {
        const v = Number((this.keys.get(f) || {})[name]);
        if (Number.isFinite(v)) { pts.set(f, v); keyPts.push([f, v]); }
      }
      const points = [...pts.entries()].sort((a, b) => a[0] - b[0]);
      c.chart.set([{ points, color: "#5be3b4" }], keyPts, domain);
      c.box.dataset.points = String(solved.filter((f) => Number.isFinite(pts.get(f))).length);
      c.chart.render();
    }
    this.hover(this.hoverFrame);
    this.renderPyramidLevels();
    if (this.alertsDirty) { this.alertsDirty = false; this.renderAlerts(); }
  }

  /** Values at `frame` (the mouse) or at the latest solved frame. */
  hover(frame) {
    this.hoverFrame = frame;
    const f = frame ?? this.latestFrame;
    const fr = f !== null && f !== undefined ? this.frames.get(f) : null;
    const key = f !== null && f !== undefined ? this.keys.get(f) : null;
    for (const [name, c] of this.controlCharts) {
      c.chart.showCursor(frame);
      const v = key && Number.isFinite(Number(key[name])) ? Number(key[name]) : fr ? Number(fr.params[name]) : NaN;
      c.value.textContent = Number.isFinite(v) ? fmt(v) : "";
      c.value.className = key ? "value at-key" : "value";
    }
    this.costChart.showCursor(frame);
    if (f === null || f === undefined) { this.hoverLabel.textContent = ""; this.costValue.textContent = ""; return; }
    this.hoverLabel.textContent = key ? `frame ${f} (key)` : fr ? `frame ${f}` : `frame ${f}: not solved`;
    if (fr) {
      const cost = fr.stats.cost || {};
      const parts = (this.levels || []).filter((l) => cost[String(l)] !== undefined).map((l) => `${l}²: ${fmt(Number(cost[String(l)]))}`);
      const t = Number(fr.stats.time_s);
      this.costValue.textContent = `frame ${f} · ${parts.join(" · ")}` + (Number.isFinite(t) ? ` · ${t.toFixed(2)} s` : "");
    } else {
      this.costValue.textContent = key ? `frame ${f}: key` : `frame ${f}: not solved`;
    }
  }

  renderPyramidLevels() {
    const lv = this.levels || [];
    for (const fig of this.previewFigures().filter((f) => f.img.dataset.kind === "pyramid")) {
      const extra = clear(fig.extra);
      if (lv.length) extra.append(h("div", { class: "levels" }, lv.map((l) => h("span", { text: `${l}×${l}` }))));
      extra.append(h("div", { class: "legend" }, h("span", {}, h("span", { class: "swatch pink" }),
        "pink: hidden from the camera (not used by the solve)")));
    }
  }

  /* ---- previews ---- */
  refreshPreviews(force) {
    if (this.stopped) return;
    const now = Date.now();
    const wait = PREVIEW_MIN_MS - (now - this.previewAt);
    if (!force && wait > 0) {
      if (!this.previewTimer) this.previewTimer = setTimeout(() => { this.previewTimer = null; this.refreshPreviews(true); }, wait);
      return;
    }
    this.previewAt = now;
    for (const fig of this.previewFigures()) this.loadPreview(fig, now);
  }

  /** Fetch one preview (bearer header, cache-busted) and swap it in once it has loaded: no flicker. */
  async loadPreview(fig, stamp) {
    const kind = fig.img.dataset.kind;
    const view = fig.view === MAIN_VIEW ? null : fig.view; // the main view's URL stays the one it always was
    const url = api.url(`/v1/sessions/${encodeURIComponent(this.ref)}/preview/${kind}.png`,
      { view, v: `${this.lastId}-${stamp}` });
    let blob, frame, views;
    try {
      const headers = {};
      if (api.token) headers.Authorization = "Bearer " + api.token;
      const resp = await fetch(url, { headers, cache: "no-store" });
      if (!resp.ok) throw new ApiError(resp.status, resp.statusText, url);
      frame = resp.headers.get("X-Primitex-Frame");
      views = resp.headers.get("X-Primitex-Views");
      blob = await resp.blob();
    } catch (err) {
      if (!fig.loaded) { fig.img.hidden = true; fig.placeholder.hidden = false; }
      return;
    }
    if (this.stopped || stamp < (fig.stamp || 0)) return;
    if (fig === this.overlay && views !== null) this.syncViews(views);
    fig.stamp = stamp;
    const src = URL.createObjectURL(blob);
    const probe = new Image();
    probe.src = src;
    try { await probe.decode(); } catch (err) { URL.revokeObjectURL(src); return; }
    if (this.stopped) { URL.revokeObjectURL(src); return; }
    fig.img.src = src;
    if (fig.objectUrl) URL.revokeObjectURL(fig.objectUrl);
    fig.objectUrl = src;
    fig.img.hidden = false;
    fig.placeholder.hidden = true;
    fig.loaded = true;
    fig.el.dataset.loaded = "true";
    fig.caption.textContent = frame ? `frame ${frame}` : "a recent solved frame";
  }
}

document.addEventListener("DOMContentLoaded", () => app.start());
