/**
 * The robot as a hologram: platforms as polygons (one vertex per actuator), actuators as tubes
 * coloured by elongation between their limits (green = length_min, red = length_max), the tip.
 * The same class draws the ghost (the IK preview of the target), translucent and single-coloured.
 * Input: a Pose in the robot frame (kinematics.ts); geometry.ts converts to three.js.
 */
import {
  BufferGeometry, Color, CylinderGeometry, Group, InstancedMesh, Material, Matrix4, Mesh, MeshBasicMaterial,
  MeshStandardMaterial, Object3D, Quaternion, SphereGeometry, Vector3,
} from 'three';
import { robotRotationToThree, robotToThree, MM_PER_M } from '../geometry';
import { add, anchors, elongation, matVec, type Pose, type RobotDescription } from '../kinematics';

export interface RobotViewOptions {
  ghost?: boolean;
  color?: number;
  opacity?: number;
}

/** Elongation 0..1 -> green .. yellow .. red. */
export function elongationColor(e: number, out = new Color()): Color {
  const t = Math.min(1, Math.max(0, e));
  return out.setHSL((1 - t) * (120 / 360), 0.85, 0.5);
}

/** Thickness of the drawn platform plates [mm]; an upper plate lies above its frame, a lower one below (their centres half of it along the normal). */
export const PLATFORM_THICKNESS_MM = 3;
const UP = new Vector3(0, 1, 0);

export class RobotView {
  readonly group = new Group();
  /** meshes that can be picked: userData.platform = 1..M (upper platform) or 0 = the tip */
  readonly pickables: Object3D[] = [];
  private robot: RobotDescription | null = null;
  private lower: Mesh[] = [];
  private upper: Mesh[] = [];
  private tip: Mesh | null = null;
  private tubes: InstancedMesh | null = null;
  private anchorCache: [number, number, number][][] = [];
  private readonly materials: Material[] = [];
  private readonly geometries: BufferGeometry[] = [];
  private readonly platformMat: MeshStandardMaterial | MeshBasicMaterial;
  private readonly selectedMat: MeshStandardMaterial | MeshBasicMaterial;
  private readonly tubeMat: MeshStandardMaterial | MeshBasicMaterial;
  private readonly tipMat: MeshStandardMaterial | MeshBasicMaterial;
  private selected: number | null | undefined = undefined;
  private readonly ghost: boolean;
  // scratch
  private readonly m4 = new Matrix4();
  private readonly q = new Quaternion();
  private readonly v = new Vector3();
  private readonly a = new Vector3();
  private readonly b = new Vector3();
  private readonly s = new Vector3();
  private readonly c = new Color();

  constructor(opts: RobotViewOptions = {}) {
    this.ghost = !!opts.ghost;
    this.group.name = this.ghost ? 'ghost' : 'hologram';
    if (this.ghost) {
      const common = { transparent: true, opacity: opts.opacity ?? 0.28, depthWrite: false, color: opts.color ?? 0x55ccff };
      this.platformMat = new MeshBasicMaterial(common);
      this.selectedMat = new MeshBasicMaterial({ ...common, color: 0xffee55, opacity: 0.45 });
      this.tubeMat = new MeshBasicMaterial(common);
      this.tipMat = new MeshBasicMaterial({ ...common, opacity: 0.5 });
    } else {
      this.platformMat = new MeshStandardMaterial({ color: 0x9fb3c8, roughness: 0.55, metalness: 0.1, transparent: true, opacity: 0.92 });
      this.selectedMat = new MeshStandardMaterial({ color: 0xffd33d, emissive: 0x664400, roughness: 0.4 });
      this.tubeMat = new MeshStandardMaterial({ color: 0xffffff, roughness: 0.45, metalness: 0.05 });
      this.tipMat = new MeshStandardMaterial({ color: 0xff55aa, emissive: 0x330011, roughness: 0.3 });
    }
    this.materials.push(this.platformMat, this.selectedMat, this.tubeMat, this.tipMat);
  }

  get built(): RobotDescription | null {
    return this.robot;
  }

  /** (Re)build the meshes for a robot description. */
  build(robot: RobotDescription): void {
    this.clear();
    this.robot = robot;
    const M = robot.modules.length;
    let nAct = 0;
    this.anchorCache = robot.modules.map((m) => anchors(m));
    for (let i = 0; i < M; i++) {
      const m = robot.modules[i];
      nAct += m.actuators;
      const R = m.radius_mm * 1.3 / MM_PER_M;
      // polygon with a vertex at each actuator angle (thetaStart pi/2: see geometry.ts, x -> x, y -> -z)
      const geo = new CylinderGeometry(R, R, PLATFORM_THICKNESS_MM / MM_PER_M, Math.max(3, m.actuators), 1, false, Math.PI / 2);
      this.geometries.push(geo);
      const lo = new Mesh(geo, this.platformMat);
      lo.name = `m${i + 1}-lower`;
      const up = new Mesh(geo, this.platformMat);
      up.name = `m${i + 1}-upper`;
      up.userData.platform = i + 1;
      this.lower.push(lo);
      this.upper.push(up);
      this.group.add(lo, up);
      this.pickables.push(up);
    }
    const tubeR = Math.min(6, Math.max(2, 0.12 * Math.min(...robot.modules.map((m) => m.radius_mm))));
    const cyl = new CylinderGeometry(1, 1, 1, this.ghost ? 8 : 12, 1, false);
    this.geometries.push(cyl);
    this.tubes = new InstancedMesh(cyl, this.tubeMat, nAct);
    this.tubes.name = 'actuators';
    this.tubes.userData.radiusMm = tubeR;
    this.tubes.frustumCulled = false;
    for (let k = 0; k < nAct; k++) this.tubes.setColorAt(k, this.ghost ? this.c.set(0xffffff) : this.c.set(0x888888));
    this.group.add(this.tubes);
    const tipGeo = new SphereGeometry((tubeR * 1.6) / MM_PER_M, 16, 12);
    this.geometries.push(tipGeo);
    this.tip = new Mesh(tipGeo, this.tipMat);
    this.tip.name = 'tip';
    this.tip.userData.platform = 0;
    this.group.add(this.tip);
    this.pickables.push(this.tip);
    this.setSelected(this.selected ?? undefined);
  }

  /** Highlight platform k (1..M), the tip (null) or nothing (undefined). */
  setSelected(platform: number | null | undefined): void {
    this.selected = platform;
    this.upper.forEach((m, i) => (m.material = platform === i + 1 ? this.selectedMat : this.platformMat));
    if (this.tip) this.tip.material = platform === null ? this.selectedMat : this.tipMat;
    if (this.tip) this.tip.scale.setScalar(platform === null ? 1.6 : 1);
  }

  /** Place every part from a pose in the robot frame. */
  applyPose(pose: Pose): void {
    const robot = this.robot;
    if (!robot || !this.tubes) return;
    const M = Math.min(robot.modules.length, pose.upperP.length);
    const tubeR = (this.tubes.userData.radiusMm as number) / MM_PER_M;
    let k = 0;
    for (let i = 0; i < M; i++) {
      const m = robot.modules[i];
      this.place(this.lower[i], pose.lowerP[i], pose.lowerR[i], -PLATFORM_THICKNESS_MM / 2);
      this.place(this.upper[i], pose.upperP[i], pose.upperR[i], PLATFORM_THICKNESS_MM / 2);
      const an = this.anchorCache[i];
      for (let j = 0; j < m.actuators; j++, k++) {
        robotToThree(add(pose.lowerP[i], matVec(pose.lowerR[i], an[j])), this.a);
        robotToThree(add(pose.upperP[i], matVec(pose.upperR[i], an[j])), this.b);
        const len = this.v.subVectors(this.b, this.a).length();
        this.q.setFromUnitVectors(UP, len > 1e-9 ? this.v.divideScalar(len) : UP);
        this.m4.compose(this.s.addVectors(this.a, this.b).multiplyScalar(0.5), this.q, this.v.set(tubeR, Math.max(len, 1e-6), tubeR));
        this.tubes.setMatrixAt(k, this.m4);
        if (!this.ghost) {
          const l = pose.lengths[k];
          if (l == null || !Number.isFinite(l)) this.c.set(0x777777);
          else elongationColor(elongation(l, m), this.c);
          this.tubes.setColorAt(k, this.c);
        }
      }
    }
    this.tubes.count = k;
    this.tubes.instanceMatrix.needsUpdate = true;
    if (this.tubes.instanceColor) this.tubes.instanceColor.needsUpdate = true;
    if (this.tip) robotToThree(pose.tip, this.tip.position);
  }

  /** World-space position of a pickable platform (three.js, metres). */
  platformWorldPosition(platform: number | null, out = new Vector3()): Vector3 {
    const obj = platform == null ? this.tip : this.upper[platform - 1];
    return obj ? obj.getWorldPosition(out) : out.set(0, 0, 0);
  }

  private place(mesh: Mesh, p: ArrayLike<number>, R: Parameters<typeof robotRotationToThree>[0], dzMm: number): void {
    robotRotationToThree(R, mesh.quaternion);
    robotToThree(p, mesh.position);
    // shift by half the plate thickness along the platform normal (so the plate sits on the frame)
    mesh.position.addScaledVector(this.v.set(0, 1, 0).applyQuaternion(mesh.quaternion), dzMm / MM_PER_M);
  }

  clear(): void {
    this.group.clear();
    this.pickables.length = 0;
    this.lower = [];
    this.upper = [];
    this.tip = null;
    this.tubes?.dispose();
    this.tubes = null;
    for (const g of this.geometries) g.dispose();
    this.geometries.length = 0;
    this.robot = null;
  }

  dispose(): void {
    this.clear();
    for (const m of this.materials) m.dispose();
  }
}
