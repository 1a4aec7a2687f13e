// The operator console: one shared state on the server, shown and edited here.
// Every edit goes to the same API a script would use; a refusal (422) is shown and
// the page re-reads the server's state, so the page never shows what is not in force.
"use strict";

const $ = (id) => document.getElementById(id);
const HISTORY_S = 10;        // telemetry window, seconds
const STREAM_HZ = 20;        // state stream rate

const state = {
  rules: null,               // the server's rule base (JSON form)
  rulesVersion: -1,
  snapshot: null,
  ws: null,
  connected: false,
  pending: 0,                // edits in flight (do not overwrite controls meanwhile)
  system: "shared",          // the system the editor shows: shared or "<component>.<axis>"
};

// ------------------------------------------------------------------ messages

let messageTimer = null;
function showMessage(text, ok = false) {
  const el = $("message");
  el.textContent = text;
  el.className = ok ? "ok" : "";
  el.hidden = false;
  clearTimeout(messageTimer);
  messageTimer = setTimeout(() => { el.hidden = true; }, ok ? 2000 : 8000);
}

function describeError(body, status) {
  const d = body && body.detail;
  if (d && typeof d === "object" && !Array.isArray(d) && d.reason) {
    return `${d.field ? d.field + ": " : ""}${d.reason}`;
  }
  if (Array.isArray(d)) {
    return d.map((e) => `${(e.loc || []).slice(1).join(".")}: ${e.msg}`).join("; ");
  }
  return typeof d === "string" ? d : `HTTP ${status}`;
}

async function api(method, path, body, raw = false) {
  const opts = { method, headers: {} };
  if (body !== undefined) {
    if (raw) { opts.body = body; opts.headers["Content-Type"] = "text/plain"; }
    else { opts.body = JSON.stringify(body); opts.headers["Content-Type"] = "application/json"; }
  }
  state.pending += 1;
  try {
    const r = await fetch(path, opts);
    const text = await r.text();
    let data = null;
    try { data = text ? JSON.parse(text) : null; } catch (e) { data = text; }
    if (!r.ok) {
      const msg = describeError(data, r.status);
      // While the loop starts the banner says so; its refusals (503, Retry-After) are not news.
      if (!(r.status === 503 && r.headers.get("Retry-After"))) showMessage(`Refused (nothing changed): ${msg}`);
      throw new Error(msg);
    }
    return data;
  } finally {
    state.pending -= 1;
  }
}

// ------------------------------------------------------------------ telemetry plots

function makePlot(el, labels, colours) {
  const series = [{}].concat(labels.map((l, i) => ({ label: l, stroke: colours[i], width: 1.5 })));
  const opts = {
    width: el.clientWidth || 360, height: 120, series,
    scales: { x: { time: false } },
    axes: [{ size: 24 }, { size: 40 }],
    legend: { live: false },
  };
  const data = [[]].concat(labels.map(() => []));
  return { plot: new uPlot(opts, data, el), data };
}

const plots = {};
function initPlots() {
  plots.force = makePlot($("plot-force"), ["Fx", "Fy", "Fz"], ["#d32f2f", "#388e3c", "#1976d2"]);
  plots.spread = makePlot($("plot-spread"), ["upper_arm", "forearm", "gripper"],
    ["#6a1b9a", "#ef6c00", "#00838f"]);
}

function pushPlot(p, t, values) {
  // Time went back (a replay's seek): drop what lies after it.
  while (p.data[0].length && p.data[0][p.data[0].length - 1] > t) p.data.forEach((s) => s.pop());
  p.data[0].push(t);
  values.forEach((v, i) => p.data[i + 1].push(v));
  while (p.data[0].length && p.data[0][0] < t - HISTORY_S) p.data.forEach((s) => s.shift());
}

let lastPlotDraw = 0;
function updateTelemetry(s) {
  const L = s.loop;
  // A replay of a headless trial (simulated time) has no step times: a dash, not a zero.
  const num = (v) => (typeof v === "number" ? v.toFixed(0) : "–");
  $("rate").textContent = num(L.rate_hz);
  $("p50").textContent = num(L.step_us_p50);
  $("p99").textContent = num(L.step_us_p99);
  $("misses").textContent = L.deadline_misses;
  pushPlot(plots.force, s.t_s, s.device_force);
  const means = s.components.map((c) => 1000 * (c.spread[0] + c.spread[1] + c.spread[2]) / 3);
  pushPlot(plots.spread, s.t_s, means);
  const now = performance.now();
  if (now - lastPlotDraw > 100) {
    plots.force.plot.setData(plots.force.data);
    plots.spread.plot.setData(plots.spread.data);
    lastPlotDraw = now;
  }
  $("devices").innerHTML = s.devices
    .map((d) => {
      const rates = Object.entries(d.rates_hz || {})
        .map(([k, v]) => `${k} ${Number(v).toFixed(0)} Hz`)
        .join(", ");
      const text = `${d.name}: ${d.state}` + (rates ? ` (${rates})` : "");
      return `<span class="dev ${escapeHtml(d.state)}" title="${escapeHtml(d.detail)}">${escapeHtml(text)}</span>`;
    })
    .join("");
}

/** Device names and details come from drivers (a brick's name, say): never trust them as HTML. */
function escapeHtml(text) {
  return String(text ?? "").replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}

function setStatus(status, fault) {
  const el = $("status");
  el.className = `badge ${status}`;
  el.dataset.status = status;
  el.textContent = status + (fault ? ` (${fault})` : "");
  el.title = fault || "";
  // Reset only means something when stopped or faulted (a fault stays until its cause is gone).
  const reset = $("reset");
  if (reset) reset.disabled = status === "running" || status === "offline" || status === "starting";
}

// ------------------------------------------------------------------ method and params

const PARAMS = [
  // key, label, min, max, step, scale for display
  ["delta_f", "δF (force threshold)", 0.005, 0.5, 0.005, 1],
  ["gain", "force gain", 0, 5, 0.05, 1],
  ["weight_floor_mps", "weight floor (m/s)", 0.001, 0.1, 0.001, 1],
  ["newtons_per_unit", "N per unit force", 0, 10, 0.1, 1],
  ["force_limit_n", "force limit (N)", 0, 8.9, 0.1, 1],
];

function sliderRow(label, min, max, step, value, onCommit, attrs = {}) {
  const row = document.createElement("div");
  row.className = "slider";
  const lab = document.createElement("span");
  lab.textContent = label;
  const input = document.createElement("input");
  input.type = "range"; input.min = min; input.max = max; input.step = step; input.value = value;
  Object.entries(attrs).forEach(([k, v]) => input.setAttribute(k, v));
  const out = document.createElement("output");
  out.textContent = (+value).toPrecision(3);
  input.addEventListener("input", () => { out.textContent = (+input.value).toPrecision(3); });
  // Apply on release (and keyboard): one validated edit per gesture.
  input.addEventListener("change", () => { if (!redrawing) onCommit(parseFloat(input.value)); });
  row.append(lab, input, out);
  return { row, input, out };
}

const paramInputs = {};
function buildParams(params) {
  const box = $("params");
  box.innerHTML = "";
  for (const [key, label, min, max, step] of PARAMS) {
    const s = sliderRow(label, min, max, step, params[key], async (v) => {
      try { await api("PUT", "/api/params", { [key]: v }); } catch (e) { refreshParams(); }
    }, { "data-param": key });
    paramInputs[key] = s;
    box.append(s.row);
  }
}

function showParams(s) {
  if (!Object.keys(paramInputs).length) buildParams(s.params);
  if (state.pending) return;
  for (const [key] of PARAMS) {
    const p = paramInputs[key];
    if (document.activeElement !== p.input) {
      p.input.value = s.params[key];
      p.out.textContent = (+s.params[key]).toPrecision(3);
    }
  }
  $(`method-${s.method}`).checked = true;
  const sig = $("static-sigma");
  if (document.activeElement !== sig) sig.value = (1000 * s.params.static_sigma_m).toFixed(1);
}

async function refreshParams() {
  try { showParams(await api("GET", "/api/state")); } catch (e) { /* shown */ }
}

function initMethod() {
  document.querySelectorAll('input[name="method"]').forEach((r) => {
    r.addEventListener("change", async () => {
      try { await api("PUT", "/api/method", { method: r.value }); } catch (e) { refreshParams(); }
    });
  });
  $("static-sigma").addEventListener("change", async (ev) => {
    const m = document.querySelector('input[name="method"]:checked');
    const mm = parseFloat(ev.target.value);
    try {
      await api("PUT", "/api/method", { method: m ? m.value : "static", static_sigma_m: mm / 1000 });
    } catch (e) { refreshParams(); }
  });
}

// ------------------------------------------------------------------ rule base
//
// The editor works on one system at a time: the shared one, or the override of one
// component's axis. Every edit sends the whole rule base (shared + overrides) to
// PUT /api/rules, so the server validates it exactly as it would a script's.

const limits = { max_eval_cost: 65536, max_points: 10001, max_terms: 16 };  // from /api/info
const history = { undo: [], redo: [], max: 100 };
let tableOne = null;         // GET /api/rules/default

/** The system ``key`` of a rule-base document (null: an axis without an override). */
function sysOf(doc, key) {
  if (!doc) return null;
  if (key === "shared") { const { overrides, ...shared } = doc; return shared; }
  return (doc.overrides && doc.overrides[key]) || null;
}

/** The system the editor shows: the selected override, or the shared one serving it. */
function editedSystem() {
  return sysOf(state.rules, state.system) || sysOf(state.rules, "shared");
}

function editable() { return state.system === "shared" || sysOf(state.rules, state.system) !== null; }

/** A copy of the whole document with ``mutate`` applied to the edited system. */
function editedDoc(mutate) {
  const doc = structuredClone(state.rules);
  mutate(state.system === "shared" ? doc : doc.overrides[state.system]);
  return doc;
}

// Bumped when the page sends a rule-base change and again when it is answered: a
// GET /api/rules that overlapped one may predate it, and is dropped (see loadRules).
let rulesEdits = 0;

async function sendRules(method, path, body, raw = false) {
  rulesEdits += 1;
  try {
    return await api(method, path, body, raw);
  } finally {
    rulesEdits += 1;
  }
}

async function putRules(rules, record = true) {
  const before = state.rules;
  try {
    state.rules = await sendRules("PUT", "/api/rules", rules);
    if (record && before) {
      history.undo.push(before);
      if (history.undo.length > history.max) history.undo.shift();
      history.redo = [];
    }
    renderRules();
    return true;
  } catch (e) {
    await loadRules(true);  // back to what the server has, inputs too
    return false;
  }
}

async function undoRedo(from, to, label) {
  const doc = from.pop();
  if (!doc) return;
  const current = state.rules;
  if (await putRules(doc, false)) {
    to.push(current);
    showMessage(label, true);
  } else {
    from.push(doc);
  }
  showHistory();
}

function showHistory() {
  $("undo").disabled = !history.undo.length;
  $("redo").disabled = !history.redo.length;
  $("undo").title = `undo the last rule-base edit (${history.undo.length} kept)`;
}

function systemKeys() {
  const names = state.snapshot ? state.snapshot.components.map((c) => c.name) : [];
  const keys = [];
  for (const n of names) for (const a of ["x", "y", "z"]) keys.push(`${n}.${a}`);
  // Overrides for components this scene does not have are still shown (they can be removed).
  for (const k of Object.keys((state.rules && state.rules.overrides) || {})) if (!keys.includes(k)) keys.push(k);
  return keys;
}

function renderSystemSelect() {
  const sel = $("system-select");
  const over = (state.rules && state.rules.overrides) || {};
  const want = ["shared", ...systemKeys()];
  const label = (k) => k === "shared" ? "shared (every component and axis)" : `${k}${over[k] ? " (override)" : " (uses shared)"}`;
  const have = [...sel.options].map((o) => o.value + "|" + o.textContent).join(",");
  const next = want.map((k) => k + "|" + label(k)).join(",");
  if (have !== next) {
    sel.innerHTML = want.map((k) => `<option value="${escapeHtml(k)}">${escapeHtml(label(k))}</option>`).join("");
  }
  if (!want.includes(state.system)) state.system = "shared";
  sel.value = state.system;
  const shared = state.system === "shared";
  $("copy-override").hidden = shared || !!over[state.system];
  $("remove-override").hidden = shared || !over[state.system];
  $("system-note").textContent = shared
    ? `${Object.keys(over).length} override(s) in force`
    : over[state.system] ? "this axis uses its own system" : "this axis uses the shared system (copy it to edit)";
}

function renderTable() {
  const rb = editedSystem();
  const table = $("rule-table");
  const dNames = Object.keys(rb.distance.terms);
  const vNames = Object.keys(rb.velocity.terms);
  const sNames = Object.keys(rb.spread.terms);
  const dis = editable() ? "" : " disabled";
  let html = "<tr><th>distance \\ velocity</th>" + vNames.map((v) => `<th>${v}</th>`).join("") + "</tr>";
  for (const d of dNames) {
    html += `<tr><th>${d}</th>`;
    for (const v of vNames) {
      const cur = rb.rules[d][v];
      const opts = sNames.map((s) => `<option${s === cur ? " selected" : ""}>${s}</option>`).join("");
      html += `<td data-d="${d}" data-v="${v}"><select data-d="${d}" data-v="${v}" aria-label="${d} × ${v}"${dis}>${opts}</select></td>`;
    }
    html += "</tr>";
  }
  table.innerHTML = html;
  table.querySelectorAll("select").forEach((sel) => {
    sel.addEventListener("change", () => {
      if (redrawing) return;
      putRules(editedDoc((s) => { s.rules[sel.dataset.d][sel.dataset.v] = sel.value; }));
    });
  });
}

function gauss(x, m, s) { return Math.exp(-0.5 * ((x - m) / s) ** 2); }
const TERM_COLOURS = ["#d32f2f", "#f57c00", "#388e3c", "#1976d2", "#7b1fa2", "#00838f", "#5d4037"];

function drawMF(canvas, variable) {
  const w = canvas.width = canvas.clientWidth || 340;
  const h = canvas.height = 90;
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, w, h);
  const lo = variable.min, hi = variable.max;
  Object.entries(variable.terms).forEach(([name, t], k) => {
    ctx.strokeStyle = TERM_COLOURS[k % TERM_COLOURS.length];
    ctx.beginPath();
    for (let i = 0; i <= 200; i++) {
      const x = lo + (hi - lo) * i / 200;
      const y = gauss(x, t.mean, t.sigma);
      const px = (w - 4) * i / 200 + 2, py = h - 12 - (h - 20) * y;
      if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
    }
    ctx.stroke();
    ctx.fillStyle = ctx.strokeStyle;
    ctx.font = "10px sans-serif";
    const px = (w - 4) * (t.mean - lo) / (hi - lo) + 2;
    ctx.fillText(name, Math.min(Math.max(px - 12, 0), w - 60), 10 + 10 * (k % 2));
  });
  ctx.fillStyle = "#555";
  ctx.fillText(String(lo), 2, h - 1);
  ctx.fillText(String(hi), w - 30, h - 1);
}

/** spread.points x rules of one system: what the evaluation-cost limit counts. */
function evalCost(rb) {
  return rb.spread.points * Object.keys(rb.distance.terms).length * Object.keys(rb.velocity.terms).length;
}

function numberRow(label, value, attrs, onCommit, note = "") {
  const row = document.createElement("div");
  row.className = "numrow";
  const lab = document.createElement("span");
  lab.textContent = label;
  const input = document.createElement("input");
  input.type = "number";
  Object.entries(attrs).forEach(([k, v]) => input.setAttribute(k, v));
  input.value = value;
  input.addEventListener("change", () => { if (!redrawing) onCommit(input.valueAsNumber, input); });
  const hint = document.createElement("span");
  hint.className = "note";
  hint.textContent = note;
  row.append(lab, input, hint);
  return { row, input, hint };
}

const UNITS = { distance: "m", velocity: "m/s", spread: "m" };
function renderMFs() {
  const rb = editedSystem();
  const box = $("mfs");
  box.innerHTML = "";
  const cost = evalCost(rb);
  const costLine = document.createElement("div");
  costLine.id = "eval-cost";
  costLine.className = "cost" + (cost > limits.max_eval_cost ? " over" : "");
  const rulesN = Object.keys(rb.distance.terms).length * Object.keys(rb.velocity.terms).length;
  const maxPoints = Math.min(limits.max_points, Math.floor(limits.max_eval_cost / rulesN));
  costLine.textContent = `evaluation cost: spread.points × rules = ${rb.spread.points} × ${rulesN} = ${cost} of ${limits.max_eval_cost} allowed (spread.points ≤ ${maxPoints} with ${rulesN} rules)`;
  costLine.dataset.cost = String(cost);
  costLine.dataset.maxSpreadPoints = String(maxPoints);
  box.append(costLine);
  const dis = !editable();
  for (const name of ["distance", "velocity", "spread"]) {
    const v = rb[name];
    const wrap = document.createElement("div");
    wrap.className = "mfvar";
    wrap.innerHTML = `<h4>${name} (${UNITS[name]})</h4>`;
    const canvas = document.createElement("canvas");
    wrap.append(canvas);
    const span = v.max - v.min;
    const top = name === "velocity" ? 1.0 : 0.2;
    const edit = (mutate) => (x) => putRules(editedDoc((s) => mutate(s[name], x)));
    const add = (row) => { row.querySelectorAll("input").forEach((i) => { i.disabled = dis; }); wrap.append(row); };
    add(sliderRow("range min", 0, top, top / 400, v.min, edit((t, x) => { t.min = x; }),
      { "data-var": name, "data-key": "min" }).row);
    add(sliderRow("range max", 0, top, top / 400, v.max, edit((t, x) => { t.max = x; }),
      { "data-var": name, "data-key": "max" }).row);
    // The number of universe samples; for the output it sets the evaluation cost.
    const pmax = name === "spread" ? maxPoints : limits.max_points;
    const pts = numberRow("universe points", v.points,
      { min: 2, max: pmax, step: 1, "data-var": name, "data-key": "points" },
      (x, input) => {
        if (!Number.isInteger(x)) { showMessage(`Refused (nothing changed): ${name}.points: a whole number`); input.value = v.points; return; }
        putRules(editedDoc((s) => { s[name].points = x; }));
      },
      name === "spread" ? `≤ ${pmax} keeps the cost within the limit` : `2 … ${limits.max_points}`);
    add(pts.row);
    for (const [tn, t] of Object.entries(v.terms)) {
      const m = sliderRow(`${tn} mean`, v.min, v.max, span / 200, t.mean,
        edit((tv, x) => { tv.terms[tn].mean = x; }), { "data-var": name, "data-term": tn, "data-key": "mean" });
      const s = sliderRow(`${tn} sigma`, span / 500, span / 2, span / 500, t.sigma,
        edit((tv, x) => { tv.terms[tn].sigma = x; }), { "data-var": name, "data-term": tn, "data-key": "sigma" });
      m.row.classList.add("term");
      add(m.row); add(s.row);
    }
    box.append(wrap);
    requestAnimationFrame(() => drawMF(canvas, v));
  }
}

/** Every difference of one system from Table I, as "path: Table I -> now" lines. */
function diffSystem(prefix, a, b) {
  const out = [];
  for (const name of ["distance", "velocity", "spread"]) {
    for (const k of ["min", "max", "points"]) {
      if (a[name][k] !== b[name][k]) out.push(`${prefix}${name}.${k}: ${a[name][k]} → ${b[name][k]}`);
    }
    const ta = a[name].terms, tb = b[name].terms;
    for (const t of Object.keys(ta)) {
      if (!(t in tb)) { out.push(`${prefix}${name}.terms.${t}: removed`); continue; }
      for (const k of ["mean", "sigma"]) {
        if (ta[t][k] !== tb[t][k]) out.push(`${prefix}${name}.terms.${t}.${k}: ${ta[t][k]} → ${tb[t][k]}`);
      }
    }
    for (const t of Object.keys(tb)) if (!(t in ta)) out.push(`${prefix}${name}.terms.${t}: added`);
  }
  for (const d of Object.keys(b.rules)) {
    for (const v of Object.keys(b.rules[d])) {
      const was = a.rules[d] && a.rules[d][v];
      if (was !== b.rules[d][v]) out.push(`${prefix}rule ${d} × ${v}: ${was ?? "–"} → ${b.rules[d][v]}`);
    }
  }
  return out;
}

function renderDiff() {
  const box = $("diff");
  if (!tableOne || !state.rules) { box.innerHTML = ""; return; }
  let lines = diffSystem("", tableOne, sysOf(state.rules, "shared"));
  for (const [k, rb] of Object.entries(state.rules.overrides || {})) {
    lines.push(`override ${k} in force`);
    lines = lines.concat(diffSystem(`${k}: `, tableOne, rb));
  }
  box.innerHTML = lines.length ? lines.map((l) => `<li>${escapeHtml(l)}</li>`).join("") : "<li>none: this is Table I</li>";
  box.dataset.count = String(lines.length);
}

// ------------------------------------------------------------------ Fig. 9 surface and operating points

const COMP_COLOURS = ["#6a1b9a", "#ef6c00", "#00838f", "#2e7d32", "#5d4037"];
const TRAIL_LEN = 30;        // points kept per component axis (3 s at the 10 Hz drawing rate)
const surface = { data: null, image: null, trails: {}, lastDraw: 0 };

async function drawSurface() {
  let surf;
  const key = state.system;
  try { surf = await api("GET", `/api/rules/surface?n=31&system=${encodeURIComponent(key)}`); } catch (e) { return; }
  const canvas = $("surface");
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, pad = 34;
  ctx.clearRect(0, 0, W, H);
  const n = surf.distance.length, m = surf.velocity.length;
  const flat = surf.spread.flat();
  const lo = Math.min(...flat), hi = Math.max(...flat);
  const cw = (W - pad - 40) / n, ch = (H - pad) / m;
  for (let i = 0; i < n; i++) {
    for (let j = 0; j < m; j++) {
      const x = (surf.spread[i][j] - lo) / (hi - lo || 1);
      ctx.fillStyle = `hsl(${240 - 240 * x}, 80%, 50%)`;
      ctx.fillRect(pad + i * cw, H - pad - (j + 1) * ch, cw + 0.5, ch + 0.5);
    }
  }
  ctx.fillStyle = "#333";
  ctx.font = "10px sans-serif";
  ctx.fillText("distance (m) →", pad, H - 8);
  ctx.fillText(`${surf.distance[0]}`, pad, H - pad + 11);
  ctx.fillText(`${surf.distance[n - 1]}`, W - 40 - 24, H - pad + 11);
  ctx.save(); ctx.translate(10, H - pad); ctx.rotate(-Math.PI / 2);
  ctx.fillText("velocity (m/s) →", 0, 0); ctx.restore();
  for (let k = 0; k <= 10; k++) {  // colour bar
    ctx.fillStyle = `hsl(${240 - 24 * k}, 80%, 50%)`;
    ctx.fillRect(W - 30, H - pad - (k + 1) * (H - pad) / 11, 10, (H - pad) / 11 + 0.5);
  }
  ctx.fillStyle = "#333";
  ctx.fillText(`${(1000 * hi).toFixed(1)}mm`, W - 40, 10);
  ctx.fillText(`${(1000 * lo).toFixed(1)}`, W - 40, H - pad + 11);
  surface.data = { ...surf, W, H, pad, cw: W - pad - 40, ch: H - pad };
  surface.image = ctx.getImageData(0, 0, W, H);
  canvas.dataset.version = String(state.rulesVersion);
  canvas.dataset.system = surf.system;
  drawOperatingPoints(true);
}

function marker(ctx, axis, x, y, r) {
  ctx.beginPath();
  if (axis === "x") ctx.arc(x, y, r, 0, 2 * Math.PI);
  else if (axis === "y") ctx.rect(x - r, y - r, 2 * r, 2 * r);
  else { ctx.moveTo(x, y - r * 1.2); ctx.lineTo(x + r * 1.1, y + r); ctx.lineTo(x - r * 1.1, y + r); ctx.closePath(); }
}

/** Each component axis's (distance, speed) from the loop's own explanation, with a trail. */
function drawOperatingPoints(force = false) {
  const s = surface.data, ex = state.snapshot && state.snapshot.explain;
  if (!s || !surface.image || !ex) return;
  const now = performance.now();
  if (!force && now - surface.lastDraw < 100) return;
  surface.lastDraw = now;
  const canvas = $("surface");
  const ctx = canvas.getContext("2d");
  ctx.putImageData(surface.image, 0, 0);
  const d0 = s.distance[0], d1 = s.distance[s.distance.length - 1];
  const v0 = s.velocity[0], v1 = s.velocity[s.velocity.length - 1];
  const clip = (x, a, b) => Math.min(Math.max(x, a), b);
  const px = (d) => s.pad + s.cw * (clip(d, d0, d1) - d0) / (d1 - d0 || 1);
  const py = (v) => s.H - s.pad - s.ch * (clip(v, v0, v1) - v0) / (v1 - v0 || 1);
  const shown = [];
  ex.components.forEach((c, ci) => {
    const colour = COMP_COLOURS[ci % COMP_COLOURS.length];
    for (const a of c.axes) {
      const key = `${c.name}.${a.axis}`;
      const trail = surface.trails[key] || (surface.trails[key] = []);
      if (!force) { trail.push([a.distance_m, a.speed_mps]); if (trail.length > TRAIL_LEN) trail.shift(); }
      // Points served by another system than the one drawn are hollow.
      const own = a.system === s.system;
      ctx.strokeStyle = colour; ctx.globalAlpha = 0.5; ctx.lineWidth = 1;
      ctx.beginPath();
      trail.forEach(([d, v], i) => { if (i === 0) ctx.moveTo(px(d), py(v)); else ctx.lineTo(px(d), py(v)); });
      ctx.stroke();
      ctx.globalAlpha = 1; ctx.lineWidth = 1.5;
      marker(ctx, a.axis, px(a.distance_m), py(a.speed_mps), 4);
      ctx.fillStyle = colour;
      if (own) ctx.fill();
      ctx.strokeStyle = "#fff"; ctx.stroke();
      shown.push({ name: c.name, axis: a.axis, distance_m: a.distance_m, speed_mps: a.speed_mps, system: a.system });
    }
  });
  canvas.dataset.points = JSON.stringify(shown);
  canvas.dataset.t = String(state.snapshot.t_s);
  $("surface-legend").innerHTML = ex.components.map((c, ci) =>
    `<span style="color:${COMP_COLOURS[ci % COMP_COLOURS.length]}">■ ${escapeHtml(c.name)}</span>`).join(" ")
    + " — x ●, y ■, z ▲; hollow: served by another system than the one drawn";
}

// ------------------------------------------------------------------ rule viewer

function renderViewerSelect() {
  const sel = $("view-comp");
  const names = state.snapshot.components.map((c) => c.name);
  if ([...sel.options].map((o) => o.value).join(",") !== names.join(",")) {
    const keep = sel.value;
    sel.innerHTML = names.map((n) => `<option>${escapeHtml(n)}</option>`).join("");
    if (names.includes(keep)) sel.value = keep;
  }
}

let lastViewer = 0;
function renderViewer(force = false) {
  const snap = state.snapshot;
  const ex = snap && snap.explain;
  if (!ex || !state.rules) return;
  const now = performance.now();
  if (!force && now - lastViewer < 100) return;
  lastViewer = now;
  renderViewerSelect();
  const comp = ex.components.find((c) => c.name === $("view-comp").value) || ex.components[0];
  const a = comp.axes.find((x) => x.axis === $("view-axis").value) || comp.axes[0];
  const rb = sysOf(state.rules, a.system) || sysOf(state.rules, "shared");
  const dN = Object.keys(rb.distance.terms), vN = Object.keys(rb.velocity.terms), sN = Object.keys(rb.spread.terms);
  if (a.distance_mu.length !== dN.length || a.velocity_mu.length !== vN.length) return;  // rules just changed
  $("view-inputs").textContent =
    `d = ${(1000 * a.distance_m).toFixed(1)} mm, |v| = ${a.speed_mps.toFixed(4)} m/s → spread ${(1000 * a.spread_m).toFixed(2)} mm (system: ${a.system})`;
  const chips = (names, mu) => names.map((n, i) =>
    `<span class="mu" style="background:rgba(25,118,210,${mu[i].toFixed(3)});color:${mu[i] > 0.55 ? "#fff" : "#222"}">${escapeHtml(n)} ${mu[i].toFixed(2)}</span>`).join("");
  $("mu-distance").innerHTML = chips(dN, a.distance_mu);
  $("mu-velocity").innerHTML = chips(vN, a.velocity_mu);
  let html = "<tr><th></th>" + vN.map((v) => `<th>${escapeHtml(v)}</th>`).join("") + "</tr>";
  dN.forEach((d, i) => {
    html += `<tr><th>${escapeHtml(d)}</th>`;
    vN.forEach((v, j) => {
      const f = a.firing[i][j];
      html += `<td data-d="${d}" data-v="${v}" data-firing="${f}" style="background:rgba(239,108,0,${f.toFixed(3)})">${escapeHtml(rb.rules[d][v])} ${f.toFixed(2)}</td>`;
    });
    html += "</tr>";
  });
  $("fire-table").innerHTML = html;
  // Shade the editor's Table I cells too when it shows the system serving this axis.
  const editing = (state.system === "shared" && a.system === "shared") || state.system === a.system;
  $("rule-table").querySelectorAll("td[data-d]").forEach((td) => {
    const i = dN.indexOf(td.dataset.d), j = vN.indexOf(td.dataset.v);
    const f = editing && i >= 0 && j >= 0 ? a.firing[i][j] : 0;
    td.style.background = f > 0.001 ? `rgba(239,108,0,${f.toFixed(3)})` : "";
    td.dataset.firing = String(f);
  });
  drawAggregated(ex.systems[a.system].universe_m, a, rb, sN);
}

function drawAggregated(u, a, rb, sN) {
  const canvas = $("agg");
  const W = canvas.width, H = canvas.height, top = 12, bottom = 14;
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, W, H);
  const lo = u[0], hi = u[u.length - 1];
  const px = (x) => 2 + (W - 4) * (x - lo) / (hi - lo || 1);
  const py = (y) => H - bottom - (H - top - bottom) * y;
  sN.forEach((n, k) => {  // each output term, faint, cut at its height
    const t = rb.spread.terms[n];
    ctx.strokeStyle = TERM_COLOURS[k % TERM_COLOURS.length];
    ctx.globalAlpha = 0.35;
    ctx.beginPath();
    u.forEach((x, i) => { const y = gauss(x, t.mean, t.sigma); if (i === 0) ctx.moveTo(px(x), py(y)); else ctx.lineTo(px(x), py(y)); });
    ctx.stroke();
  });
  ctx.globalAlpha = 1;
  ctx.fillStyle = "rgba(239,108,0,0.55)";
  ctx.beginPath();
  ctx.moveTo(px(lo), py(0));
  u.forEach((x, i) => ctx.lineTo(px(x), py(a.aggregated[i])));
  ctx.lineTo(px(hi), py(0));
  ctx.closePath();
  ctx.fill();
  ctx.strokeStyle = "#000"; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(px(a.spread_m), py(0)); ctx.lineTo(px(a.spread_m), py(1)); ctx.stroke();
  ctx.lineWidth = 1;
  ctx.fillStyle = "#222"; ctx.font = "10px sans-serif";
  ctx.fillText(`centroid ${(1000 * a.spread_m).toFixed(2)} mm`, Math.min(px(a.spread_m) + 4, W - 110), 10);
  ctx.fillText(`${(1000 * lo).toFixed(0)} mm`, 2, H - 2);
  ctx.fillText(`${(1000 * hi).toFixed(0)} mm`, W - 44, H - 2);
  canvas.dataset.centroid = String(a.spread_m);
}

// Set while the page replaces its inputs: the browser commits a focused input that was
// typed in as it is removed (a change event), which is no edit of the operator's (after a
// refusal it would send the refused value again, and redraw once more).
let redrawing = 0;

function renderRules() {
  redrawing += 1;
  try {
    renderSystemSelect();
    renderTable();
    renderMFs();
    renderDiff();
    showHistory();
    drawSurface();
    renderViewer(true);
  } finally {
    redrawing -= 1;
  }
}

/** Re-read the server's rule base. Redrawn only when it differs from the one shown
 * (``redraw``: always, to put back the inputs of a refused edit): the stream announces
 * the page's own edits too, and redrawing then would replace an input being typed in. */
async function loadRules(redraw = false) {
  const edits = rulesEdits;
  let rules;
  try {
    rules = await api("GET", "/api/rules");
  } catch (e) { return; /* shown */ }
  if (edits !== rulesEdits) return;  // an edit went out meanwhile: its answer is newer
  if (!redraw && state.rules && JSON.stringify(rules) === JSON.stringify(state.rules)) return;
  state.rules = rules;
  renderRules();
}

function download(name, text, type) {
  const a = document.createElement("a");
  a.href = URL.createObjectURL(new Blob([text], { type }));
  a.download = name;
  a.click();
  setTimeout(() => URL.revokeObjectURL(a.href), 1000);
}

function initRuleFiles() {
  $("save-json").addEventListener("click", () =>
    download("rules.json", JSON.stringify(state.rules, null, 2) + "\n", "application/json"));
  $("save-fis").addEventListener("click", async () => {
    const r = await fetch("/api/rules/fis");
    download("rules.fis", await r.text(), "text/plain");
  });
  $("reset-rules").addEventListener("click", async () => {
    const before = state.rules;
    try {
      state.rules = await sendRules("POST", "/api/rules/reset");
      if (before) { history.undo.push(before); history.redo = []; }
      renderRules(); showMessage("Table I restored", true);
    } catch (e) { /* shown */ }
  });
  $("undo").addEventListener("click", () => undoRedo(history.undo, history.redo, "Undone"));
  $("redo").addEventListener("click", () => undoRedo(history.redo, history.undo, "Redone"));
  $("system-select").addEventListener("change", (ev) => { state.system = ev.target.value; renderRules(); });
  $("copy-override").addEventListener("click", () => {
    const doc = structuredClone(state.rules);
    doc.overrides = doc.overrides || {};
    doc.overrides[state.system] = sysOf(state.rules, "shared");
    putRules(doc);
  });
  $("remove-override").addEventListener("click", () => {
    const doc = structuredClone(state.rules);
    delete doc.overrides[state.system];
    if (!Object.keys(doc.overrides).length) delete doc.overrides;
    putRules(doc);
  });
  $("view-comp").addEventListener("change", () => renderViewer(true));
  $("view-axis").addEventListener("change", () => renderViewer(true));
  $("load-file").addEventListener("change", async (ev) => {
    const f = ev.target.files[0];
    ev.target.value = "";
    if (!f) return;
    const text = await f.text();
    const before = state.rules;
    try {
      if (f.name.toLowerCase().endsWith(".fis")) {
        state.rules = await sendRules("PUT", "/api/rules/fis", text, true);
      } else {
        let data;
        try { data = JSON.parse(text); } catch (e) { showMessage(`Refused (nothing changed): ${f.name}: not JSON (${e.message})`); return; }
        state.rules = await sendRules("PUT", "/api/rules", data);
      }
      if (before) { history.undo.push(before); history.redo = []; }
      renderRules();
      showMessage(`Loaded ${f.name}`, true);
    } catch (e) { /* shown */ }
  });
}

async function loadInfo() {
  try {
    const info = await api("GET", "/api/info");
    Object.assign(limits, info.limits || {});
    tableOne = await api("GET", "/api/rules/default");
    renderDiff();
  } catch (e) { /* shown */ }
}

// ------------------------------------------------------------------ state stream

function setLink(up) {
  state.connected = up;
  const el = $("link-state");
  el.textContent = up ? "connected" : "reconnecting…";
  el.className = up ? "up" : "down";
  if (!up) setStatus("offline", "");
}

function onSnapshot(s) {
  if (s.status === "offline") { setStatus("offline", s.reason); return; }
  // Before the loop runs (the first start compiles its kernels): what it is doing, nothing else.
  if (s.status === "starting") { setStatus("starting", s.starting); showBanner(s); return; }
  state.snapshot = s;
  setStatus(s.status, s.fault);
  updateTelemetry(s);
  showParams(s);
  showBanner(s);
  const names = s.components.map((c) => c.name).join(",");
  if (state.rules && names !== state.compNames) { state.compNames = names; renderSystemSelect(); }
  renderViewer();
  drawOperatingPoints();
  if (s.scene_version !== state.sceneVersion) { state.sceneVersion = s.scene_version; showScene(); }
  // Another operator (or a script) changed the rule base: show theirs.
  if (s.rules_version !== state.rulesVersion) {
    const first = state.rulesVersion < 0;
    state.rulesVersion = s.rules_version;
    if (!first || !state.rules) loadRules();
  }
}

function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${proto}//${location.host}/api/state/ws?hz=${STREAM_HZ}`);
  state.ws = ws;
  ws.onopen = () => {
    setLink(true);
    loadRules();             // the server may have restarted with other rules
  };
  ws.onmessage = (ev) => onSnapshot(JSON.parse(ev.data));
  ws.onclose = () => {
    setLink(false);
    setTimeout(connect, 1000);  // reconnect by itself when the server is back
  };
  ws.onerror = () => ws.close();
}

// ------------------------------------------------------------------ scene

async function loadScenes() {
  try {
    const list = await api("GET", "/api/scenes");
    $("scene-builtin").innerHTML = list.builtin.map((n) => `<option>${escapeHtml(n)}</option>`).join("");
  } catch (e) { /* shown */ }
  showScene();
}

async function showScene() {
  try {
    const sc = await api("GET", "/api/scene");
    state.scene = sc;
    const box = (sc.task && sc.task.workspace && sc.task.workspace.lo_m) ? "; arm guard box from the scene" : "";
    $("scene-info").textContent = `${sc.name}: ${sc.obstacles.length} obstacle(s)${box}`;
    $("scene-info").dataset.name = sc.name;
    if ([...$("scene-builtin").options].some((o) => o.value === sc.name)) $("scene-builtin").value = sc.name;
  } catch (e) { /* shown */ }
}

function initScene() {
  $("scene-use").addEventListener("click", async () => {
    const name = $("scene-builtin").value;
    try { await api("PUT", `/api/scene/builtin/${encodeURIComponent(name)}`); showMessage(`Scene ${name} in use`, true); }
    catch (e) { /* shown */ }
    showScene();
  });
  $("scene-file").addEventListener("change", async (ev) => {
    const f = ev.target.files[0];
    ev.target.value = "";
    if (!f) return;
    let data;
    try { data = JSON.parse(await f.text()); } catch (e) { showMessage(`Refused (nothing changed): ${f.name}: not JSON (${e.message})`); return; }
    try { await api("PUT", "/api/scene", data); showMessage(`Scene from ${f.name} in use`, true); } catch (e) { /* shown */ }
    showScene();
  });
  $("scene-save").addEventListener("click", async () => {
    const sc = await api("GET", "/api/scene");
    download(`${sc.name || "scene"}.json`, JSON.stringify(sc, null, 2) + "\n", "application/json");
  });
}

// ------------------------------------------------------------------ stop, reset, fault banner

/** Why the loop is not running and what brings it back, in words, over the whole page. */
function showBanner(s) {
  const el = $("banner");
  if (s.status === "running") { el.hidden = true; el.className = ""; return; }
  const log = s.fault_log || [];
  const last = log.length ? log[log.length - 1].reason : "";
  let text;
  if (s.status === "starting") {
    const st = s.startup || {};
    const done = st.compiled ? `, ${st.compiled} kernel(s) compiled so far` : "";
    text = `STARTING: ${s.starting} (${Math.round(st.elapsed_s || 0)} s${done}).\n`
      + "The first start after an install compiles the loop's kernels once; later starts load them in seconds. "
      + "No force is sent until the loop runs; then this page fills in.\n"
      + (s.estop_pending ? "Emergency stop taken: the loop starts stopped." : "The emergency stop is taken meanwhile: the loop would start stopped.");
  } else if (s.status === "faulted") {
    text = `FAULTED: ${s.fault || last || "unknown reason"}. Forces are zero and the arm is braked.\n`
      + "Reset (button, or POST /api/reset) resumes once the cause is gone; while it is still present the reset is refused and says why.";
    if (state.refused) text += `\nLast reset refused: ${state.refused}`;
  } else {
    text = `STOPPED: ${last || "emergency stop"}. Forces are zero and the arm is braked. Reset resumes from the measured arm pose.`;
  }
  el.className = s.status;
  el.dataset.status = s.status;
  if (el.textContent !== text) el.textContent = text;
  el.hidden = false;
}

async function estop() {
  try { setStatus((await api("POST", "/api/estop")).status); } catch (e) { /* shown */ }
}

/** The space bar stops, wherever the focus is on this page (the 3D view's frame too). */
function onKey(ev) {
  if (ev.code !== "Space" && ev.key !== " ") return;
  ev.preventDefault();
  ev.stopPropagation();
  if (!ev.repeat) estop();
}

function initControl() {
  $("estop").addEventListener("click", estop);
  $("reset").addEventListener("click", async () => {
    try {
      const out = await api("POST", "/api/reset");
      state.refused = out.refused || "";
      setStatus(out.status, out.fault);
      if (out.refused) showMessage(`Reset refused: ${out.refused}`);
    } catch (e) { /* shown */ }
  });
  // A focused button would also "click" on the space's key-up: that is swallowed too.
  const swallow = (ev) => { if (ev.code === "Space" || ev.key === " ") ev.preventDefault(); };
  window.addEventListener("keydown", onKey, true);
  window.addEventListener("keyup", swallow, true);
  const frame = $("viser");
  const hook = () => {
    try {
      frame.contentWindow.addEventListener("keydown", onKey, true);
      frame.contentWindow.addEventListener("keyup", swallow, true);
    } catch (e) { /* not same-origin */ }
  };
  frame.addEventListener("load", hook);
  hook();
}

window.addEventListener("load", () => {
  initPlots();
  initMethod();
  initRuleFiles();
  initControl();
  initScene();
  loadInfo();
  loadScenes();
  connect();
});
