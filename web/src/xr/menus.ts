/** The XR panels: the paper's menu (left) and the sliders + move button (right), e-stop on both. */
import type { App } from '../app';
import type { ModuleDescription } from '../kinematics';
import { STATE_NAMES, STEPS, stepIndex } from '../stateMachine';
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
      const cur = stepIndex(app.step);
      return STEPS.map((s, i) => `${i < cur ? '\u2713' : i === cur ? '\u25B6' : '\u00B7'} ${s.label}`).join('   ');
    },
  });
  p.add({ id: 'hint', kind: 'label', x: 36, y: 130, w: 950, h: 70, font: 27, text: () => app.hint });
  p.add({
    id: 'status', kind: 'label', x: 36, y: 208, w: 950, h: 40, font: 24,
    text: () => {
      const st = app.latest;
      const lease = !connected() ? 'not connected' : app.lease.you ? 'you operate' : `watching (${app.lease.holder ?? 'free'})`;
      return `${app.connStatus === 'open' ? 'connected' : app.connStatus}  |  ${lease}  |  mode ${st?.mode ?? '-'}${st && !st.valid ? '  |  sensors invalid' : ''}`;
    },
  });
  const col = (i: number) => 36 + i * 322;
  const row = (j: number) => 264 + j * 104;
  const B = (id: string, c: number, r: number, text: () => string, onPress: () => void, enabled: () => boolean, extra: Partial<Parameters<Panel['add']>[0]> = {}) =>
    p.add({ id, kind: 'button', x: col(c), y: row(r), w: 306, h: 88, text, onPress, enabled, ...extra });
  B('generate', 0, 0, () => (app.draftDirty && app.operator ? 'Apply + Generate' : 'Generate'), () => app.generate(), () => app.sm.state === 0 && connected(), { style: 'primary', active: () => app.step === 'generate' });
  B('lock', 1, 0, () => 'Lock', () => app.lock(), () => app.sm.state === 1, { style: 'primary', active: () => app.step === 'lock' });
  B('drag', 2, 0, () => 'Drag', () => app.drag(), () => app.sm.state === 2);
  B('sliders', 0, 1, () => `Sliders: ${app.slidersVisible ? 'on' : 'off'}`, () => app.toggleSliders(), () => true, { style: 'toggle', active: () => app.slidersVisible });
  B('geometry', 1, 1, () => 'Edit geometry', () => app.editGeometry(), () => app.sm.state === 1 || app.sm.state === 2);
  B('workspace', 2, 1, () => `Workspace: ${app.workspaceVisible ? 'on' : 'off'}`, () => app.toggleWorkspace(), () => true, { style: 'toggle', active: () => app.workspaceVisible });
  B('take', 0, 2, () => 'Take control', () => app.takeControl(), () => connected() && !app.lease.you);
  B('release', 1, 2, () => 'Release control', () => app.releaseControl(), () => connected() && app.lease.you && app.sm.state !== 3);
  B('observer', 2, 2, () => `Observer: ${app.latest?.observer ?? app.welcome?.observer ?? '-'}`, () => {
    const obs = app.welcome?.observers ?? [];
    if (!obs.length) return;
    const cur = app.latest?.observer ?? app.welcome?.observer ?? '';
    app.setObserver(obs[(obs.indexOf(cur) + 1) % obs.length]);
  }, () => connected() && app.lease.you);
  B('replay', 0, 3, () => (app.player ? 'Stop replay' : 'Replay last move'), () => (app.player ? app.stopReplay() : app.replay()), () => app.sm.state !== 3 && (app.recorder.last.length >= 2 || !!app.player));
  B('reset', 1, 3, () => 'Reset (after e-stop)', () => app.resetFaults(), () => connected() && app.lease.you && (app.latest?.mode === 'estop' || (app.latest?.faults?.length ?? 0) > 0));
  B('exit', 2, 3, () => 'Exit XR', exitXR, () => true);
  // geometry editor (State 0)
  const geoVisible = () => app.sm.state === 0 && !!app.draft;
  const gy = 690;
  p.add({ id: 'g-title', kind: 'label', x: 36, y: gy, w: 560, h: 50, font: 30, visible: geoVisible, text: () => `Geometry: module ${geoModule + 1} of ${app.draft?.modules.length ?? 0}${app.draftDirty ? ' (edited)' : ''}` });
  p.add({ id: 'g-prev', kind: 'button', x: 620, y: gy - 6, w: 110, h: 62, visible: geoVisible, text: () => '\u25C0', onPress: () => (geoModule = Math.max(0, geoModule - 1)), enabled: () => geoModule > 0 });
  p.add({ id: 'g-next', kind: 'button', x: 744, y: gy - 6, w: 110, h: 62, visible: geoVisible, text: () => '\u25B6', onPress: () => (geoModule = Math.min((app.draft?.modules.length ?? 1) - 1, geoModule + 1)), enabled: () => geoModule < (app.draft?.modules.length ?? 1) - 1 });
  GEO_PARAMS.forEach((g, k) => {
    const y = gy + 66 + k * 64;
    const val = () => {
      geoModule = Math.min(geoModule, (app.draft?.modules.length ?? 1) - 1);
      return Number(app.draft?.modules[geoModule]?.[g.key] ?? 0);
    };
    p.add({ id: `g-${g.key}`, kind: 'label', x: 36, y, w: 520, h: 56, font: 28, visible: geoVisible, text: () => `${g.label}: ${val()}` });
    p.add({ id: `g-${g.key}-minus`, kind: 'button', x: 620, y, w: 110, h: 56, visible: geoVisible, text: () => '\u2212', onPress: () => app.setDraftModule(geoModule, g.key, val() - g.step), enabled: () => true });
    p.add({ id: `g-${g.key}-plus`, kind: 'button', x: 744, y, w: 110, h: 56, visible: geoVisible, text: () => '+', onPress: () => app.setDraftModule(geoModule, g.key, val() + g.step), enabled: () => true });
  });
  const gb = gy + 66 + GEO_PARAMS.length * 64 + 6;
  p.add({ id: 'g-add', kind: 'button', x: 36, y: gb, w: 306, h: 70, visible: geoVisible, text: () => '+ module', onPress: () => { app.addModule(); geoModule = (app.draft?.modules.length ?? 1) - 1; }, enabled: () => true });
  p.add({ id: 'g-remove', kind: 'button', x: 358, y: gb, w: 306, h: 70, visible: geoVisible, text: () => '\u2212 module', onPress: () => app.removeModule(geoModule), enabled: () => (app.draft?.modules.length ?? 0) > 1 });
  p.add({ id: 'g-problems', kind: 'label', x: 680, y: gb, w: 320, h: 70, font: 22, visible: geoVisible, text: () => app.draftProblems()[0] ?? app.geometryError ?? '' });
  p.add({ id: 'estop', kind: 'button', x: 36, y: 1150, w: 952, h: 110, style: 'danger', font: 44, text: () => 'E-STOP', onPress: () => app.estop(), enabled: () => true });
  return p;
}

export function buildControlPanel(app: App): Panel {
  const p = new Panel('control', { w: 1024, h: 1080 }, 0.4);
  const locked = () => app.sm.state >= 2;
  p.add({ id: 'title', kind: 'label', x: 36, y: 24, w: 500, h: 50, font: 34, text: () => (locked() ? 'Target' : 'Target: lock the robot first') });
  const names = () => app.platformNames();
  const curName = () => (app.sm.selected ? names().find((n) => n.value === app.sm.platform)?.label ?? '?' : 'select a platform');
  const cycle = (d: number) => {
    const n = names();
    const i = app.sm.selected ? n.findIndex((x) => x.value === app.sm.platform) : -1;
    app.selectPlatform(i < 0 ? n[0].value : n[(i + d + n.length) % n.length].value);
  };
  p.add({ id: 'p-prev', kind: 'button', x: 36, y: 90, w: 120, h: 80, text: () => '\u25C0', onPress: () => cycle(1), enabled: () => app.sm.state === 2 });
  p.add({ id: 'p-name', kind: 'label', x: 180, y: 100, w: 640, h: 60, font: 34, text: () => curName() });
  p.add({ id: 'p-next', kind: 'button', x: 868, y: 90, w: 120, h: 80, text: () => '\u25B6', onPress: () => cycle(-1), enabled: () => app.sm.state === 2, active: () => app.step === 'select' });
  const sliderVisible = () => app.slidersVisible && app.sm.selected && locked();
  (['X', 'Y', 'Z'] as const).forEach((a, i) => {
    const axis = i as 0 | 1 | 2;
    p.add({
      id: `slider-${a.toLowerCase()}`, kind: 'slider', x: 36, y: 196 + i * 120, w: 952, h: 104, visible: sliderVisible,
      text: () => a, enabled: () => app.sm.state === 2 && app.lease.you,
      slider: {
        min: () => app.sliderRange.min[axis], max: () => app.sliderRange.max[axis], value: () => app.target[axis], unit: 'mm',
        onChange: (v, final) => app.setTargetAxis(axis, v, final),
      },
    });
  });
  p.add({
    id: 'readout', kind: 'label', x: 36, y: 560, w: 600, h: 130, font: 28,
    text: () => {
      if (!app.sm.selected) return app.sm.state >= 2 ? 'Select a platform with \u25C0 \u25B6 or point at it on the hologram.' : '';
      const st = app.latest;
      const err = st?.error_mm ?? app.localError();
      const tg = st?.target;
      const reach = tg ? (tg.reachable ? 'reachable' : 'UNREACHABLE') : '';
      const end = app.sm.lastMoveEnd ? `   last move: ${app.sm.lastMoveEnd}` : '';
      return `error ${err != null ? err.toFixed(1) : '-'} mm (tolerance 3)   ${reach}${end}\ntarget ${app.target.map((v) => v.toFixed(1)).join(', ')} mm`;
    },
  });
  p.add({ id: 'closest', kind: 'button', x: 640, y: 600, w: 348, h: 76, font: 26, visible: () => app.targetUnreachable && app.sm.state === 2, text: () => 'Use closest point', onPress: () => app.useClosest(), enabled: () => app.operator });
  p.add({
    id: 'move', kind: 'button', x: 36, y: 700, w: 600, h: 150, style: 'primary', font: 48,
    text: () => (app.sm.state === 3 ? 'Moving...' : 'MOVE'), onPress: () => app.move(),
    enabled: () => app.canMove, active: () => app.step === 'move' && app.canMove,
  });
  p.add({ id: 'stop', kind: 'button', x: 656, y: 700, w: 332, h: 150, font: 36, text: () => 'Stop', onPress: () => app.stop(), enabled: () => app.operator && (app.sm.state === 3 || app.latest?.mode === 'moving') });
  p.add({ id: 'estop', kind: 'button', x: 36, y: 880, w: 952, h: 170, style: 'danger', font: 56, text: () => 'E-STOP', onPress: () => app.estop(), enabled: () => true });
  return p;
}
