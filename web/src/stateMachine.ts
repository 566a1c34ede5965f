/**
 * The PETER-H state diagram (the paper, Fig. "PETER-H State Diagram"), exactly:
 *
 *   State 0  connected: configure the robot's geometric parameters
 *      | generate
 *   State 1  a virtual robot is generated; drag and rotate it freely
 *      | lock
 *   State 2  locked: a platform can be selected and its target set with the sliders
 *      | move
 *   State 3  moving under closed loop until within tolerance (3 mm)
 *      | reached (or timeout / stopped / operator lost / e-stop / refused)
 *   back to State 2
 *
 * Around it: the menu's "drag" unlocks (2 -> 1), "edit geometric parameters" returns to 0 from
 * 1 or 2; losing the connection ends a move (3 -> 2, never resumed) and blocks 0 -> 1 until
 * connected again. Pure: `transition(s, event)` returns a new snapshot, no side effects.
 */

/** The paper's four states; the values are the paper's numbers (shown as "State 0" ... "State 3"). */
export enum State {
  /** connected: configure the robot's geometric parameters */
  Configure = 0,
  /** a virtual robot is generated: drag and rotate it freely */
  Place = 1,
  /** locked: select a platform and set its target */
  Locked = 2,
  /** moving under closed loop until within tolerance */
  Moving = 3,
}

export const STATE_NAMES: Record<State, string> = {
  [State.Configure]: 'State 0: configure',
  [State.Place]: 'State 1: place the robot',
  [State.Locked]: 'State 2: locked, set a target',
  [State.Moving]: 'State 3: moving',
};

/** What the log says on entering a state. */
export const STATE_ENTERED: Record<State, string> = {
  [State.Configure]: 'State 0',
  [State.Place]: 'State 1: robot generated, drag it into place',
  [State.Locked]: 'State 2: locked',
  [State.Moving]: 'State 3: moving',
};

/** A virtual robot exists (States 1, 2, 3): the hologram is shown. */
export const generated = (s: State): boolean => s !== State.Configure;
/** The hologram is locked in place (States 2, 3): platforms, targets and the workspace are shown. */
export const locked = (s: State): boolean => s === State.Locked || s === State.Moving;

/** `null` selects the tip; a number 1..M an upper platform. */
export type PlatformSel = number | null;

export interface Snapshot {
  state: State;
  connected: boolean;
  /** we hold the operator lease */
  operator: boolean;
  /** a platform is selected (state 2, 3) */
  selected: boolean;
  platform: PlatformSel;
  /** a target has been set for the selected platform */
  targetSet: boolean;
  /** in state 3: move sent, move_started not yet seen */
  movePending: boolean;
  /** the last reason the machine left state 3 (for the UI) */
  lastMoveEnd: MoveEnd | null;
}

export type MoveEnd = 'reached' | 'timeout' | 'stopped' | 'operator_lost' | 'estop' | 'refused' | 'disconnected' | 'lost';

export type Event =
  | { type: 'connected'; operator: boolean }
  | { type: 'disconnected' }
  | { type: 'lease'; operator: boolean }
  | { type: 'generate' }
  | { type: 'lock' }
  | { type: 'unlock' }
  | { type: 'edit_geometry' }
  | { type: 'select'; platform: PlatformSel }
  | { type: 'target_set' }
  | { type: 'move' }
  | { type: 'move_started' }
  | { type: 'move_ended'; reason: MoveEnd }
  | { type: 'estop' };

export const INITIAL: Snapshot = {
  state: State.Configure,
  connected: false,
  operator: false,
  selected: false,
  platform: null,
  targetSet: false,
  movePending: false,
  lastMoveEnd: null,
};

/** Is the event allowed in this snapshot (would it change anything)? */
export function can(s: Snapshot, type: Event['type']): boolean {
  switch (type) {
    case 'generate':
      return s.state === State.Configure && s.connected;
    case 'lock':
      return s.state === State.Place;
    case 'unlock':
      return s.state === State.Locked;
    case 'edit_geometry':
      return s.state === State.Place || s.state === State.Locked;
    case 'select':
    case 'target_set':
      return s.state === State.Locked;
    case 'move':
      return s.state === State.Locked && s.connected && s.operator && s.selected && s.targetSet;
    case 'move_started':
    case 'move_ended':
      return s.state === State.Moving;
    default:
      return true;
  }
}

export function transition(s: Snapshot, e: Event): Snapshot {
  switch (e.type) {
    case 'connected':
      return { ...s, connected: true, operator: e.operator };
    case 'disconnected':
      // a move never survives a lost connection, and is never resumed by itself
      if (s.state === State.Moving) return { ...s, connected: false, state: State.Locked, movePending: false, lastMoveEnd: 'disconnected' };
      return { ...s, connected: false };
    case 'lease':
      if (!e.operator && s.state === State.Moving) return { ...s, operator: false, state: State.Locked, movePending: false, lastMoveEnd: 'lost' };
      return { ...s, operator: e.operator };
    case 'generate':
      return can(s, 'generate') ? { ...s, state: State.Place } : s;
    case 'lock':
      return can(s, 'lock') ? { ...s, state: State.Locked } : s;
    case 'unlock':
      return can(s, 'unlock') ? { ...s, state: State.Place } : s;
    case 'edit_geometry':
      return can(s, 'edit_geometry') ? { ...s, state: State.Configure, selected: false, platform: null, targetSet: false } : s;
    case 'select':
      if (!can(s, 'select')) return s;
      if (s.selected && s.platform === e.platform) return s;
      return { ...s, selected: true, platform: e.platform, targetSet: false };
    case 'target_set':
      return can(s, 'target_set') && s.selected ? { ...s, targetSet: true } : s;
    case 'move':
      return can(s, 'move') ? { ...s, state: State.Moving, movePending: true, lastMoveEnd: null } : s;
    case 'move_started':
      return s.state === State.Moving ? { ...s, movePending: false } : s;
    case 'move_ended':
      return s.state === State.Moving ? { ...s, state: State.Locked, movePending: false, lastMoveEnd: e.reason } : s;
    case 'estop':
      return s.state === State.Moving ? { ...s, state: State.Locked, movePending: false, lastMoveEnd: 'estop' } : s;
  }
}

export type Step = 'connect' | 'generate' | 'lock' | 'select' | 'target' | 'move' | 'moving';

export const STEPS: { id: Step; label: string }[] = [
  { id: 'connect', label: 'Connect' },
  { id: 'generate', label: 'Generate' },
  { id: 'lock', label: 'Lock' },
  { id: 'select', label: 'Select platform' },
  { id: 'move', label: 'Move' },
];

/** The next thing the user should do (the step indicator). */
export function currentStep(s: Snapshot): Step {
  if (s.state === State.Moving) return 'moving';
  if (!s.connected && s.state === State.Configure) return 'connect';
  if (s.state === State.Configure) return 'generate';
  if (s.state === State.Place) return 'lock';
  if (!s.selected) return 'select';
  if (!s.targetSet) return 'target';
  return 'move';
}

/** Index into STEPS of the current step ('target' belongs to 'Select platform' -> 'Move'). */
export function stepIndex(step: Step): number {
  switch (step) {
    case 'connect': return 0;
    case 'generate': return 1;
    case 'lock': return 2;
    case 'select': return 3;
    case 'target': return 4;
    case 'move': return 4;
    case 'moving': return 5;
  }
}

export function hint(s: Snapshot): string {
  switch (currentStep(s)) {
    case 'connect': return 'Connect to the softtwin server (address + token).';
    case 'generate': return 'Check the geometry, then press Generate to create the virtual robot.';
    case 'lock': return 'Drag / rotate the hologram where you want it, then press Lock.';
    case 'select': return 'Select a platform: click it on the hologram, or pick one from the list (Tip).';
    case 'target': return s.operator ? 'Set the target with the X/Y/Z sliders (the ghost shows where the robot will go).' : 'You are watching: take control to set a target.';
    case 'move': return s.operator ? (s.connected ? 'Press Move (or M). Space / Esc = emergency stop.' : 'Reconnecting... the move button returns when connected.') : 'You are watching: take control to move the robot.';
    case 'moving': return s.movePending ? 'Move requested...' : 'Moving under closed loop until within tolerance. Space / Esc = emergency stop.';
  }
}
