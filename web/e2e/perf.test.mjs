// Frame rate and per-frame JS time for a 9-module robot (the paper's real-time demonstration),
// measured with requestAnimationFrame timestamps while states stream at the server's rate.
// Headless Chromium renders with SwiftShader (CPU): the frame rate here is a floor, not the
// desktop figure; the JS time per frame is what the app itself costs.
import { after, before, describe, it } from 'node:test';
import assert from 'node:assert/strict';
import fs from 'node:fs';
import path from 'node:path';
import { launch } from './browser.mjs';
import { startServer } from './server.mjs';
import { ARTIFACTS, shot, waitFor, watchPage } from './helpers.mjs';

describe('performance: 9 modules', () => {
  let server, browser, page, errors;
  before(async () => {
    server = await startServer({ robot: 'peter-9.toml', modules: 9 });
    browser = await launch();
    page = await browser.context.newPage();
    await page.setViewportSize({ width: 1280, height: 800 });
    errors = watchPage(page);
  });
  after(async () => {
    await browser?.close();
    await server?.stop();
  });

  it('draws a 9-module robot, each state in the next frame; reports fps and JS time per frame', async () => {
    await page.goto(server.url);
    await waitFor(page, () => window.__softtwin?.app.session.robot?.modules.length === 9 && !!window.__softtwin.app.session.latest, null, { timeout: 20000, what: '9-module robot' });
    await page.click('#btn-generate');
    await page.click('#btn-lock');
    await page.selectOption('#platform', 'tip');
    await page.waitForTimeout(1500);
    const r = await page.evaluate(async (ms) => {
      const a = window.__softtwin.app;
      a.stats.stateLatencyMaxMs = 0;
      const s0 = { rx: a.stats.statesReceived, drawn: a.stats.statesDrawn };
      const ts = [];
      const js = [];
      let go = true;
      const f = (t) => { ts.push(t); js.push(a.stats.updateMs); if (go) requestAnimationFrame(f); };
      requestAnimationFrame(f);
      const lat = [];
      const id = setInterval(() => lat.push(a.stats.stateLatencyMs), 50);
      await new Promise((res) => setTimeout(res, ms));
      go = false;
      clearInterval(id);
      const gaps = ts.slice(1).map((t, i) => t - ts[i]).sort((x, y) => x - y);
      const fms = [];
      // per-frame JS time: App keeps the last 120 frames (update + render call)
      const st = a.stats;
      return {
        modules: a.session.robot.modules.length, actuators: a.session.robot.modules.reduce((s, m) => s + m.actuators, 0),
        frames: ts.length, seconds: (ts[ts.length - 1] - ts[0]) / 1000,
        fps: (ts.length - 1) / ((ts[ts.length - 1] - ts[0]) / 1000),
        frameIntervalMedianMs: gaps[Math.floor(gaps.length / 2)], frameIntervalP95Ms: gaps[Math.floor(gaps.length * 0.95)],
        jsPerFrameMeanMs: st.frameMs, jsPerFrameMaxMs: st.frameMsMax, jsUpdateMs: st.updateMs,
        statesReceived: st.statesReceived - s0.rx, statesDrawn: st.statesDrawn - s0.drawn,
        stateLatencyMeanMs: lat.reduce((x, y) => x + y, 0) / Math.max(1, lat.length), stateLatencyMaxMs: st.stateLatencyMaxMs,
        viewport: [innerWidth, innerHeight], pixelRatio: devicePixelRatio, renderer: (() => {
          const gl = a.stage.renderer.getContext();
          const ext = gl.getExtension('WEBGL_debug_renderer_info');
          return ext ? gl.getParameter(ext.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
        })(), drawCalls: a.stage.renderer.info.render.calls, triangles: a.stage.renderer.info.render.triangles, fms,
      };
    }, 5000);
    delete r.fms;
    // the app's own CPU cost per frame, without the wait on the (software) GPU: timed back to back
    r.isolated = await page.evaluate(() => {
      const a = window.__softtwin.app;
      const time = (fn, n) => { const t0 = performance.now(); for (let i = 0; i < n; i++) fn(); return (performance.now() - t0) / n; };
      return {
        applyStateMs: time(() => a.stage.hologram.applyPose(a.observedPose()), 300),
        renderCallMs: time(() => a.stage.renderer.render(a.stage.scene, a.stage.camera), 30),
        domUiMs: time(() => window.__softtwin.ui.render(), 100),
      };
    });
    r.server = server.kind;
    fs.writeFileSync(path.join(ARTIFACTS, 'perf-9-modules.json'), JSON.stringify(r, null, 2));
    console.log(`# 9 modules (${r.actuators} actuators), ${r.viewport.join('x')} px, ${r.renderer}: ${r.fps.toFixed(1)} fps (rAF, median interval ${r.frameIntervalMedianMs.toFixed(1)} ms), ` +
      `JS per frame ${r.jsPerFrameMeanMs.toFixed(2)} ms mean / ${r.jsPerFrameMaxMs.toFixed(1)} ms max (before render ${r.jsUpdateMs.toFixed(2)} ms), ` +
      `${r.drawCalls} draw calls; isolated CPU cost: apply state ${r.isolated.applyStateMs.toFixed(3)} ms, render call ${r.isolated.renderCallMs.toFixed(2)} ms, DOM UI ${r.isolated.domUiMs.toFixed(2)} ms; states ${r.statesReceived} received / ${r.statesDrawn} drawn, arrival -> frame ${r.stateLatencyMeanMs.toFixed(1)} ms mean / ${r.stateLatencyMaxMs.toFixed(1)} ms max`);
    await shot(page, 'web-8-nine-modules');
    assert.equal(r.modules, 9);
    assert.ok(r.frames > 10, 'the frame loop runs');
    assert.ok(r.statesDrawn >= Math.min(r.statesReceived, r.frames) * 0.8, 'the latest state is drawn every frame that has one');
    // "within one frame of arrival": applied at the start of the next animation frame
    assert.ok(r.stateLatencyMeanMs <= r.frameIntervalMedianMs * 1.5 + 2, `state arrival -> drawn ${r.stateLatencyMeanMs} ms vs frame ${r.frameIntervalMedianMs} ms`);
    assert.deepEqual(errors, []);
  });
});
