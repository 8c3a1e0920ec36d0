// Copies the pinned chart library (uPlot, from web/node_modules after `npm ci`) into web/dist,
// which is checked in and embedded in the `dash` binary next to the page's own sources in
// web/src (src/dash/assets.rs), so that building the Rust workspace never needs npm.
// `node build.mjs --check` writes nothing and fails when web/dist is not what the pinned
// packages and web/src give (CI runs it after `npm ci`).
import { readFileSync, writeFileSync, existsSync, mkdirSync } from "node:fs";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const here = dirname(fileURLToPath(import.meta.url));
const check = process.argv.includes("--check");
const uplot = join(here, "node_modules", "uplot", "dist");
if (!existsSync(uplot)) {
  console.error(`${uplot} is missing: run \`npm ci\` in ${here} first`);
  process.exit(1);
}
const files = [
  [join(uplot, "uPlot.iife.min.js"), "uPlot.iife.min.js"],
  [join(uplot, "uPlot.min.css"), "uPlot.min.css"],
];
const out = join(here, "dist");
mkdirSync(out, { recursive: true });
let stale = 0;
for (const [src, name] of files) {
  const data = readFileSync(src);
  const dst = join(out, name);
  if (check) {
    if (!existsSync(dst) || !readFileSync(dst).equals(data)) {
      console.error(`web/dist/${name} differs from ${src}: run \`npm run build\` in web/`);
      stale += 1;
    }
  } else {
    writeFileSync(dst, data);
  }
}
if (stale > 0) process.exit(1);
console.log(check ? `web/dist is up to date (${files.length} files)` : `wrote ${files.length} files to web/dist`);
