/**
 * The desktop / phone UI in HTML: the step indicator, the paper's menu (connect, toggle sliders,
 * edit geometric parameters, drag, lock), the sliders and the move button, the e-stop, the lease,
 * the observer, replay, status and messages. It shows `app.session` (with the selectors of
 * session.ts) and everything it does goes through the app's actions.
 */
import type { App } from '../app';
import type { ModuleDescription } from '../kinematics';
import * as P from '../protocol';
import { canMove, hint, isOperator, platformNames, stepOf, targetUnreachable } from '../session';
import { STATE_NAMES, STEPS, State, locked, stepIndex } from '../stateMachine';
import type { XRSupport } from '../support';

const $ = <T extends HTMLElement = HTMLElement>(root: ParentNode, sel: string) => root.querySelector(sel) as T;
/** mm with one decimal, no "-0.0" */
const f1 = (v: number) => (Math.abs(v) < 0.05 ? 0 : v).toFixed(1);

const PARAMS: { key: keyof ModuleDescription; label: string; step: number; min: number }[] = [
  { key: 'actuators', label: 'actuators', step: 1, min: 3 },
  { key: 'radius_mm', label: 'radius [mm]', step: 1, min: 1 },
  { key: 'platform_height_mm', label: 'platform height [mm]', step: 0.5, min: 0 },
  { key: 'length_min_mm', label: 'min length [mm]', step: 0.5, min: 1 },
  { key: 'length_max_mm', label: 'max length [mm]', step: 0.5, min: 1 },
];

export interface DomUiHooks {
  enterXR: () => void;
  xrSupport: () => XRSupport | null;
}

export class DomUI {
  private readonly root: HTMLElement;
  private geometrySig = '';
  private observerSig = '';
  private platformSig = '';
  private logSig = '';
  private sliderDragging = false;

  constructor(private readonly app: App, host: HTMLElement, private readonly hooks: DomUiHooks) {
    this.root = host;
    host.innerHTML = TEMPLATE;
    this.wire();
    app.onChange(() => this.render());
    this.render();
  }

  openConnectDialog(): void {
    const d = $<HTMLDialogElement>(this.root, '#connect-dialog');
    $<HTMLInputElement>(d, '#cd-address').value = this.app.serverAddress || location.host;
    $<HTMLInputElement>(d, '#cd-token').value = this.app.token;
    $<HTMLSelectElement>(d, '#cd-role').value = this.app.session.role;
    // not modal: a modal dialog's backdrop would take the E-STOP's clicks (nothing may cover it)
    if (!d.open) d.show();
    $<HTMLInputElement>(d, this.app.token ? '#cd-address' : '#cd-token').focus();
  }

  private wire(): void {
    const r = this.root, app = this.app;
    const on = (sel: string, fn: () => void) => $(r, sel).addEventListener('click', fn);
    on('#estop', () => app.estop());
    on('#btn-connect', () => this.openConnectDialog());
    on('#btn-generate', () => app.generate());
    on('#btn-lock', () => app.user({ type: 'lock' }));
    on('#btn-drag', () => app.user({ type: 'unlock' }));
    on('#btn-geometry', () => app.user({ type: 'edit_geometry' }));
    on('#btn-sliders', () => app.toggleSliders());
    on('#btn-workspace', () => app.toggleWorkspace());
    on('#btn-take', () => app.send(P.lease('acquire')));
    on('#btn-release', () => app.send(P.lease('release')));
    on('#btn-replay', () => (app.player ? app.stopReplay() : app.replay()));
    on('#btn-reset', () => app.send(P.reset()));
    on('#btn-xr', () => this.hooks.enterXR());
    on('#btn-move', () => app.move());
    on('#btn-stop', () => app.send(P.stop()));
    on('#btn-closest', () => app.useClosest());
    on('#btn-translate', () => app.setTransformMode('translate'));
    on('#btn-rotate', () => app.setTransformMode('rotate'));
    on('#g-add', () => app.editDraft({ kind: 'add' }));
    on('#g-remove', () => app.editDraft({ kind: 'remove', module: -1 }));
    on('#g-revert', () => app.editDraft({ kind: 'revert' }));
    on('#g-apply', () => app.applyGeometry());
    on('#g-generate', () => app.generate());
    $<HTMLSelectElement>(r, '#observer').addEventListener('change', (e) => app.send(P.setObserver((e.target as HTMLSelectElement).value)));
    $<HTMLSelectElement>(r, '#platform').addEventListener('change', (e) => {
      const v = (e.target as HTMLSelectElement).value;
      app.selectPlatform(v === 'tip' ? null : Number(v));
    });
    for (const axis of [0, 1, 2] as const) {
      const input = $<HTMLInputElement>(r, `#s-${axis}`);
      input.addEventListener('input', () => {
        this.sliderDragging = true;
        app.setTargetAxis(axis, Number(input.value), false);
      });
      input.addEventListener('change', () => {
        this.sliderDragging = false;
        app.setTargetAxis(axis, Number(input.value), true);
      });
      const num = $<HTMLInputElement>(r, `#n-${axis}`);
      num.addEventListener('change', () => app.setTargetAxis(axis, Number(num.value), true));
    }
    const d = $<HTMLDialogElement>(r, '#connect-dialog');
    $(d, 'form').addEventListener('submit', (e) => {
      e.preventDefault();
      const addr = $<HTMLInputElement>(d, '#cd-address').value;
      const token = $<HTMLInputElement>(d, '#cd-token').value.trim();
      const role = $<HTMLSelectElement>(d, '#cd-role').value as 'operator' | 'viewer';
      d.close();
      app.connect(addr, token, role);
    });
    on('#cd-cancel', () => d.close());
    on('#cd-disconnect', () => {
      d.close();
      app.disconnect();
    });
    // the geometry table: delegated input handling
    $(r, '#g-table').addEventListener('change', (e) => {
      const t = e.target as HTMLInputElement;
      const i = Number(t.dataset.module), key = t.dataset.key as keyof ModuleDescription;
      if (key) app.editDraft({ kind: 'set', module: i, key, value: Number(t.value) });
    });
    $(r, '#g-table').addEventListener('click', (e) => {
      const t = e.target as HTMLElement;
      if (t.dataset.remove) app.editDraft({ kind: 'remove', module: Number(t.dataset.remove) });
    });
  }

  render(): void {
    const r = this.root, app = this.app, ses = app.session, sm = ses.machine;
    const s = sm.state;
    const st = ses.latest;
    const operator = isOperator(ses), lease = ses.lease, draft = ses.draft;
    // steps
    const next = stepOf(ses);
    const cur = stepIndex(next);
    $(r, '#steps').dataset.step = next;
    r.querySelectorAll<HTMLLIElement>('#steps li').forEach((li, i) => {
      li.classList.toggle('done', i < cur);
      li.classList.toggle('current', i === cur);
    });
    $(r, '#state-name').textContent = STATE_NAMES[s];
    $(r, '#state-name').dataset.state = String(s);
    $(r, '#hint').textContent = hint(ses);
    // connection + lease
    const cp = $(r, '#conn-pill');
    const connText: Record<string, string> = {
      idle: 'not connected', connecting: 'connecting...', open: 'connected', reconnecting: 'connection lost: reconnecting...',
      unauthorized: 'token refused', closed: 'disconnected',
    };
    cp.textContent = connText[ses.link] ?? ses.link;
    cp.title = ses.linkDetail;
    cp.className = `pill ${ses.link === 'open' ? 'ok' : ses.link === 'reconnecting' || ses.link === 'connecting' ? 'warn' : 'error'}`;
    const lp = $(r, '#lease-pill');
    const me = ses.welcome?.session;
    lp.textContent = !sm.connected ? 'lease: -' : lease.you ? 'you operate' : lease.holder ? `watching (${lease.holder} operates)` : 'watching (control is free)';
    lp.className = `pill ${lease.you ? 'ok' : 'warn'}`;
    lp.title = me ? `your session: ${me}` : '';
    // menu
    setBtn(r, '#btn-connect', true, next === 'connect', sm.connected ? 'Connection...' : 'Connect...');
    setBtn(r, '#btn-generate', s === State.Configure && sm.connected && !draft.pendingGenerate, next === 'generate');
    setBtn(r, '#btn-lock', s === State.Place, next === 'lock');
    setBtn(r, '#btn-drag', s === State.Locked, false);
    setBtn(r, '#btn-geometry', s === State.Place || s === State.Locked, false);
    const sl = $(r, '#btn-sliders');
    sl.textContent = `Sliders: ${app.slidersVisible ? 'on' : 'off'}`;
    sl.classList.toggle('on', app.slidersVisible);
    const wsb = $(r, '#btn-workspace');
    wsb.textContent = `Workspace: ${app.workspaceVisible ? 'on' : 'off'}`;
    wsb.classList.toggle('on', app.workspaceVisible);
    $(r, '#drag-tools').classList.toggle('hidden', s !== State.Place);
    $(r, '#btn-translate').classList.toggle('on', app.stage.transform.mode === 'translate');
    $(r, '#btn-rotate').classList.toggle('on', app.stage.transform.mode === 'rotate');
    setBtn(r, '#btn-take', sm.connected && !lease.you, false);
    setBtn(r, '#btn-release', sm.connected && lease.you && s !== State.Moving, false);
    const rp = $<HTMLButtonElement>(r, '#btn-replay');
    rp.disabled = s === State.Moving || (app.recorder.last.length < 2 && !app.player);
    rp.textContent = app.player ? 'Stop replay' : `Replay last move${app.recorder.last.length >= 2 ? ` (${app.recorder.duration.toFixed(1)} s)` : ''}`;
    $(r, '#replay-badge').classList.toggle('hidden', !app.player);
    const faulty = st?.mode === 'estop' || (st?.faults?.length ?? 0) > 0;
    setBtn(r, '#btn-reset', sm.connected && lease.you && faulty, faulty && lease.you);
    // XR
    const xs = this.hooks.xrSupport();
    const xb = $<HTMLButtonElement>(r, '#btn-xr');
    xb.disabled = !xs?.mode;
    xb.textContent = xs?.mode === 'immersive-vr' ? 'Enter XR (VR mode)' : 'Enter AR';
    const xm = $(r, '#xr-msg');
    xm.textContent = xs ? xs.message : 'checking WebXR...';
    xm.className = xs && xs.mode !== 'immersive-ar' ? 'warn' : '';
    // observer
    const obs = ses.welcome?.observers ?? [];
    const cur_obs = st?.observer ?? ses.welcome?.observer ?? '';
    const osig = obs.join(',') + '|' + cur_obs + '|' + lease.you;
    if (osig !== this.observerSig) {
      this.observerSig = osig;
      const sel = $<HTMLSelectElement>(r, '#observer');
      sel.innerHTML = obs.map((o) => `<option value="${esc(o)}">${esc(o)}</option>`).join('');
      sel.value = cur_obs;
      sel.disabled = !lease.you;
    }
    // geometry editor (State 0)
    const gp = $(r, '#geometry');
    gp.classList.toggle('hidden', s !== State.Configure || !draft.robot);
    if (s === State.Configure && draft.robot) this.renderGeometry();
    // control panel: platform, sliders, move
    const cpnl = $(r, '#control');
    cpnl.classList.toggle('hidden', !locked(s));
    const names = platformNames(ses.robot);
    const psig = names.map((p) => p.label).join(',');
    const psel = $<HTMLSelectElement>(r, '#platform');
    if (psig !== this.platformSig) {
      this.platformSig = psig;
      psel.innerHTML = `<option value="" disabled>select a platform...</option>` +
        names.map((p) => `<option value="${p.value ?? 'tip'}">${p.label}</option>`).join('');
    }
    psel.value = sm.selected ? String(sm.platform ?? 'tip') : '';
    psel.disabled = s !== State.Locked;
    psel.classList.toggle('next', next === 'select');
    const sliders = $(r, '#sliders');
    sliders.classList.toggle('hidden', !app.slidersVisible || !sm.selected);
    for (const axis of [0, 1, 2] as const) {
      const input = $<HTMLInputElement>(r, `#s-${axis}`);
      const target = app.target.value, range = app.target.range;
      input.min = range.min[axis].toFixed(1);
      input.max = range.max[axis].toFixed(1);
      input.disabled = s !== State.Locked || !lease.you;
      if (!this.sliderDragging) input.value = String(target[axis]);
      $(r, `#o-${axis}`).textContent = `${f1(target[axis])} mm`;
      const num = $<HTMLInputElement>(r, `#n-${axis}`);
      if (document.activeElement !== num) num.value = String(target[axis]);
      num.disabled = input.disabled;
    }
    const movable = canMove(ses);
    setBtn(r, '#btn-move', movable, next === 'move' && movable);
    $(r, '#btn-move').textContent = s === State.Moving ? (sm.movePending ? 'Move requested...' : 'Moving...') : 'Move (M)';
    $(r, '#btn-closest').classList.toggle('hidden', !(targetUnreachable(ses) && s === State.Locked && operator));
    setBtn(r, '#btn-stop', operator && (s === State.Moving || st?.mode === 'moving'), false);
    // readout
    const tg = st?.target;
    const err = st?.error_mm;
    const here = app.observedPosition(sm.platform);
    $(r, '#readout').innerHTML = [
      `<div>observed: <b>${here ? here.map(f1).join(', ') : '-'}</b> mm</div>`,
      `<div>target: <b>${app.target.value.map(f1).join(', ')}</b> mm</div>`,
      `<div>error: <b id="error-mm" class="${err != null && err <= 3 ? 'good' : ''}">${err != null ? err.toFixed(1) : app.localError()?.toFixed(1) ?? '-'}</b> mm (tolerance 3 mm)</div>`,
      tg ? `<div>IK preview: <b class="${tg.reachable ? 'good' : 'bad'}" id="reachable">${tg.reachable ? 'reachable' : 'unreachable'}</b>${!tg.reachable && tg.closest_mm ? ` (closest ${tg.closest_mm.map(f1).join(', ')})` : ''}</div>` : '',
      sm.lastMoveEnd ? `<div>last move: <b id="last-move" class="${sm.lastMoveEnd === 'reached' ? 'good' : 'bad'}">${sm.lastMoveEnd}</b></div>` : '',
    ].join('');
    // status bar (nothing stale while disconnected)
    const stats = app.stats;
    const st0 = st;
    {
      const st = sm.connected ? st0 : null;
    $(r, '#st-mode').textContent = `mode: ${st?.mode ?? '-'}`;
    $(r, '#st-mode').className = `pill ${st?.mode === 'estop' ? 'error' : st?.mode === 'moving' ? 'warn' : ''}`;
    $(r, '#st-link').textContent = `link: ${st?.link ?? '-'}`;
    $(r, '#st-link').className = `pill ${st?.link === 'ready' ? 'ok' : 'warn'}`;
    $(r, '#st-valid').textContent = st ? (st.valid ? 'sensors ok' : 'sensors invalid') : 'sensors -';
    $(r, '#st-valid').className = `pill ${st?.valid ? 'ok' : 'warn'}`;
    $(r, '#st-observer').textContent = `observer: ${st?.observer ?? '-'}`;
    $(r, '#st-fps').textContent = `${stats.fps.toFixed(0)} fps, ${stats.frameMs.toFixed(1)} ms/frame`;
    $(r, '#st-valves').textContent = st?.valves ? `valves ${st.valves}` : 'valves -';
    $(r, '#st-faults').textContent = st?.faults?.length ? `faults: ${st.faults.join(', ')}` : 'no faults';
    $(r, '#st-faults').className = `pill ${st?.faults?.length ? 'error' : ''}`;
    }
    const log = ses.log;
    const lsig = log.length + '|' + (log[log.length - 1]?.t ?? 0);
    if (lsig !== this.logSig) {
      this.logSig = lsig;
      // log times are on the page's monotonic clock
      $(r, '#log').innerHTML = log.slice(-6).reverse().map((l) => `<div class="${l.level}">${new Date(performance.timeOrigin + l.t).toLocaleTimeString()} ${esc(l.text)}</div>`).join('');
    }
  }

  private renderGeometry(): void {
    const app = this.app, ses = app.session, draft = ses.draft, d = draft.robot!;
    const operator = isOperator(ses);
    const sig = JSON.stringify(d) + draft.serverError + draft.dirty + operator + draft.pendingGenerate;
    if (sig === this.geometrySig) return;
    this.geometrySig = sig;
    const focused = document.activeElement as HTMLInputElement | null;
    const keep = focused?.dataset?.key ? `${focused.dataset.module}:${focused.dataset.key}` : '';
    // what the user is typing lives only in the focused field until its 'change': carry it over
    const typing = keep ? focused!.value : '';
    const rows = PARAMS.map((p) => `<tr><th>${p.label}</th>${d.modules.map((m, i) =>
      `<td><input type="number" data-module="${i}" data-key="${p.key}" step="${p.step}" min="${p.min}" value="${m[p.key]}" aria-label="module ${i + 1} ${p.label}"></td>`).join('')}</tr>`).join('');
    const head = `<tr><th>${esc(d.name)}: ${d.modules.length} module${d.modules.length > 1 ? 's' : ''}</th>${d.modules.map((_, i) =>
      `<th>module ${i + 1} ${d.modules.length > 1 ? `<button data-remove="${i}" title="remove module ${i + 1}">x</button>` : ''}</th>`).join('')}</tr>`;
    $(this.root, '#g-table').innerHTML = `<table>${head}${rows}</table>`;
    if (keep) {
      const el = this.root.querySelector(`[data-module="${keep.split(':')[0]}"][data-key="${keep.split(':')[1]}"]`) as HTMLInputElement | null;
      if (el) {
        el.value = typing;
        el.focus();
      }
    }
    const problems = draft.problems;
    const errs = [...problems, ...(draft.serverError ? [`server: ${draft.serverError}`] : [])];
    $(this.root, '#g-errors').innerHTML = errs.map((e) => `<div>${esc(e)}</div>`).join('');
    $(this.root, '#g-state').textContent = draft.pendingGenerate ? 'sending...' : draft.dirty ? (operator ? 'edited (not applied yet)' : 'edited: only the operator can apply') : `in force (revision ${ses.revision})`;
    ($(this.root, '#g-apply') as HTMLButtonElement).disabled = !draft.dirty || !operator || problems.length > 0;
    ($(this.root, '#g-revert') as HTMLButtonElement).disabled = !draft.dirty;
    ($(this.root, '#g-remove') as HTMLButtonElement).disabled = d.modules.length <= 1;
    const gen = $(this.root, '#g-generate') as HTMLButtonElement;
    gen.disabled = problems.length > 0 || !ses.machine.connected || draft.pendingGenerate;
    gen.textContent = draft.dirty && operator ? 'Apply & Generate' : 'Generate';
    gen.classList.toggle('next', stepOf(ses) === 'generate');
  }
}

function setBtn(r: ParentNode, sel: string, enabled: boolean, next: boolean, text?: string): void {
  const b = $<HTMLButtonElement>(r, sel);
  b.disabled = !enabled;
  b.classList.toggle('next', enabled && next);
  if (text !== undefined) b.textContent = text;
}

function esc(s: string): string {
  return s.replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' })[c]!);
}

const TEMPLATE = /* html */ `
<header id="topbar">
  <div class="brand">softtwin</div>
  <ol id="steps">${STEPS.map((s, i) => `<li data-step="${s.id}">${i + 1}. ${s.label}</li>`).join('')}</ol>
  <span id="state-name" class="pill" data-testid="state"></span>
  <span id="conn-pill" class="pill"></span>
  <span id="lease-pill" class="pill"></span>
</header>
<div id="hint" class="panel" role="status"></div>
<button id="estop" title="Emergency stop: every actuator vents (Space or Esc)">E-STOP<small>Space / Esc</small></button>
<aside id="menu" class="panel">
  <h2>Menu</h2>
  <button id="btn-connect">Connect...</button>
  <button id="btn-generate" class="primary">Generate</button>
  <button id="btn-lock" class="primary">Lock</button>
  <div id="drag-tools" class="row hidden"><button id="btn-translate">Move</button><button id="btn-rotate">Rotate</button></div>
  <button id="btn-drag" title="unlock the hologram to drag and rotate it">Drag</button>
  <button id="btn-geometry">Edit geometry</button>
  <div class="row"><button id="btn-sliders">Sliders: on</button><button id="btn-workspace">Workspace: on</button></div>
  <h2 style="margin-top:8px">Control</h2>
  <div class="row"><button id="btn-take">Take control</button><button id="btn-release">Release</button></div>
  <label>Observer <select id="observer"></select></label>
  <button id="btn-replay">Replay last move</button>
  <button id="btn-reset">Reset after e-stop</button>
  <h2 style="margin-top:8px">Headset</h2>
  <button id="btn-xr">Enter AR</button>
  <p id="xr-msg"></p>
</aside>
<section id="geometry" class="panel hidden">
  <h2>Geometric parameters <span id="g-state" style="text-transform:none;letter-spacing:0"></span></h2>
  <div id="g-table"></div>
  <div id="g-errors" class="errors"></div>
  <div class="actions">
    <button id="g-add">+ Add module</button><button id="g-remove">- Remove last</button>
    <button id="g-revert">Revert</button><button id="g-apply">Apply</button>
    <button id="g-generate" class="primary">Generate</button>
  </div>
</section>
<section id="control" class="panel hidden">
  <h2>Target</h2>
  <label>Platform <select id="platform"></select></label>
  <div id="sliders">
    ${['X', 'Y', 'Z'].map((a, i) => `<div class="slider"><label for="s-${i}">${a} <output id="o-${i}"></output></label>
      <input type="range" id="s-${i}" step="0.5" aria-label="target ${a}"><input type="number" id="n-${i}" step="0.5" aria-label="target ${a} (mm)" style="width:90px"></div>`).join('')}
  </div>
  <div id="readout" class="readout"></div>
  <button id="btn-closest" class="hidden">Use the closest reachable point</button>
  <button id="btn-move" class="primary">Move (M)</button>
  <button id="btn-stop">Stop (hold)</button>
</section>
<div id="replay-badge" class="hidden">REPLAY of the last move</div>
<footer id="status">
  <div class="pills">
    <span id="st-mode" class="pill"></span><span id="st-link" class="pill"></span><span id="st-valid" class="pill"></span>
    <span id="st-observer" class="pill"></span><span id="st-valves" class="pill"></span><span id="st-faults" class="pill"></span>
    <span id="st-fps" class="pill"></span>
  </div>
  <div id="log" class="panel" aria-live="polite"></div>
</footer>
<dialog id="connect-dialog">
  <form method="dialog">
    <h2>Connect to the softtwin server</h2>
    <label>Server address <input id="cd-address" placeholder="host:port (this page's server if empty)" autocomplete="off"></label>
    <label>Token <input id="cd-token" placeholder="the token printed by softtwin serve" autocomplete="off" required></label>
    <label>Role <select id="cd-role"><option value="operator">operator (control the robot)</option><option value="viewer">viewer (watch)</option></select></label>
    <div class="actions"><button type="button" id="cd-disconnect">Disconnect</button><button type="button" id="cd-cancel">Cancel</button><button type="submit" class="primary" id="cd-connect">Connect</button></div>
  </form>
</dialog>
`;
