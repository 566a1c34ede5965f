import { describe, expect, it } from 'vitest';
import type { RobotDescription } from '../../src/kinematics';
import type * as P from '../../src/protocol';
import {
  LOG_LENGTH, MOVE_START_TIMEOUT_MS, NOT_MOVING_STATES, START, canMove, eventLevel, hint, isOperator, observedPose,
  platformNames, reduce, stepOf, targetUnreachable, type Session, type SessionEvent,
} from '../../src/session';
import { State } from '../../src/stateMachine';

// ---- the server's side of a conversation -------------------------------------------------------
const ROBOT: RobotDescription = {
  name: 'PETER', tool_offset_mm: 0,
  modules: [
    { actuators: 3, radius_mm: 30, platform_height_mm: 5, length_min_mm: 46, length_max_mm: 60, tof_offset_mm: 0, imu_frame: 'world' },
    { actuators: 3, radius_mm: 30, platform_height_mm: 5, length_min_mm: 46, length_max_mm: 60, tof_offset_mm: 0, imu_frame: 'world' },
  ],
};
const welcome = (role: P.Role = 'operator'): P.Welcome => ({ type: 'welcome', protocol: 1, session: 's1', role, observers: ['cc'], observer: 'cc' });
const robotMsg = (robot = ROBOT, revision = 1): P.RobotMsg => ({ type: 'robot', robot, revision });
const state = (mode: P.Mode = 'idle', extra: Partial<P.StateMsg> = {}): P.StateMsg => ({
  type: 'state', seq: 1, t_s: 0, link: 'ready', mode, valid: true, tip_mm: [0, 0, 110],
  platforms: [{ position_mm: [0, 0, 53], normal: [0, 0, 1] }, { position_mm: [0, 0, 111], normal: [0, 0, 1] }],
  lengths_mm: [53, 53, 53, 53, 53, 53], sensors: [], target: null, error_mm: null, observer: 'cc', lease: { holder: 's1', you: true },
  ...extra,
});
const event = (kind: P.EventKind, message = ''): P.EventMsg => ({ type: 'event', kind, message: message || kind });
const error = (code: P.ErrorCode, ref?: string, message = 'no'): P.ErrorMsg => ({ type: 'error', code, message, ...(ref ? { ref } : {}) });

const msg = (message: P.ServerMessage): SessionEvent => ({ type: 'message', message });
const user = (action: Extract<SessionEvent, { type: 'user' }>['action']): SessionEvent => ({ type: 'user', action });
/** events at time 0 unless given as [event, time] */
const run = (s: Session, ...events: (SessionEvent | [SessionEvent, number])[]) =>
  events.reduce((acc, e) => (Array.isArray(e) ? reduce(acc, e[0], e[1]) : reduce(acc, e, 0)), s);
const texts = (s: Session) => s.log.map((l) => l.text);
const last = (s: Session) => s.log[s.log.length - 1];

const connected = run(START, { type: 'status', status: 'open', detail: 'connected to ws://h/ws' }, msg(welcome()), msg(robotMsg()), msg(state()));
const placed = run(connected, user({ type: 'generate' }));
const locked = run(placed, user({ type: 'lock' }));
const ready = run(locked, user({ type: 'select', platform: null }), user({ type: 'target_set' }));
const sent = run(ready, [{ type: 'move_sent' }, 1000]);
const moving = run(sent, [msg(event('move_started')), 1100]);

describe('the session: connection and lease', () => {
  it('starts in State 0, not connected, knowing nothing of the server', () => {
    expect(START.machine.state).toBe(State.Configure);
    expect(START.machine.connected).toBe(false);
    expect([START.robot, START.latest, START.welcome]).toEqual([null, null, null]);
    expect(stepOf(START)).toBe('connect');
  });

  it('a welcome as operator connects us and gives us the lease', () => {
    expect(connected.machine.connected).toBe(true);
    expect(connected.lease.you).toBe(true);
    expect(isOperator(connected)).toBe(true);
    expect(texts(connected)).toContain('connected to ws://h/ws');
  });

  it('a welcome as viewer when we asked to operate says that someone else operates', () => {
    const s = run(START, { type: 'connect', role: 'operator' }, msg(welcome('viewer')));
    expect(isOperator(s)).toBe(false);
    expect(last(s)).toMatchObject({ level: 'warn', text: expect.stringContaining('someone else operates') });
    expect(run(START, { type: 'connect', role: 'viewer' }, msg(welcome('viewer'))).log).toEqual([]);
  });

  it('the lease follows lease_state, and the lease field of every state', () => {
    const lost = run(connected, msg({ type: 'lease_state', holder: 's2', you: false }));
    expect(lost.lease).toEqual({ holder: 's2', you: false });
    expect(lost.machine.operator).toBe(false);
    const back = run(lost, msg(state('idle', { lease: { holder: 's1', you: true } })));
    expect(back.lease).toEqual({ holder: 's1', you: true });
    expect(back.machine.operator).toBe(true);
  });

  it('a lost link while moving ends the move as disconnected, and reconnecting does not resume it', () => {
    const s = run(moving, { type: 'status', status: 'reconnecting', detail: 'connection lost' });
    expect(s.machine.state).toBe(State.Locked);
    expect(s.machine.lastMoveEnd).toBe('disconnected');
    expect(s.lease.you).toBe(false);
    expect(s.watch.running).toBe(false);
    expect(texts(s)).toContain('connection lost: reconnecting (a move is never resumed by itself)');
    const again = run(s, { type: 'status', status: 'open', detail: 'connected' }, msg(welcome()));
    expect(again.machine.state).toBe(State.Locked);
    expect(again.machine.movePending).toBe(false);
  });

  it('a refused token is logged as an error', () => {
    const s = run(START, { type: 'status', status: 'unauthorized', detail: 'bad token' });
    expect(last(s)).toMatchObject({ level: 'error', text: 'the server refused the token: bad token' });
  });

  it('closing the connection: not connected, the link idle, the welcome gone, logged unless quiet', () => {
    const s = run(moving, { type: 'disconnect', quiet: false });
    expect([s.machine.connected, s.link, s.welcome, s.machine.state]).toEqual([false, 'idle', null, State.Locked]);
    expect(texts(s)).toContain('disconnected');
    expect(texts(run(connected, { type: 'disconnect', quiet: true }))).not.toContain('disconnected');
  });
});

describe('the session: the robot and its geometry draft', () => {
  it('the first robot fills the draft and counts as a change of geometry', () => {
    expect(connected.robot).toBe(ROBOT);
    expect(connected.revision).toBe(1);
    expect(connected.geometry).toBe(1);
    expect(connected.draft).toMatchObject({ robot: ROBOT, dirty: false, problems: [] });
    expect(connected.draft.robot).not.toBe(ROBOT); // a copy to edit
  });

  it('a new revision with the same geometry does not rebuild the scene', () => {
    const s = run(connected, msg(robotMsg({ ...ROBOT, name: 'renamed' }, 2)));
    expect(s.revision).toBe(2);
    expect(s.geometry).toBe(connected.geometry);
  });

  it('a new geometry while locked is logged, and a selected platform that is gone becomes the tip', () => {
    const on2 = run(locked, user({ type: 'select', platform: 2 }));
    const s = run(on2, msg(robotMsg({ ...ROBOT, modules: [ROBOT.modules[0]] }, 2)));
    expect(s.geometry).toBe(on2.geometry + 1);
    expect(texts(s)).toContain('geometry changed (revision 2): the hologram was rebuilt');
    expect(s.machine).toMatchObject({ selected: true, platform: null });
  });

  it('an edit makes the draft dirty, and the server\'s robot no longer overwrites it', () => {
    const s = run(connected, { type: 'edit', edit: { kind: 'set', module: 1, key: 'length_max_mm', value: 59 } });
    expect(s.draft.dirty).toBe(true);
    expect(s.draft.robot!.modules[1].length_max_mm).toBe(59);
    expect(run(s, msg(robotMsg(ROBOT, 2))).draft.robot!.modules[1].length_max_mm).toBe(59);
  });

  it('Generate with an edited draft waits for the server\'s answer, then adopts it and goes to State 1', () => {
    const edited = run(connected, { type: 'edit', edit: { kind: 'remove', module: -1 } }, { type: 'geometry_sent', generate: true });
    expect(edited.draft.pendingGenerate).toBe(true);
    expect(edited.machine.state).toBe(State.Configure);
    expect(hint(edited)).toBe('Sending the geometry to the server...');
    const answer = { ...ROBOT, modules: [ROBOT.modules[0]] };
    const s = run(edited, msg(robotMsg(answer, 2)));
    expect(s.draft).toMatchObject({ robot: answer, dirty: false, pendingGenerate: false });
    expect(s.machine.state).toBe(State.Place);
    expect(texts(s)).toContain('State 1: robot generated, drag it into place');
  });

  it('a refused geometry stops the waiting, keeps the edits and shows the server\'s reason', () => {
    const edited = run(connected, { type: 'edit', edit: { kind: 'add' } }, { type: 'geometry_sent', generate: true });
    const s = run(edited, msg(error('invalid_geometry', 'set_geometry', 'modules[2]: too many')));
    expect(s.draft).toMatchObject({ dirty: true, pendingGenerate: false, serverError: 'modules[2]: too many' });
    expect(s.draft.robot!.modules).toHaveLength(3);
    expect(s.machine.state).toBe(State.Configure);
    expect(run(s, { type: 'geometry_sent', generate: false }).draft.serverError).toBe('');
  });

  it('a viewer\'s Generate drops its edits and generates the geometry in force', () => {
    const viewer = run(START, msg(welcome('viewer')), msg(robotMsg()), { type: 'edit', edit: { kind: 'add' } });
    const s = run(viewer, user({ type: 'generate' }));
    expect(s.draft).toMatchObject({ dirty: false, robot: ROBOT });
    expect(s.machine.state).toBe(State.Place);
    expect(texts(s)).toContain('only the operator can change the geometry: generating the one in force');
  });

  it('edits that the schema refuses are the draft\'s problems, and revert clears them', () => {
    const bad = run(connected, { type: 'edit', edit: { kind: 'set', module: 0, key: 'radius_mm', value: 0 } });
    expect(bad.draft.problems).toEqual(['modules[0].radius_mm: must be >= 1']);
    const back = run(bad, { type: 'edit', edit: { kind: 'revert' } });
    expect(back.draft).toMatchObject({ dirty: false, problems: [], robot: ROBOT });
  });

  it('a robot keeps at least one module, and values that are not numbers are ignored', () => {
    const one = run(connected, { type: 'edit', edit: { kind: 'remove', module: 0 } });
    expect(run(one, { type: 'edit', edit: { kind: 'remove', module: 0 } }).draft).toBe(one.draft);
    expect(run(connected, { type: 'edit', edit: { kind: 'set', module: 0, key: 'radius_mm', value: NaN } }).draft).toBe(connected.draft);
    expect(run(connected, { type: 'edit', edit: { kind: 'set', module: 0, key: 'actuators', value: 4.4 } }).draft.robot!.modules[0].actuators).toBe(4);
  });
});

describe('the session: the diagram, driven by the user', () => {
  it('generate, lock, select, target, move: State 0 -> 1 -> 2 -> 3, each state entered is logged', () => {
    expect([placed.machine.state, locked.machine.state, ready.machine.state, sent.machine.state])
      .toEqual([State.Place, State.Locked, State.Locked, State.Moving]);
    expect(texts(sent)).toEqual(expect.arrayContaining(['State 1: robot generated, drag it into place', 'State 2: locked', 'State 3: moving']));
    expect(sent.machine.movePending).toBe(true);
    expect(sent.watch.sentAt).toBe(1000);
  });

  it('a move that the diagram does not allow changes nothing', () => {
    expect(run(locked, { type: 'move_sent' })).toBe(locked);
    expect(run(START, user({ type: 'generate' }))).toBe(START);
  });
});

describe('the session: the move heuristics', () => {
  it('move_started: the move runs, no longer pending, and is counted for the recorder', () => {
    expect(moving.machine).toMatchObject({ state: State.Moving, movePending: false });
    expect(moving.watch).toMatchObject({ running: true, starts: 1 });
    expect(last(moving)).toMatchObject({ text: 'move_started: move_started', level: 'info' });
  });

  it('reached ends our move: back to State 2, the last move reached', () => {
    const s = run(moving, msg(event('reached', 'within 3 mm')));
    expect(s.machine).toMatchObject({ state: State.Locked, lastMoveEnd: 'reached' });
    expect(s.watch).toMatchObject({ running: false, lastEnd: 'reached' });
    expect(s.log.find((l) => l.text === 'reached: within 3 mm')?.level).toBe('ok');
  });

  it('every end event ends the move with its own reason', () => {
    for (const kind of ['timeout', 'stopped', 'operator_lost', 'estop'] as const)
      expect(run(moving, msg(event(kind))).machine).toMatchObject({ state: State.Locked, lastMoveEnd: kind });
  });

  it('an error about the move before it started refuses it', () => {
    expect(run(sent, msg(error('unreachable'))).machine).toMatchObject({ state: State.Locked, lastMoveEnd: 'refused' });
    expect(run(sent, msg(error('busy', 'move'))).machine.lastMoveEnd).toBe('refused');
    expect(run(sent, msg(error('rate_limited', 'set_target'))).machine.state).toBe(State.Moving);
  });

  it('an error once the move runs does not end it', () => {
    expect(run(moving, msg(error('unreachable'))).machine.state).toBe(State.Moving);
  });

  it(`a move the server has not started ${MOVE_START_TIMEOUT_MS} ms after it was sent is refused, and says why`, () => {
    const waiting = run(sent, [msg(state('idle')), 1000 + MOVE_START_TIMEOUT_MS]);
    expect(waiting.machine.state).toBe(State.Moving);
    const s = run(sent, [msg(state('idle')), 1001 + MOVE_START_TIMEOUT_MS]);
    expect(s.machine).toMatchObject({ state: State.Locked, lastMoveEnd: 'refused' });
    expect(texts(s)).toContain('the server did not start the move');
  });

  it(`a missed end: ${NOT_MOVING_STATES} states that do not move keep the move, one more ends it as stopped`, () => {
    const idle = Array.from({ length: NOT_MOVING_STATES }, () => msg(state('stopped')));
    const s = run(moving, ...idle);
    expect(s.machine.state).toBe(State.Moving);
    expect(s.watch.notMoving).toBe(NOT_MOVING_STATES);
    const end = run(s, msg(state('stopped')));
    expect(end.machine).toMatchObject({ state: State.Locked, lastMoveEnd: 'stopped' });
    expect(end.watch).toMatchObject({ running: false, notMoving: 0 });
    expect(texts(end)).toContain('the robot is stopped');
  });

  it('a missed end while the robot is in e-stop ends the move as estop', () => {
    const s = run(moving, ...Array.from({ length: NOT_MOVING_STATES + 1 }, () => msg(state('estop'))));
    expect(s.machine.lastMoveEnd).toBe('estop');
  });

  it('one state that moves starts the count again', () => {
    const s = run(moving, msg(state('idle')), msg(state('idle')), msg(state('moving')));
    expect(s.watch.notMoving).toBe(0);
  });

  it('a viewer sees the operator\'s move run and end (for replay), its own state unchanged', () => {
    const viewer = run(START, msg(welcome('viewer')), msg(robotMsg()), user({ type: 'generate' }), user({ type: 'lock' }));
    const watching = run(viewer, msg(event('move_started')));
    expect(watching.watch).toMatchObject({ running: true, starts: 1 });
    expect(watching.machine).toBe(viewer.machine);
    const done = run(watching, msg(event('reached')));
    expect(done.watch).toMatchObject({ running: false, lastEnd: 'reached' });
    expect(done.machine).toBe(viewer.machine);
  });

  it('our e-stop ends our move at once; the server\'s estop event then ends the running move', () => {
    const s = run(moving, user({ type: 'estop' }));
    expect(s.machine).toMatchObject({ state: State.Locked, lastMoveEnd: 'estop' });
    expect(run(s, msg(event('estop'))).watch.running).toBe(false);
  });

  it('losing the lease while moving ends our move as lost', () => {
    const s = run(moving, msg({ type: 'lease_state', holder: 's2', you: false }));
    expect(s.machine).toMatchObject({ state: State.Locked, lastMoveEnd: 'lost' });
  });
});

describe('the session: what the page shows', () => {
  it('the hint: sending, reconnecting, a latched e-stop, a link that is not ready, else the diagram\'s', () => {
    expect(hint(run(connected, { type: 'geometry_sent', generate: true }))).toBe('Sending the geometry to the server...');
    expect(hint(run(connected, { type: 'status', status: 'reconnecting', detail: '' }))).toBe('Connection lost: reconnecting...');
    expect(hint(run(connected, msg(state('estop'))))).toMatch(/^Emergency stop latched: every actuator vented/);
    expect(hint(run(connected, msg(state('estop', { lease: { holder: 's2', you: false } }))))).toBe('Emergency stop latched: the operator must reset it.');
    expect(hint(run(locked, msg(state('idle', { link: 'connecting' }))))).toBe('The robot\'s link is connecting: moves wait until it is ready.');
    expect(hint(locked)).toMatch(/^Select a platform/);
  });

  it('Move needs the diagram\'s permission, a state, a ready link and no e-stop', () => {
    expect(canMove(ready)).toBe(true);
    expect(canMove(locked)).toBe(false);
    expect(canMove(run(ready, msg(state('estop'))))).toBe(false);
    expect(canMove(run(ready, msg(state('unknown'))))).toBe(false);
    expect(canMove(run(ready, msg(state('idle', { link: 'unknown' }))))).toBe(false);
  });

  it('an unreachable target is offered its closest point only for the selected platform', () => {
    const target = { platform: null, position_mm: [0, 0, 300] as [number, number, number], reachable: false, closest_mm: [0, 0, 120] as [number, number, number] };
    expect(targetUnreachable(run(ready, msg(state('idle', { target }))))).toBe(true);
    expect(targetUnreachable(run(ready, msg(state('idle', { target: { ...target, platform: 1 } }))))).toBe(false);
    expect(targetUnreachable(run(ready, msg(state('idle', { target: { ...target, reachable: true } }))))).toBe(false);
  });

  it('the log says reached as ok, trouble as a warning, the rest as information', () => {
    expect([eventLevel('reached'), eventLevel('timeout'), eventLevel('estop'), eventLevel('recording_stopped'), eventLevel('geometry')])
      .toEqual(['ok', 'warn', 'warn', 'warn', 'info']);
  });

  it(`the log keeps the last ${LOG_LENGTH} entries with their times`, () => {
    let s = START;
    for (let k = 0; k < LOG_LENGTH + 5; k++) s = reduce(s, { type: 'note', text: `n${k}`, level: 'info' }, k);
    expect(s.log).toHaveLength(LOG_LENGTH);
    expect(s.log[0]).toEqual({ t: 5, text: 'n5', level: 'info' });
    expect(last(s).text).toBe(`n${LOG_LENGTH + 4}`);
  });

  it('the platforms to select: the tip first, then the modules from the top', () => {
    expect(platformNames(ROBOT)).toEqual([{ value: null, label: 'Tip' }, { value: 2, label: 'Module 2 top' }, { value: 1, label: 'Module 1 top' }]);
  });

  it('the observed pose waits for a state that fits the robot', () => {
    expect(observedPose(run(START, msg(state())))).toBeNull();
    expect(observedPose(connected)!.tip).toEqual([0, 0, 110]);
    expect(observedPose(run(connected, msg(state('idle', { platforms: [] }))))).toBeNull();
  });

  it('a pong or anything unknown changes nothing', () => {
    expect(run(connected, msg({ type: 'pong', id: 1 }))).toBe(connected);
  });
});
