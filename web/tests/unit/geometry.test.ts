import { describe, expect, it } from 'vitest';
import { Vector3 } from 'three';
import { robotToThree, threeToRobot, robotDirToThree, threeDirToRobot, robotRotationToThree, robotToThreeMatrix, robotBufferToThree, ROBOT_TO_THREE_ROTATION } from '../../src/geometry';
import { bendRotation } from '../../src/kinematics';

describe('robot frame (Z up, mm) <-> three.js (Y up, m)', () => {
  it('maps the axes: +Z up -> +Y, +X -> +X, +Y -> -Z; mm -> m', () => {
    expect(robotToThree([0, 0, 1000]).toArray()).toEqual([0, 1, -0]);
    expect(robotToThree([1000, 0, 0]).toArray()).toEqual([1, 0, -0]);
    expect(robotToThree([0, 1000, 0]).toArray()).toEqual([0, 0, -1]);
    const v = robotToThree([12, -34, 56]);
    expect(v.x).toBeCloseTo(0.012);
    expect(v.y).toBeCloseTo(0.056);
    expect(v.z).toBeCloseTo(0.034);
  });

  it('is a proper rotation (right-handed kept): det = +1, x cross y = z', () => {
    const C = ROBOT_TO_THREE_ROTATION;
    const det = C[0][0] * (C[1][1] * C[2][2] - C[1][2] * C[2][1]) - C[0][1] * (C[1][0] * C[2][2] - C[1][2] * C[2][0]) + C[0][2] * (C[1][0] * C[2][1] - C[1][1] * C[2][0]);
    expect(det).toBe(1);
    const x = robotDirToThree([1, 0, 0]), y = robotDirToThree([0, 1, 0]), z = robotDirToThree([0, 0, 1]);
    const c = new Vector3().crossVectors(x, y);
    expect(c.distanceTo(z)).toBeLessThan(1e-12);
  });

  it('round-trips positions and directions', () => {
    const p: [number, number, number] = [3.5, -7.25, 110];
    const back = threeToRobot(robotToThree(p));
    back.forEach((v, i) => expect(v).toBeCloseTo(p[i], 12));
    const d = threeDirToRobot(robotDirToThree([0.1, 0.2, 0.97]));
    expect(d[0]).toBeCloseTo(0.1);
    expect(d[1]).toBeCloseTo(0.2);
    expect(d[2]).toBeCloseTo(0.97);
  });

  it('rotations: a platform rotated by R has its local +Y along the converted normal', () => {
    const R = bendRotation(0.2, -0.1);
    const q = robotRotationToThree(R);
    const up = new Vector3(0, 1, 0).applyQuaternion(q);
    const n = robotDirToThree([R[0][2], R[1][2], R[2][2]]);
    expect(up.distanceTo(n)).toBeLessThan(1e-6);
    // and local +X (three) = the platform's x axis converted
    const xLocal = new Vector3(1, 0, 0).applyQuaternion(q);
    expect(xLocal.distanceTo(robotDirToThree([R[0][0], R[1][0], R[2][0]]))).toBeLessThan(1e-6);
  });

  it('the Matrix4 and the buffer conversion agree with robotToThree', () => {
    const m = robotToThreeMatrix();
    const p: [number, number, number] = [10, 20, 30];
    expect(new Vector3(...p).applyMatrix4(m).distanceTo(robotToThree(p))).toBeLessThan(1e-12);
    const buf = robotBufferToThree([10, 20, 30, -1, -2, -3]);
    expect(Array.from(buf)).toEqual(Array.from(new Float32Array([0.01, 0.03, -0.02, -0.001, -0.003, 0.002])));
  });
});
