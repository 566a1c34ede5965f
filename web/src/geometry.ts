/**
 * The ONE place where the robot's frame meets three.js's.
 *
 * The robot (docs/design.md, the WebSocket API) uses a right-handed world frame with Z up, +X towards
 * actuator 0 of module 1, lengths in millimetres. three.js and WebXR use a right-handed frame
 * with Y up, lengths in metres. The change of frame is a rotation of -90 degrees about X:
 *
 *     three.x =  robot.x / 1000
 *     three.y =  robot.z / 1000
 *     three.z = -robot.y / 1000
 *
 * (a proper rotation, det = +1, so handedness and rotation senses are kept). Every other module
 * works in one frame only: kinematics.ts in the robot's (Z up, mm), the renderer in three's.
 */
import { Matrix4, Quaternion, Vector3 } from 'three';

export type Vec3 = [number, number, number];
/** 3x3 rotation, row-major: R[r][c]. */
export type Mat3 = [Vec3, Vec3, Vec3];

export const MM_PER_M = 1000;

/** Position [mm] in the robot frame (Z up) -> three.js position [m] (Y up). */
export function robotToThree(p: ArrayLike<number>, out: Vector3 = new Vector3()): Vector3 {
  return out.set(p[0] / MM_PER_M, p[2] / MM_PER_M, -p[1] / MM_PER_M);
}

/** three.js position [m] (Y up) -> robot frame position [mm] (Z up). */
export function threeToRobot(v: { x: number; y: number; z: number }): Vec3 {
  return [v.x * MM_PER_M, -v.z * MM_PER_M, v.y * MM_PER_M];
}

/** A direction (unit vector, no units) in the robot frame -> three.js direction. */
export function robotDirToThree(n: ArrayLike<number>, out: Vector3 = new Vector3()): Vector3 {
  return out.set(n[0], n[2], -n[1]);
}

/** A three.js direction -> robot-frame direction. */
export function threeDirToRobot(v: { x: number; y: number; z: number }): Vec3 {
  return [v.x, -v.z, v.y];
}

/** The frame change itself, C with v_three = C v_robot (rotation part only, no scale). */
export const ROBOT_TO_THREE_ROTATION: Mat3 = [
  [1, 0, 0],
  [0, 0, 1],
  [0, -1, 0],
];

/**
 * An orientation in the robot frame (R maps platform-frame vectors to robot-world vectors) ->
 * the three.js quaternion of the same physical orientation, for an object whose local axes are
 * three's (local +Y = the platform's normal z): Q = C R C^T.
 */
export function robotRotationToThree(R: Mat3, out: Quaternion = new Quaternion()): Quaternion {
  // C R C^T with C = ROBOT_TO_THREE_ROTATION, written out: rows/cols permuted (x, z, -y).
  const m = _m4.set(
    R[0][0], R[0][2], -R[0][1], 0,
    R[2][0], R[2][2], -R[2][1], 0,
    -R[1][0], -R[1][2], R[1][1], 0,
    0, 0, 0, 1,
  );
  return out.setFromRotationMatrix(m);
}

/** Matrix4 taking robot-frame points [mm] to three.js points [m] (for whole buffers). */
export function robotToThreeMatrix(out: Matrix4 = new Matrix4()): Matrix4 {
  const s = 1 / MM_PER_M;
  return out.set(
    s, 0, 0, 0,
    0, 0, s, 0,
    0, -s, 0, 0,
    0, 0, 0, 1,
  );
}

/** Convert a flat buffer of robot-frame points [mm] (x,y,z,...) into three.js points [m], in place or into out. */
export function robotBufferToThree(src: ArrayLike<number>, out: Float32Array = new Float32Array(src.length)): Float32Array {
  for (let i = 0; i + 2 < src.length; i += 3) {
    const x = src[i], y = src[i + 1], z = src[i + 2];
    out[i] = x / MM_PER_M;
    out[i + 1] = z / MM_PER_M;
    out[i + 2] = -y / MM_PER_M;
  }
  return out;
}

const _m4 = new Matrix4();
