import { describe, expect, it } from 'vitest';
import Ajv2020 from 'ajv/dist/2020';
import { readFileSync } from 'node:fs';
import { fileURLToPath } from 'node:url';
import * as P from '../../src/protocol';

const dir = fileURLToPath(new URL('../../../protocol/ws/', import.meta.url));
const schema = JSON.parse(readFileSync(dir + 'schema.json', 'utf8'));
const examples = JSON.parse(readFileSync(dir + 'examples.json', 'utf8')).examples as {
  name: string; direction: string; valid: boolean; message: unknown;
}[];
const ajv = new Ajv2020({ allErrors: true, strict: false });
const validate = ajv.compile(schema);
const ok = (m: unknown) => {
  const v = validate(m);
  if (!v) throw new Error(`${JSON.stringify(m)}: ${ajv.errorsText(validate.errors)}`);
  return v;
};

const ROBOT = (examples.find((e) => e.name === 'robot')!.message as P.RobotMsg).robot;

describe('protocol/ws examples against schema.json', () => {
  it('has examples of both directions, valid and invalid', () => {
    expect(examples.length).toBeGreaterThan(20);
    expect(examples.some((e) => !e.valid)).toBe(true);
  });
  for (const ex of examples) {
    it(`${ex.valid ? 'accepts' : 'refuses'} "${ex.name}"`, () => {
      expect(validate(ex.message)).toBe(ex.valid);
    });
  }
});

describe('message builders produce schema-valid messages', () => {
  const cases: [string, P.ClientMessage][] = [
    ['hello', P.hello('Zx9-3kq')],
    ['hello viewer', P.hello('t', 'viewer', 'x'.repeat(200))],
    ['heartbeat', P.heartbeat()],
    ['lease acquire', P.lease('acquire')],
    ['lease release', P.lease('release')],
    ['set_geometry', P.setGeometry(ROBOT)],
    ['set_target tip', P.setTarget(null, [5, -3, 110])],
    ['set_target platform', P.setTarget(1, new Float32Array([2, 0, 53]))],
    ['move', P.move()],
    ['move full', P.move({ platform: 2, position_mm: [5, -3, 110], tolerance_mm: 3 })],
    ['stop', P.stop()],
    ['estop', P.estop()],
    ['reset', P.reset()],
    ['set_observer', P.setObserver('rigid')],
    ['ping', P.ping(7)],
  ];
  for (const [name, m] of cases) it(name, () => expect(ok(JSON.parse(P.encode(m))), name).toBe(true));

  it('set_geometry keeps only the keys the schema allows, numbers as numbers', () => {
    const edited = {
      ...ROBOT,
      actuator: { gain: 1 },
      modules: [
        { ...ROBOT.modules[0], actuators: 4.0, radius_mm: '35' as unknown as number, colour: 'red' } as unknown as P.RobotMsg['robot']['modules'][0],
        ROBOT.modules[1],
      ],
    };
    const m = P.setGeometry(edited);
    expect(ok(m)).toBe(true);
    expect(m.robot.modules[0]).not.toHaveProperty('colour');
    expect(m.robot.modules[0].radius_mm).toBe(35);
    expect(m.robot.actuator).toEqual({ gain: 1 });
  });

  it('a target for the tip carries no platform (null/absent = tip)', () => {
    expect(P.setTarget(null, [0, 0, 100])).not.toHaveProperty('platform');
    expect(P.move({ platform: null })).toEqual({ type: 'move' });
  });

  it('decode accepts objects with a type only', () => {
    expect(P.decode('{"type":"pong","id":1}')).toEqual({ type: 'pong', id: 1 });
    expect(P.decode('[1]')).toBeNull();
    expect(P.decode('nope')).toBeNull();
    expect(P.decode('{"x":1}')).toBeNull();
  });
});
