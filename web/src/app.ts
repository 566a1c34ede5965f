/**
 * The application: it wires the connection, the session (session.ts: the state machine, the
 * server's messages, the move heuristics, the geometry draft, the log; pure), the scene
 * (scene/stage.ts), the target sliders, replay and the frame loop. Every server message and user
 * action becomes a session event; the app then makes the scene and the recorder follow the new
 * session. The HTML UI (ui/dom.ts) and the XR panels (xr/) read `session` and call the actions.
 */
import { wsUrl } from './connection';
import { distance, sampleWorkspace, type Pose, type RobotDescription } from './kinematics';
import type { Vec3 } from './geometry';
import { createLink, type Link } from './net/net';
import * as P from './protocol';
import { MoveRecorder, Player } from './replay';
import { Stage, type TransformMode } from './scene/stage';
import {
  START, canMove, isOperator, observedPose, observedPosition, reduce,
  type DraftEdit, type LogLevel, type Session, type SessionEvent, type UserAction,
} from './session';
import { State, can, type PlatformSel, type Snapshot } from './stateMachine';
import { FrameStats } from './stats';
import { TargetSliders } from './target';

export const TOLERANCE_MM = 3;
export const WORKSPACE_SAMPLES = 1500;
/** The page sends `alive` to the network worker this often [ms]. */
const ALIVE_MS = 100;
/** The UI is refreshed at least this often while states arrive [ms]. */
const UI_REFRESH_MS = 100;

export class App {
  readonly stage: Stage;
  readonly stats = new FrameStats();
  readonly recorder = new MoveRecorder();
  readonly target: TargetSliders;
  /** hooks run every frame before rendering (the XR module uses it) */
  readonly frameHooks: ((time: number, frame: XRFrame | undefined) => void)[] = [];
  conn: Link | null = null;
  serverAddress = '';
  token = '';
  /** the reachable points [mm] of each platform 1..M and of the tip (index M) */
  workspace: Float32Array[] = [];
  slidersVisible = true;
  workspaceVisible = true;
  player: Player | null = null;
  private current: Session = START;
  private playStart = 0;
  /** the latest state not drawn yet, and when it arrived */
  private pending: P.StateMsg | null = null;
  private pendingArrival = 0;
  private aliveTimer: ReturnType<typeof setInterval> | null = null;
  private readonly listeners = new Set<() => void>();
  private changeQueued = false;
  private lastUiEmit = 0;

  constructor(canvasHost: HTMLElement) {
    this.stage = new Stage(canvasHost);
    this.target = new TargetSliders((v) => {
      if (isOperator(this.current)) this.conn?.send(P.setTarget(this.sm.platform, v));
    });
    this.stage.onClick((x, y) => {
      if (this.sm.state !== State.Locked) return;
      const p = this.stage.pickAt(x, y);
      if (p !== undefined) this.selectPlatform(p);
    });
    this.stage.renderer.setAnimationLoop((t, f) => this.frame(t, f));
  }

  /** Everything the page knows of the session (immutable: each event makes a new one). */
  get session(): Session {
    return this.current;
  }

  /** The PETER-H state machine's snapshot. */
  get sm(): Snapshot {
    return this.current.machine;
  }

  // =============================================================================== connection ==
  connect(address: string, token: string, role: P.Role = 'operator'): void {
    this.disconnect(true);
    this.serverAddress = address;
    this.token = token;
    this.dispatch({ type: 'connect', role });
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
      onStatus: (status, detail) => this.dispatch({ type: 'status', status, detail }),
    }, worker);
    this.conn.connect();
    if (!this.aliveTimer) this.aliveTimer = setInterval(() => this.conn?.beat(), ALIVE_MS);
  }

  disconnect(quiet = false): void {
    if (!this.conn) return;
    const c = this.conn;
    this.conn = null;
    c.close();
    this.dispatch({ type: 'disconnect', quiet });
  }

  /** Send a message now; false if it could not go (not connected). */
  send(m: P.ClientMessage): boolean {
    return !!this.conn?.send(m);
  }

  private onMessage(m: P.ServerMessage): void {
    if (m.type === 'state') {
      // drawn (and the UI refreshed) in the next animation frame
      this.pending = m;
      this.pendingArrival = performance.now();
      this.stats.stateReceived();
      this.recorder.push(m);
    }
    this.dispatch({ type: 'message', message: m });
  }

  private dispatch(e: SessionEvent): void {
    const before = this.current;
    this.current = reduce(before, e, performance.now());
    if (this.current !== before) this.follow(before, e);
  }

  /** Make the scene, the recorder and the UI follow the session. */
  private follow(before: Session, e: SessionEvent): void {
    const s = this.current;
    if (s.geometry !== before.geometry && s.robot) this.rebuildRobot(s.robot);
    if (s.draft.robot !== before.draft.robot) this.stage.showDraft(s.draft.robot, s.draft.problems.length === 0, s.machine.state);
    if (s.machine !== before.machine)
      this.stage.showMachine(s.machine, s.machine.state !== before.machine.state, !!s.draft.robot, this.workspaceVisible);
    if (s.geometry !== before.geometry && s.machine.selected) this.focusPlatform(s.machine.platform === before.machine.platform);
    if (s.watch.starts !== before.watch.starts) this.recorder.start(before.latest);
    else if (before.watch.running && !s.watch.running) this.recorder.stop(s.watch.lastEnd ?? '');
    const onlyAState = e.type === 'message' && e.message.type === 'state';
    if (!onlyAState || s.machine !== before.machine || s.log !== before.log || s.lease !== before.lease) this.changed();
  }

  private rebuildRobot(r: RobotDescription): void {
    this.workspace = sampleWorkspace(r, WORKSPACE_SAMPLES, 1);
    this.stage.build(r);
    this.stage.frameCamera(r);
  }

  /** The sliders' range and the workspace cloud of the selected platform; the target at its observed position unless kept. */
  private focusPlatform(keepTarget: boolean): void {
    const m = this.sm;
    const M = this.current.robot?.modules.length ?? 0;
    const ws = this.workspace[m.platform == null ? M : m.platform - 1];
    if (ws) {
      this.target.fit(ws);
      this.stage.cloud.set(ws);
    }
    if (!keepTarget || !m.targetSet) {
      const here = this.observedPosition(m.platform);
      if (here) this.target.place(here);
    }
    this.changed();
  }

  // ================================================================================== actions ==
  /** A step of the state diagram: lock, unlock (the menu's "drag"), edit_geometry, select, ... */
  user(action: UserAction): void {
    this.dispatch({ type: 'user', action });
  }

  /** An edit of the geometry draft (State 0). */
  editDraft(edit: DraftEdit): void {
    this.dispatch({ type: 'edit', edit });
  }

  /** State 0 -> 1: apply the edited geometry if needed (then generate on the server's answer), else generate. */
  generate(): void {
    const s = this.current;
    if (!can(s.machine, 'generate') || !s.robot) return;
    if (s.draft.dirty && isOperator(s)) this.sendDraft(true);
    else this.user({ type: 'generate' });
  }

  /** Send the draft geometry without leaving State 0. */
  applyGeometry(): void {
    if (this.current.draft.dirty && isOperator(this.current)) this.sendDraft(false);
  }

  private sendDraft(generate: boolean): void {
    const d = this.current.draft;
    if (!d.robot) return;
    if (d.problems.length) this.note(`the geometry was not sent: ${d.problems[0]}`, 'error');
    else if (!this.send(P.setGeometry(d.robot))) this.note('not connected: the geometry was not sent', 'error');
    else this.dispatch({ type: 'geometry_sent', generate });
  }

  selectPlatform(p: PlatformSel): void {
    const before = this.sm;
    this.user({ type: 'select', platform: p });
    if (this.sm !== before) this.focusPlatform(false);
  }

  /** A slider moved: the target of the selected platform (sent at most every 100 ms, the latest wins). */
  setTargetAxis(axis: 0 | 1 | 2, valueMm: number, final = true): void {
    if (this.sm.state !== State.Locked || !this.sm.selected) return;
    this.target.setAxis(axis, valueMm, final);
    this.user({ type: 'target_set' });
    this.changed();
  }

  setTarget(p: Vec3): void {
    if (this.sm.state !== State.Locked || !this.sm.selected) return;
    this.target.set(p, true);
    this.user({ type: 'target_set' });
    this.changed();
  }

  /** The server's IK says the target is out of reach: take the closest reachable point instead. */
  useClosest(): void {
    const tg = this.current.latest?.target;
    if (tg && !tg.reachable && tg.closest_mm) this.setTarget(tg.closest_mm);
  }

  /** State 2 -> 3. */
  move(): void {
    const s = this.current;
    if (!canMove(s)) {
      if (s.machine.state === State.Locked && !isOperator(s)) this.note('you are watching: take control to move', 'warn');
      else if (s.latest?.mode === 'estop') this.note('e-stop latched: reset it first', 'warn');
      return;
    }
    this.target.cancel();
    if (!this.send(P.move({ platform: s.machine.platform, position_mm: this.target.value, tolerance_mm: TOLERANCE_MM }))) {
      this.note('not connected: move not sent', 'error');
      return;
    }
    this.dispatch({ type: 'move_sent' });
  }

  /** Emergency stop: allowed for everyone, in every state. */
  estop(): void {
    if (!this.send(P.estop())) this.note('E-STOP NOT SENT: not connected to the server. Use the robot\'s hardware stop!', 'error');
    else this.note('e-stop sent: every actuator vents', 'warn');
    this.user({ type: 'estop' });
  }

  toggleSliders(): void {
    this.slidersVisible = !this.slidersVisible;
    this.changed();
  }

  toggleWorkspace(): void {
    this.workspaceVisible = !this.workspaceVisible;
    this.stage.showMachine(this.sm, false, !!this.current.draft.robot, this.workspaceVisible);
    this.changed();
  }

  setTransformMode(mode: TransformMode): void {
    this.stage.setTransformMode(mode);
    this.changed();
  }

  /** Play the last move back on the hologram. */
  replay(): void {
    if (this.sm.state === State.Moving || this.recorder.last.length < 2) return;
    this.player = new Player(this.recorder.last);
    this.playStart = performance.now();
    this.note(`replaying the last move (${this.player.duration.toFixed(1)} s)`, 'info');
  }

  stopReplay(): void {
    this.player = null;
    if (this.current.latest) this.pending = this.current.latest;
    this.changed();
  }

  note(text: string, level: LogLevel = 'info'): void {
    this.dispatch({ type: 'note', text, level });
  }

  // ===================================================================================== view ==
  observedPose(): Pose | null {
    return observedPose(this.current);
  }

  observedPosition(p: PlatformSel): Vec3 | null {
    return observedPosition(this.current, p);
  }

  /** Error between the observed selected platform and the slider target [mm]. */
  localError(): number | null {
    const here = this.observedPosition(this.sm.platform);
    return here ? distance(here, this.target.value) : null;
  }

  onChange(fn: () => void): () => void {
    this.listeners.add(fn);
    return () => this.listeners.delete(fn);
  }

  /** Something the UI shows changed: notify once, in the next frame. */
  changed(): void {
    this.changeQueued = true;
  }

  // ================================================================================ the frame ==
  private frame(time: number, xrFrame?: XRFrame): void {
    const t0 = performance.now();
    if (this.player) {
      const elapsed = (t0 - this.playStart) / 1000;
      const s = this.player.at(elapsed);
      if (s) this.draw(s);
      if (this.player.done(elapsed)) this.stopReplay();
    } else if (this.pending) {
      const s = this.pending;
      this.pending = null;
      this.stats.stateDrawn(t0 - this.pendingArrival);
      this.draw(s);
      if (t0 - this.lastUiEmit > UI_REFRESH_MS) this.changeQueued = true;
    }
    this.conn?.beat(); // the page is alive (the heartbeat itself runs in the network worker)
    for (const hook of this.frameHooks) hook(time, xrFrame);
    if (this.changeQueued) {
      this.changeQueued = false;
      this.lastUiEmit = t0;
      for (const fn of this.listeners) fn();
    }
    this.stats.updated(performance.now() - t0);
    this.stage.render();
    this.stats.frame(time, performance.now() - t0);
  }

  private draw(s: P.StateMsg): void {
    this.stage.drawState(this.current.robot, s, this.sm, this.target.value);
  }
}

function clientName(): string {
  const ua = navigator.userAgent;
  if (/OculusBrowser|Quest/i.test(ua)) return 'quest';
  if (/Edg\//.test(ua) && /Windows NT 10.*ARM|HoloLens/i.test(ua)) return 'hololens';
  if (/Android/i.test(ua)) return 'android';
  return 'browser';
}
