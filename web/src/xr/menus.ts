/** The XR panels: the paper's menu (left) and the sliders + move button (right), e-stop on both. */
import type { App } from '../app';
import type { ModuleDescription } from '../kinematics';
import * as P from '../protocol';
import { canMove, hint, isOperator, platformNames, stepOf, targetUnreachable } from '../session';
import { STATE_NAMES, STEPS, State, locked as isLocked, stepIndex } from '../stateMachine';
import { Panel } from './panel';

const GEO_PARAMS: { key: keyof ModuleDescription; label: string; step: number }[] = [
  { key: 'actuators', label: 'actuators', step: 1 },
  { key: 'radius_mm', label: 'radius mm', step: 1 },
  { key: 'platform_height_mm', label: 'platform height mm', step: 0.5 },
  { key: 'length_min_mm', label: 'min length mm', step: 0.5 },
  { key: 'length_max_mm', label: 'max length mm', step: 0.5 },
];

export function buildMenuPanel(app: App, exitXR: () => void): Panel {
  const p = new Panel('menu', { w: 1024, h: 1280 }, 0.44);
  let geoModule = 0;
  const connected = () => app.sm.connected;
  p.add({ id: 'title', kind: 'label', x: 36, y: 24, w: 950, h: 44, font: 36, text: () => `softtwin   ${STATE_NAMES[app.sm.state]}` });
  p.add({
    id: 'steps', kind: 'label', x: 36, y: 80, w: 950, h: 40, font: 26,
    text: () => {
      const cur = stepIndex(stepOf(app.session));
      return STEPS.map((s, i) => `${i < cur ? '\u2713' : i === cur ? '\u25B6' : '\u00B7'} ${s.label}`).join('   ');
    },
  });
  p.add({ id: 'hint', kind: 'label', x: 36, y: 130, w: 950, h: 70, font: 27, text: () => hint(app.session) });
  p.add({
    id: 'status', kind: 'label', x: 36, y: 208, w: 950, h: 40, font: 24,
    text: () => {
      const { latest: st, lease: l, link } = app.session;
      const lease = !connected() ? 'not connected' : l.you ? 'you operate' : `watching (${l.holder ?? 'free'})`;
      return `${link === 'open' ? 'connected' : link}  |  ${lease}  |  mode ${st?.mode ?? '-'}${st && !st.valid ? '  |  sensors invalid' : ''}`;
    },
  });
  const col = (i: number) => 36 + i * 322;
  const row = (j: number) => 264 + j * 104;
  const B = (id: string, c: number, r: number, text: () => string, onPress: () => void, enabled: () => boolean, extra: Partial<Parameters<Panel['add']>[0]> = {}) =>
    p.add({ id, kind: 'button', x: col(c), y: row(r), w: 306, h: 88, text, onPress, enabled, ...extra });
  B('generate', 0, 0, () => (app.session.draft.dirty && isOperator(app.session) ? 'Apply + Generate' : 'Generate'), () => app.generate(), () => app.sm.state === State.Configure && connected() && !app.session.draft.problems.length, { style: 'primary', active: () => stepOf(app.session) === 'generate' });
  B('lock', 1, 0, () => 'Lock', () => app.user({ type: 'lock' }), () => app.sm.state === State.Place, { style: 'primary', active: () => stepOf(app.session) === 'lock' });
  B('drag', 2, 0, () => 'Drag', () => app.user({ type: 'unlock' }), () => app.sm.state === State.Locked);
  B('sliders', 0, 1, () => `Sliders: ${app.slidersVisible ? 'on' : 'off'}`, () => app.toggleSliders(), () => true, { style: 'toggle', active: () => app.slidersVisible });
  B('geometry', 1, 1, () => 'Edit geometry', () => app.user({ type: 'edit_geometry' }), () => app.sm.state === State.Place || app.sm.state === State.Locked);
  B('workspace', 2, 1, () => `Workspace: ${app.workspaceVisible ? 'on' : 'off'}`, () => app.toggleWorkspace(), () => true, { style: 'toggle', active: () => app.workspaceVisible });
  const you = () => app.session.lease.you;
  const observer = () => app.session.latest?.observer ?? app.session.welcome?.observer;
  B('take', 0, 2, () => 'Take control', () => app.send(P.lease('acquire')), () => connected() && !you());
  B('release', 1, 2, () => 'Release control', () => app.send(P.lease('release')), () => connected() && you() && app.sm.state !== State.Moving);
  B('observer', 2, 2, () => `Observer: ${observer() ?? '-'}`, () => {
    const obs = app.session.welcome?.observers ?? [];
    if (!obs.length) return;
    app.send(P.setObserver(obs[(obs.indexOf(observer() ?? '') + 1) % obs.length]));
  }, () => connected() && you());
  B('replay', 0, 3, () => (app.player ? 'Stop replay' : 'Replay last move'), () => (app.player ? app.stopReplay() : app.replay()), () => app.sm.state !== State.Moving && (app.recorder.last.length >= 2 || !!app.player));
  B('reset', 1, 3, () => 'Reset (after e-stop)', () => app.send(P.reset()), () => connected() && you() && (app.session.latest?.mode === 'estop' || (app.session.latest?.faults?.length ?? 0) > 0));
  B('exit', 2, 3, () => 'Exit XR', exitXR, () => true);
  // geometry editor (State 0)
  const draft = () => app.session.draft.robot;
  const geoVisible = () => app.sm.state === State.Configure && !!draft();
  const gy = 690;
  p.add({ id: 'g-title', kind: 'label', x: 36, y: gy, w: 560, h: 50, font: 30, visible: geoVisible, text: () => `Geometry: module ${geoModule + 1} of ${draft()?.modules.length ?? 0}${app.session.draft.dirty ? ' (edited)' : ''}` });
  p.add({ id: 'g-prev', kind: 'button', x: 620, y: gy - 6, w: 110, h: 62, visible: geoVisible, text: () => '\u25C0', onPress: () => (geoModule = Math.max(0, geoModule - 1)), enabled: () => geoModule > 0 });
  p.add({ id: 'g-next', kind: 'button', x: 744, y: gy - 6, w: 110, h: 62, visible: geoVisible, text: () => '\u25B6', onPress: () => (geoModule = Math.min((draft()?.modules.length ?? 1) - 1, geoModule + 1)), enabled: () => geoModule < (draft()?.modules.length ?? 1) - 1 });
  GEO_PARAMS.forEach((g, k) => {
    const y = gy + 66 + k * 64;
    const val = () => {
      geoModule = Math.min(geoModule, (draft()?.modules.length ?? 1) - 1);
      return Number(draft()?.modules[geoModule]?.[g.key] ?? 0);
    };
    p.add({ id: `g-${g.key}`, kind: 'label', x: 36, y, w: 520, h: 56, font: 28, visible: geoVisible, text: () => `${g.label}: ${val()}` });
    p.add({ id: `g-${g.key}-minus`, kind: 'button', x: 620, y, w: 110, h: 56, visible: geoVisible, text: () => '\u2212', onPress: () => app.editDraft({ kind: 'set', module: geoModule, key: g.key, value: val() - g.step }), enabled: () => true });
    p.add({ id: `g-${g.key}-plus`, kind: 'button', x: 744, y, w: 110, h: 56, visible: geoVisible, text: () => '+', onPress: () => app.editDraft({ kind: 'set', module: geoModule, key: g.key, value: val() + g.step }), enabled: () => true });
  });
  const gb = gy + 66 + GEO_PARAMS.length * 64 + 6;
  p.add({ id: 'g-add', kind: 'button', x: 36, y: gb, w: 306, h: 70, visible: geoVisible, text: () => '+ module', onPress: () => { app.editDraft({ kind: 'add' }); geoModule = (draft()?.modules.length ?? 1) - 1; }, enabled: () => true });
  p.add({ id: 'g-remove', kind: 'button', x: 358, y: gb, w: 306, h: 70, visible: geoVisible, text: () => '\u2212 module', onPress: () => app.editDraft({ kind: 'remove', module: geoModule }), enabled: () => (draft()?.modules.length ?? 0) > 1 });
  p.add({ id: 'g-problems', kind: 'label', x: 680, y: gb, w: 320, h: 70, font: 22, visible: geoVisible, text: () => app.session.draft.problems[0] ?? app.session.draft.serverError });
  p.add({ id: 'estop', kind: 'button', x: 36, y: 1150, w: 952, h: 110, style: 'danger', font: 44, text: () => 'E-STOP', onPress: () => app.estop(), enabled: () => true });
  return p;
}

export function buildControlPanel(app: App): Panel {
  const p = new Panel('control', { w: 1024, h: 1080 }, 0.4);
  const locked = () => isLocked(app.sm.state);
  p.add({ id: 'title', kind: 'label', x: 36, y: 24, w: 500, h: 50, font: 34, text: () => (locked() ? 'Target' : 'Target: lock the robot first') });
  const names = () => platformNames(app.session.robot);
  const curName = () => (app.sm.selected ? names().find((n) => n.value === app.sm.platform)?.label ?? '?' : 'select a platform');
  const cycle = (d: number) => {
    const n = names();
    const i = app.sm.selected ? n.findIndex((x) => x.value === app.sm.platform) : -1;
    app.selectPlatform(i < 0 ? n[0].value : n[(i + d + n.length) % n.length].value);
  };
  p.add({ id: 'p-prev', kind: 'button', x: 36, y: 90, w: 120, h: 80, text: () => '\u25C0', onPress: () => cycle(1), enabled: () => app.sm.state === State.Locked });
  p.add({ id: 'p-name', kind: 'label', x: 180, y: 100, w: 640, h: 60, font: 34, text: () => curName() });
  p.add({ id: 'p-next', kind: 'button', x: 868, y: 90, w: 120, h: 80, text: () => '\u25B6', onPress: () => cycle(-1), enabled: () => app.sm.state === State.Locked, active: () => stepOf(app.session) === 'select' });
  const sliderVisible = () => app.slidersVisible && app.sm.selected && locked();
  (['X', 'Y', 'Z'] as const).forEach((a, i) => {
    const axis = i as 0 | 1 | 2;
    p.add({
      id: `slider-${a.toLowerCase()}`, kind: 'slider', x: 36, y: 196 + i * 120, w: 952, h: 104, visible: sliderVisible,
      text: () => a, enabled: () => app.sm.state === State.Locked && app.session.lease.you,
      slider: {
        min: () => app.target.range.min[axis], max: () => app.target.range.max[axis], value: () => app.target.value[axis], unit: 'mm',
        onChange: (v, final) => app.setTargetAxis(axis, v, final),
      },
    });
  });
  p.add({
    id: 'readout', kind: 'label', x: 36, y: 560, w: 600, h: 130, font: 28,
    text: () => {
      if (!app.sm.selected) return locked() ? 'Select a platform with \u25C0 \u25B6 or point at it on the hologram.' : '';
      const st = app.session.latest;
      const err = st?.error_mm ?? app.localError();
      const tg = st?.target;
      const reach = tg ? (tg.reachable ? 'reachable' : 'UNREACHABLE') : '';
      const end = app.sm.lastMoveEnd ? `   last move: ${app.sm.lastMoveEnd}` : '';
      return `error ${err != null ? err.toFixed(1) : '-'} mm (tolerance 3)   ${reach}${end}\ntarget ${app.target.value.map((v) => v.toFixed(1)).join(', ')} mm`;
    },
  });
  p.add({ id: 'closest', kind: 'button', x: 640, y: 600, w: 348, h: 76, font: 26, visible: () => targetUnreachable(app.session) && app.sm.state === State.Locked, text: () => 'Use closest point', onPress: () => app.useClosest(), enabled: () => isOperator(app.session) });
  p.add({
    id: 'move', kind: 'button', x: 36, y: 700, w: 600, h: 150, style: 'primary', font: 48,
    text: () => (app.sm.state === State.Moving ? 'Moving...' : 'MOVE'), onPress: () => app.move(),
    enabled: () => canMove(app.session), active: () => stepOf(app.session) === 'move' && canMove(app.session),
  });
  p.add({ id: 'stop', kind: 'button', x: 656, y: 700, w: 332, h: 150, font: 36, text: () => 'Stop', onPress: () => app.send(P.stop()), enabled: () => isOperator(app.session) && (app.sm.state === State.Moving || app.session.latest?.mode === 'moving') });
  p.add({ id: 'estop', kind: 'button', x: 36, y: 880, w: 952, h: 170, style: 'danger', font: 56, text: () => 'E-STOP', onPress: () => app.estop(), enabled: () => true });
  return p;
}
