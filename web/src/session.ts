/**
 * The page's session, as a pure reducer: `reduce(session, event, now)` returns the next session
 * and never touches the DOM, the scene or the socket. It holds the PETER-H state machine
 * (stateMachine.ts), what the server said (welcome, robot, lease, the latest state, the last
 * event and error), the geometry draft (draft.ts), the log, and the move heuristics: what the
 * page concludes about a move from the server's messages, including when an event was missed.
 *
 *  - Our move is running from `move` (State 3) until the server reports its end (`reached`,
 *    `timeout`, `stopped`, `operator_lost`, `estop`), refuses it (an `error` about the move
 *    before `move_started`), the connection is lost, or we lose the lease.
 *  - Missed events: a move the server has not started after MOVE_START_TIMEOUT_MS is refused;
 *    after `move_started`, NOT_MOVING_STATES states in a row whose mode is not `moving` end it
 *    (as `estop` if the robot is in e-stop, else `stopped`).
 *  - Any client's move (viewers watch the operator's) runs from `move_started` to its end event:
 *    `watch.starts` counts the starts and `watch.running` says one runs (the replay recorder
 *    follows them).
 *
 * `now` is the time of the event in ms on the page's monotonic clock (performance.now()); the
 * log keeps it.
 */
import type { ConnStatus } from './connection';
import * as D from './draft';
import { poseFromPlatforms, platformPosition, type ModuleDescription, type Pose, type RobotDescription } from './kinematics';
import type * as P from './protocol';
import {
  INITIAL, STATE_ENTERED, State, can, currentStep, hint as machineHint, locked, transition,
  type Event as MachineEvent, type MoveEnd, type PlatformSel, type Snapshot, type Step,
} from './stateMachine';
import type { Vec3 } from './geometry';

export type LogLevel = 'info' | 'warn' | 'error' | 'ok';
export interface LogEntry { t: number; text: string; level: LogLevel }
/** entries kept in the log */
export const LOG_LENGTH = 50;

/** A move the server has not started this long after we sent it was refused [ms]. */
export const MOVE_START_TIMEOUT_MS = 4000;
/** More states than this in a row that say the robot does not move end a started move. */
export const NOT_MOVING_STATES = 15;

export interface LeaseView { holder: string | null; you: boolean }

export interface MoveWatch {
  /** when our last move was sent [ms] */
  sentAt: number;
  /** states in a row, since our move started, whose mode is not `moving` */
  notMoving: number;
  /** a move (anyone's) has started and has not ended */
  running: boolean;
  /** moves started so far (move_started events) */
  starts: number;
  /** how the last move ended */
  lastEnd: MoveEnd | null;
}

export interface Session {
  machine: Snapshot;
  /** the WebSocket link's status and its detail text */
  link: ConnStatus;
  linkDetail: string;
  /** the role we asked for */
  role: P.Role;
  welcome: P.Welcome | null;
  lease: LeaseView;
  /** the description in force (the server's last `robot`) and its revision */
  robot: RobotDescription | null;
  revision: number;
  /** changes of the robot's geometry (modules, tool offset) seen so far: the scene rebuilds on a change */
  geometry: number;
  draft: D.Draft;
  latest: P.StateMsg | null;
  lastEvent: P.EventMsg | null;
  lastError: P.ErrorMsg | null;
  watch: MoveWatch;
  log: readonly LogEntry[];
}

export const START: Session = {
  machine: INITIAL,
  link: 'idle',
  linkDetail: '',
  role: 'operator',
  welcome: null,
  lease: { holder: null, you: false },
  robot: null,
  revision: -1,
  geometry: 0,
  draft: D.NO_DRAFT,
  latest: null,
  lastEvent: null,
  lastError: null,
  watch: { sentAt: 0, notMoving: 0, running: false, starts: 0, lastEnd: null },
  log: [],
};

/** What the user does to the state diagram itself. */
export type UserAction = Extract<MachineEvent, { type: 'generate' | 'lock' | 'unlock' | 'edit_geometry' | 'select' | 'target_set' | 'estop' }>;

export type DraftEdit =
  | { kind: 'set'; module: number; key: keyof ModuleDescription; value: number }
  | { kind: 'add' }
  | { kind: 'remove'; module: number }
  | { kind: 'revert' };

export type SessionEvent =
  /** a new connection is being opened, asking for this role */
  | { type: 'connect'; role: P.Role }
  /** the link's status changed */
  | { type: 'status'; status: ConnStatus; detail: string }
  | { type: 'message'; message: P.ServerMessage }
  /** the user closed the connection */
  | { type: 'disconnect'; quiet: boolean }
  | { type: 'user'; action: UserAction }
  /** our move went out */
  | { type: 'move_sent' }
  /** set_geometry went out (by Generate: generate when the server answers) */
  | { type: 'geometry_sent'; generate: boolean }
  | { type: 'edit'; edit: DraftEdit }
  | { type: 'note'; text: string; level: LogLevel };

/** The events that end a move on the server. */
const END_KINDS: ReadonlySet<P.EventKind> = new Set(['reached', 'timeout', 'stopped', 'operator_lost', 'estop']);
const WARN_KINDS: ReadonlySet<P.EventKind> = new Set(['timeout', 'operator_lost', 'estop', 'link_lost', 'sensor_invalid', 'recording_stopped']);
/** Error codes that refuse a move we sent. */
const MOVE_REFUSALS: ReadonlySet<P.ErrorCode> = new Set(['unreachable', 'not_ready', 'fault']);

/** How the log shows an event of the server. */
export function eventLevel(kind: P.EventKind): LogLevel {
  return kind === 'reached' ? 'ok' : WARN_KINDS.has(kind) ? 'warn' : 'info';
}

export function reduce(s: Session, e: SessionEvent, now: number): Session {
  const next = step(s, e, now);
  return next === s ? s : settle(s, next, now);
}

function step(s: Session, e: SessionEvent, now: number): Session {
  switch (e.type) {
    case 'connect':
      return { ...s, role: e.role };
    case 'status':
      return onStatus(s, e.status, e.detail, now);
    case 'message':
      return onMessage(s, e.message, now);
    case 'disconnect': {
      const out = lostConnection({ ...s, welcome: null, link: 'idle' });
      return e.quiet ? out : note(out, 'disconnected', 'info', now);
    }
    case 'user':
      return onUser(s, e.action, now);
    case 'move_sent':
      if (!can(s.machine, 'move')) return s;
      return { ...s, machine: transition(s.machine, { type: 'move' }), watch: { ...s.watch, sentAt: now, notMoving: 0 } };
    case 'geometry_sent':
      return { ...s, draft: D.sent(s.draft, e.generate) };
    case 'edit':
      return { ...s, draft: edit(s, e.edit) };
    case 'note':
      return note(s, e.text, e.level, now);
  }
}

/** After every event: say when the state changed; the not-moving count only lives in State 3. */
function settle(before: Session, s: Session, now: number): Session {
  if (s.machine.state !== before.machine.state) s = note(s, STATE_ENTERED[s.machine.state], 'info', now);
  if (s.machine.state !== State.Moving && s.watch.notMoving !== 0) s = { ...s, watch: { ...s.watch, notMoving: 0 } };
  return s;
}

export function note(s: Session, text: string, level: LogLevel, now: number): Session {
  const log = s.log.length >= LOG_LENGTH ? s.log.slice(s.log.length - LOG_LENGTH + 1) : s.log.slice();
  log.push({ t: now, text, level });
  return { ...s, log };
}

function machine(s: Session, e: MachineEvent): Session {
  const m = transition(s.machine, e);
  return m === s.machine ? s : { ...s, machine: m };
}

/** The link is gone: our move ends (never resumed), nothing runs as far as we can know. */
function lostConnection(s: Session): Session {
  const watch = s.watch.running ? { ...s.watch, running: false, lastEnd: 'disconnected' as const } : s.watch;
  return { ...machine(s, { type: 'disconnected' }), lease: { holder: s.lease.holder, you: false }, watch };
}

function onStatus(s: Session, status: ConnStatus, detail: string, now: number): Session {
  const was = s.link;
  let out: Session = { ...s, link: status, linkDetail: detail };
  if (status !== 'open' && s.machine.connected) out = lostConnection(out);
  if (status === 'reconnecting' && was === 'open') out = note(out, 'connection lost: reconnecting (a move is never resumed by itself)', 'warn', now);
  if (status === 'unauthorized') out = note(out, `the server refused the token: ${detail}`, 'error', now);
  if (status === 'open') out = note(out, detail, 'ok', now);
  return out;
}

function onMessage(s: Session, m: P.ServerMessage, now: number): Session {
  switch (m.type) {
    case 'welcome': {
      const operator = m.role === 'operator';
      const out = { ...machine(s, { type: 'connected', operator }), welcome: m, lease: { holder: s.lease.holder, you: operator } };
      return !operator && s.role === 'operator' ? note(out, 'someone else operates: you are watching (take control when it is free)', 'warn', now) : out;
    }
    case 'robot':
      return onRobot(s, m, now);
    case 'lease_state':
      return setLease(s, m.holder, m.you);
    case 'state':
      return onState(s, m, now);
    case 'event':
      return onEvent(s, m, now);
    case 'error':
      return onError(s, m, now);
    default:
      return s;
  }
}

function setLease(s: Session, holder: string | null, you: boolean): Session {
  return { ...machine(s, { type: 'lease', operator: you }), lease: { holder, you } };
}

/** The geometry that the hologram is built from. */
export function geometryKey(r: RobotDescription | null): string {
  return r ? JSON.stringify([r.modules, r.tool_offset_mm ?? 0]) : '';
}

function onRobot(s: Session, m: P.RobotMsg, now: number): Session {
  const changed = s.robot === null || geometryKey(m.robot) !== geometryKey(s.robot);
  let out: Session = { ...s, robot: m.robot, revision: m.revision, draft: D.adoptRobot(s.draft, m.robot) };
  if (changed) {
    out = { ...out, geometry: s.geometry + 1 };
    if (s.machine.state !== State.Configure) out = note(out, `geometry changed (revision ${m.revision}): the hologram was rebuilt`, 'info', now);
    // a selected platform that no longer exists: the tip instead
    const M = m.robot.modules.length;
    if (out.machine.selected && out.machine.platform != null && out.machine.platform > M) out = machine(out, { type: 'select', platform: null });
  }
  if (out.draft.pendingGenerate) out = machine({ ...out, draft: { ...out.draft, pendingGenerate: false } }, { type: 'generate' });
  return out;
}

function onState(s: Session, m: P.StateMsg, now: number): Session {
  let out: Session = { ...s, latest: m };
  if (m.lease) {
    const you = !!m.lease.you, holder = m.lease.holder ?? null;
    if (you !== s.lease.you || holder !== s.lease.holder) out = setLease(out, holder, you);
  }
  // the safety nets of State 3, for an event that never came
  if (out.machine.state !== State.Moving) return out;
  const w = out.watch;
  if (out.machine.movePending) {
    if (now - w.sentAt > MOVE_START_TIMEOUT_MS) return endOurMove(out, 'refused', now, 'the server did not start the move');
    return w.notMoving ? { ...out, watch: { ...w, notMoving: 0 } } : out;
  }
  if (m.mode === 'moving') return w.notMoving ? { ...out, watch: { ...w, notMoving: 0 } } : out;
  const count = w.notMoving + 1;
  if (count > NOT_MOVING_STATES) return endOurMove({ ...out, watch: { ...w, running: false } }, m.mode === 'estop' ? 'estop' : 'stopped', now, `the robot is ${m.mode}`);
  return { ...out, watch: { ...w, notMoving: count } };
}

/** Our move is over (State 3 -> 2); `why` is logged when the page concluded it itself. */
function endOurMove(s: Session, reason: MoveEnd, now: number, why?: string): Session {
  if (s.machine.state !== State.Moving) return s;
  const out = why ? note(s, why, 'warn', now) : s;
  return { ...machine(out, { type: 'move_ended', reason }), watch: { ...out.watch, notMoving: 0, lastEnd: reason } };
}

function onEvent(s: Session, m: P.EventMsg, now: number): Session {
  const out = note({ ...s, lastEvent: m }, `${m.kind}: ${m.message}`, eventLevel(m.kind), now);
  if (m.kind === 'move_started') {
    const w = out.watch;
    return { ...machine(out, { type: 'move_started' }), watch: { ...w, running: true, starts: w.starts + 1, notMoving: 0 } };
  }
  if (END_KINDS.has(m.kind)) {
    const reason = m.kind as MoveEnd;
    return endOurMove({ ...out, watch: { ...out.watch, running: false, lastEnd: reason } }, reason, now);
  }
  return out;
}

function onError(s: Session, m: P.ErrorMsg, now: number): Session {
  const text = m.message.startsWith(`${m.ref ?? m.code}:`) ? m.message : `${m.ref ? m.ref + ': ' : ''}${m.code}: ${m.message}`;
  let out = note({ ...s, lastError: m }, text, 'error', now);
  const aboutMove = m.ref === 'move' || MOVE_REFUSALS.has(m.code);
  if (aboutMove && out.machine.state === State.Moving && out.machine.movePending) out = endOurMove(out, 'refused', now);
  if (m.ref === 'set_geometry' || m.code === 'invalid_geometry') out = { ...out, draft: D.refused(out.draft, m.message) };
  return out;
}

function onUser(s: Session, a: UserAction, now: number): Session {
  if (a.type !== 'generate') return machine(s, a);
  if (!can(s.machine, 'generate') || !s.robot) return s;
  let out = s;
  if (s.draft.dirty && !isOperator(s)) {
    out = note({ ...s, draft: D.revert(s.draft, s.robot) }, 'only the operator can change the geometry: generating the one in force', 'warn', now);
  }
  return machine(out, a);
}

function edit(s: Session, e: DraftEdit): D.Draft {
  switch (e.kind) {
    case 'set': return D.setModuleValue(s.draft, e.module, e.key, e.value);
    case 'add': return D.addModule(s.draft);
    case 'remove': return D.removeModule(s.draft, e.module);
    case 'revert': return D.revert(s.draft, s.robot);
  }
}

// ---- what the page shows ----------------------------------------------------------------------

/** We may command the robot: connected and holding the lease. */
export function isOperator(s: Session): boolean {
  return s.machine.connected && s.lease.you;
}

export function stepOf(s: Session): Step {
  return currentStep(s.machine);
}

/** Move is allowed by the state machine and the robot can take it (no latched e-stop, link ready). */
export function canMove(s: Session): boolean {
  const st = s.latest;
  return can(s.machine, 'move') && !!st && st.mode !== 'estop' && st.mode !== 'unknown' && st.link === 'ready';
}

/** The one line that says what to do now. */
export function hint(s: Session): string {
  if (s.draft.pendingGenerate) return 'Sending the geometry to the server...';
  if (!s.machine.connected && s.link === 'reconnecting') return 'Connection lost: reconnecting...';
  const st = s.latest;
  if (st?.mode === 'estop') return s.lease.you ? 'Emergency stop latched: every actuator vented. Press "Reset after e-stop" to go on.' : 'Emergency stop latched: the operator must reset it.';
  if (locked(s.machine.state) && st && st.link !== 'ready') return `The robot's link is ${st.link}: moves wait until it is ready.`;
  return machineHint(s.machine);
}

export function samePlatform(a: number | null | undefined, b: PlatformSel): boolean {
  return (a ?? null) === (b ?? null);
}

/** The server's IK says the selected platform's target is out of reach (and offers the closest point). */
export function targetUnreachable(s: Session): boolean {
  const tg = s.latest?.target;
  return !!tg && !tg.reachable && !!tg.closest_mm && s.machine.selected && samePlatform(tg.platform, s.machine.platform);
}

/** The robot's frames from the latest state (null before a state that fits the robot). */
export function observedPose(s: Session): Pose | null {
  const st = s.latest, r = s.robot;
  if (!st || !r || st.platforms.length !== r.modules.length) return null;
  return poseFromPlatforms(r, st.platforms, st.lengths_mm, st.tip_mm);
}

export function observedPosition(s: Session, p: PlatformSel): Vec3 | null {
  const pose = observedPose(s);
  return pose ? platformPosition(pose, p) : null;
}

/** The platforms a user can select, tip first, then the modules from the top. */
export function platformNames(r: RobotDescription | null): { value: PlatformSel; label: string }[] {
  const M = r?.modules.length ?? 0;
  const out: { value: PlatformSel; label: string }[] = [{ value: null, label: 'Tip' }];
  for (let i = M; i >= 1; i--) out.push({ value: i, label: `Module ${i} top` });
  return out;
}
