/**
 * The geometry editor's draft (State 0, "edit geometric parameters"): the description in force
 * with the user's edits, whether it differs from the server's, the problems the server would
 * refuse it for (validate.ts: the schema) and the server's own refusal. Pure: every function
 * returns a new Draft.
 */
import type { ModuleDescription, RobotDescription } from './kinematics';
import * as P from './protocol';
import { robotProblems } from './validate';

export interface Draft {
  /** the edited description (null until the server sent its robot) */
  robot: RobotDescription | null;
  /** edited since the description in force */
  dirty: boolean;
  /** what `robotProblems` says of the set_geometry it would send ([] = none) */
  problems: readonly string[];
  /** set_geometry was sent by Generate: generate once the server answers with the new robot */
  pendingGenerate: boolean;
  /** the server's refusal of the last set_geometry ('' = none) */
  serverError: string;
}

export const NO_DRAFT: Draft = { robot: null, dirty: false, problems: [], pendingGenerate: false, serverError: '' };

export function cloneRobot(r: RobotDescription): RobotDescription {
  return JSON.parse(JSON.stringify(r));
}

/** The problems of what Apply would send for this description. */
export function problemsOf(robot: RobotDescription | null): string[] {
  return robot ? robotProblems(P.setGeometry(robot).robot) : [];
}

function edited(d: Draft, robot: RobotDescription): Draft {
  return { ...d, robot, dirty: true, problems: problemsOf(robot) };
}

/** The server's description replaces the draft unless the user is editing it (or it is the answer to Generate). */
export function adoptRobot(d: Draft, robot: RobotDescription): Draft {
  if (d.dirty && !d.pendingGenerate) return d;
  return { ...d, robot: cloneRobot(robot), dirty: false, problems: problemsOf(robot), serverError: '' };
}

/** Back to the description in force. */
export function revert(d: Draft, robot: RobotDescription | null): Draft {
  if (!robot) return d;
  return { ...d, robot: cloneRobot(robot), dirty: false, problems: problemsOf(robot), serverError: '' };
}

/** One value of module i (actuators are rounded to a whole number); non-numbers are ignored. */
export function setModuleValue(d: Draft, i: number, key: keyof ModuleDescription, value: number): Draft {
  const r = d.robot;
  if (!r || !r.modules[i] || !Number.isFinite(value)) return d;
  const m = { ...r.modules[i], [key]: key === 'actuators' ? Math.round(value) : value };
  return edited(d, { ...r, modules: r.modules.map((x, k) => (k === i ? m : x)) });
}

/** A copy of the last module on top. */
export function addModule(d: Draft): Draft {
  const r = d.robot;
  if (!r || !r.modules.length) return d;
  return edited(d, { ...r, modules: [...r.modules, { ...r.modules[r.modules.length - 1] }] });
}

/** Remove module i (the last one for i < 0); a robot keeps at least one module. */
export function removeModule(d: Draft, i = -1): Draft {
  const r = d.robot;
  if (!r || r.modules.length <= 1) return d;
  const k = i < 0 ? r.modules.length - 1 : i;
  return edited(d, { ...r, modules: r.modules.filter((_, j) => j !== k) });
}

/** set_geometry went out (with Generate: generate on the answer). */
export function sent(d: Draft, generate: boolean): Draft {
  return { ...d, pendingGenerate: generate, serverError: '' };
}

/** The server refused the geometry. */
export function refused(d: Draft, message: string): Draft {
  return { ...d, pendingGenerate: false, serverError: message };
}
