/**
 * The check of a robot description before it is sent (the geometry editor's Apply / Generate):
 * ajv against `robot_description` of protocol/ws/schema.json, the same schema the server and the
 * Python tests validate `set_geometry` with, so the rules live in one place. Each problem names
 * the field in the server's notation (`modules[0].radius_mm`) and what is wrong with it.
 *
 * One rule cannot be written in JSON Schema (a bound that depends on another field) and is
 * checked here after the schema: length_max_mm > length_min_mm.
 */
import Ajv2020, { type ErrorObject } from 'ajv/dist/2020';
import schema from '../../protocol/ws/schema.json';

const ROBOT_DESCRIPTION = `${schema.$id}#/$defs/robot_description`;

const ajv = new Ajv2020({ allErrors: true, strict: false });
ajv.addSchema(schema);
const check = ajv.getSchema(ROBOT_DESCRIPTION)!;

/** `/modules/0/radius_mm` -> `modules[0].radius_mm` */
export function fieldPath(pointer: string): string {
  let out = '';
  for (const raw of pointer.split('/').slice(1)) {
    const part = raw.replace(/~1/g, '/').replace(/~0/g, '~');
    out += /^\d+$/.test(part) ? `[${part}]` : out ? `.${part}` : part;
  }
  return out;
}

const join = (path: string, key: string) => (path ? `${path}.${key}` : key);
const TYPE_NAMES: Record<string, string> = {
  number: 'a number', integer: 'an integer', string: 'a string', object: 'an object', array: 'a list', boolean: 'true or false',
};

/** One ajv error as "field: what is wrong". */
export function describeError(e: ErrorObject): string {
  const at = fieldPath(e.instancePath);
  const p = e.params as Record<string, unknown>;
  switch (e.keyword) {
    case 'required':
      return `${join(at, String(p.missingProperty))}: missing`;
    case 'additionalProperties':
      return `${join(at, String(p.additionalProperty))}: unknown key`;
    case 'type':
      return `${at || 'robot'}: must be ${String(p.type).split(',').map((t) => TYPE_NAMES[t] ?? t).join(' or ')}`;
    case 'enum':
      return `${at}: must be one of ${(p.allowedValues as unknown[]).map((v) => JSON.stringify(v)).join(', ')}`;
    case 'minimum':
    case 'maximum':
    case 'exclusiveMinimum':
    case 'exclusiveMaximum':
      return `${at}: must be ${p.comparison} ${p.limit}`;
    case 'minItems':
      return `${at}: needs at least ${p.limit}`;
    case 'maxItems':
      return `${at}: at most ${p.limit}`;
    case 'minLength':
      return `${at}: must not be empty`;
    case 'maxLength':
      return `${at}: at most ${p.limit} characters`;
    default:
      return `${at || 'robot'}: ${e.message ?? e.keyword}`;
  }
}

/** Every problem of a robot description (the schema's, then the cross-field rule); [] = none. */
export function robotProblems(description: unknown): string[] {
  const out = check(description) ? [] : (check.errors ?? []).map(describeError);
  const modules = (description as { modules?: unknown } | null)?.modules;
  if (Array.isArray(modules))
    modules.forEach((m, i) => {
      const lo = (m as Record<string, unknown> | null)?.length_min_mm, hi = (m as Record<string, unknown> | null)?.length_max_mm;
      if (typeof lo === 'number' && typeof hi === 'number' && !(hi > lo))
        out.push(`modules[${i}].length_max_mm: must be > length_min_mm (${lo})`);
    });
  return [...new Set(out)];
}
