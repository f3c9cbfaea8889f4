// Opens the appliance's viewer in headless Chromium as a person would, and reports what the
// page shows. Used by tests/tests/viewer.rs and scripts/bench-viewer.sh.
//
//   node viewer.mjs --url http://127.0.0.1:8080/ --out DIR [--chunks N] [--until-closed]
//                   [--pages N] [--frozen] [--seconds S]
//
// Waits until the page shows at least N chunks (default 1), writes DIR/viewer-live.png (the
// page as seen) and DIR/viewer-live-canvas.png (the 3D view alone, the panels hidden), then
// with --until-closed waits for the appliance to stop and writes DIR/viewer-after*.png the same
// way. With --seconds it instead keeps the page open that long. --pages opens more pages in
// the same browser (they only watch); --frozen also opens one raw WebSocket that never reads.
// Prints one JSON object on stdout.
import puppeteer from 'puppeteer-core';
import WebSocket from 'ws';
import { mkdirSync } from 'node:fs';

const arg = (name, dflt) => {
  const i = process.argv.indexOf(`--${name}`);
  return i < 0 ? dflt : process.argv[i + 1];
};
const flag = (name) => process.argv.includes(`--${name}`);
const url = arg('url');
const out = arg('out', '.');
const want = Number(arg('chunks', '1'));
const pages = Number(arg('pages', '1'));
const seconds = Number(arg('seconds', '0'));
if (!url) {
  console.error('viewer.mjs: --url is required');
  process.exit(2);
}
mkdirSync(out, { recursive: true });

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
async function until(what, fn, timeoutMs) {
  const end = Date.now() + timeoutMs;
  for (;;) {
    const v = await fn();
    if (v) return v;
    if (Date.now() > end) throw new Error(`timed out after ${timeoutMs} ms waiting for ${what}`);
    await sleep(100);
  }
}

const browser = await puppeteer.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  args: [
    '--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist',
    '--window-size=1280,800', '--disable-dev-shm-usage', ...(process.env.CHROMIUM_FLAGS ? process.env.CHROMIUM_FLAGS.split(' ') : []),
  ],
  defaultViewport: { width: 1280, height: 800 },
});
const result = { url, errors: [] };
try {
  let frozen = null;
  if (flag('frozen')) {
    // A client that connects and then never reads: the appliance must drop it, not wait.
    frozen = new WebSocket(url.replace(/^http/, 'ws') + 'ws');
    frozen.on('open', () => frozen._socket.pause());
    frozen.on('error', () => {});
  }
  const page = await browser.newPage();
  page.on('pageerror', (e) => result.errors.push(String(e)));
  page.on('console', (m) => { if (m.type() === 'error') result.errors.push(m.text()); });
  const t0 = Date.now();
  await page.goto(url, { waitUntil: 'load' });
  const others = [];
  for (let i = 1; i < pages; i++) {
    const p = await browser.newPage();
    await p.goto(url, { waitUntil: 'load' });
    others.push(p);
  }
  await until(`${want} chunks on the page`, () => page.evaluate((n) => window.endoViewer && window.endoViewer.chunkCount() >= n, want), 120000);
  result.load_to_chunks_ms = Date.now() - t0;
  await sleep(700);
  const shoot = async (name) => {
    await page.screenshot({ path: `${out}/${name}.png` });
    await page.evaluate(() => document.querySelectorAll('.card').forEach((e) => { e.style.visibility = 'hidden'; }));
    await sleep(100);
    await page.screenshot({ path: `${out}/${name}-canvas.png` });
    await page.evaluate(() => document.querySelectorAll('.card').forEach((e) => { e.style.visibility = ''; }));
    return page.evaluate(() => ({
      chunks: window.endoViewer.chunkCount(), ids: window.endoViewer.chunkIds(), ...window.endoViewer.state(),
    }));
  };
  result.live = await shoot('viewer-live');
  if (seconds > 0) await sleep(seconds * 1000);
  if (flag('until-closed')) {
    await until('the appliance to stop', () => page.evaluate(() => !window.endoViewer.state().connected), 300000);
    await sleep(700);
    result.after = await shoot('viewer-after');
  }
  result.latencies_ms = await page.evaluate(() => window.endoViewer.latencies());
  result.arrivals_ms = await page.evaluate(() => window.endoViewer.arrivals());
  result.other_pages = await Promise.all(others.map((p) => p.evaluate(() => window.endoViewer.chunkCount())));
  if (frozen) frozen.terminate();
} catch (e) {
  result.failure = String(e && e.stack ? e.stack : e);
} finally {
  await browser.close();
}
console.log(JSON.stringify(result));
process.exit(result.failure ? 1 : 0);
