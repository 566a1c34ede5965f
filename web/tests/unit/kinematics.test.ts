import { describe, expect, it } from 'vitest';
import {
  arcFromLengths, arcPosition, bendRotation, fkLengths, lengthsFromArc, minimalRotation, poseFromPlatforms,
  sampleWorkspace, bounds, elongation, type RobotDescription,
} from '../../src/kinematics';

const close = (a: ArrayLike<number>, b: ArrayLike<number>, eps = 1e-9) => {
  expect(a.length).toBe(b.length);
  for (let i = 0; i < a.length; i++) expect(Math.abs(a[i] - b[i])).toBeLessThan(eps);
};

const ROBOT: RobotDescription = {
  name: 't',
  tool_offset_mm: 7,
  modules: [
    { actuators: 3, radius_mm: 30, platform_height_mm: 5, length_min_mm: 46, length_max_mm: 60 },
    { actuators: 4, radius_mm: 25, platform_height_mm: 8, length_min_mm: 40, length_max_mm: 70 },
  ],
};
const L = [50, 55, 60, 45, 52, 61, 58];

describe('CC kinematics, by hand from the formulas', () => {
  it('arc of module 1: s = mean, k = -2/(n r) sum l cos/sin', () => {
    const arc = arcFromLengths([50, 55, 60], 3, 30);
    const c = 50 * 1 + 55 * Math.cos((2 * Math.PI) / 3) + 60 * Math.cos((4 * Math.PI) / 3);
    const s = 0 + 55 * Math.sin((2 * Math.PI) / 3) + 60 * Math.sin((4 * Math.PI) / 3);
    expect(arc.s).toBeCloseTo(55, 12);
    expect(arc.kx).toBeCloseTo((-2 / 90) * c, 12);
    expect(arc.ky).toBeCloseTo((-2 / 90) * s, 12);
    // -2/90 * (50 - 27.5 - 30) = 1/6, -2/90 * (55 - 60) * sqrt(3)/2 = sqrt(3)/18
    expect(arc.kx).toBeCloseTo(1 / 6, 12);
    expect(arc.ky).toBeCloseTo(Math.sqrt(3) / 18, 12);
    close(lengthsFromArc(arc, 3, 30), [50, 55, 60], 1e-9);
  });

  it('arc end p = s [kx I, ky I, sin t / t] and the bend about [-ky, kx, 0]', () => {
    const kx = 1 / 6, ky = Math.sqrt(3) / 18, s = 55;
    const t = Math.hypot(kx, ky);
    const I = (1 - Math.cos(t)) / (t * t);
    close(arcPosition({ s, kx, ky }), [s * kx * I, s * ky * I, (s * Math.sin(t)) / t], 1e-9);
    const R = bendRotation(kx, ky);
    // the bend takes e_z to n = [kx/t sin t, ky/t sin t, cos t] and leaves the axis fixed
    close([R[0][2], R[1][2], R[2][2]], [(kx / t) * Math.sin(t), (ky / t) * Math.sin(t), Math.cos(t)], 1e-12);
    const w = [-ky / t, kx / t, 0];
    close([0, 1, 2].map((i) => R[i][0] * w[0] + R[i][1] * w[1] + R[i][2] * w[2]), w, 1e-12);
    // orthonormal
    for (let i = 0; i < 3; i++)
      for (let j = 0; j < 3; j++) {
        const d = R[0][i] * R[0][j] + R[1][i] * R[1][j] + R[2][i] * R[2][j];
        expect(d).toBeCloseTo(i === j ? 1 : 0, 12);
      }
  });

  it('straight module: p = [0, 0, l], R = I', () => {
    const pose = fkLengths({ name: 's', modules: [ROBOT.modules[0]] }, [50, 50, 50]);
    close(pose.upperP[0], [0, 0, 50], 1e-12);
    close(pose.upperR[0].flat(), [1, 0, 0, 0, 1, 0, 0, 0, 1], 1e-12);
    close(pose.tip, [0, 0, 50], 1e-12);
  });

  it('chains modules: lower_{i+1} = upper_i + d n_i, tip = upper_N + tool n_N', () => {
    const pose = fkLengths(ROBOT, L);
    const n0 = [pose.upperR[0][0][2], pose.upperR[0][1][2], pose.upperR[0][2][2]];
    close(pose.lowerP[1], [0, 1, 2].map((c) => pose.upperP[0][c] + 5 * n0[c]), 1e-12);
    const n1 = [pose.upperR[1][0][2], pose.upperR[1][1][2], pose.upperR[1][2][2]];
    close(pose.tip, [0, 1, 2].map((c) => pose.upperP[1][c] + 7 * n1[c]), 1e-12);
  });

  it('matches the server (softtwin.model.kinematics.fk_lengths) to 1e-9 mm', () => {
    // numbers printed by src/softtwin/kinematics.py for this robot and these lengths
    const pose = fkLengths(ROBOT, L);
    close(pose.upperP[0], [4.569204695561946, 2.6380315609651763, 54.66112198815797]);
    close(pose.upperP[1], [22.58095523671282, 11.305764992656036, 109.82201693377327]);
    close(pose.lowerP[1], [5.397403513564341, 3.1161923714813864, 59.568814822591065]);
    close(pose.tip, [25.83302518572751, 12.738856014627988, 115.85279558743474]);
    close(pose.upperR[1].flat(), [
      0.8843254705092691, -0.046179705529113324, 0.464581421287813,
      -0.05652483575129985, 0.9771855914523777, 0.20472728885313618,
      -0.4634365168519294, -0.20730594457253573, 0.8615398076659256,
    ]);
  });

  it('frames from observed platforms (positions + normals) equal the CC frames', () => {
    const fk = fkLengths(ROBOT, L);
    const platforms = fk.upperP.map((p, i) => ({ position_mm: p, normal: [fk.upperR[i][0][2], fk.upperR[i][1][2], fk.upperR[i][2][2]] as [number, number, number] }));
    const pose = poseFromPlatforms(ROBOT, platforms, L);
    for (let i = 0; i < 2; i++) {
      close(pose.upperR[i].flat(), fk.upperR[i].flat(), 1e-9);
      close(pose.lowerP[i], fk.lowerP[i], 1e-9);
    }
    close(pose.tip, fk.tip, 1e-9);
  });

  it('minimal rotation maps a to b, also for opposite vectors', () => {
    const a = [0, 0, 1], b = [0.6, 0, 0.8];
    const R = minimalRotation(a, b);
    close([R[0][2], R[1][2], R[2][2]], b, 1e-12);
    const R2 = minimalRotation(a, [0, 0, -1]);
    close([R2[0][2], R2[1][2], R2[2][2]], [0, 0, -1], 1e-12);
  });

  it('workspace: reproducible samples inside the reach of the robot', () => {
    const ws = sampleWorkspace(ROBOT, 200, 7);
    expect(ws.length).toBe(3);
    expect(ws[2].length).toBe(600);
    expect(Array.from(sampleWorkspace(ROBOT, 200, 7)[2])).toEqual(Array.from(ws[2]));
    const b = bounds(ws[0]);
    expect(b.min[2]).toBeGreaterThan(40);
    expect(b.max[2]).toBeLessThan(61);
    const bt = bounds(ws[2]);
    expect(bt.max[2]).toBeLessThan(60 + 5 + 70 + 7 + 1e-6);
  });

  it('elongation is 0 at the minimum, 1 at the maximum, clamped', () => {
    const m = ROBOT.modules[0];
    expect(elongation(46, m)).toBe(0);
    expect(elongation(60, m)).toBe(1);
    expect(elongation(53, m)).toBeCloseTo(0.5);
    expect(elongation(80, m)).toBe(1);
    expect(elongation(NaN, m)).toBe(0);
  });
});
