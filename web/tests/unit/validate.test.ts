import { describe, expect, it } from 'vitest';
import { readFileSync } from 'node:fs';
import { fileURLToPath } from 'node:url';
import { problemsOf } from '../../src/draft';
import type { RobotDescription } from '../../src/kinematics';
import { fieldPath, robotProblems } from '../../src/validate';

const read = (p: string) => JSON.parse(readFileSync(fileURLToPath(new URL(`../../../protocol/${p}`, import.meta.url)), 'utf8'));
const examples = read('ws/examples.json').examples as { name: string; valid: boolean; message: { type: string; robot?: unknown } }[];
const shipped = (read('kinematics/vectors.json').robots as { source: string; robot: RobotDescription }[]);

const PETER: RobotDescription = shipped.find((r) => r.source === 'robots/peter.toml')!.robot;
/** PETER with module `i` changed (undefined deletes the key) */
const withModule = (i: number, change: Record<string, unknown>): unknown => ({
  ...PETER,
  modules: PETER.modules.map((m, k) => {
    if (k !== i) return m;
    const out: Record<string, unknown> = { ...m, ...change };
    for (const key of Object.keys(change)) if (change[key] === undefined) delete out[key];
    return out;
  }),
});

describe('draft validation against protocol/ws/schema.json (robot_description)', () => {
  it('a valid description passes: every robot in robots/', () => {
    expect(shipped.length).toBeGreaterThanOrEqual(4);
    for (const r of shipped) expect(robotProblems(r.robot), r.source).toEqual([]);
  });

  const refusals: [string, unknown, string][] = [
    ['fewer than 3 actuators', withModule(0, { actuators: 2 }), 'modules[0].actuators: must be >= 3'],
    ['more than 32 actuators', withModule(1, { actuators: 33 }), 'modules[1].actuators: must be <= 32'],
    ['a fractional actuator count', withModule(0, { actuators: 3.5 }), 'modules[0].actuators: must be an integer'],
    ['a radius of 0', withModule(0, { radius_mm: 0 }), 'modules[0].radius_mm: must be >= 1'],
    ['a radius that is text', withModule(0, { radius_mm: '30' }), 'modules[0].radius_mm: must be a number'],
    ['a negative platform height', withModule(1, { platform_height_mm: -1 }), 'modules[1].platform_height_mm: must be >= 0'],
    ['a minimum length of 0', withModule(0, { length_min_mm: 0 }), 'modules[0].length_min_mm: must be >= 1'],
    ['a radius past the sane range (the server\'s too)', withModule(0, { radius_mm: 2000 }), 'modules[0].radius_mm: must be <= 1000'],
    ['a maximum length not above the minimum', withModule(1, { length_max_mm: 46 }), 'modules[1].length_max_mm: must be > length_min_mm (46)'],
    ['a missing key', withModule(0, { length_max_mm: undefined }), 'modules[0].length_max_mm: missing'],
    ['an unknown module key', withModule(0, { colour: 'red' }), 'modules[0].colour: unknown key'],
    ['an unknown IMU frame', withModule(0, { imu_frame: 'up' }), 'modules[0].imu_frame: must be one of "world", "parent"'],
    ['no modules', { ...PETER, modules: [] }, 'modules: needs at least 1'],
    ['more than 200 modules', { ...PETER, modules: Array(201).fill(PETER.modules[0]) }, 'modules: at most 200'],
    ['an empty name', { ...PETER, name: '' }, 'name: must not be empty'],
    ['no name', { modules: PETER.modules }, 'name: missing'],
    ['a tool offset that is text', { ...PETER, tool_offset_mm: 'x' }, 'tool_offset_mm: must be a number'],
    ['not an object at all', [1, 2], 'robot: must be an object'],
  ];
  for (const [what, description, problem] of refusals)
    it(`refuses ${what}, naming the field: "${problem}"`, () => {
      const problems = robotProblems(description);
      expect(problems).toContain(problem);
      const field = problem.slice(0, problem.indexOf(':'));
      for (const p of problems) expect(p.startsWith(`${field}:`), p).toBe(true); // no other field blamed
    });

  it('lists every problem of a description at once', () => {
    const bad = { ...PETER, modules: [{ ...PETER.modules[0], radius_mm: -1, length_max_mm: 10 }, PETER.modules[1]] };
    expect(robotProblems(bad)).toEqual(['modules[0].radius_mm: must be >= 1', 'modules[0].length_max_mm: must be > length_min_mm (46)']);
  });

  const geometry = examples.filter((e) => e.message.type === 'set_geometry');
  it('protocol/ws/examples.json has set_geometry examples, valid and invalid', () => {
    expect(geometry.some((e) => e.valid) && geometry.some((e) => !e.valid)).toBe(true);
  });
  for (const ex of geometry)
    it(`agrees with the example "${ex.name}" (${ex.valid ? 'valid' : 'invalid'})`, () => {
      expect(robotProblems(ex.message.robot).length === 0).toBe(ex.valid);
    });

  it('the draft is checked as Apply would send it (set_geometry keeps only the schema\'s module keys)', () => {
    expect(problemsOf(withModule(0, { colour: 'red' }) as RobotDescription)).toEqual([]);
    expect(problemsOf(withModule(0, { actuators: 2 }) as RobotDescription)).toEqual(['modules[0].actuators: must be >= 3']);
    expect(problemsOf(null)).toEqual([]);
  });

  it('writes JSON pointers as the server names fields', () => {
    expect(fieldPath('/modules/0/radius_mm')).toBe('modules[0].radius_mm');
    expect(fieldPath('/name')).toBe('name');
    expect(fieldPath('')).toBe('');
    expect(fieldPath('/a~1b/c~0d')).toBe('a/b.c~d');
  });
});
