/**
 * Kinematics of modular parallel soft robots in the robot's own frame (Z up, millimetres),
 * the same constant-curvature (CC) model as the server (src/softtwin/kinematics.py):
 *
 *  - actuator j of a module with n actuators sits at p_j = r [cos a_j, sin a_j, 0], a_j = 2 pi j / n,
 *    in both the lower (B_i) and the upper (U_i) platform frames;
 *  - lengths -> arc: s = mean(l), k_x = -2/(n r) sum l_j cos a_j, k_y = -2/(n r) sum l_j sin a_j;
 *  - the bend is a rotation about w = [-k_y, k_x, 0] by theta = |k| (no twist);
 *  - the arc end (upper platform centre in B_i) is p = s [k_x I, k_y I, sin(theta)/theta],
 *    I = (1 - cos theta) / theta^2;
 *  - B_{i+1} = U_i moved d_i along U_i's z axis; the tip = U_N moved tool_offset along its z.
 *
 * No three.js here: geometry.ts converts the results for the renderer. The unit tests check it
 * against protocol/kinematics/vectors.json, written from the server's own fk_lengths.
 */
import type { Mat3, Vec3 } from './geometry';

export interface ModuleDescription {
  actuators: number;
  radius_mm: number;
  platform_height_mm: number;
  length_min_mm: number;
  length_max_mm: number;
  tof_offset_mm?: number;
  imu_frame?: 'world' | 'parent';
}

export interface RobotDescription {
  name: string;
  tool_offset_mm?: number;
  modules: ModuleDescription[];
  [key: string]: unknown;
}

/** Frames of a whole robot: positions [mm] and orientations (columns = frame axes) in the robot frame. */
export interface Pose {
  lowerP: Vec3[];
  lowerR: Mat3[];
  upperP: Vec3[];
  upperR: Mat3[];
  tip: Vec3;
  /** actuator lengths [mm], all modules in order */
  lengths: number[];
}

export const IDENTITY: Mat3 = [
  [1, 0, 0],
  [0, 1, 0],
  [0, 0, 1],
];

/** sin(x)/x, 1 at 0 (Taylor below 1e-4). */
export function sinc(x: number): number {
  return Math.abs(x) < 1e-4 ? 1 - (x * x) / 6 : Math.sin(x) / x;
}

/** (1 - cos x)/x^2 computed as sinc(x/2)^2 / 2, smooth through 0. */
export function versc(x: number): number {
  const h = sinc(0.5 * x);
  return 0.5 * h * h;
}

export function actuatorAngles(n: number): number[] {
  const a: number[] = [];
  for (let j = 0; j < n; j++) a.push((2 * Math.PI * j) / n);
  return a;
}

/** Attachment points p_j = r [cos a_j, sin a_j, 0] [mm]. */
export function anchors(m: ModuleDescription): Vec3[] {
  return actuatorAngles(m.actuators).map((a) => [m.radius_mm * Math.cos(a), m.radius_mm * Math.sin(a), 0] as Vec3);
}

export interface Arc {
  s: number;
  kx: number;
  ky: number;
}

/** Arc parameters of one module from its actuator lengths (same units as r). */
export function arcFromLengths(l: ArrayLike<number>, n: number, r: number): Arc {
  let sum = 0, c = 0, sn = 0;
  for (let j = 0; j < n; j++) {
    const a = (2 * Math.PI * j) / n;
    sum += l[j];
    c += l[j] * Math.cos(a);
    sn += l[j] * Math.sin(a);
  }
  return { s: sum / n, kx: (-2 / (n * r)) * c, ky: (-2 / (n * r)) * sn };
}

/** Inverse of arcFromLengths: l_j = s - r (k_x cos a_j + k_y sin a_j). */
export function lengthsFromArc(arc: Arc, n: number, r: number): number[] {
  return actuatorAngles(n).map((a) => arc.s - r * (arc.kx * Math.cos(a) + arc.ky * Math.sin(a)));
}

/** Rotation about w = [-k_y, k_x, 0] by |k|: R = I + sinc(t) [w]x + versc(t) [w]x^2. */
export function bendRotation(kx: number, ky: number): Mat3 {
  const t = Math.hypot(kx, ky);
  const a = sinc(t);
  const b = versc(t);
  const wx = -ky, wy = kx;
  return [
    [1 - b * wy * wy, b * wx * wy, a * wy],
    [b * wx * wy, 1 - b * wx * wx, -a * wx],
    [-a * wy, a * wx, 1 - b * (wx * wx + wy * wy)],
  ];
}

/** Arc end in the lower frame: s [k_x I, k_y I, sin(t)/t], I = (1 - cos t)/t^2. */
export function arcPosition(arc: Arc): Vec3 {
  const t = Math.hypot(arc.kx, arc.ky);
  const I = versc(t);
  return [arc.s * arc.kx * I, arc.s * arc.ky * I, arc.s * sinc(t)];
}

export function matMul(A: Mat3, B: Mat3): Mat3 {
  const C: Mat3 = [[0, 0, 0], [0, 0, 0], [0, 0, 0]];
  for (let i = 0; i < 3; i++)
    for (let j = 0; j < 3; j++) C[i][j] = A[i][0] * B[0][j] + A[i][1] * B[1][j] + A[i][2] * B[2][j];
  return C;
}

export function matVec(A: Mat3, v: ArrayLike<number>): Vec3 {
  return [
    A[0][0] * v[0] + A[0][1] * v[1] + A[0][2] * v[2],
    A[1][0] * v[0] + A[1][1] * v[1] + A[1][2] * v[2],
    A[2][0] * v[0] + A[2][1] * v[1] + A[2][2] * v[2],
  ];
}

export function add(a: ArrayLike<number>, b: ArrayLike<number>, k = 1): Vec3 {
  return [a[0] + k * b[0], a[1] + k * b[1], a[2] + k * b[2]];
}

export function zAxis(R: Mat3): Vec3 {
  return [R[0][2], R[1][2], R[2][2]];
}

export function norm(v: ArrayLike<number>): number {
  return Math.hypot(v[0], v[1], v[2]);
}

export function distance(a: ArrayLike<number>, b: ArrayLike<number>): number {
  return Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);
}

export function actuatorCount(robot: RobotDescription): number {
  return robot.modules.reduce((s, m) => s + m.actuators, 0);
}

/** Forward kinematics (CC) from actuator lengths [mm], all modules in order. */
export function fkLengths(robot: RobotDescription, lengths: ArrayLike<number>): Pose {
  const M = robot.modules.length;
  const pose: Pose = { lowerP: [], lowerR: [], upperP: [], upperR: [], tip: [0, 0, 0], lengths: Array.from(lengths) };
  let RB: Mat3 = IDENTITY;
  let pB: Vec3 = [0, 0, 0];
  let off = 0;
  for (let i = 0; i < M; i++) {
    const m = robot.modules[i];
    const l = pose.lengths.slice(off, off + m.actuators);
    off += m.actuators;
    const arc = arcFromLengths(l, m.actuators, m.radius_mm);
    const RU = matMul(RB, bendRotation(arc.kx, arc.ky));
    const pU = add(pB, matVec(RB, arcPosition(arc)));
    pose.lowerP.push(pB);
    pose.lowerR.push(RB);
    pose.upperP.push(pU);
    pose.upperR.push(RU);
    RB = RU;
    pB = add(pU, zAxis(RU), m.platform_height_mm); // x_{i+1}^base = x_i + d n
  }
  pose.tip = add(pose.upperP[M - 1], zAxis(pose.upperR[M - 1]), robot.tool_offset_mm ?? 0);
  return pose;
}

/** The rotation without twist about a x b taking unit vector a to unit vector b (Rodrigues). */
export function minimalRotation(a: ArrayLike<number>, b: ArrayLike<number>): Mat3 {
  const w: Vec3 = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  if (c < -1 + 1e-9) {
    // opposite: rotate pi about any axis perpendicular to a
    const p: Vec3 = Math.abs(a[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
    const ax = normalize([a[1] * p[2] - a[2] * p[1], a[2] * p[0] - a[0] * p[2], a[0] * p[1] - a[1] * p[0]]);
    return [
      [2 * ax[0] * ax[0] - 1, 2 * ax[0] * ax[1], 2 * ax[0] * ax[2]],
      [2 * ax[1] * ax[0], 2 * ax[1] * ax[1] - 1, 2 * ax[1] * ax[2]],
      [2 * ax[2] * ax[0], 2 * ax[2] * ax[1], 2 * ax[2] * ax[2] - 1],
    ];
  }
  const k = 1 / (1 + c); // (1 - cos)/sin^2
  const [x, y, z] = w;
  return [
    [1 - k * (y * y + z * z), -z + k * x * y, y + k * x * z],
    [z + k * x * y, 1 - k * (x * x + z * z), -x + k * y * z],
    [-y + k * x * z, x + k * y * z, 1 - k * (x * x + y * y)],
  ];
}

export function normalize(v: ArrayLike<number>): Vec3 {
  const n = norm(v) || 1;
  return [v[0] / n, v[1] / n, v[2] / n];
}

export interface PlatformState {
  position_mm: Vec3;
  normal: Vec3;
}

/**
 * Robot frames from an observed `state` (upper platform positions and normals): each upper
 * platform is its lower one bent without twist onto the reported normal, which is exactly the
 * CC bend (its axis [-k_y, k_x, 0] is perpendicular to both z axes), so for a CC observer this
 * reproduces the server's frames; the lower platform of module i+1 is U_i + d_i n_i.
 */
export function poseFromPlatforms(robot: RobotDescription, platforms: PlatformState[], lengths: ArrayLike<number | null>, tip?: Vec3 | null): Pose {
  const M = Math.min(robot.modules.length, platforms.length);
  const pose: Pose = { lowerP: [], lowerR: [], upperP: [], upperR: [], tip: [0, 0, 0], lengths: [] };
  let RB: Mat3 = IDENTITY;
  let pB: Vec3 = [0, 0, 0];
  for (let i = 0; i < M; i++) {
    const m = robot.modules[i];
    const n = normalize(platforms[i].normal);
    const RU = matMul(minimalRotation(zAxis(RB), n), RB);
    const pU = platforms[i].position_mm;
    pose.lowerP.push(pB);
    pose.lowerR.push(RB);
    pose.upperP.push([pU[0], pU[1], pU[2]]);
    pose.upperR.push(RU);
    RB = RU;
    pB = add(pU, zAxis(RU), m.platform_height_mm);
  }
  for (let k = 0; k < lengths.length; k++) pose.lengths.push(lengths[k] ?? NaN);
  pose.tip = tip ? [tip[0], tip[1], tip[2]] : M > 0 ? add(pose.upperP[M - 1], zAxis(pose.upperR[M - 1]), robot.tool_offset_mm ?? 0) : [0, 0, 0];
  return pose;
}

/** Position [mm] of platform k (1..M) or of the tip (null / undefined). */
export function platformPosition(pose: Pose, platform: number | null | undefined): Vec3 {
  if (platform == null || platform > pose.upperP.length) return pose.tip;
  return pose.upperP[platform - 1];
}

/** Elongation between the limits: 0 at length_min, 1 at length_max (clamped). */
export function elongation(length: number, m: ModuleDescription): number {
  const span = m.length_max_mm - m.length_min_mm;
  if (!(span > 0) || !Number.isFinite(length)) return 0;
  return Math.min(1, Math.max(0, (length - m.length_min_mm) / span));
}

/** Small deterministic PRNG (mulberry32) so workspaces are reproducible. */
export function mulberry32(seed: number): () => number {
  let a = seed >>> 0;
  return () => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
}

/**
 * Reachable workspace: FK of `count` random length vectors within the limits. Returns, for each
 * platform 1..M and the tip (index M), a flat Float32Array [x,y,z,...] of positions [mm].
 */
export function sampleWorkspace(robot: RobotDescription, count: number, seed = 1): Float32Array[] {
  const M = robot.modules.length;
  const out = Array.from({ length: M + 1 }, () => new Float32Array(count * 3));
  const rnd = mulberry32(seed);
  const N = actuatorCount(robot);
  const l = new Array<number>(N);
  for (let k = 0; k < count; k++) {
    let off = 0;
    for (const m of robot.modules) {
      for (let j = 0; j < m.actuators; j++) l[off + j] = m.length_min_mm + rnd() * (m.length_max_mm - m.length_min_mm);
      off += m.actuators;
    }
    const pose = fkLengths(robot, l);
    for (let i = 0; i < M; i++) out[i].set(pose.upperP[i], 3 * k);
    out[M].set(pose.tip, 3 * k);
  }
  return out;
}

/** Axis-aligned bounds [min, max] of a flat point buffer. */
export function bounds(points: ArrayLike<number>): { min: Vec3; max: Vec3 } {
  const min: Vec3 = [Infinity, Infinity, Infinity];
  const max: Vec3 = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i + 2 < points.length; i += 3)
    for (let c = 0; c < 3; c++) {
      const v = points[i + c];
      if (v < min[c]) min[c] = v;
      if (v > max[c]) max[c] = v;
    }
  return { min, max };
}

/** The robot at rest: every actuator at the middle of its range. */
export function restLengths(robot: RobotDescription): number[] {
  const l: number[] = [];
  for (const m of robot.modules) for (let j = 0; j < m.actuators; j++) l.push(0.5 * (m.length_min_mm + m.length_max_mm));
  return l;
}
