/**
 * The application: connection, the PETER-H state machine, the robot description and its draft,
 * the latest state (drawn in the next animation frame), the target sliders, replay, and the
 * three.js scene. The HTML UI (ui/dom.ts) and the XR panels (xr/) only call the actions here.
 */
import {
  AmbientLight, DirectionalLight, GridHelper, Group, PerspectiveCamera, Raycaster, Scene, Vector2, WebGLRenderer,
} from 'three';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
import { TransformControls } from 'three/examples/jsm/controls/TransformControls.js';
import { wsUrl, type ConnStatus } from './connection';
import { createLink, type Link } from './net/net';
import type { Vec3 } from './geometry';
import {
  bounds, distance, fkLengths, platformPosition, poseFromPlatforms, restLengths, sampleWorkspace,
  type ModuleDescription, type Pose, type RobotDescription,
} from './kinematics';
import * as P from './protocol';
import { MoveRecorder, Player } from './replay';
import { RobotView } from './scene/robotView';
import { TargetMarkers, WorkspaceCloud } from './scene/extras';
import { INITIAL, can, currentStep, hint, transition, type Event as SmEvent, type PlatformSel, type Snapshot } from './stateMachine';

export type LogLevel = 'info' | 'warn' | 'error' | 'ok';
export interface LogEntry { t: number; text: string; level: LogLevel }

export const TOLERANCE_MM = 3;
export const WORKSPACE_SAMPLES = 1500;
const TARGET_SEND_INTERVAL_MS = 100;

export interface Stats {
  fps: number;
  frameMs: number;
  frameMsMax: number;
  frames: number;
  statesReceived: number;
  statesDrawn: number;
  /** arrival of a state -> start of the frame that draws it */
  stateLatencyMs: number;
  stateLatencyMaxMs: number;
  /** JS time of the frame before renderer.render (state -> scene, UI, XR input) */
  updateMs: number;
}

export class App {
  // ---- three.js ----
  readonly renderer: WebGLRenderer;
  readonly scene = new Scene();
  readonly camera = new PerspectiveCamera(50, 1, 0.01, 50);
  readonly orbit: OrbitControls;
  readonly transform: TransformControls;
  /** the user's placement of the hologram (drag / rotate / lock) */
  readonly placement = new Group();
  readonly hologram = new RobotView();
  readonly ghost = new RobotView({ ghost: true });
  readonly preview = new RobotView({ ghost: true, color: 0xc8d6e5, opacity: 0.35 });
  readonly cloud = new WorkspaceCloud();
  readonly markers = new TargetMarkers();
  readonly grid = new GridHelper(1, 20, 0x44536b, 0x2a3345);

  // ---- logic ----
  sm: Snapshot = INITIAL;
  conn: Link | null = null;
  connStatus: ConnStatus = 'idle';
  connDetail = '';
  serverAddress = '';
  token = '';
  role: P.Role = 'operator';
  welcome: P.Welcome | null = null;
  robot: RobotDescription | null = null;
  revision = -1;
  draft: RobotDescription | null = null;
  draftDirty = false;
  geometryError = '';
  pendingGenerate = false;
  workspace: Float32Array[] = [];
  latest: P.StateMsg | null = null;
  lease: { holder: string | null; you: boolean } = { holder: null, you: false };
  /** slider values [mm], robot frame */
  target: Vec3 = [0, 0, 0];
  sliderRange: { min: Vec3; max: Vec3 } = { min: [-50, -50, 0], max: [50, 50, 150] };
  slidersVisible = true;
  workspaceVisible = true;
  lastEvent: P.EventMsg | null = null;
  lastError: P.ErrorMsg | null = null;
  readonly log: LogEntry[] = [];
  readonly recorder = new MoveRecorder();
  player: Player | null = null;
  private playStart = 0;
  private pending: P.StateMsg | null = null;
  private aliveTimer: ReturnType<typeof setInterval> | null = null;
  private pendingArrival = 0;
  private lastTargetSent = -1e9;
  private targetTimer: ReturnType<typeof setTimeout> | null = null;
  private notMovingCount = 0;
  private movePendingSince = 0;
  private ghostKey = '';
  private listeners = new Set<() => void>();
  private changeQueued = false;
  private lastUiEmit = 0;
  readonly stats: Stats = { fps: 0, frameMs: 0, frameMsMax: 0, frames: 0, statesReceived: 0, statesDrawn: 0, stateLatencyMs: 0, stateLatencyMaxMs: 0, updateMs: 0 };
  private fpsWindow: number[] = [];
  private frameMsWindow: number[] = [];
  /** hooks run every frame before rendering (the XR module uses it) */
  readonly frameHooks: ((time: number, frame: XRFrame | undefined) => void)[] = [];
  readonly raycaster = new Raycaster();

  constructor(readonly canvasHost: HTMLElement) {
    this.renderer = new WebGLRenderer({ antialias: true, alpha: true, powerPreference: 'high-performance' });
    this.renderer.setPixelRatio(Math.min(2, window.devicePixelRatio || 1));
    this.renderer.xr.enabled = true;
    this.renderer.setClearColor(0x0b1020, 1);
    canvasHost.appendChild(this.renderer.domElement);
    this.renderer.domElement.id = 'view';

    this.scene.add(new AmbientLight(0xffffff, 0.9));
    const sun = new DirectionalLight(0xffffff, 1.6);
    sun.position.set(0.5, 1.5, 0.8);
    this.scene.add(sun);
    this.scene.add(this.grid);
    this.placement.name = 'placement';
    this.scene.add(this.placement);
    this.placement.add(this.hologram.group, this.ghost.group, this.preview.group, this.cloud.points,
      this.markers.target, this.markers.closest, this.markers.errorLine);
    this.hologram.group.visible = this.ghost.group.visible = false;

    this.camera.position.set(0.28, 0.22, 0.34);
    this.orbit = new OrbitControls(this.camera, this.renderer.domElement);
    this.orbit.target.set(0, 0.07, 0);
    this.orbit.enableDamping = true;
    this.orbit.update();
    this.transform = new TransformControls(this.camera, this.renderer.domElement);
    this.transform.setSize(0.8);
    this.transform.addEventListener('dragging-changed', (e) => {
      this.orbit.enabled = !(e as unknown as { value: boolean }).value;
    });
    this.scene.add(this.transform.getHelper());
    this.setTransformMode('translate');

    this.resize();
    window.addEventListener('resize', () => this.resize());
    this.installPicking();
    this.renderer.setAnimationLoop((t, f) => this.frame(t, f));
  }

  // =============================================================================== connection ==
  connect(address: string, token: string, role: P.Role = 'operator'): void {
    this.disconnect(true);
    this.serverAddress = address;
    this.token = token;
    this.role = role;
    let url: string;
    try {
      url = wsUrl(address, location);
    } catch {
      this.note(`not a server address: ${address}`, 'error');
      return;
    }
    const worker = new URLSearchParams(location.search).get('worker') !== '0';
    this.conn = createLink({
      url, token, role, client: clientName(),
      onMessage: (m) => this.onMessage(m),
      onStatus: (s, d) => this.onStatus(s, d),
    }, worker);
    this.conn.connect();
    if (!this.aliveTimer) this.aliveTimer = setInterval(() => this.conn?.beat(), 100);
  }

  disconnect(quiet = false): void {
    if (!this.conn) return;
    const c = this.conn;
    this.conn = null;
    c.close();
    this.welcome = null;
    this.dispatch({ type: 'disconnected' });
    this.connStatus = 'idle';
    if (!quiet) this.note('disconnected', 'info');
    this.changed();
  }

  private onStatus(s: ConnStatus, detail: string): void {
    const was = this.connStatus;
    this.connStatus = s;
    this.connDetail = detail;
    if (s !== 'open' && this.sm.connected) {
      if (this.sm.state === 3) this.recorder.stop('connection lost');
      this.dispatch({ type: 'disconnected' });
      this.lease = { holder: this.lease.holder, you: false };
    }
    if (s === 'reconnecting' && was === 'open') this.note('connection lost: reconnecting (a move is never resumed by itself)', 'warn');
    if (s === 'unauthorized') this.note(`the server refused the token: ${detail}`, 'error');
    if (s === 'open') this.note(detail, 'ok');
    this.changed();
  }

  private onMessage(m: P.ServerMessage): void {
    switch (m.type) {
      case 'welcome':
        this.welcome = m;
        this.dispatch({ type: 'connected', operator: m.role === 'operator' });
        this.lease = { holder: this.lease.holder, you: m.role === 'operator' };
        if (m.role !== 'operator' && this.role === 'operator') this.note('someone else operates: you are watching (take control when it is free)', 'warn');
        break;
      case 'robot':
        this.onRobot(m);
        break;
      case 'lease_state':
        this.lease = { holder: m.holder, you: m.you };
        this.dispatch({ type: 'lease', operator: m.you });
        break;
      case 'state':
        this.onState(m);
        return; // drawn (and the UI refreshed) in the next animation frame
      case 'event':
        this.onEvent(m);
        break;
      case 'error':
        this.onError(m);
        break;
      default:
        return;
    }
    this.changed();
  }

  private onRobot(m: P.RobotMsg): void {
    const first = this.robot === null;
    const changedGeometry = JSON.stringify(m.robot.modules) !== JSON.stringify(this.robot?.modules) || m.robot.tool_offset_mm !== this.robot?.tool_offset_mm;
    this.robot = m.robot;
    this.revision = m.revision;
    if (!this.draftDirty || this.pendingGenerate) {
      this.draft = cloneRobot(m.robot);
      this.draftDirty = false;
      this.geometryError = '';
    }
    if (changedGeometry || first) {
      this.workspace = sampleWorkspace(m.robot, WORKSPACE_SAMPLES, 1);
      this.hologram.build(m.robot);
      this.ghost.build(m.robot);
      this.ghostKey = '';
      this.rebuildPreview();
      this.frameCamera();
      if (this.sm.state !== 0) this.note(`geometry changed (revision ${m.revision}): the hologram was rebuilt`, 'info');
      if (this.sm.selected) {
        const M = m.robot.modules.length;
        const p = this.sm.platform != null && this.sm.platform > M ? null : this.sm.platform;
        this.selectPlatform(p, p === this.sm.platform);
      }
    }
    if (this.pendingGenerate) {
      this.pendingGenerate = false;
      this.dispatch({ type: 'generate' });
    }
  }

  private onState(m: P.StateMsg): void {
    this.latest = m;
    this.pending = m;
    this.pendingArrival = performance.now();
    this.stats.statesReceived++;
    this.recorder.push(m);
    if (m.lease) {
      const you = !!m.lease.you;
      if (you !== this.lease.you || (m.lease.holder ?? null) !== this.lease.holder) {
        this.lease = { holder: m.lease.holder ?? null, you };
        this.dispatch({ type: 'lease', operator: you });
      }
    }
    // safety nets for State 3 if an event was missed
    if (this.sm.state === 3) {
      if (this.sm.movePending && performance.now() - this.movePendingSince > 4000) this.endMove('refused', 'the server did not start the move');
      else if (!this.sm.movePending && m.mode !== 'moving') {
        if (++this.notMovingCount > 15) this.endMove(m.mode === 'estop' ? 'estop' : 'stopped', `the robot is ${m.mode}`);
      } else this.notMovingCount = 0;
    }
  }

  private onEvent(m: P.EventMsg): void {
    this.lastEvent = m;
    const level: LogLevel = m.kind === 'reached' ? 'ok' : ['timeout', 'operator_lost', 'estop', 'link_lost', 'sensor_invalid'].includes(m.kind) ? 'warn' : 'info';
    this.note(`${m.kind}: ${m.message}`, level);
    switch (m.kind) {
      case 'move_started':
        this.dispatch({ type: 'move_started' });
        this.notMovingCount = 0;
        this.recorder.start(this.latest);
        break;
      case 'reached':
      case 'timeout':
      case 'stopped':
      case 'operator_lost':
        this.endMove(m.kind);
        break;
      case 'estop':
        this.endMove('estop');
        break;
      default:
        break;
    }
  }

  private onError(m: P.ErrorMsg): void {
    this.lastError = m;
    this.note(m.message.startsWith(`${m.ref ?? m.code}:`) ? m.message : `${m.ref ? m.ref + ': ' : ''}${m.code}: ${m.message}`, 'error');
    if ((m.ref === 'move' || m.code === 'unreachable' || m.code === 'not_ready' || m.code === 'fault') && this.sm.state === 3 && this.sm.movePending) this.endMove('refused');
    if (m.ref === 'set_geometry' || m.code === 'invalid_geometry') {
      this.pendingGenerate = false;
      this.geometryError = m.message;
    }
  }

  private endMove(reason: 'reached' | 'timeout' | 'stopped' | 'operator_lost' | 'estop' | 'refused', why?: string): void {
    if (this.sm.state !== 3) return;
    if (why) this.note(why, 'warn');
    this.recorder.stop(reason);
    this.dispatch({ type: 'move_ended', reason });
  }

  // ================================================================================== actions ==
  get operator(): boolean {
    return this.sm.connected && this.lease.you;
  }

  /** State 0 -> 1: apply the edited geometry if needed, then generate the virtual robot. */
  generate(): void {
    if (!can(this.sm, 'generate') || !this.robot) return;
    if (this.draftDirty && this.draft) {
      if (!this.operator) {
        this.note('only the operator can change the geometry: generating the one in force', 'warn');
        this.draft = cloneRobot(this.robot);
        this.draftDirty = false;
        this.rebuildPreview();
      } else {
        this.pendingGenerate = true;
        this.geometryError = '';
        this.conn?.send(P.setGeometry(this.draft));
        this.changed();
        return;
      }
    }
    this.dispatch({ type: 'generate' });
    this.changed();
  }

  /** Send the draft geometry without leaving State 0. */
  applyGeometry(): void {
    if (!this.draft || !this.operator) return;
    this.geometryError = '';
    this.conn?.send(P.setGeometry(this.draft));
  }

  lock(): void {
    this.dispatch({ type: 'lock' });
    this.changed();
  }

  /** The menu's "drag": unlock (2 -> 1). */
  drag(): void {
    this.dispatch({ type: 'unlock' });
    this.changed();
  }

  editGeometry(): void {
    if (this.sm.state === 3) return;
    this.dispatch({ type: 'edit_geometry' });
    this.changed();
  }

  selectPlatform(p: PlatformSel, keepTarget = false): void {
    if (this.sm.state !== 2 && !keepTarget) return;
    const before = this.sm;
    this.dispatch({ type: 'select', platform: p });
    if (this.sm === before && !keepTarget) return;
    // sliders start at the platform's observed position, ranges from its workspace
    const M = this.robot?.modules.length ?? 0;
    const ws = this.workspace[p == null ? M : p - 1];
    if (ws) {
      const b = bounds(ws);
      const pad = (b.max[2] - b.min[2]) * 0.15 + 5;
      this.sliderRange = {
        min: [b.min[0] - pad, b.min[1] - pad, b.min[2] - pad],
        max: [b.max[0] + pad, b.max[1] + pad, b.max[2] + pad],
      };
      this.cloud.set(ws);
    }
    if (!keepTarget || !this.sm.targetSet) {
      const here = this.observedPlatformPosition(p);
      if (here) this.target = [round1(here[0]), round1(here[1]), round1(here[2])];
    }
    this.changed();
  }

  /** A slider moved: the target of the selected platform (latest wins, at most every 100 ms). */
  setTargetAxis(axis: 0 | 1 | 2, valueMm: number, final = true): void {
    if (this.sm.state !== 2 || !this.sm.selected) return;
    this.target = [...this.target] as Vec3;
    this.target[axis] = round1(valueMm);
    this.dispatch({ type: 'target_set' });
    this.scheduleTargetSend(final);
    this.changed();
  }

  setTarget(p: Vec3): void {
    if (this.sm.state !== 2 || !this.sm.selected) return;
    this.target = [round1(p[0]), round1(p[1]), round1(p[2])];
    this.dispatch({ type: 'target_set' });
    this.scheduleTargetSend(true);
    this.changed();
  }

  private scheduleTargetSend(now: boolean): void {
    const send = () => {
      this.targetTimer = null;
      this.lastTargetSent = performance.now();
      if (this.operator) this.conn?.send(P.setTarget(this.sm.platform, this.target));
    };
    const wait = TARGET_SEND_INTERVAL_MS - (performance.now() - this.lastTargetSent);
    if (now && wait <= 0) {
      if (this.targetTimer) clearTimeout(this.targetTimer);
      send();
    } else if (!this.targetTimer) this.targetTimer = setTimeout(send, Math.max(0, wait));
  }

  /** The server's IK says the target is out of reach: take the closest reachable point instead. */
  useClosest(): void {
    const tg = this.latest?.target;
    if (tg && !tg.reachable && tg.closest_mm) this.setTarget(tg.closest_mm);
  }

  get targetUnreachable(): boolean {
    const tg = this.latest?.target;
    return !!tg && !tg.reachable && !!tg.closest_mm && this.sm.selected && samePlatform(tg.platform, this.sm.platform);
  }

  /** State 2 -> 3. */
  move(): void {
    if (!this.canMove) {
      if (this.sm.state === 2 && !this.operator) this.note('you are watching: take control to move', 'warn');
      else if (this.latest?.mode === 'estop') this.note('e-stop latched: reset it first', 'warn');
      return;
    }
    if (this.targetTimer) clearTimeout(this.targetTimer);
    this.targetTimer = null;
    const ok = this.conn?.send(P.move({ platform: this.sm.platform, position_mm: this.target, tolerance_mm: TOLERANCE_MM }));
    if (!ok) {
      this.note('not connected: move not sent', 'error');
      return;
    }
    this.movePendingSince = performance.now();
    this.dispatch({ type: 'move' });
    this.changed();
  }

  stop(): void {
    this.conn?.send(P.stop());
  }

  /** Emergency stop: allowed for everyone, in every state. */
  estop(): void {
    const ok = this.conn?.send(P.estop());
    if (!ok) this.note('E-STOP NOT SENT: not connected to the server. Use the robot\'s hardware stop!', 'error');
    else this.note('e-stop sent: every actuator vents', 'warn');
    this.recorder.stop('estop');
    this.dispatch({ type: 'estop' });
    this.changed();
  }

  resetFaults(): void {
    this.conn?.send(P.reset());
  }

  takeControl(): void {
    this.conn?.send(P.lease('acquire'));
  }

  releaseControl(): void {
    this.conn?.send(P.lease('release'));
  }

  setObserver(name: string): void {
    this.conn?.send(P.setObserver(name));
  }

  toggleSliders(): void {
    this.slidersVisible = !this.slidersVisible;
    this.changed();
  }

  toggleWorkspace(): void {
    this.workspaceVisible = !this.workspaceVisible;
    this.changed();
  }

  setTransformMode(mode: 'translate' | 'rotate'): void {
    this.transform.setMode(mode);
    this.transform.showX = mode === 'translate';
    this.transform.showZ = mode === 'translate';
    this.transform.showY = true;
    this.changed();
  }

  /** Play the last move back on the hologram. */
  replay(): void {
    if (this.sm.state === 3 || this.recorder.last.length < 2) return;
    this.player = new Player(this.recorder.last);
    this.playStart = performance.now();
    this.note(`replaying the last move (${this.player.duration.toFixed(1)} s)`, 'info');
    this.changed();
  }

  stopReplay(): void {
    this.player = null;
    if (this.latest) this.pending = this.latest;
    this.changed();
  }

  // ---- geometry draft (State 0) ----
  setDraftModule(i: number, key: keyof ModuleDescription, value: number): void {
    if (!this.draft || !this.draft.modules[i] || !Number.isFinite(value)) return;
    const m = { ...this.draft.modules[i], [key]: key === 'actuators' ? Math.round(value) : value };
    this.draft = { ...this.draft, modules: this.draft.modules.map((x, k) => (k === i ? m : x)) };
    this.draftDirty = true;
    this.rebuildPreview();
    this.changed();
  }

  addModule(): void {
    if (!this.draft) return;
    const last = this.draft.modules[this.draft.modules.length - 1];
    this.draft = { ...this.draft, modules: [...this.draft.modules, { ...last }] };
    this.draftDirty = true;
    this.rebuildPreview();
    this.changed();
  }

  removeModule(i = -1): void {
    if (!this.draft || this.draft.modules.length <= 1) return;
    const k = i < 0 ? this.draft.modules.length - 1 : i;
    this.draft = { ...this.draft, modules: this.draft.modules.filter((_, j) => j !== k) };
    this.draftDirty = true;
    this.rebuildPreview();
    this.changed();
  }

  revertDraft(): void {
    if (!this.robot) return;
    this.draft = cloneRobot(this.robot);
    this.draftDirty = false;
    this.geometryError = '';
    this.rebuildPreview();
    this.changed();
  }

  /** Problems of the draft that the server would refuse anyway (shown before sending). */
  draftProblems(): string[] {
    const out: string[] = [];
    this.draft?.modules.forEach((m, i) => {
      const at = `module ${i + 1}`;
      if (!(m.actuators >= 3 && m.actuators <= 32)) out.push(`${at}: actuators must be 3..32`);
      if (!(m.radius_mm > 0)) out.push(`${at}: radius must be > 0`);
      if (!(m.platform_height_mm >= 0)) out.push(`${at}: platform height must be >= 0`);
      if (!(m.length_min_mm > 0)) out.push(`${at}: min length must be > 0`);
      if (!(m.length_max_mm > m.length_min_mm)) out.push(`${at}: max length must be > min length`);
    });
    return out;
  }

  // ===================================================================================== view ==
  observedPose(): Pose | null {
    const s = this.latest, r = this.robot;
    if (!s || !r || s.platforms.length !== r.modules.length) return null;
    return poseFromPlatforms(r, s.platforms, s.lengths_mm, s.tip_mm);
  }

  observedPlatformPosition(p: PlatformSel): Vec3 | null {
    const pose = this.observedPose();
    return pose ? platformPosition(pose, p) : null;
  }

  get step(): ReturnType<typeof currentStep> {
    return currentStep(this.sm);
  }

  get hint(): string {
    if (this.pendingGenerate) return 'Sending the geometry to the server...';
    if (!this.sm.connected && this.connStatus === 'reconnecting') return 'Connection lost: reconnecting...';
    const st = this.latest;
    if (st?.mode === 'estop') return this.lease.you ? 'Emergency stop latched: every actuator vented. Press "Reset after e-stop" to go on.' : 'Emergency stop latched: the operator must reset it.';
    if (this.sm.state >= 2 && st && st.link !== 'ready') return `The robot's link is ${st.link}: moves wait until it is ready.`;
    return hint(this.sm);
  }

  /** Move is allowed by the state machine and the robot can take it (no latched e-stop, link ready). */
  get canMove(): boolean {
    const st = this.latest;
    return can(this.sm, 'move') && !!st && st.mode !== 'estop' && st.mode !== 'unknown' && st.link === 'ready';
  }

  onChange(fn: () => void): () => void {
    this.listeners.add(fn);
    return () => this.listeners.delete(fn);
  }

  /** Something the UI shows changed: notify once, in the next frame. */
  changed(): void {
    this.changeQueued = true;
  }

  note(text: string, level: LogLevel = 'info'): void {
    this.log.push({ t: Date.now(), text, level });
    if (this.log.length > 50) this.log.shift();
    this.changed();
  }

  private dispatch(e: SmEvent): void {
    const before = this.sm;
    this.sm = transition(this.sm, e);
    if (this.sm !== before) this.onSmChange(before);
  }

  private onSmChange(before: Snapshot): void {
    const s = this.sm.state;
    this.hologram.group.visible = s >= 1;
    this.preview.group.visible = s === 0 && !!this.draft;
    this.hologram.setSelected(s >= 2 && this.sm.selected ? this.sm.platform : undefined);
    if (s === 1 && !this.renderer.xr.isPresenting) this.transform.attach(this.placement);
    else this.transform.detach();
    if (before.state !== s && s < 2) this.cloud.set(null);
    if (s < 2 || !this.sm.selected) this.markers.hide();
    this.ghost.group.visible = s >= 2 && this.sm.selected;
    this.cloud.points.visible = s >= 2 && this.sm.selected && this.workspaceVisible;
    if (s !== 3) this.notMovingCount = 0;
    if (before.state !== s) this.note(`State ${s}${['', ': robot generated, drag it into place', ': locked', ': moving'][s]}`, 'info');
  }

  private rebuildPreview(): void {
    if (!this.draft) return;
    if (this.draftProblems().length) return;
    this.preview.build(this.draft);
    this.preview.applyPose(fkLengths(this.draft, restLengths(this.draft)));
    this.preview.group.visible = this.sm.state === 0;
  }

  /** Fit the desktop camera to the robot. */
  frameCamera(): void {
    if (!this.robot || this.renderer.xr.isPresenting) return;
    const hMm = this.robot.modules.reduce((s, m) => s + m.length_max_mm + m.platform_height_mm, 0) + (this.robot.tool_offset_mm ?? 0);
    const h = hMm / 1000;
    const r = Math.max(...this.robot.modules.map((m) => m.radius_mm)) / 1000;
    const d = Math.max(0.3, 2.3 * Math.max(h, 4 * r));
    this.orbit.target.set(this.placement.position.x, this.placement.position.y + h * 0.5, this.placement.position.z);
    this.camera.position.set(this.orbit.target.x + d * 0.6, this.orbit.target.y + d * 0.35, this.orbit.target.z + d * 0.75);
    this.grid.scale.setScalar(Math.max(0.5, h * 2));
    this.orbit.update();
  }

  private installPicking(): void {
    const el = this.renderer.domElement;
    let down: { x: number; y: number } | null = null;
    el.addEventListener('pointerdown', (e) => (down = { x: e.clientX, y: e.clientY }));
    el.addEventListener('pointerup', (e) => {
      if (!down || Math.hypot(e.clientX - down.x, e.clientY - down.y) > 5) return;
      down = null;
      const p = this.pickAt(e.clientX, e.clientY);
      if (p !== undefined) this.selectPlatform(p);
    });
  }

  /** The platform under a screen point: 1..M, null = tip, undefined = none. */
  pickAt(clientX: number, clientY: number): PlatformSel | undefined {
    if (this.sm.state !== 2) return undefined;
    const r = this.renderer.domElement.getBoundingClientRect();
    const ndc = new Vector2(((clientX - r.left) / r.width) * 2 - 1, -((clientY - r.top) / r.height) * 2 + 1);
    this.raycaster.setFromCamera(ndc, this.camera);
    const hits = this.raycaster.intersectObjects(this.hologram.pickables, false);
    if (!hits.length) return undefined;
    // the tip wins when it is under the pointer (with no tool offset it sits on the last platform)
    const hit = hits.find((h) => h.object.userData.platform === 0) ?? hits[0];
    const k = hit.object.userData.platform as number;
    return k === 0 ? null : k;
  }

  resize(): void {
    const w = this.canvasHost.clientWidth || window.innerWidth;
    const h = this.canvasHost.clientHeight || window.innerHeight;
    this.camera.aspect = w / Math.max(1, h);
    this.camera.updateProjectionMatrix();
    if (!this.renderer.xr.isPresenting) this.renderer.setSize(w, h);
  }

  // ================================================================================ the frame ==
  private frame(time: number, xrFrame?: XRFrame): void {
    const t0 = performance.now();
    if (this.player) {
      const elapsed = (t0 - this.playStart) / 1000;
      const s = this.player.at(elapsed);
      if (s) this.drawState(s);
      if (this.player.done(elapsed)) this.stopReplay();
    } else if (this.pending) {
      const s = this.pending;
      this.pending = null;
      const lat = t0 - this.pendingArrival;
      this.stats.stateLatencyMs = lat;
      this.stats.stateLatencyMaxMs = Math.max(this.stats.stateLatencyMaxMs, lat);
      this.stats.statesDrawn++;
      this.drawState(s);
      if (t0 - this.lastUiEmit > 100) this.changeQueued = true;
    }
    this.conn?.beat(); // the page is alive (the heartbeat itself runs in the network worker)
    for (const hook of this.frameHooks) hook(time, xrFrame);
    if (!this.renderer.xr.isPresenting) this.orbit.update();
    if (this.changeQueued) {
      this.changeQueued = false;
      this.lastUiEmit = t0;
      for (const fn of this.listeners) fn();
    }
    const t1 = performance.now();
    this.stats.updateMs = 0.9 * this.stats.updateMs + 0.1 * (t1 - t0);
    this.renderer.render(this.scene, this.camera);
    const dt = performance.now() - t0;
    this.recordFrame(time, dt);
  }

  private recordFrame(time: number, dt: number): void {
    const st = this.stats;
    st.frames++;
    this.fpsWindow.push(time);
    while (this.fpsWindow.length > 2 && time - this.fpsWindow[0] > 1000) this.fpsWindow.shift();
    if (this.fpsWindow.length > 1) st.fps = ((this.fpsWindow.length - 1) * 1000) / (time - this.fpsWindow[0]);
    this.frameMsWindow.push(dt);
    if (this.frameMsWindow.length > 120) this.frameMsWindow.shift();
    st.frameMs = this.frameMsWindow.reduce((a, b) => a + b, 0) / this.frameMsWindow.length;
    st.frameMsMax = Math.max(...this.frameMsWindow);
  }

  private drawState(s: P.StateMsg): void {
    const r = this.robot;
    if (!r || !this.hologram.built || s.platforms.length !== r.modules.length) return;
    const pose = poseFromPlatforms(r, s.platforms, s.lengths_mm, s.tip_mm);
    this.hologram.applyPose(pose);
    // the ghost: the IK preview of the target, with the same CC kinematics as the server
    const tg = s.target;
    const showTarget = this.sm.state >= 2 && this.sm.selected && !!tg;
    if (showTarget && tg!.lengths_mm && tg!.lengths_mm.length === this.ghost.built?.modules.reduce((a, m) => a + m.actuators, 0)) {
      const key = tg!.lengths_mm.join(',');
      if (key !== this.ghostKey) {
        this.ghostKey = key;
        this.ghost.applyPose(fkLengths(r, tg!.lengths_mm));
      }
      this.ghost.group.visible = true;
    } else this.ghost.group.visible = false;
    if (this.sm.state >= 2 && this.sm.selected) {
      const from = platformPosition(pose, this.sm.platform);
      // the slider target at once; reachable / closest from the server's preview of that same target
      const preview = showTarget && samePlatform(tg!.platform, this.sm.platform) && distance(tg!.position_mm, this.target) < 0.5 ? tg! : null;
      this.markers.set(this.target, preview ? preview.reachable : true, preview?.closest_mm ?? null, from);
    }
  }

  /** Error between the observed selected platform and the slider target [mm]. */
  localError(): number | null {
    const here = this.observedPlatformPosition(this.sm.platform);
    return here ? distance(here, this.target) : null;
  }

  platformNames(): { value: PlatformSel; label: string }[] {
    const M = this.robot?.modules.length ?? 0;
    const out: { value: PlatformSel; label: string }[] = [{ value: null, label: 'Tip' }];
    for (let i = M; i >= 1; i--) out.push({ value: i, label: `Module ${i} top` });
    return out;
  }
}

function samePlatform(a: number | null | undefined, b: PlatformSel): boolean {
  return (a ?? null) === (b ?? null);
}

function round1(v: number): number {
  return Math.round(v * 10) / 10 + 0; // + 0: no -0
}

export function cloneRobot(r: RobotDescription): RobotDescription {
  return JSON.parse(JSON.stringify(r));
}

function clientName(): string {
  const ua = navigator.userAgent;
  if (/OculusBrowser|Quest/i.test(ua)) return 'quest';
  if (/Edg\//.test(ua) && /Windows NT 10.*ARM|HoloLens/i.test(ua)) return 'hololens';
  if (/Android/i.test(ua)) return 'android';
  return 'browser';
}
