import { describe, expect, it } from 'vitest';
import { INITIAL, STATE_NAMES, State, can, currentStep, generated, locked, transition, type Event, type Snapshot } from '../../src/stateMachine';

const run = (s: Snapshot, ...events: Event[]) => events.reduce(transition, s);
const connected = run(INITIAL, { type: 'connected', operator: true });

describe('PETER-H state machine (0 -> 1 -> 2 -> 3 -> 2)', () => {
  it('names the paper\'s four states, numbered as in the paper', () => {
    expect([State.Configure, State.Place, State.Locked, State.Moving]).toEqual([0, 1, 2, 3]);
    expect(STATE_NAMES[State.Moving]).toBe('State 3: moving');
    expect([State.Configure, State.Place, State.Locked, State.Moving].map(generated)).toEqual([false, true, true, true]);
    expect([State.Configure, State.Place, State.Locked, State.Moving].map(locked)).toEqual([false, false, true, true]);
  });

  it('starts in State 0, not connected', () => {
    expect(INITIAL.state).toBe(State.Configure);
    expect(currentStep(INITIAL)).toBe('connect');
  });

  it('generate needs a connection', () => {
    expect(run(INITIAL, { type: 'generate' }).state).toBe(State.Configure);
    expect(currentStep(connected)).toBe('generate');
    expect(run(connected, { type: 'generate' }).state).toBe(State.Place);
  });

  it('walks the paper\'s diagram and returns to State 2 when the target is reached', () => {
    const seen: State[] = [connected.state];
    let s = connected;
    for (const e of [
      { type: 'generate' }, { type: 'lock' }, { type: 'select', platform: null }, { type: 'target_set' },
      { type: 'move' }, { type: 'move_started' }, { type: 'move_ended', reason: 'reached' },
    ] as Event[]) {
      s = transition(s, e);
      seen.push(s.state);
    }
    expect(seen).toEqual([State.Configure, State.Place, State.Locked, State.Locked, State.Locked, State.Moving, State.Moving, State.Locked]);
    expect(s.lastMoveEnd).toBe('reached');
    expect(s.selected).toBe(true);
    expect(currentStep(s)).toBe('move'); // the target stays set: move again
  });

  it('no shortcuts: lock only from 1, move only from 2 with a selection and a target', () => {
    expect(run(connected, { type: 'lock' }).state).toBe(State.Configure);
    expect(run(connected, { type: 'move' }).state).toBe(State.Configure);
    const s2 = run(connected, { type: 'generate' }, { type: 'lock' });
    expect(s2.state).toBe(State.Locked);
    expect(currentStep(s2)).toBe('select');
    expect(run(s2, { type: 'move' }).state).toBe(State.Locked);
    expect(run(s2, { type: 'select', platform: 1 }, { type: 'move' }).state).toBe(State.Locked);
    const ready = run(s2, { type: 'select', platform: 1 }, { type: 'target_set' });
    expect(currentStep(ready)).toBe('move');
    expect(can(ready, 'move')).toBe(true);
    expect(run(ready, { type: 'move' }).state).toBe(State.Moving);
  });

  it('a viewer can place and watch but not move', () => {
    const v = run(INITIAL, { type: 'connected', operator: false }, { type: 'generate' }, { type: 'lock' }, { type: 'select', platform: null }, { type: 'target_set' });
    expect(v.state).toBe(State.Locked);
    expect(can(v, 'move')).toBe(false);
    expect(run(v, { type: 'lease', operator: true }, { type: 'move' }).state).toBe(State.Moving);
  });

  const moving = run(connected, { type: 'generate' }, { type: 'lock' }, { type: 'select', platform: 2 }, { type: 'target_set' }, { type: 'move' });

  it('every way out of State 3 leads to State 2', () => {
    for (const reason of ['timeout', 'stopped', 'operator_lost', 'estop', 'refused'] as const)
      expect(run(moving, { type: 'move_ended', reason }).state).toBe(State.Locked);
    expect(run(moving, { type: 'estop' }).state).toBe(State.Locked);
    expect(run(moving, { type: 'lease', operator: false }).state).toBe(State.Locked);
  });

  it('a lost connection ends the move and nothing resumes it', () => {
    const s = run(moving, { type: 'disconnected' });
    expect(s.state).toBe(State.Locked);
    expect(s.lastMoveEnd).toBe('disconnected');
    const back = run(s, { type: 'connected', operator: true });
    expect(back.state).toBe(State.Locked);
    expect(back.movePending).toBe(false);
  });

  it('the menu: drag unlocks (2 -> 1), edit geometry returns to 0 and clears the selection', () => {
    const s2 = run(connected, { type: 'generate' }, { type: 'lock' }, { type: 'select', platform: 1 });
    expect(run(s2, { type: 'unlock' }).state).toBe(State.Place);
    const s0 = run(s2, { type: 'edit_geometry' });
    expect(s0.state).toBe(State.Configure);
    expect(s0.selected).toBe(false);
    expect(run(moving, { type: 'edit_geometry' }).state).toBe(State.Moving); // not while moving
  });

  it('selecting another platform asks for a new target', () => {
    const s = run(connected, { type: 'generate' }, { type: 'lock' }, { type: 'select', platform: 1 }, { type: 'target_set' });
    expect(run(s, { type: 'select', platform: 1 }).targetSet).toBe(true);
    expect(run(s, { type: 'select', platform: null }).targetSet).toBe(false);
  });
});
