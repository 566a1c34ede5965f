import { describe, expect, it } from 'vitest';
import { readFileSync } from 'node:fs';
import { fileURLToPath } from 'node:url';
import { Vector3 } from 'three';
import { robotDirToThree, robotToThree } from '../../src/geometry';
import { fkLengths, poseFromPlatforms, zAxis, type RobotDescription } from '../../src/kinematics';
import { PLATFORM_THICKNESS_MM, RobotView } from '../../src/scene/robotView';

/**
 * protocol/kinematics/vectors.json: actuator lengths -> every platform and the tip, computed by
 * the server's softtwin.model.kinematics (make_vectors.py). Robot frame, Z up, mm, as in Python; only
 * the renderer's checks below convert to three.js (Y up, m).
 */
type V3 = [number, number, number];
interface Case { name: string; lengths_mm: number[]; lower_mm: V3[]; platforms: { position_mm: V3; normal: V3; rotation: [V3, V3, V3] }[]; tip_mm: V3 }
const V = JSON.parse(readFileSync(fileURLToPath(new URL('../../../protocol/kinematics/vectors.json', import.meta.url)), 'utf8')) as {
  version: number; tolerance_mm: number; robots: { name: string; source: string; robot: RobotDescription; cases: Case[] }[];
};
const TOL = V.tolerance_mm;
const maxDiff = (a: ArrayLike<number>, b: ArrayLike<number>) => {
  expect(a.length).toBe(b.length);
  let d = 0;
  for (let i = 0; i < a.length; i++) d = Math.max(d, Math.abs(a[i] - b[i]));
  return d;
};
let worst = 0;
const near = (a: ArrayLike<number>, b: ArrayLike<number>, tol = TOL) => {
  const d = maxDiff(a, b);
  worst = Math.max(worst, d);
  expect(d).toBeLessThanOrEqual(tol);
};

describe('kinematics.ts reproduces the server\'s forward kinematics (protocol/kinematics/vectors.json)', () => {
  it(`holds vectors for several robots, to be met within ${TOL} mm`, () => {
    expect(V.version).toBe(1);
    expect(TOL).toBeLessThanOrEqual(1e-6);
    expect(V.robots.map((r) => r.source)).toEqual(expect.arrayContaining(['robots/peter.toml', 'robots/square-4.toml']));
  });

  for (const r of V.robots)
    describe(`${r.name} (${r.source})`, () => {
      for (const c of r.cases)
        it(`${c.name}: every platform's position and normal, the lower platforms and the tip`, () => {
          const pose = fkLengths(r.robot, c.lengths_mm);
          c.platforms.forEach((p, i) => {
            near(pose.upperP[i], p.position_mm);
            near(zAxis(pose.upperR[i]), p.normal);
            near(pose.upperR[i].flat(), p.rotation.flat());
            near(pose.lowerP[i], c.lower_mm[i]);
          });
          near(pose.tip, c.tip_mm);
        });

      it('the hologram\'s frames from observed platforms (what a state carries) equal the server\'s', () => {
        for (const c of r.cases) {
          const pose = poseFromPlatforms(r.robot, c.platforms.map((p) => ({ position_mm: p.position_mm, normal: p.normal })), c.lengths_mm);
          c.platforms.forEach((p, i) => {
            near(pose.upperR[i].flat(), p.rotation.flat(), 1e-9);
            near(pose.lowerP[i], c.lower_mm[i]);
          });
          near(pose.tip, c.tip_mm);
        }
      });
    });

  it('the renderer draws them in three.js\'s frame (Y up, m): platforms along their normals, the tip where it is', () => {
    const r = V.robots.find((x) => x.source === 'robots/square-4.toml')!;
    const view = new RobotView();
    view.build(r.robot);
    const up = new Vector3();
    for (const c of r.cases) {
      view.applyPose(fkLengths(r.robot, c.lengths_mm));
      const tip = view.group.getObjectByName('tip')!;
      expect(tip.position.distanceTo(robotToThree(c.tip_mm))).toBeLessThan(1e-9);
      c.platforms.forEach((p, i) => {
        const plate = view.group.getObjectByName(`m${i + 1}-upper`)!;
        up.set(0, 1, 0).applyQuaternion(plate.quaternion);
        expect(up.distanceTo(robotDirToThree(p.normal))).toBeLessThan(1e-9);
        // the plate's centre: the platform's, half a plate along the normal
        const centre = robotToThree(p.position_mm).addScaledVector(up, PLATFORM_THICKNESS_MM / 2000);
        expect(plate.position.distanceTo(centre)).toBeLessThan(1e-9);
      });
    }
  });

  it('the largest difference seen is only the file\'s own rounding (1e-9 mm), far below the tolerance', () => {
    expect(worst).toBeLessThan(1e-8);
  });
});
