/**
 * The softtwin WebSocket API, version 1 (protocol/ws/schema.json is the contract; the unit tests
 * check every builder here against it). Builders return plain objects; `encode` makes the text.
 */
import type { Vec3 } from './geometry';
import type { ModuleDescription, PlatformState, RobotDescription } from './kinematics';

export const PROTOCOL_VERSION = 1;

// ---- client -> server -------------------------------------------------------------------------
export type Role = 'operator' | 'viewer';
export interface Hello { type: 'hello'; token: string; role: Role; client?: string; protocol?: 1 }
/** move: the id of the move this client believes is running (null: none); a lost stop is caught by it. */
export interface Heartbeat { type: 'heartbeat'; t_ms?: number; move?: MoveId | null }
export type MoveId = number | string;
export interface Lease { type: 'lease'; action: 'acquire' | 'release' }
export interface SetGeometry { type: 'set_geometry'; robot: RobotDescription }
export interface SetTarget { type: 'set_target'; platform?: number | null; position_mm: Vec3 }
export interface Move { type: 'move'; platform?: number | null; position_mm?: Vec3; tolerance_mm?: number; id?: MoveId }
export interface Stop { type: 'stop' }
export interface Estop { type: 'estop' }
export interface Reset { type: 'reset' }
export interface SetObserver { type: 'set_observer'; name: string }
export interface Ping { type: 'ping'; id?: number | string }
export type ClientMessage = Hello | Heartbeat | Lease | SetGeometry | SetTarget | Move | Stop | Estop | Reset | SetObserver | Ping;

// ---- server -> client -------------------------------------------------------------------------
export interface Welcome {
  type: 'welcome'; protocol: 1; server?: string; session: string; role: Role;
  observers: string[]; observer: string; heartbeat_timeout_ms?: number; state_rate_hz?: number;
  limits?: { max_message_bytes?: number; max_messages_per_s?: number };
}
export interface RobotMsg { type: 'robot'; robot: RobotDescription; revision: number; workspace_mm?: number[][][] }
export interface Target {
  platform?: number | null; position_mm: Vec3; reachable: boolean;
  lengths_mm?: number[]; closest_mm?: Vec3; residual_mm?: number;
}
export interface SensorState {
  tof_mm?: number | null; tof_filtered_mm?: number | null; roll_deg?: number | null; pitch_deg?: number | null;
  tof_ok?: boolean; imu_ok?: boolean;
}
export type Mode = 'idle' | 'moving' | 'stopped' | 'estop' | 'unknown';
export interface StateMsg {
  type: 'state'; seq: number; t_s: number; link: 'connecting' | 'ready' | 'unknown'; mode: Mode; valid: boolean;
  tip_mm: Vec3 | null; platforms: PlatformState[]; lengths_mm: (number | null)[]; sensors: SensorState[];
  valves?: string; faults?: string[]; target: Target | null; error_mm: number | null; observer: string;
  recording?: 'on' | 'off' | 'stopped';
  lease: { holder?: string | null; you?: boolean };
}
export type EventKind = 'move_started' | 'reached' | 'timeout' | 'stopped' | 'operator_lost' | 'estop' | 'reset'
  | 'link_lost' | 'link_ready' | 'geometry' | 'observer' | 'sensor_invalid' | 'recording_stopped';
export interface EventMsg { type: 'event'; kind: EventKind; message: string; data?: Record<string, unknown> }
export interface LeaseState { type: 'lease_state'; holder: string | null; you: boolean }
export type ErrorCode = 'bad_json' | 'bad_message' | 'unknown_type' | 'unauthorized' | 'forbidden' | 'lease_held'
  | 'invalid_geometry' | 'invalid_target' | 'unreachable' | 'not_ready' | 'fault' | 'busy' | 'rate_limited' | 'too_large';
export interface ErrorMsg { type: 'error'; code: ErrorCode; message: string; ref?: string }
export interface Pong { type: 'pong'; id?: number | string; t_s?: number }
export type ServerMessage = Welcome | RobotMsg | StateMsg | EventMsg | LeaseState | ErrorMsg | Pong;

// ---- builders -----------------------------------------------------------------------------------
export const hello = (token: string, role: Role = 'operator', client = 'softtwin-web'): Hello =>
  ({ type: 'hello', token, role, client: client.slice(0, 80), protocol: PROTOCOL_VERSION });
export const heartbeat = (t_ms = nowMs(), move?: MoveId | null): Heartbeat =>
  move === undefined ? { type: 'heartbeat', t_ms } : { type: 'heartbeat', t_ms, move };
export const lease = (action: 'acquire' | 'release'): Lease => ({ type: 'lease', action });
export const stop = (): Stop => ({ type: 'stop' });
export const estop = (): Estop => ({ type: 'estop' });
export const reset = (): Reset => ({ type: 'reset' });
export const setObserver = (name: string): SetObserver => ({ type: 'set_observer', name });
export const ping = (id: number | string): Ping => ({ type: 'ping', id });

export function setTarget(platform: number | null, position_mm: ArrayLike<number>): SetTarget {
  const m: SetTarget = { type: 'set_target', position_mm: vec3(position_mm) };
  if (platform != null) m.platform = platform;
  return m;
}

export function move(opts: { platform?: number | null; position_mm?: ArrayLike<number>; tolerance_mm?: number } = {}): Move {
  const m: Move = { type: 'move' };
  if (opts.platform != null) m.platform = opts.platform;
  if (opts.position_mm) m.position_mm = vec3(opts.position_mm);
  if (opts.tolerance_mm != null) m.tolerance_mm = opts.tolerance_mm;
  return m;
}

const MODULE_KEYS: (keyof ModuleDescription)[] = ['actuators', 'radius_mm', 'platform_height_mm', 'length_min_mm', 'length_max_mm', 'tof_offset_mm', 'imu_frame'];

/** Only the keys the schema allows in a module, with numbers as numbers. */
export function cleanModule(m: ModuleDescription): ModuleDescription {
  const out: Record<string, unknown> = {};
  for (const k of MODULE_KEYS) {
    const v = (m as unknown as Record<string, unknown>)[k];
    if (v === undefined || v === null) continue;
    out[k] = k === 'imu_frame' ? v : Number(v);
  }
  out.actuators = Math.round(Number(m.actuators));
  return out as unknown as ModuleDescription;
}

/** The paper's "edit geometric parameters": the description in force with the edited modules. */
export function setGeometry(robot: RobotDescription): SetGeometry {
  const r: RobotDescription = { ...robot, modules: robot.modules.map(cleanModule) };
  if (typeof r.name !== 'string' || !r.name) r.name = 'robot';
  return { type: 'set_geometry', robot: r };
}

export function encode(m: ClientMessage): string {
  return JSON.stringify(m);
}

/** Parse a server text frame; null if it is not a JSON object with a string `type`. */
export function decode(text: string): ServerMessage | null {
  try {
    const v = JSON.parse(text);
    if (v && typeof v === 'object' && !Array.isArray(v) && typeof v.type === 'string') return v as ServerMessage;
  } catch {
    /* not JSON */
  }
  return null;
}

function vec3(p: ArrayLike<number>): Vec3 {
  return [Number(p[0]), Number(p[1]), Number(p[2])];
}

function nowMs(): number {
  return typeof performance !== 'undefined' ? Math.round(performance.now()) : Date.now();
}

/** Operator-only messages (a viewer gets `forbidden`). */
export const OPERATOR_ONLY = new Set(['set_geometry', 'set_target', 'move', 'stop', 'reset', 'set_observer']);
