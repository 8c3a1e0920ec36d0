// Drives the dashboard page in Debian's headless chromium through playwright-core, one step
// per line read on stdin, so that the Rust test (tests/dash_browser.rs) can restart the
// plant and push posteriors between steps. Each step answers one line on stdout:
// `OK <step> <json>` or `FAIL <step> <reason>`; the process exits non-zero after a FAIL.
//
// Steps:
//   open URL               launch, open the page, wait until it is live and charts have data
//   marker KIND [TEXT]     wait for a marker of KIND (label containing TEXT) on the time axis
//                          and in the event list
//   decisions N TEXT       wait for the Decisions panel to hold at least N decisions, the
//                          latest reason containing TEXT and both decision charts N points
//   state STATE            wait for the connection indicator to show STATE (live|stale|down)
//   remember               note the window now held by the page
//   window_kept            check that the page's window still starts where it did at
//                          `remember` and holds at least as many rows
//   reload                 reload the page, wait until live, then `window_kept`
//   cmd_forbidden          POST /api/cmd from the page: expect 403 (read-only default)
//   markers                every marker the page holds (kind, label, x)
//   plotted ID X           what chart ID plots at x = X (each series' value), waiting until
//                          the page has that point
//   readable               what a user reads is readable: no axis repeats a tick label, plant
//                          times read "x = 41 s" (not "41.0000"), and the posterior's dtype and
//                          the plant's scenario are shown when the snapshot has them
//   screenshot PATH        full-page screenshot
//   quit
//
// playwright-core is resolved from web/node_modules (web/package.json pins it); the browser
// is /usr/bin/chromium (or $CHROMIUM), never a downloaded one.
import { createRequire } from "node:module";
import { mkdtempSync, rmSync, mkdirSync } from "node:fs";
import { tmpdir } from "node:os";
import { dirname, join } from "node:path";
import { createInterface } from "node:readline";

const require = createRequire(new URL("../../web/package.json", import.meta.url));
const { chromium } = require("playwright-core");

const TIMEOUT_MS = Number(process.env.DASH_STEP_TIMEOUT_MS || 30000);
const profile = mkdtempSync(join(tmpdir(), "dash-chromium-"));
let browser = null;
let page = null;
let remembered = null;
const consoleErrors = [];

async function waitFor(what, fn, timeout = TIMEOUT_MS) {
  const t0 = Date.now();
  let last;
  while (Date.now() - t0 < timeout) {
    last = await page.evaluate(fn).catch((e) => ({ error: String(e) }));
    if (last && last.ok) return last;
    await new Promise((r) => setTimeout(r, 200));
  }
  throw new Error(`timed out after ${timeout} ms waiting for ${what}; last: ${JSON.stringify(last)}`);
}

const liveWithData = () => {
  const d = window.__dash;
  if (!d) return { ok: false, why: "no __dash" };
  const drawn = Object.fromEntries(d.drawn.map((c) => [c.id, c.points]));
  const ok = d.state === "live" && d.counts.meas > 0 && d.counts.pred > 0
    && drawn["well1-q_l_lpm"] > 0 && drawn["well1-p_rh_bar"] > 0 && drawn["inputs-ppump"] > 0;
  return { ok, state: d.state, counts: d.counts, rows: d.rows, span: d.span, drawn, snapshots: d.snapshots, posterior: d.posterior };
};

async function open(url) {
  // A fresh profile (--user-data-dir) each run: playwright passes it for a persistent context.
  browser = await chromium.launchPersistentContext(profile, {
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    headless: true,
    viewport: { width: 1600, height: 1000 },
    args: [
      "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
      "--disable-background-networking", "--disable-component-update", "--disable-sync",
    ],
  });
  page = browser.pages()[0] ?? (await browser.newPage());
  page.on("console", (m) => { if (m.type() === "error") consoleErrors.push(m.text()); });
  page.on("pageerror", (e) => consoleErrors.push(String(e)));
  // Every request must go to the dashboard itself: no CDN, nothing from outside.
  const origin = new URL(url).origin;
  const foreign = [];
  page.on("request", (r) => { if (!r.url().startsWith(origin)) foreign.push(r.url()); });
  await page.goto(url);
  const r = await waitFor("the page to be live with data in its charts", liveWithData);
  if (foreign.length) throw new Error(`requests outside ${origin}: ${foreign.join(", ")}`);
  if (consoleErrors.length) throw new Error(`console errors: ${consoleErrors.join(" | ")}`);
  return r;
}

async function marker(kind, text = "") {
  return waitFor(`a ${kind} marker ${text}`, new Function(`
    const d = window.__dash;
    const m = d.markers.find((m) => m.kind === ${JSON.stringify(kind)} && m.label.includes(${JSON.stringify(text)}));
    const li = [...document.querySelectorAll('#markers li[data-kind=${JSON.stringify(kind)}]')]
      .some((e) => e.textContent.includes(${JSON.stringify(text)}));
    return { ok: !!m && li, marker: m || null, markers: d.markers.length, posterior: d.posterior };
  `));
}

async function decisions(n, text) {
  return waitFor(`${n} decisions, the latest "${text}"`, new Function(`
    const d = window.__dash;
    const drawn = Object.fromEntries(d.drawn.map((c) => [c.id, c.points]));
    const shown = (id) => document.getElementById(id).textContent;
    const panel = { action: shown("dec-action"), reason: shown("dec-reason"),
      constraints: shown("dec-constraints"), sent: shown("dec-sent"), solve: shown("dec-solve") };
    const ok = d.decisions >= ${n} && panel.reason.includes(${JSON.stringify(text)})
      && drawn["decision-qg"] >= ${n} && drawn["decision-objective"] >= ${n};
    return { ok, decisions: d.decisions, panel, qg: drawn["decision-qg"], objective: drawn["decision-objective"] };
  `));
}

async function state(s) {
  return waitFor(`the connection indicator to show ${s}`, new Function(`
    const el = document.getElementById("conn");
    return { ok: el.dataset.state === ${JSON.stringify(s)} && window.__dash.state === ${JSON.stringify(s)},
      shown: el.dataset.state, text: document.getElementById("conn-text").textContent };
  `));
}

async function remember() {
  remembered = await page.evaluate(() => ({ rows: window.__dash.rows, span: window.__dash.span }));
  return remembered;
}

async function windowKept() {
  const now = await page.evaluate(() => ({ rows: window.__dash.rows, span: window.__dash.span }));
  if (!remembered || !now.span) throw new Error(`nothing to compare: ${JSON.stringify({ remembered, now })}`);
  if (now.span[0] !== remembered.span[0] || now.rows < remembered.rows) {
    throw new Error(`window lost: was ${JSON.stringify(remembered)}, now ${JSON.stringify(now)}`);
  }
  return { before: remembered, now };
}

async function reload() {
  const before = await page.evaluate(() => window.__dash.snapshots);
  await page.reload();
  const r = await waitFor("the reloaded page to be live", liveWithData);
  if (r.snapshots < 1 || before < 1) throw new Error(`snapshots: before ${before}, after ${r.snapshots}`);
  return { live: r, kept: await windowKept() };
}

async function cmdForbidden() {
  const r = await page.evaluate(async () => {
    const res = await fetch("api/cmd", {
      method: "POST", headers: { "content-type": "application/json" },
      body: JSON.stringify({ schema_version: 1, id: "t", action: { kind: "clear_overrides" } }),
    });
    return { status: res.status, body: await res.json() };
  });
  if (r.status !== 403 || !String(r.body.error).includes("read-only")) throw new Error(JSON.stringify(r));
  return r;
}

async function readable() {
  return waitFor("a readable page", new Function(`
    const d = window.__dash;
    const problems = [];
    for (const c of d.axisLabels) {
      c.axes.forEach((labels, i) => {
        const shown = labels.filter((l) => l !== "");
        if (new Set(shown).size !== shown.length) problems.push(c.id + " axis " + i + " repeats a tick: " + shown.join(" | "));
      });
    }
    const text = document.body.innerText;
    const padded = text.match(/x = -?\\d+\\.0000/);
    if (padded) problems.push("padded time: " + padded[0]);
    const shown = (id) => document.getElementById(id).textContent;
    const po = d.posterior;
    if (po && po.dtype && shown("post-dtype") !== po.dtype) problems.push("dtype shows " + shown("post-dtype") + ", snapshot " + po.dtype);
    if (shown("plant-scenario") === "–") problems.push("scenario shows –");
    if (!po || !po.dtype) problems.push("no dtype in the posterior " + JSON.stringify(po));
    // Issue #28: the panel says who signed it (as the dashboard verified it, or, for a
    // dashboard without the run's key, as the twin reports it); issue #31: the band's interval
    // score beside its coverage, one row per target.
    if (!shown("post-sig").includes("signed by key")) problems.push("signature shows " + shown("post-sig"));
    const bandRows = document.getElementById("band-score").tBodies[0].rows;
    if (bandRows.length < 6) problems.push("band score rows: " + bandRows.length);
    return { ok: problems.length === 0, problems, dtype: shown("post-dtype"), scenario: shown("plant-scenario"), since: shown("post-since"), signature: shown("post-sig"), bandRows: bandRows.length };
  `));
}

async function markers() {
  return page.evaluate(() => ({ markers: window.__dash.markers }));
}

async function plotted(id, x) {
  return waitFor(`chart ${id} to plot x = ${x}`, new Function(`
    const v = window.__dash.plottedAt(${JSON.stringify(id)}, ${Number(x)});
    return { ok: v !== null, values: v };
  `));
}

async function screenshot(path) {
  mkdirSync(dirname(path), { recursive: true });
  await page.screenshot({ path, fullPage: true });
  return { path };
}

async function step(line) {
  const [cmd, ...rest] = line.trim().split(/\s+/);
  switch (cmd) {
    case "open": return open(rest[0]);
    case "marker": return marker(rest[0], rest.slice(1).join(" "));
    case "decisions": return decisions(Number(rest[0]), rest.slice(1).join(" "));
    case "state": return state(rest[0]);
    case "remember": return remember();
    case "window_kept": return windowKept();
    case "reload": return reload();
    case "cmd_forbidden": return cmdForbidden();
    case "readable": return readable();
    case "markers": return markers();
    case "plotted": return plotted(rest[0], rest[1]);
    case "screenshot": return screenshot(rest[0]);
    default: throw new Error(`unknown step ${JSON.stringify(line)}`);
  }
}

async function close() {
  if (browser) await browser.close().catch(() => {});
  rmSync(profile, { recursive: true, force: true });
}

const rl = createInterface({ input: process.stdin });
let failed = false;
for await (const line of rl) {
  if (!line.trim()) continue;
  const name = line.trim().split(/\s+/)[0];
  if (name === "quit") break;
  try {
    const r = await step(line);
    process.stdout.write(`OK ${name} ${JSON.stringify(r)}\n`);
  } catch (e) {
    process.stdout.write(`FAIL ${name} ${String(e.message || e).replace(/\n/g, " ")}\n`);
    failed = true;
    break;
  }
}
await close();
process.exit(failed ? 1 : 0);
