/** Scene helpers in the robot's placement: the workspace point cloud and the target markers. */
import {
  BufferAttribute, BufferGeometry, Line, LineBasicMaterial, LineDashedMaterial, Mesh, MeshBasicMaterial, Points,
  PointsMaterial, SphereGeometry, Vector3,
} from 'three';
import { robotBufferToThree, robotToThree } from '../geometry';

export class WorkspaceCloud {
  readonly points: Points;
  private readonly geo = new BufferGeometry();
  constructor() {
    this.geo.setAttribute('position', new BufferAttribute(new Float32Array(0), 3));
    this.points = new Points(this.geo, new PointsMaterial({ color: 0x4da3ff, size: 0.0025, transparent: true, opacity: 0.55, depthWrite: false }));
    this.points.name = 'workspace';
    this.points.frustumCulled = false;
    this.points.visible = false;
  }
  /** Points [mm] in the robot frame, flat. */
  set(pointsMm: Float32Array | null): void {
    if (!pointsMm) {
      this.points.visible = false;
      return;
    }
    this.geo.setAttribute('position', new BufferAttribute(robotBufferToThree(pointsMm), 3));
    this.geo.computeBoundingSphere();
  }
}

export class TargetMarkers {
  readonly target: Mesh;
  readonly closest: Mesh;
  readonly errorLine: Line;
  private readonly linePos = new Float32Array(6);
  constructor() {
    this.target = new Mesh(new SphereGeometry(0.005, 16, 12), new MeshBasicMaterial({ color: 0x33ddff, transparent: true, opacity: 0.9, depthTest: false }));
    this.target.name = 'target';
    this.target.renderOrder = 5;
    this.closest = new Mesh(new SphereGeometry(0.004, 12, 8), new MeshBasicMaterial({ color: 0xff8800, transparent: true, opacity: 0.9, depthTest: false }));
    this.closest.name = 'closest';
    const g = new BufferGeometry();
    g.setAttribute('position', new BufferAttribute(this.linePos, 3));
    this.errorLine = new Line(g, new LineDashedMaterial({ color: 0xffffff, dashSize: 0.004, gapSize: 0.003, depthTest: false, transparent: true }));
    this.errorLine.frustumCulled = false;
    this.errorLine.renderOrder = 5;
    this.hide();
  }
  hide(): void {
    this.target.visible = this.closest.visible = this.errorLine.visible = false;
  }
  /** target, closest reachable point and the current platform position, all [mm] robot frame. */
  set(targetMm: ArrayLike<number> | null, reachable: boolean, closestMm: ArrayLike<number> | null, fromMm: ArrayLike<number> | null): void {
    if (!targetMm) return this.hide();
    robotToThree(targetMm, this.target.position);
    this.target.visible = true;
    (this.target.material as MeshBasicMaterial).color.set(reachable ? 0x33ddff : 0xff3344);
    this.closest.visible = !reachable && !!closestMm;
    if (closestMm) robotToThree(closestMm, this.closest.position);
    if (fromMm) {
      const a = robotToThree(fromMm, _v);
      this.linePos.set([a.x, a.y, a.z, this.target.position.x, this.target.position.y, this.target.position.z]);
      this.errorLine.geometry.attributes.position.needsUpdate = true;
      this.errorLine.computeLineDistances();
      this.errorLine.visible = true;
    } else this.errorLine.visible = false;
  }
}

const _v = new Vector3();

/** A plain line, for rays. */
export function rayLine(length = 1, color = 0xffffff): Line {
  const g = new BufferGeometry().setFromPoints([new Vector3(0, 0, 0), new Vector3(0, 0, -length)]);
  const l = new Line(g, new LineBasicMaterial({ color, transparent: true, opacity: 0.7 }));
  l.name = 'ray';
  return l;
}
