// End to end in XR, with iwer (the WebXR emulation runtime, a Meta Quest 3) installed over
// Chromium's own navigator.xr: immersive-ar starts, the hologram is in the XR camera's view,
// the 3D panels are operated with a controller's ray and trigger (select): Generate, Lock,
// select the tip, a slider, MOVE starts a move on the real server; the XR e-stop stops it.
import { after, before, describe, it } from 'node:test';
import assert from 'node:assert/strict';
import { createRequire } from 'node:module';
import path from 'node:path';
import { launch } from './browser.mjs';
import { startServer } from './server.mjs';
import { recordFrames, shot, until, waitFor, watchPage } from './helpers.mjs';

const require = createRequire(import.meta.url);
const IWER = path.join(path.dirname(require.resolve('iwer/package.json')), 'build/iwer.min.js');

describe('XR (iwer, Meta Quest 3 emulation, immersive-ar)', () => {
  let server, browser, page, errors, frames;
  const app = (fn, arg) => page.evaluate(fn, arg);

  /** Point the right controller at a panel widget (XR-origin coordinates = three.js world) and pull the trigger. */
  async function press(widget) {
    const p = await app((w) => window.__softtwin.xr.widgetWorldPosition(w), widget);
    assert.ok(p, `widget ${widget}`);
    await app(async (p) => {
      const d = window.__iwer;
      await d.remote.dispatch('look_at', { device: 'controller-right', target: { x: p[0], y: p[1], z: p[2] }, moveToDistance: 0.25 });
    }, p);
    await waitFor(page, (w) => window.__softtwin.xr.hands.some((h) => h.hoverPanel && h.hoverWidget?.id === w.split('@')[0].split(':').pop()), widget, { timeout: 5000, what: `the ray on ${widget}` });
    await pull('trigger');
  }

  /** Hold a controller button for a few XR frames, then let go (events fire at XR frame starts). */
  async function pull(button) {
    const frames = () => app(() => window.__softtwin.xr.xrFrames);
    const f0 = await frames();
    await app((b) => window.__iwer.controllers.right.updateButtonValue(b, 1), button);
    await until(async () => (await frames()) >= f0 + 3, { what: 'XR frames (press)', timeout: 15000 });
    const f1 = await frames();
    await app((b) => window.__iwer.controllers.right.updateButtonValue(b, 0), button);
    await until(async () => (await frames()) >= f1 + 2, { what: 'XR frames (release)', timeout: 15000 });
  }

  before(async () => {
    server = await startServer();
    browser = await launch();
    page = await browser.context.newPage();
    await page.setViewportSize({ width: 1200, height: 700 });
    errors = watchPage(page);
    frames = recordFrames(page);
    await page.addInitScript({ path: IWER });
    await page.addInitScript(() => {
      const d = new IWER.XRDevice(IWER.metaQuest3);
      d.installRuntime({ forceInstall: true });
      window.__iwer = d;
    });
  });
  after(async () => {
    await browser?.close();
    await server?.stop();
  });

  it('finds immersive-ar and starts the session from the Enter AR button', async () => {
    await page.goto(server.url);
    await waitFor(page, () => window.__softtwin?.app.session.link === 'open' && window.__softtwin.xr.support?.mode === 'immersive-ar', null, { what: 'connected + AR supported' });
    assert.equal(await page.textContent('#btn-xr'), 'Enter AR');
    await page.click('#btn-xr');
    await waitFor(page, () => window.__softtwin.xr.presenting && window.__softtwin.xr.xrFrames > 10, null, { timeout: 20000, what: 'XR frames' });
    const s = await app(() => ({ mode: window.__softtwin.xr.mode, blend: window.__softtwin.xr.blendMode, presenting: window.__softtwin.app.stage.renderer.xr.isPresenting }));
    assert.equal(s.mode, 'immersive-ar');
    assert.equal(s.presenting, true);
  });

  it('the menu works by ray + select: Generate, then the hologram renders in the XR frame', async () => {
    await press('menu:generate');
    await waitFor(page, () => window.__softtwin.app.sm.state === 1, null, { what: 'State 1 from the XR menu' });
    const v = await app(() => {
      const a = window.__softtwin.app;
      const cam = a.stage.renderer.xr.getCamera();
      const ndc = a.stage.hologram.platformWorldPosition(1).project(cam.cameras[0] ?? cam);
      return { visible: a.stage.hologram.group.visible, ndc: [ndc.x, ndc.y, ndc.z], frames: window.__softtwin.xr.xrFrames, calls: a.stage.renderer.info.render.calls };
    });
    assert.equal(v.visible, true);
    assert.ok(Math.abs(v.ndc[0]) < 1 && Math.abs(v.ndc[1]) < 1 && v.ndc[2] < 1, `the hologram is in the left eye's view: ${v.ndc}`);
    assert.ok(v.calls > 0);
    await shot(page, 'web-xr-1-generated');
  });

  it('squeeze grabs the hologram (State 1) and moves it with the controller', async () => {
    const before = await app(() => window.__softtwin.app.stage.placement.position.toArray());
    await app(async (p) => {
      const d = window.__iwer;
      await d.remote.dispatch('look_at', { device: 'controller-right', target: { x: p[0], y: p[1] + 0.05, z: p[2] }, moveToDistance: 0.3 });
    }, before);
    await app(() => window.__iwer.controllers.right.updateButtonValue('squeeze', 1));
    await waitFor(page, () => window.__softtwin.xr.hands.some((h) => h.grabbing), null, { timeout: 5000, what: 'grab' });
    // move the controller 8 cm to the right: the hologram follows
    await app(async () => {
      const d = window.__iwer;
      const t = await d.remote.dispatch('get_transform', { device: 'controller-right' });
      await d.remote.dispatch('set_transform', { device: 'controller-right', position: { x: t.position.x + 0.08, y: t.position.y, z: t.position.z } });
    });
    await page.waitForTimeout(300);
    await app(() => window.__iwer.controllers.right.updateButtonValue('squeeze', 0));
    await waitFor(page, () => !window.__softtwin.xr.hands.some((h) => h.grabbing), null, { timeout: 5000, what: 'release' });
    const afterPos = await app(() => window.__softtwin.app.stage.placement.position.toArray());
    const moved = Math.hypot(...afterPos.map((v, i) => v - before[i]));
    assert.ok(moved > 0.01, `the hologram moved ${moved} m`);
    const upright = await app(() => { const q = window.__softtwin.app.stage.placement.quaternion; return Math.abs(q.x) < 1e-6 && Math.abs(q.z) < 1e-6; });
    assert.ok(upright, 'released upright (yaw only)');
  });

  it('Lock, select the tip, set Z with the slider, MOVE: a move starts on the server', async () => {
    await press('menu:lock');
    await waitFor(page, () => window.__softtwin.app.sm.state === 2, null, { what: 'State 2' });
    await waitFor(page, () => window.__softtwin.xr.anchored, null, { timeout: 8000, what: 'an XRAnchor for the locked hologram' });
    await press('control:p-next');
    await waitFor(page, () => window.__softtwin.app.sm.selected, null, { what: 'a platform selected' });
    assert.equal(await app(() => window.__softtwin.app.sm.platform), null, 'the tip');
    await press('control:slider-z@0.45');
    await waitFor(page, () => window.__softtwin.app.sm.targetSet, null, { what: 'target set by the slider' });
    // one evaluation: a later state may clear the preview again while the server recomputes it
    const tg = await waitFor(page, () => {
      const t = window.__softtwin.app.session.latest?.target;
      return t?.lengths_mm?.length > 0 ? { slider: window.__softtwin.app.target.value, server: t } : null;
    }, null, { what: 'IK preview' });
    assert.equal(tg.server.reachable, true, JSON.stringify(tg));
    await shot(page, 'web-xr-2-target');
    const nMoves = frames.sent.filter((f) => f.m.type === 'move').length;
    await press('control:move');
    await until(() => frames.sent.filter((f) => f.m.type === 'move').length > nMoves, { what: 'move sent from the XR button' });
    await waitFor(page, () => window.__softtwin.app.session.log.some((l) => l.text.startsWith('move_started')), null, { timeout: 8000, what: 'move_started' });
    assert.equal(await app(() => window.__softtwin.xr.lastSelect), 'move');
    await shot(page, 'web-xr-3-moving');
  });

  it('HoloLens 2-like device (immersive-vr only, additive display): the VR fallback, cleared to transparent black', async () => {
    const p2 = await browser.context.newPage();
    await p2.setViewportSize({ width: 800, height: 500 });
    const errs = watchPage(p2);
    await p2.addInitScript({ path: IWER });
    await p2.addInitScript(() => {
      const cfg = { ...IWER.metaQuest3, name: 'additive headset', supportedSessionModes: ['inline', 'immersive-vr'], environmentBlendModes: { 'immersive-vr': 'additive' } };
      const d = new IWER.XRDevice(cfg);
      d.installRuntime({ forceInstall: true });
      window.__iwer = d;
    });
    await p2.goto(`${server.origin}/?token=${server.token}&role=viewer`);
    await waitFor(p2, () => window.__softtwin?.xr.support?.mode === 'immersive-vr' && window.__softtwin.app.sm.connected, null, { what: 'VR fallback offered' });
    const msg = await p2.textContent('#xr-msg');
    assert.match(msg, /^AR not supported here/);
    assert.equal(await p2.textContent('#btn-xr'), 'Enter XR (VR mode)');
    await p2.click('#btn-xr');
    await waitFor(p2, () => window.__softtwin.xr.presenting && window.__softtwin.xr.xrFrames > 3, null, { timeout: 20000, what: 'VR session frames' });
    const r = await p2.evaluate(() => {
      const a = window.__softtwin.app;
      return { mode: window.__softtwin.xr.mode, blend: window.__softtwin.xr.blendMode, alpha: a.stage.renderer.getClearAlpha(), bg: a.stage.scene.background, grid: a.stage.grid.visible };
    });
    assert.deepEqual({ mode: r.mode, blend: r.blend, alpha: r.alpha, bg: r.bg, grid: r.grid }, { mode: 'immersive-vr', blend: 'additive', alpha: 0, bg: null, grid: false });
    await p2.evaluate(() => window.__softtwin.xr.exit());
    await p2.close();
    assert.deepEqual(errs, []);
  });

  it('the XR e-stop', async () => {
    await press('control:estop');
    await waitFor(page, () => window.__softtwin.app.session.latest?.mode === 'estop', null, { timeout: 5000, what: 'estop' });
    await app(() => window.__softtwin.xr.exit());
    await waitFor(page, () => !window.__softtwin.xr.presenting, null, { what: 'session ended' });
    assert.deepEqual(errors, []);
  });
});
