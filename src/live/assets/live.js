// The live page of one session: state from server-sent events (a snapshot first, then frames),
// drawn on plain canvas. No library: the maps are images, the rest are a few lines and bars,
// and the page must work in a lab with no way to the internet.
"use strict";

const S = {
  session: null, grid: null, seq: 0, dropped: 0, snapshots: 0, frames: 0,
  lines: new Map(), preds: new Map(), fits: new Map(), pixels: null, closed: false, guardedSince: 0,
};
// What was drawn, for a person debugging the page and for the browser test.
const drawn = { band: { line: null, points: 0 }, maps: {}, tableRows: 0, lines: 0 };
window.sqdmLive = { state: S, drawn };

const sessionId = document.body.dataset.session;
const $ = (id) => document.getElementById(id);

// ---- numbers and ticks -------------------------------------------------------------------

function niceStep(span, n) {
  const raw = span / Math.max(1, n);
  const p = Math.pow(10, Math.floor(Math.log10(raw)));
  const f = raw / p;
  return (f < 1.5 ? 1 : f < 3 ? 2 : f < 7 ? 5 : 10) * p;
}

function ticks(lo, hi, n) {
  const step = niceStep(hi - lo, n);
  const out = [];
  for (let v = Math.ceil(lo / step - 1e-9) * step; v <= hi + step * 1e-9; v += step) {
    out.push(Math.abs(v) < step * 1e-6 ? 0 : v);
  }
  return { step, values: out };
}

function decimals(step) {
  return Math.max(0, Math.ceil(-Math.log10(step) - 1e-9));
}

// Volts shown in mV when the values are small, as a person reads a small error.
function voltScale(lo, hi) {
  return Math.max(Math.abs(lo), Math.abs(hi)) < 0.1 ? { k: 1e3, unit: "mV" } : { k: 1, unit: "V" };
}

function range(values, extra) {
  let lo = Infinity, hi = -Infinity;
  for (const v of values) if (Number.isFinite(v)) { if (v < lo) lo = v; if (v > hi) hi = v; }
  if (extra) for (const v of extra) if (Number.isFinite(v)) { if (v < lo) lo = v; if (v > hi) hi = v; }
  if (!Number.isFinite(lo)) return null;
  if (hi - lo < 1e-12) { const d = Math.max(1e-4, Math.abs(lo) * 0.01); lo -= d; hi += d; }
  return [lo, hi];
}

const finite = (v) => (v === null || v === undefined ? NaN : v);

// ---- colour map (viridis, 11 stops) --------------------------------------------------------

const VIRIDIS = [[68, 1, 84], [72, 36, 117], [65, 68, 135], [53, 95, 141], [42, 120, 142],
  [33, 145, 140], [34, 168, 132], [68, 191, 112], [122, 209, 81], [189, 223, 38], [253, 231, 37]];

function viridis(t) {
  const x = Math.min(1, Math.max(0, t)) * (VIRIDIS.length - 1);
  const i = Math.min(VIRIDIS.length - 2, Math.floor(x));
  const f = x - i;
  return VIRIDIS[i].map((c, k) => Math.round(c + f * (VIRIDIS[i + 1][k] - c)));
}

// ---- drawing helpers ------------------------------------------------------------------------

function axisX(ctx, x0, x1, px, pw, y, label) {
  const t = ticks(x0, x1, Math.max(2, Math.floor(pw / 70)));
  ctx.fillStyle = "#333"; ctx.strokeStyle = "#333"; ctx.textAlign = "center"; ctx.textBaseline = "top";
  for (const v of t.values) {
    const x = px + ((v - x0) / (x1 - x0)) * pw;
    ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(x, y + 4); ctx.stroke();
    ctx.fillText(v.toFixed(decimals(t.step)), x, y + 6);
  }
  ctx.fillText(label, px + pw / 2, y + 20);
}

function axisY(ctx, y0, y1, py, ph, x, label, fmt, down) {
  const t = ticks(Math.min(y0, y1), Math.max(y0, y1), Math.max(2, Math.floor(ph / 40)));
  ctx.fillStyle = "#333"; ctx.strokeStyle = "#333"; ctx.textAlign = "right"; ctx.textBaseline = "middle";
  for (const v of t.values) {
    const f = (v - y0) / (y1 - y0);
    const y = down ? py + f * ph : py + ph - f * ph;
    ctx.beginPath(); ctx.moveTo(x - 4, y); ctx.lineTo(x, y); ctx.stroke();
    ctx.fillText(fmt ? fmt(v, t.step) : v.toFixed(decimals(t.step)), x - 6, y);
  }
  ctx.save(); ctx.translate(12, py + ph / 2); ctx.rotate(-Math.PI / 2);
  ctx.textAlign = "center"; ctx.fillText(label, 0, 0); ctx.restore();
}

function clear(canvas) {
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.font = "11px system-ui, sans-serif";
  ctx.lineWidth = 1;
  return ctx;
}

function placeholder(ctx, canvas, text) {
  ctx.fillStyle = "#888"; ctx.textAlign = "center"; ctx.textBaseline = "middle";
  ctx.fillText(text, canvas.width / 2, canvas.height / 2);
}

// A map of rows (one array per line or undefined) with nm axes and a colour bar.
function drawMap(canvas, rows, name) {
  const ctx = clear(canvas);
  const g = S.grid;
  const all = [];
  for (const r of rows) if (r) for (const v of r) all.push(finite(v));
  const rg = range(all);
  drawn.maps[name] = rows.filter(Boolean).length;
  if (!g || !rg) { placeholder(ctx, canvas, "no data yet"); return; }
  const W = g.pixels_per_line, H = g.lines;
  const x0 = g.origin_x - g.pitch_x / 2, x1 = x0 + W * g.pitch_x;
  const y0 = g.origin_y - g.pitch_y / 2, y1 = y0 + H * g.pitch_y;
  const left = 56, right = 86, top = 22, bottom = 40;
  const aw = canvas.width - left - right, ah = canvas.height - top - bottom;
  const aspect = (x1 - x0) / (y1 - y0);
  let pw = aw, ph = aw / aspect;
  if (ph > ah) { ph = ah; pw = ah * aspect; }
  const px = left, py = top;
  const off = document.createElement("canvas");
  off.width = W; off.height = H;
  const octx = off.getContext("2d");
  const img = octx.createImageData(W, H);
  const [lo, hi] = rg;
  rows.forEach((r, k) => {
    if (!r || k >= H) return;
    for (let i = 0; i < W && i < r.length; i++) {
      const v = finite(r[i]);
      if (!Number.isFinite(v)) continue;
      const [cr, cg, cb] = viridis((v - lo) / (hi - lo));
      const o = 4 * (k * W + i);
      img.data[o] = cr; img.data[o + 1] = cg; img.data[o + 2] = cb; img.data[o + 3] = 255;
    }
  });
  octx.putImageData(img, 0, 0);
  ctx.fillStyle = "#eee"; ctx.fillRect(px, py, pw, ph);
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(off, px, py, pw, ph);
  ctx.strokeStyle = "#999"; ctx.strokeRect(px + 0.5, py + 0.5, pw, ph);
  axisX(ctx, x0, x1, px, pw, py + ph, "x (nm)");
  axisY(ctx, y0, y1, py, ph, px, "y (nm)", null, true);
  // Colour bar with round ticks, in mV when the values are small.
  const bx = px + pw + 12, bw = 14;
  for (let j = 0; j < ph; j++) {
    const [cr, cg, cb] = viridis(1 - j / ph);
    ctx.fillStyle = `rgb(${cr},${cg},${cb})`;
    ctx.fillRect(bx, py + j, bw, 1);
  }
  ctx.strokeStyle = "#999"; ctx.strokeRect(bx + 0.5, py + 0.5, bw, ph);
  const sc = voltScale(lo, hi);
  const t = ticks(lo * sc.k, hi * sc.k, 5);
  ctx.fillStyle = "#333"; ctx.strokeStyle = "#333"; ctx.textAlign = "left"; ctx.textBaseline = "middle";
  for (const v of t.values) {
    const y = py + ph - ((v / sc.k - lo) / (hi - lo)) * ph;
    ctx.beginPath(); ctx.moveTo(bx + bw, y); ctx.lineTo(bx + bw + 4, y); ctx.stroke();
    ctx.fillText(v.toFixed(decimals(t.step)), bx + bw + 6, y);
  }
  ctx.textAlign = "center"; ctx.textBaseline = "bottom";
  ctx.fillText(sc.unit, bx + bw / 2, py - 4);
}

// A chart of series over the line index: {x, y, color, kind: "line"|"bars"|"dots", colors}.
function drawChart(canvas, series, opts) {
  const ctx = clear(canvas);
  const xs = [], ys = opts.yFrom0 ? [0] : [];
  for (const s of series) { xs.push(...s.x); ys.push(...s.y); }
  const rx = range(xs), ry = range(ys);
  if (!rx || !ry) { placeholder(ctx, canvas, opts.empty || "no data yet"); return; }
  if (rx[1] - rx[0] < 1) rx[1] = rx[0] + 1;
  const left = 62, right = 12, top = 10, bottom = 38;
  const pw = canvas.width - left - right, ph = canvas.height - top - bottom;
  const sc = opts.volts ? voltScale(ry[0], ry[1]) : { k: opts.scale || 1, unit: opts.unit };
  const X = (x) => left + ((x - rx[0]) / (rx[1] - rx[0])) * pw;
  const Y = (y) => top + ph - ((y - ry[0]) / (ry[1] - ry[0])) * ph;
  ctx.strokeStyle = "#ccc"; ctx.strokeRect(left + 0.5, top + 0.5, pw, ph);
  axisX(ctx, rx[0], rx[1], left, pw, top + ph, opts.xLabel || "line");
  axisY(ctx, ry[0] * sc.k, ry[1] * sc.k, top, ph, left, `${opts.yLabel} (${sc.unit})`);
  const barW = Math.max(1, pw / Math.max(1, rx[1] - rx[0] + 1) - 1);
  for (const s of series) {
    ctx.strokeStyle = s.color; ctx.fillStyle = s.color; ctx.lineWidth = s.width || 1.5;
    if (s.kind === "bars") {
      s.x.forEach((x, i) => {
        if (!Number.isFinite(s.y[i])) return;
        ctx.fillStyle = s.colors ? s.colors[i] : s.color;
        const y = Y(Math.max(s.y[i], ry[0]));
        ctx.fillRect(X(x) - barW / 2, y, barW, Y(Math.max(0, ry[0])) - y);
      });
    } else {
      ctx.beginPath();
      let pen = false;
      s.x.forEach((x, i) => {
        const y = s.y[i];
        if (!Number.isFinite(y)) { pen = false; return; }
        if (pen) ctx.lineTo(X(x), Y(y)); else ctx.moveTo(X(x), Y(y));
        pen = true;
      });
      if (s.dash) ctx.setLineDash(s.dash);
      ctx.stroke();
      ctx.setLineDash([]);
      if (s.kind === "dots") s.x.forEach((x, i) => {
        if (Number.isFinite(s.y[i])) ctx.fillRect(X(x) - 1.5, Y(s.y[i]) - 1.5, 3, 3);
      });
    }
  }
  return { X, Y, ctx };
}

// ---- the line in progress -------------------------------------------------------------------

function drawLine() {
  const canvas = $("line-plot");
  const g = S.grid;
  let L = null, measured = [], title = "";
  if (S.pixels) {
    L = S.pixels.line_index;
    measured = S.pixels.values.map(finite);
    const n = measured.filter(Number.isFinite).length;
    title = `line ${L}: ${n} of ${g ? g.pixels_per_line : "?"} pixels (pixel path)`
      + (S.pixels.guard ? `; rest of the line replaced by the guard (${S.pixels.guard})` : "");
  } else if (S.lines.size) {
    L = Math.max(...S.lines.keys());
    measured = S.lines.get(L).measured.map(finite);
    title = `line ${L}, complete`;
  }
  $("progress-title").textContent = title;
  drawn.band = { line: L, points: 0 };
  const pred = L === null ? null : S.preds.get(L);
  const ctx0 = clear(canvas);
  if (L === null || !g) { placeholder(ctx0, canvas, "no line yet"); return; }
  const W = g.pixels_per_line;
  const xnm = (i) => g.origin_x + i * g.pitch_x;
  const idx = [...Array(W).keys()];
  const bandOf = (mean, std, noise) => mean.map((m, i) => 2 * Math.hypot(finite(std[i]), noise));
  let up = [], lo = [];
  if (pred) {
    const b = bandOf(pred.mean, pred.std, pred.noise_std);
    up = pred.mean.map((m, i) => m + b[i]); lo = pred.mean.map((m, i) => m - b[i]);
  }
  const px = S.pixels && S.pixels.mean.length ? S.pixels : null;
  let pxUp = [], pxLo = [], pxX = [];
  if (px) {
    const b = bandOf(px.mean, px.std, px.noise_std);
    pxX = px.mean.map((_, j) => xnm(px.predicted_from + j));
    pxUp = px.mean.map((m, j) => m + b[j]); pxLo = px.mean.map((m, j) => m - b[j]);
  }
  const series = [];
  // The bands are drawn below; these invisible series only set the ranges.
  if (pred) series.push({ x: idx.map(xnm), y: up, color: "rgba(0,0,0,0)" }, { x: idx.map(xnm), y: lo, color: "rgba(0,0,0,0)" });
  if (px) series.push({ x: pxX, y: pxUp, color: "rgba(0,0,0,0)" }, { x: pxX, y: pxLo, color: "rgba(0,0,0,0)" });
  series.push({ x: idx.map(xnm), y: idx.map((i) => finite(measured[i])), color: "#111", kind: "dots" });
  const chart = drawChart(canvas, series, { volts: true, yLabel: "V_FF", xLabel: "x (nm)" });
  if (!chart) return;
  const { X, Y, ctx } = chart;
  const band = (xs, u, l, fill) => {
    ctx.beginPath();
    xs.forEach((x, i) => (i ? ctx.lineTo(X(x), Y(u[i])) : ctx.moveTo(X(x), Y(u[i]))));
    for (let i = xs.length - 1; i >= 0; i--) ctx.lineTo(X(xs[i]), Y(l[i]));
    ctx.closePath(); ctx.fillStyle = fill; ctx.fill();
  };
  const path = (xs, ys, color, dash) => {
    ctx.beginPath(); ctx.strokeStyle = color; ctx.lineWidth = 1.5; ctx.setLineDash(dash || []);
    xs.forEach((x, i) => (i ? ctx.lineTo(X(x), Y(ys[i])) : ctx.moveTo(X(x), Y(ys[i]))));
    ctx.stroke(); ctx.setLineDash([]);
  };
  if (pred) {
    band(idx.map(xnm), up, lo, "rgba(31,95,191,0.25)");
    path(idx.map(xnm), pred.mean, "#1f5fbf");
    drawn.band.points = up.filter(Number.isFinite).length;
  }
  if (px) {
    band(pxX, pxUp, pxLo, "rgba(224,123,0,0.18)");
    path(pxX, px.mean, "#e07b00", [5, 3]);
    drawn.band.points += pxUp.filter(Number.isFinite).length;
  }
  // The measured values on top of the bands.
  ctx.fillStyle = "#111"; ctx.strokeStyle = "#111";
  ctx.beginPath();
  let pen = false;
  measured.forEach((v, i) => {
    if (!Number.isFinite(v)) { pen = false; return; }
    if (pen) ctx.lineTo(X(xnm(i)), Y(v)); else ctx.moveTo(X(xnm(i)), Y(v));
    pen = true;
  });
  ctx.stroke();
}

// ---- per line: traces and table ------------------------------------------------------------

const STATUS_COLOUR = { complete: "#2e8b57", cut: "#e0a000", shared: "#8a5cc2", skipped: "#999", late: "#c83232", none: "#ccc" };

function drawTraces() {
  const ks = [...S.lines.keys()].sort((a, b) => a - b);
  const err = ks.filter((k) => S.lines.get(k).ff_rms_error !== null && S.lines.get(k).ff_rms_error !== undefined);
  drawChart($("trace-error"), [{
    x: err, y: err.map((k) => S.lines.get(k).ff_rms_error), color: "#1f5fbf", kind: "dots",
  }], { volts: true, yLabel: "RMS error", yFrom0: true, empty: "no line scored yet" });
  const fk = [...S.fits.keys()].sort((a, b) => a - b);
  const secs = fk.map((k) => S.fits.get(k).fit_seconds);
  const budget = fk.map((k) => S.fits.get(k).budget_seconds);
  const big = Math.max(0, ...budget, ...secs) >= 1;
  drawChart($("trace-fit"), [
    { x: fk, y: secs, color: "#2e8b57", kind: "bars", colors: fk.map((k) => STATUS_COLOUR[S.fits.get(k).status] || "#555") },
    { x: fk, y: budget, color: "#c83232", dash: [4, 3], width: 1 },
  ], { yLabel: "time", unit: big ? "s" : "ms", scale: big ? 1 : 1e3, yFrom0: true, empty: "no fit yet" });
  // Hyperparameter traces: one small chart per name.
  const names = new Map();
  for (const k of fk) for (const [n, v] of S.fits.get(k).hyperparameters) {
    if (!names.has(n)) names.set(n, { x: [], y: [] });
    names.get(n).x.push(k); names.get(n).y.push(v);
  }
  const box = $("hyper");
  for (const [n, s] of names) {
    let c = box.querySelector(`canvas[data-name="${n}"]`);
    if (!c) {
      const f = document.createElement("figure");
      const cap = document.createElement("figcaption");
      cap.textContent = n;
      c = document.createElement("canvas");
      c.width = 300; c.height = 170; c.dataset.name = n;
      f.append(cap, c); box.append(f);
    }
    const nm = n.startsWith("ell");
    drawChart(c, [{ x: s.x, y: s.y, color: "#444", kind: "dots" }],
      nm ? { yLabel: n, unit: "nm" } : { yLabel: n, volts: true });
  }
  if (!names.size && !box.childElementCount) box.textContent = "no fit yet";
  else if (names.size && box.firstChild && box.firstChild.nodeType === 3) box.firstChild.remove();
}

function fmtV(v) {
  if (v === null || v === undefined || !Number.isFinite(v)) return "–";
  return Math.abs(v) < 0.1 ? `${(v * 1e3).toFixed(2)} mV` : `${v.toFixed(4)} V`;
}

function fmtS(s) { return s >= 1 ? `${s.toFixed(2)} s` : `${(s * 1e3).toFixed(1)} ms`; }

function drawTable() {
  const body = document.querySelector("#lines-table tbody");
  const ks = [...S.lines.keys()].sort((a, b) => b - a).slice(0, 200);
  const rows = [];
  let guarded = 0;
  for (const p of S.preds.values()) if (p.guard) guarded++;
  for (const k of ks) {
    const l = S.lines.get(k), f = S.fits.get(k), p = S.preds.get(k);
    const tr = document.createElement("tr");
    tr.dataset.line = k;
    if (p && p.guard) tr.className = "guarded";
    const why = p && p.predictor_errors && p.predictor_errors.length
      ? ` (${p.predictor_errors.map(([n, e]) => `${n} ${fmtV(e)}`).join(", ")})` : "";
    const cells = [
      [k, "num"],
      [(l.predictor || "–") + why],
      [l.fed || "–"],
      [fmtV(l.ff_rms_error), "num"],
      [f ? f.status + (f.reason ? `: ${f.reason}` : "") : "–"],
      [f ? f.evaluations : "–", "num"],
      [f ? `${fmtS(f.fit_seconds)} / ${fmtS(f.budget_seconds)}` : `– / ${fmtS(l.budget_seconds)}`, "num"],
      [p && p.guard ? p.guard : (p ? "passed" : "–")],
    ];
    for (const [text, cls] of cells) {
      const td = document.createElement("td");
      td.textContent = String(text);
      if (cls) td.className = cls;
      tr.append(td);
    }
    rows.push(tr);
  }
  body.replaceChildren(...rows);
  drawn.tableRows = rows.length;
  // The guard's counts from the session (all paths) when the page started, its replacements of
  // line predictions seen since.
  const gv = S.session && S.session.guard;
  const parts = [];
  if (gv) {
    const total = Object.values(gv.replacements || {}).reduce((a, b) => a + b, 0) + S.guardedSince;
    parts.push(`guard: ${total} served values replaced by the measured line`
      + (Object.keys(gv.replacements || {}).length ? ` (${Object.entries(gv.replacements).map(([r, n]) => `${r} ${n}`).join(", ")} at load)` : ""));
    if (gv.envelope_v) parts.push(`envelope ${fmtV(gv.envelope_v[0])} to ${fmtV(gv.envelope_v[1])}${gv.bias_limits_set ? " (bias limits)" : ""}`);
    if (gv.max_step_v) parts.push(`max step ${fmtV(gv.max_step_v)}`);
    if (gv.esc_tau_in_force_s) parts.push(`ESC lag undone with tau ${fmtS(gv.esc_tau_in_force_s)}`);
  }
  $("guard-summary").textContent = parts.join(" · ") || (guarded ? `${guarded} predictions replaced by the guard` : "");
}

function drawSummary() {
  const v = S.session, g = S.grid;
  if (!v || !g) return;
  drawn.lines = S.lines.size;
  const state = S.closed ? "closed"
    : S.lines.size >= g.lines ? "complete" : v.state.replace("SESSION_STATE_", "").toLowerCase();
  $("label").textContent = v.label || "";
  $("summary").textContent = `${v.method.replace("METHOD_", "")} · ${S.lines.size} of ${g.lines} lines · `
    + `${g.pixels_per_line} pixels per line · ${state}`
    + (S.dropped ? ` · ${S.dropped} frames dropped, resynchronised` : "");
  $("summary").dataset.lines = String(S.lines.size);
}

function render() {
  scheduled = false;
  const g = S.grid;
  if (!g) return;
  const rows = (f) => { const r = new Array(g.lines); for (const [k, v] of f) if (k < g.lines) r[k] = v; return r; };
  drawMap($("map-measured"), rows([...S.lines].map(([k, l]) => [k, l.measured])), "measured");
  drawMap($("map-mean"), rows([...S.preds].map(([k, p]) => [k, p.mean])), "mean");
  drawMap($("map-std"), rows([...S.preds].map(([k, p]) => [k, p.std])), "std");
  drawLine();
  drawTraces();
  drawTable();
  drawSummary();
}

let scheduled = false;
function invalidate() {
  if (scheduled) return;
  scheduled = true;
  // Many frames, one drawing: at most one render per animation frame.
  if (document.hidden) setTimeout(render, 100); else requestAnimationFrame(render);
}

// ---- the event stream -----------------------------------------------------------------------

function mergePixels(e) {
  let cur = S.pixels;
  if (!cur || cur.line_index !== e.line_index) {
    cur = { line_index: e.line_index, values: [], predicted_from: e.predicted_from, mean: [], std: [], noise_std: 0 };
  }
  const end = e.first_pixel + e.values.length;
  while (cur.values.length < end) cur.values.push(null);
  e.values.forEach((v, j) => { cur.values[e.first_pixel + j] = v; });
  if (e.mean.length) {
    cur.predicted_from = e.predicted_from; cur.mean = e.mean; cur.std = e.std; cur.noise_std = e.noise_std;
    cur.guard = e.guard;
  }
  S.pixels = cur;
}

function applySnapshot(d) {
  S.session = d.session; S.grid = d.grid; S.seq = d.seq; S.snapshots++;
  S.dropped += d.dropped || 0;
  S.lines = new Map(d.lines.map((l) => [l.index, l]));
  S.preds = new Map(d.predictions.map((p) => [p.target_line, p]));
  S.fits = new Map(d.fits.map((f) => [f.line, f]));
  S.pixels = d.pixels || null;
  S.guardedSince = 0;
  invalidate();
}

function applyFrame(f) {
  if (f.seq <= S.seq) return; // already in the snapshot
  S.seq = f.seq; S.frames++;
  switch (f.type) {
    case "line":
      S.lines.set(f.index, f);
      if (S.pixels && S.pixels.line_index <= f.index) S.pixels = null;
      break;
    case "prediction": S.preds.set(f.target_line, f); if (f.guard) S.guardedSince++; break;
    case "fit": S.fits.set(f.line, f); break;
    case "pixels": mergePixels(f); break;
    case "closed": S.closed = true; setStatus("closed", "session closed"); source.close(); break;
  }
  invalidate();
}

function setStatus(cls, text) {
  const s = $("status");
  s.className = `badge ${cls}`;
  s.textContent = text;
}

const source = new EventSource(`/v1/sessions/${encodeURIComponent(sessionId)}/live/events`);
source.addEventListener("snapshot", (m) => { applySnapshot(JSON.parse(m.data)); setStatus("live", "live"); });
source.addEventListener("frame", (m) => applyFrame(JSON.parse(m.data)));
source.onerror = () => {
  if (S.closed) return;
  setStatus("error", source.readyState === EventSource.CLOSED ? "disconnected (reload to retry)" : "reconnecting");
};
