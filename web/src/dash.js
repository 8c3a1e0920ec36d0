// gaslift-twin dashboard: one EventSource on /events. The server sends a `snapshot` of its
// whole window first (also after a reconnect or when this page lagged), then updates:
// `meas`, `pred`, `cognitive`, `decision` (the optimiser's, every decision period), `marker`,
// `posterior` and a `status` each second. The page keeps rows keyed by the server's time axis
// `x` [s of plant time] (decisions in their own list on the same axis) and redraws at most 4
// times a second. Field names are those of src/dash/window.rs and crates/bus/src/msg.rs.
"use strict";

const WELLS = [1, 2, 3];
// The twin's targets: what the rig measures (the sensor-only twin predicts these), each
// plotted against its band.
const WELL_VARS = [
  ["q_l_lpm", "Q_l [L/min]"],
  ["p_rh_bar", "P_rh [bar a]"],
];
const MARKER_COLORS = {
  drift: "#e65100", source: "#6a1b9a", retrain: "#1565c0", swap: "#2e7d32",
  rejected: "#c62828", restart: "#455a64", gap: "#9e9e9e", sensor: "#f9a825",
};
const STALE_MS = 3000;
const WELL_COLORS = ["#1565c0", "#2e7d32", "#ef6c00"];
// The optimiser's objective (src/allocation.rs, default weights): sum of w_i Q_l,i.
const OBJECTIVE_LABEL = "objective [20 Q_l1 + 10 Q_l2 + 30 Q_l3, L/min]";

const st = {
  windowS: 900,
  rows: new Map(), // x -> {x, meas, pred: {name: target}, cog}
  xs: [], // sorted keys of rows
  markers: [],
  decisions: [], // `decision` updates sorted by x
  posterior: null,
  status: null,
  statusAt: 0,
  source: null, // last identified source {variable, estimate, x}
  nodeState: null,
  trackers: [],
  sseOpen: false,
  snapshots: 0,
  updates: 0,
  counts: { meas: 0, pred: 0, cognitive: 0, decision: 0 },
  dirty: true,
};
const charts = [];

// The test (tests/browser) and curious operators read this.
window.__dash = {
  get connected() { return connState() === "live"; },
  get state() { return connState(); },
  get snapshots() { return st.snapshots; },
  get counts() { return { ...st.counts }; },
  get markers() { return st.markers.map((m) => ({ ...m })); },
  get posterior() { return st.posterior; },
  // Decisions held (on the charts) and the latest one, as received.
  get decisions() { return st.decisions.length; },
  get decision() { return st.decisions.length ? { ...st.decisions[st.decisions.length - 1] } : null; },
  get rows() { return st.xs.length; },
  get span() { return st.xs.length ? [st.xs[0], st.xs[st.xs.length - 1]] : null; },
  // Points drawn per chart (non-null values of the first series after x).
  get drawn() { return charts.map((c) => ({ id: c.id, points: c.points })); },
  // What a chart plots at x: each series' label and value (uPlot's own data arrays).
  plottedAt(id, x) {
    const c = charts.find((c) => c.id === id);
    if (!c) return null;
    const i = c.u.data[0].indexOf(x);
    if (i < 0) return null;
    return Object.fromEntries(c.series.map((s, k) => [s.label, c.u.data[k + 1][i]]));
  },
  // The tick labels each chart's axes show now (uPlot's formatted values).
  get axisLabels() { return charts.map((c) => ({ id: c.id, axes: c.u.axes.map((a) => (a._values || []).map(String)) })); },
};

const $ = (id) => document.getElementById(id);
const fmt = (v, d = 4) => (v == null || !Number.isFinite(v) ? "–" : Number(v).toPrecision(d));
// Plant time [s]: whole seconds as they are ("41 s", not "41.0000 s"), else one decimal more
// than needed to tell 0.1-s samples apart.
const fmtT = (v) => (v == null || !Number.isFinite(v) ? "–" : Number.isInteger(v) ? String(v) : Number(v).toFixed(2));
// Axis ticks: as many decimals as the tick spacing needs, and more until no two ticks read
// the same (a narrow band around 0.000349 or 1.01 must not print one value four times).
function ticks(vals) {
  const fin = vals.filter((v) => v != null && Number.isFinite(v));
  if (fin.length < 2) return vals.map((v) => fmt(v, 3));
  const step = Math.min(...fin.slice(1).map((v, i) => Math.abs(v - fin[i])).filter((d) => d > 0));
  let dec = Number.isFinite(step) ? Math.max(0, Math.ceil(-Math.log10(step))) : 0;
  for (; dec < 12; dec++) {
    const txt = fin.map((v) => v.toFixed(dec));
    if (new Set(txt).size === txt.length) break;
  }
  return vals.map((v) => (v == null || !Number.isFinite(v) ? "" : v.toFixed(dec)));
}

function row(x) {
  let r = st.rows.get(x);
  if (!r) {
    r = { x, meas: null, pred: null, cog: null };
    st.rows.set(x, r);
    const n = st.xs.length;
    if (n === 0 || x > st.xs[n - 1]) st.xs.push(x);
    else {
      // A late message (an older run's prediction): insert in order.
      let lo = 0, hi = n;
      while (lo < hi) { const mid = (lo + hi) >> 1; if (st.xs[mid] < x) lo = mid + 1; else hi = mid; }
      st.xs.splice(lo, 0, x);
    }
  }
  return r;
}

function trim() {
  const n = st.xs.length;
  if (n === 0) return;
  const from = st.xs[n - 1] - st.windowS;
  let cut = 0;
  while (cut < n && st.xs[cut] < from) { st.rows.delete(st.xs[cut]); cut++; }
  if (cut) st.xs.splice(0, cut);
  st.markers = st.markers.filter((m) => m.x >= from);
  st.decisions = st.decisions.filter((d) => d.x >= from);
}

function addDecision(u) {
  const ds = st.decisions;
  let i = ds.length;
  while (i > 0 && ds[i - 1].x > u.x) i--; // a late one (rare): keep them in order
  ds.splice(i, 0, u);
}

function apply(u) {
  st.updates++;
  switch (u.type) {
    case "meas": row(u.x).meas = u; st.counts.meas++; break;
    case "pred": {
      const t = {};
      for (const p of u.targets) t[p.name] = p;
      const r = row(u.x);
      r.pred = t;
      r.version = u.posterior_version;
      st.counts.pred++;
      break;
    }
    case "cognitive":
      row(u.x).cog = u;
      st.counts.cognitive++;
      st.nodeState = u.state;
      st.trackers = u.trackers;
      for (const e of u.events) {
        if (e.kind === "source_identified") st.source = { ...e, x: u.x };
      }
      break;
    case "decision": addDecision(u); st.counts.decision++; break;
    case "marker": st.markers.push(u); break;
    case "posterior": st.posterior = u; break;
    case "status": st.status = u; st.statusAt = Date.now(); break;
    case "snapshot":
      st.rows.clear(); st.xs = []; st.markers = []; st.decisions = [];
      st.counts = { meas: 0, pred: 0, cognitive: 0, decision: 0 };
      st.windowS = u.window_s;
      st.posterior = u.posterior;
      for (const it of u.items) apply(it);
      apply(u.status);
      st.snapshots++;
      break;
    case "error": console.error("dash server:", u.reason); break;
    default: break;
  }
  st.dirty = true;
}

function connState() {
  if (!st.sseOpen) return "down";
  const s = st.status;
  if (!s || Date.now() - st.statusAt > STALE_MS) return "stale";
  if (s.bus_waiting) return "waiting";
  if (s.age_ms.meas == null || s.age_ms.meas > STALE_MS) return "stale";
  return "live";
}

// ---- charts --------------------------------------------------------------------------------

function drawMarkers(u) {
  const { ctx } = u;
  const { top, height, left, width } = u.bbox;
  ctx.save();
  ctx.lineWidth = 2 * devicePixelRatio;
  ctx.font = `${10 * devicePixelRatio}px sans-serif`;
  for (const m of st.markers) {
    const px = u.valToPos(m.x, "x", true);
    if (!(px >= left && px <= left + width)) continue;
    ctx.strokeStyle = MARKER_COLORS[m.kind] || "#000";
    ctx.setLineDash(m.kind === "gap" ? [4, 4] : []);
    ctx.beginPath(); ctx.moveTo(px, top); ctx.lineTo(px, top + height); ctx.stroke();
    if (m.kind === "swap") {
      ctx.fillStyle = ctx.strokeStyle;
      ctx.fillText(m.label.replace(" swapped in", ""), px + 3, top + 11 * devicePixelRatio);
    }
  }
  ctx.restore();
}

function chartWidth(perRow) {
  return Math.max(240, Math.floor((document.body.clientWidth - 24 - 6 * (perRow - 1)) / perRow) - 2);
}

// The x range of the decision charts: the whole window (rows and decisions), so that they
// line up with the other charts although decisions are sparse.
function windowRange() {
  let lo = Infinity, hi = -Infinity;
  if (st.xs.length) { lo = st.xs[0]; hi = st.xs[st.xs.length - 1]; }
  if (st.decisions.length) {
    lo = Math.min(lo, st.decisions[0].x);
    hi = Math.max(hi, st.decisions[st.decisions.length - 1].x);
  }
  if (!Number.isFinite(lo)) return [0, 1];
  return hi > lo ? [lo, hi] : [lo - 1, hi + 1];
}

// `series`: [{label, stroke, get(row) -> value|null, dash?, stepped?, points?}], `bands`:
// [[upperIdx, lowerIdx]]. `extra`: {source: "rows" (default) | "decisions", height, ylabel,
// width() -> px}.
function makeChart(parent, id, title, series, bands = [], perRow = 4, extra = {}) {
  const el = document.createElement("div");
  el.className = "chart";
  el.id = `chart-${id}`;
  el.innerHTML = `<div class="title">${title}</div>`;
  parent.appendChild(el);
  const width = extra.width ?? (() => chartWidth(perRow));
  const height = extra.height ?? 170;
  const yaxis = { size: 72, values: (u, vals) => ticks(vals) };
  if (extra.ylabel) Object.assign(yaxis, { label: extra.ylabel, labelSize: 16 });
  const opts = {
    width: width(),
    height,
    scales: { x: extra.source === "decisions" ? { time: false, range: windowRange } : { time: false } },
    axes: [{ label: "plant time [s]", size: 30, labelSize: 14 }, yaxis],
    series: [{ label: "x" }, ...series.map((s) => ({
      label: s.label, stroke: s.stroke, width: s.width ?? 1.5, dash: s.dash,
      points: s.points ? { show: true, size: 5, fill: s.stroke } : { show: false },
      spanGaps: false,
      ...(s.stepped ? { paths: uPlot.paths.stepped({ align: 1 }) } : {}),
    }))],
    bands: bands.map(([a, b]) => ({ series: [a, b], fill: "rgba(33,150,243,0.18)" })),
    legend: { show: true, live: false },
    cursor: { show: false },
    hooks: { draw: [drawMarkers] },
  };
  const u = new uPlot(opts, [[], ...series.map(() => [])], el);
  const c = { id, u, series, points: 0, width, height, source: extra.source ?? "rows" };
  charts.push(c);
  return c;
}

function buildCharts() {
  const root = $("charts");
  for (const i of WELLS) {
    const h = document.createElement("h3");
    h.textContent = `Well ${i}`;
    root.appendChild(h);
    const sec = document.createElement("div");
    sec.className = "well";
    root.appendChild(sec);
    for (const [v, title] of WELL_VARS) {
      const name = `well${i}.${v}`;
      const w = (r) => r.meas?.wells.find((x) => x.well === i);
      const t = (r) => r.pred?.[name];
      makeChart(sec, `well${i}-${v}`, title, [
        { label: "measured", stroke: "#111", get: (r) => w(r)?.[v] ?? null },
        { label: "upper", stroke: "rgba(33,150,243,0.6)", width: 1, get: (r) => t(r)?.upper ?? null },
        { label: "lower", stroke: "rgba(33,150,243,0.6)", width: 1, get: (r) => t(r)?.lower ?? null },
        { label: "mean", stroke: "#1565c0", get: (r) => t(r)?.mean ?? null },
        { label: "frozen", stroke: "#ef6c00", dash: [5, 3], get: (r) => t(r)?.frozen_mean ?? null },
      ], [[2, 3]]);
    }
  }
  let h = document.createElement("h3");
  h.textContent = "Cognitive tracker: Z (samples outside the band in the horizon) vs threshold";
  root.appendChild(h);
  let sec = document.createElement("div");
  sec.className = "well";
  sec.style.gridTemplateColumns = "repeat(3, 1fr)";
  root.appendChild(sec);
  for (const i of WELLS) {
    const tr = (r, v) => r.cog?.trackers.find((x) => x.name === `well${i}.${v}`);
    makeChart(sec, `tracker${i}`, `Well ${i}: Z`, [
      { label: "Z Q_l", stroke: "#1565c0", get: (r) => tr(r, "q_l_lpm")?.outside ?? null },
      { label: "Z P_rh", stroke: "#6a1b9a", get: (r) => tr(r, "p_rh_bar")?.outside ?? null },
      { label: "threshold", stroke: "#c62828", dash: [6, 3], get: (r) => tr(r, "q_l_lpm")?.threshold ?? tr(r, "p_rh_bar")?.threshold ?? null },
    ], [], 3);
  }
  h = document.createElement("h3");
  h.textContent = "Plant inputs and disturbances";
  root.appendChild(h);
  sec = document.createElement("div");
  sec.className = "well";
  sec.style.gridTemplateColumns = "repeat(3, 1fr)";
  root.appendChild(sec);
  const colors = WELL_COLORS;
  makeChart(sec, "inputs-qg", "Q_g [sL/min]", WELLS.map((i) => ({
    label: `well ${i}`, stroke: colors[i - 1],
    get: (r) => r.meas?.wells.find((x) => x.well === i)?.q_g_slpm ?? null,
  })), [], 3);
  makeChart(sec, "inputs-ppump", "P_pump [bar a]", [
    { label: "P_pump", stroke: "#111", get: (r) => r.meas?.p_pump_bar ?? null },
  ], [], 3);
  // The virtual plant's ground truth (meas.truth): shown for the operator of a simulation,
  // never seen by the twin; empty for a real rig or `plant --sensors-only`.
  makeChart(sec, "inputs-vo", "v_o [1] (ground truth, virtual plant only)", WELLS.map((i) => ({
    label: `well ${i}`, stroke: colors[i - 1],
    get: (r) => r.meas?.truth?.wells.find((x) => x.well === i)?.v_o ?? null,
  })), [], 3);
  buildDecisionCharts();
}

// The decision charts sit in the Decisions section, right of its text panel (3/4 of the page
// width, two charts side by side); their points are the decisions, not the rows.
function buildDecisionCharts() {
  const sec = $("decision-charts");
  const width = () => Math.max(240, Math.floor(((document.body.clientWidth - 24) * 3 / 4 - 6 * 2) / 2) - 2);
  const extra = (ylabel) => ({ source: "decisions", height: 320, ylabel, width });
  makeChart(sec, "decision-qg", "Setpoints of the decisions (in force from each decision on)", WELLS.map((i) => ({
    label: `well ${i}`, stroke: WELL_COLORS[i - 1], stepped: true, points: true,
    get: (d) => d.q_g_slpm?.[i - 1] ?? null,
  })), [], 2, extra("Q_g [sL/min]"));
  makeChart(sec, "decision-objective", "Expected objective at the setpoints (members' band) vs measured", [
    { label: "expected mean", stroke: "#1565c0", points: true, get: (d) => d.expected?.mean ?? null },
    { label: "upper", stroke: "rgba(33,150,243,0.6)", width: 1, get: (d) => d.expected?.upper ?? null },
    { label: "lower", stroke: "rgba(33,150,243,0.6)", width: 1, get: (d) => d.expected?.lower ?? null },
    { label: "risk-adjusted", stroke: "#6a1b9a", dash: [5, 3], get: (d) => d.expected?.risk_adjusted ?? null },
    { label: "measured", stroke: "#111", points: true, get: (d) => d.measured_objective ?? null },
  ], [[2, 3]], 2, extra(OBJECTIVE_LABEL));
}

function redrawCharts() {
  const rows = st.xs.map((x) => st.rows.get(x));
  const xs = st.xs.slice();
  const decs = st.decisions;
  const dxs = decs.map((d) => d.x);
  for (const c of charts) {
    const byDecision = c.source === "decisions";
    const data = [byDecision ? dxs : xs];
    let points = 0;
    c.series.forEach((s, k) => {
      const col = (byDecision ? decs : rows).map((r) => s.get(r));
      if (k === 0) points = col.reduce((n, v) => n + (v == null ? 0 : 1), 0);
      data.push(col);
    });
    c.points = points;
    c.u.setData(data);
  }
}

// ---- panels --------------------------------------------------------------------------------

function text(id, v) { const e = $(id); if (e.textContent !== String(v)) e.textContent = v; }

function redrawPanels() {
  const state = connState();
  const conn = $("conn");
  conn.className = `conn ${state}`;
  conn.dataset.state = state;
  const s = st.status;
  const age = s?.age_ms?.meas;
  text("conn-text", state === "live" ? "live"
    : state === "down" ? "dashboard unreachable (reconnecting)"
      : state === "waiting" ? s.bus_waiting
      : age == null ? "no plant data yet" : `no plant data for ${(age / 1000).toFixed(1)} s`);
  if (s) {
    text("plant-time", fmtT(s.max_x));
    text("n-messages", s.messages);
    let dropped = 0, malformed = 0;
    const body = $("counters").tBodies[0];
    const rowsHtml = s.counters.map((c) => {
      const d = c.malformed + c.schema_mismatch + c.missing_field + c.non_finite + c.invalid;
      dropped += d; malformed += c.malformed;
      return `<tr><td>${c.key.split("/").slice(2).join("/")}</td><td>${c.received}</td><td>${c.decoded}</td><td>${c.malformed}</td><td>${d}</td></tr>`;
    }).join("");
    if (body.innerHTML !== rowsHtml) body.innerHTML = rowsHtml;
    const bb = $("band-score").tBodies[0];
    const bandHtml = (s.band || []).map((b) => `<tr><td>${b.target}</td><td>${fmt(100 * b.coverage, 3)} %</td><td>${fmt(b.mean_width, 3)}</td><td>${fmt(b.interval_score, 3)}</td></tr>`).join("");
    if (bb.innerHTML !== bandHtml) bb.innerHTML = bandHtml;
    text("n-dropped", dropped);
    text("n-malformed", malformed);
    const p = s.plant;
    text("plant-run", p ? p.run_id.slice(0, 12) : "–");
    text("plant-scenario", s.plant_scenario ?? "–");
    text("plant-seq", p ? p.seq : "–");
    text("plant-rate", p?.event?.kind === "heartbeat" ? `${fmt(p.event.sim_rate, 3)} s/s` : "–");
    const pb = $("pending").tBodies[0];
    const esc = (v) => String(v).replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);
    const pendingHtml = (s.pending_moves || []).map((m) => `<tr><td>${esc(m.id)}</td><td>${esc(m.setpoint)}</td><td>${fmt(m.value, 4)}</td><td>${fmt(m.expires_in_s, 3)} s</td><td><button data-id="${esc(m.id)}" data-approve="true">approve</button> <button data-id="${esc(m.id)}" data-approve="false">refuse</button></td></tr>`).join("");
    if (pb.innerHTML !== pendingHtml) pb.innerHTML = pendingHtml;
    const lc = s.last_cmd;
    text("plant-cmd", !lc ? "–" : lc.kind === "cmd_accepted" ? `accepted (${lc.id})` : `rejected (${lc.id}): ${lc.reason}`);
    const t = s.twin;
    text("twin-lat", t ? `${fmt(t.step_latency.p50_us, 3)} / ${fmt(t.step_latency.p99_us, 3)} µs` : "–");
    text("twin-gaps", t ? t.gaps : "–");
    text("twin-pushes", t ? `${t.pushes_accepted} / ${t.pushes_rejected}` : "–");
  }
  const po = st.posterior;
  text("post-version", po ? po.version : "–");
  text("post-k", po ? po.k : "–");
  text("post-dtype", po?.dtype || "–");
  text("post-since", po ? `x = ${fmtT(po.since_x)} s (${new Date(po.since_unix_ms).toISOString().slice(11, 19)} UTC)` : "–");
  text("post-sig", po?.signature || "–");
  text("post-prov", po ? JSON.stringify(po.provenance, null, 1) : "–");
  text("node-state", st.nodeState ?? "–");
  text("node-source", st.source ? `${st.source.variable} = ${fmt(st.source.estimate, 4)} (well ${st.source.well}, x = ${fmtT(st.source.x)} s)` : "none");
  const tb = $("trackers").tBodies[0];
  const th = st.trackers.map((t) => `<tr class="${t.fired ? "fired" : ""}"><td>${t.name}</td><td>${t.outside}</td><td>${t.threshold}</td><td>${t.horizon}</td><td>${t.fired ? "FIRED" : ""}</td></tr>`).join("");
  if (tb.innerHTML !== th) tb.innerHTML = th;
  redrawDecision();
  const ml = st.markers.slice(-50).reverse().map((m) => `<li data-kind="${m.kind}">x = ${fmtT(m.x)} s: ${m.label}</li>`).join("");
  const mk = $("markers");
  if (mk.innerHTML !== ml) mk.innerHTML = ml;
}

const band = (b) => (b ? `${fmt(b.mean, 4)} ± ${fmt(b.std, 2)} [${fmt(b.lower, 4)}, ${fmt(b.upper, 4)}], risk-adjusted ${fmt(b.risk_adjusted, 4)}` : "–");
const qgs = (q) => (q ? q.map((v, i) => `${i + 1}: ${fmt(v, 3)}`).join(", ") + " sL/min" : "–");

// The latest decision as text.
function redrawDecision() {
  const d = st.decisions.length ? st.decisions[st.decisions.length - 1] : null;
  text("dec-count", st.decisions.length);
  const act = $("dec-action");
  if (act.dataset.action !== (d?.action ?? "")) act.dataset.action = d?.action ?? "";
  text("dec-action", d ? d.action : "–");
  text("dec-reason", d ? d.reason : "–");
  text("dec-constraints", !d ? "–" : d.active_constraints.length ? d.active_constraints.join(", ") : "none");
  const sent = $("dec-sent");
  if (sent.dataset.sent !== String(d?.sent ?? "")) sent.dataset.sent = String(d?.sent ?? "");
  text("dec-sent", !d ? "–" : d.sent ? "sent on plant/cmd" : "advisory (not sent)");
  text("dec-qg", d ? qgs(d.q_g_slpm) : "–");
  text("dec-opt", d ? qgs(d.optimum_q_g_slpm) + (d.optimum_expected ? `, expected ${band(d.optimum_expected)}` : "") : "–");
  text("dec-expected", d ? band(d.expected) : "–");
  text("dec-measured", d ? fmt(d.measured_objective, 4) : "–");
  text("dec-solve", d ? `${fmt(d.solve_ms, 3)} ms / ${fmt(d.curves_ms, 3)} ms` : "–");
  const refd = d?.referenced_wells ?? [];
  text("dec-ref", !d ? "–" : refd.length ? `wells ${refd.join(", ")} (the trainer's plant model at the retraining's state)` : "none (the members' own)");
  text("dec-post", d ? `v${d.posterior_version} / ${d.members}` : "–");
  text("dec-node", d ? d.node_state : "–");
  const age = st.status?.age_ms?.decision;
  text("dec-at", d ? `x = ${fmtT(d.x)} s (t = ${fmtT(d.t_s)} s, seq ${d.seq})${age == null ? "" : `, ${(age / 1000).toFixed(1)} s ago`}` : "–");
}

function tick() {
  if (st.dirty) {
    trim();
    redrawCharts();
    st.dirty = false;
  }
  redrawPanels();
}

// ---- stream and controls -------------------------------------------------------------------

function connect() {
  const es = new EventSource("events");
  es.onopen = () => { st.sseOpen = true; };
  es.onerror = () => { st.sseOpen = false; }; // EventSource reconnects by itself
  es.onmessage = (ev) => {
    try { apply(JSON.parse(ev.data)); } catch (e) { console.error("bad update", e); }
  };
}

async function setupControls() {
  const cfg = await (await fetch("api/config")).json();
  text("site", `· site ${cfg.site}`);
  if (!cfg.controls_enabled) return;
  $("controls").hidden = false;
  $("cmd-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const kind = $("cmd-kind").value;
    const well = Number($("cmd-well").value);
    const value = Number($("cmd-value").value);
    const action = kind === "gas_lift" ? { kind, well, q_g_slpm: value }
      : kind === "pump_pressure" ? { kind, p_pump_bar: value }
        : kind === "valve" ? { kind, well, v_o: value } : { kind };
    const cmd = { schema_version: 1, id: `dash-${Date.now()}`, action };
    const r = await fetch("api/cmd", { method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify(cmd) });
    const body = await r.json();
    text("cmd-result", r.ok ? `sent ${body.sent}; the plant answers on plant/status` : `refused: ${body.error}`);
  });
  $("pending").tBodies[0].addEventListener("click", async (ev) => {
    const btn = ev.target.closest("button[data-id]");
    if (!btn) return;
    const answer = { schema_version: 1, id: btn.dataset.id, approve: btn.dataset.approve === "true", by: "dashboard" };
    const r = await fetch("api/approval", { method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify(answer) });
    const body = await r.json();
    text("approval-result", r.ok ? `${answer.approve ? "approved" : "refused"} ${body.sent}; the source answers on plant/status` : `refused: ${body.error}`);
  });
}

buildCharts();
connect();
setupControls().catch((e) => console.error("api/config", e));
setInterval(tick, 250);
window.addEventListener("resize", () => {
  for (const c of charts) c.u.setSize({ width: c.width(), height: c.height });
});
