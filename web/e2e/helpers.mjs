import fs from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const here = path.dirname(fileURLToPath(import.meta.url));
export const ARTIFACTS = path.resolve(here, '../test-artifacts');
fs.mkdirSync(ARTIFACTS, { recursive: true });

/** Poll fn (run in the page, with arg) until it returns a truthy value. */
export async function waitFor(page, fn, arg, { timeout = 15000, what = String(fn) } = {}) {
  const t0 = Date.now();
  let last;
  while (Date.now() - t0 < timeout) {
    last = await page.evaluate(fn, arg);
    if (last) return last;
    await page.waitForTimeout(50);
  }
  const dbg = await page.evaluate(() => {
    const a = window.__softtwin?.app;
    return a ? { state: a.sm, conn: a.session.link, mode: a.session.latest?.mode, log: a.session.log.slice(-8).map((l) => l.text) } : 'no app';
  }).catch(() => 'page gone');
  throw new Error(`timed out after ${timeout} ms waiting for ${what}: last ${JSON.stringify(last)}; app ${JSON.stringify(dbg)}`);
}

export async function shot(page, name) {
  const file = path.join(ARTIFACTS, `${name}.png`);
  await page.screenshot({ path: file });
  return file;
}

/** Log collected from the page (console errors fail the tests that check them). */
export function watchPage(page) {
  const errors = [];
  page.on('pageerror', (e) => errors.push(`pageerror: ${e.message}`));
  page.on('console', (m) => { if (m.type() === 'error') errors.push(`console: ${m.text()}`); });
  return errors;
}

/** Record the WebSocket frames the page sends (type + time). */
export function recordFrames(page) {
  const sent = [];
  const received = [];
  page.on('websocket', (ws) => {
    ws.on('framesent', (f) => { try { sent.push({ t: Date.now(), m: JSON.parse(f.payload) }); } catch { /* binary */ } });
    ws.on('framereceived', (f) => {
      try {
        const m = JSON.parse(f.payload);
        if (m.type !== 'state') received.push({ t: Date.now(), m });
      } catch { /* binary */ }
    });
  });
  return { sent, received };
}

export const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

/** Poll a node-side condition. */
export async function until(fn, { timeout = 5000, what = String(fn) } = {}) {
  const t0 = Date.now();
  while (Date.now() - t0 < timeout) {
    const v = await fn();
    if (v) return v;
    await sleep(25);
  }
  throw new Error(`timed out after ${timeout} ms waiting for ${what}`);
}
