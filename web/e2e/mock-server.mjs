#!/usr/bin/env node
// A tiny stand-in for `softtwin serve --sim` (development and fallback only: the e2e tests use the
// real server when it exists). Serves the built app and /ws with the protocol/ws contract, a
// simulated robot that moves its actuator lengths towards the IK solution of the target.
// Prints: softtwin serve: listening on http://HOST:PORT/?token=TOKEN
import http from 'node:http';
import fs from 'node:fs';
import path from 'node:path';
import crypto from 'node:crypto';
import { fileURLToPath } from 'node:url';
import { WebSocketServer } from 'ws';

const here = path.dirname(fileURLToPath(import.meta.url));
const args = process.argv.slice(2);
const opt = (name, def) => { const i = args.indexOf(name); return i >= 0 ? args[i + 1] : def; };
const port = Number(opt('--port', '0'));
const modulesN = Number(opt('--modules', '2'));
const dist = path.resolve(opt('--dist', path.join(here, '../../src/softtwin/web_dist')));
const token = opt('--token', crypto.randomBytes(9).toString('base64url'));
const RATE_HZ = 30;

const mod = () => ({ actuators: 3, radius_mm: 30.0, platform_height_mm: 5.0, length_min_mm: 46.0, length_max_mm: 60.0, tof_offset_mm: 0.0, imu_frame: 'world' });
let robot = { name: 'PETER', tool_offset_mm: 0.0, modules: Array.from({ length: modulesN }, mod) };
let revision = 0;

// ---- CC kinematics (same formulas as src/softtwin/kinematics.py) ----
const sinc = (x) => (Math.abs(x) < 1e-4 ? 1 - (x * x) / 6 : Math.sin(x) / x);
const versc = (x) => { const h = sinc(x / 2); return 0.5 * h * h; };
const mm = (A, B) => A.map((r, i) => [0, 1, 2].map((j) => r[0] * B[0][j] + r[1] * B[1][j] + r[2] * B[2][j]));
const mv = (A, v) => A.map((r) => r[0] * v[0] + r[1] * v[1] + r[2] * v[2]);
function fk(l) {
  let R = [[1, 0, 0], [0, 1, 0], [0, 0, 1]], p = [0, 0, 0], off = 0;
  const ups = [], ns = [];
  for (const m of robot.modules) {
    const n = m.actuators, r = m.radius_mm;
    let s = 0, c = 0, sn = 0;
    for (let j = 0; j < n; j++) { const a = (2 * Math.PI * j) / n; s += l[off + j]; c += l[off + j] * Math.cos(a); sn += l[off + j] * Math.sin(a); }
    off += n; s /= n;
    const kx = (-2 / (n * r)) * c, ky = (-2 / (n * r)) * sn, t = Math.hypot(kx, ky), A = sinc(t), B = versc(t), wx = -ky, wy = kx;
    const Rb = [[1 - B * wy * wy, B * wx * wy, A * wy], [B * wx * wy, 1 - B * wx * wx, -A * wx], [-A * wy, A * wx, 1 - B * (wx * wx + wy * wy)]];
    const pr = [s * kx * B, s * ky * B, s * A];
    const d = mv(R, pr);
    const pu = [p[0] + d[0], p[1] + d[1], p[2] + d[2]];
    R = mm(R, Rb);
    const nz = [R[0][2], R[1][2], R[2][2]];
    ups.push(pu); ns.push(nz);
    p = [pu[0] + m.platform_height_mm * nz[0], pu[1] + m.platform_height_mm * nz[1], pu[2] + m.platform_height_mm * nz[2]];
  }
  const last = ups[ups.length - 1], nl = ns[ns.length - 1], to = robot.tool_offset_mm ?? 0;
  return { ups, ns, tip: [last[0] + to * nl[0], last[1] + to * nl[1], last[2] + to * nl[2]] };
}
const limits = () => robot.modules.flatMap((m) => Array(m.actuators).fill([m.length_min_mm, m.length_max_mm]));
const rest = () => limits().map(([a, b]) => (a + b) / 2);
const posOf = (f, k) => (k == null ? f.tip : f.ups[k - 1]);
function ik(k, target, start) {
  const lim = limits(), N = lim.length;
  let l = start.slice();
  for (let it = 0; it < 60; it++) {
    const p = posOf(fk(l), k), e = [target[0] - p[0], target[1] - p[1], target[2] - p[2]];
    if (Math.hypot(...e) < 0.01) break;
    const J = [];
    for (let j = 0; j < N; j++) { const l2 = l.slice(); l2[j] += 1e-3; const p2 = posOf(fk(l2), k); J.push([(p2[0] - p[0]) / 1e-3, (p2[1] - p[1]) / 1e-3, (p2[2] - p[2]) / 1e-3]); }
    // damped least squares: dl = J^T (J J^T + lambda I)^-1 e
    const A = [0, 1, 2].map((a) => [0, 1, 2].map((b) => J.reduce((s, col) => s + col[a] * col[b], 0) + (a === b ? 0.5 : 0)));
    const y = solve3(A, e);
    for (let j = 0; j < N; j++) l[j] = Math.min(lim[j][1], Math.max(lim[j][0], l[j] + J[j][0] * y[0] + J[j][1] * y[1] + J[j][2] * y[2]));
  }
  const p = posOf(fk(l), k);
  return { lengths: l, closest: p, residual: Math.hypot(target[0] - p[0], target[1] - p[1], target[2] - p[2]) };
}
function solve3(A, b) {
  const d = (M) => M[0][0] * (M[1][1] * M[2][2] - M[1][2] * M[2][1]) - M[0][1] * (M[1][0] * M[2][2] - M[1][2] * M[2][0]) + M[0][2] * (M[1][0] * M[2][1] - M[1][1] * M[2][0]);
  const D = d(A);
  return [0, 1, 2].map((c) => d(A.map((r, i) => r.map((v, j) => (j === c ? b[i] : v)))) / D);
}

// ---- simulated robot + server state ----
let lengths = rest();
let mode = 'idle';
let target = null; // {platform, position_mm, lengths, closest, reachable, residual}
let moveTol = 3, moveStart = 0;
let lease = null; // session id
let observer = 'cc';
const clients = new Set();
let seq = 0;
const t0 = performance.now();
const now = () => (performance.now() - t0) / 1000;

function setTarget(platform, pos) {
  const r = ik(platform, pos, lengths);
  target = { platform: platform ?? null, position_mm: pos, reachable: r.residual < 1.0, lengths_mm: r.lengths, closest_mm: r.closest, residual_mm: r.residual };
}
function stateFor(c) {
  const f = fk(lengths);
  const tp = target ? posOf(f, target.platform) : null;
  return {
    type: 'state', seq: seq, t_s: now(), link: 'ready', mode, valid: true, tip_mm: f.tip,
    platforms: f.ups.map((p, i) => ({ position_mm: p, normal: f.ns[i] })), lengths_mm: lengths,
    sensors: robot.modules.map(() => ({ tof_mm: 53, tof_filtered_mm: 53, roll_deg: 0, pitch_deg: 0, tof_ok: true, imu_ok: true })),
    valves: lengths.map(() => (mode === 'moving' ? 'I' : '-')).join(''), faults: mode === 'estop' ? ['estop'] : [],
    target, error_mm: tp ? Math.hypot(tp[0] - target.position_mm[0], tp[1] - target.position_mm[1], tp[2] - target.position_mm[2]) : null,
    observer, lease: { holder: lease, you: lease === c.session },
  };
}
const send = (c, m) => { if (c.ws.readyState === 1) c.ws.send(JSON.stringify(m)); };
const broadcast = (m) => { for (const c of clients) if (c.authed) send(c, m); };
const leaseState = () => { for (const c of clients) if (c.authed) send(c, { type: 'lease_state', holder: lease, you: lease === c.session }); };
const event = (kind, message, data) => broadcast({ type: 'event', kind, message, ...(data ? { data } : {}) });

setInterval(() => {
  seq++;
  if (mode === 'moving' && target) {
    const dt = 1 / RATE_HZ, vmax = 12; // mm/s per actuator
    lengths = lengths.map((l, i) => l + Math.max(-vmax * dt, Math.min(vmax * dt, target.lengths_mm[i] - l)));
    const f = fk(lengths), p = posOf(f, target.platform);
    const err = Math.hypot(p[0] - target.position_mm[0], p[1] - target.position_mm[1], p[2] - target.position_mm[2]);
    const op = [...clients].find((c) => c.session === lease);
    if (!op || performance.now() - op.lastRx > 500) { mode = 'stopped'; event('operator_lost', 'no message from the operator for 500 ms: stopped'); }
    else if (err <= moveTol && lengths.every((l, i) => Math.abs(l - target.lengths_mm[i]) < 0.05)) { mode = 'idle'; event('reached', `reached within ${moveTol} mm in ${(now() - moveStart).toFixed(1)} s`, { error_mm: err, time_s: now() - moveStart }); }
    else if (now() - moveStart > 30) { mode = 'stopped'; event('timeout', 'not reached in 30 s'); }
  }
  for (const c of clients) if (c.authed) send(c, stateFor(c));
}, 1000 / RATE_HZ);

function handle(c, m) {
  const err = (code, message) => send(c, { type: 'error', code, message, ref: m.type });
  const op = lease === c.session;
  const opOnly = ['set_geometry', 'set_target', 'move', 'stop', 'reset', 'set_observer'];
  if (opOnly.includes(m.type) && !op) return err(lease ? 'lease_held' : 'forbidden', 'only the operator may do this');
  switch (m.type) {
    case 'heartbeat': return;
    case 'ping': return send(c, { type: 'pong', id: m.id, t_s: now() });
    case 'lease':
      if (m.action === 'acquire' && (!lease || lease === c.session)) { lease = c.session; leaseState(); }
      else if (m.action === 'release' && op) { lease = null; leaseState(); }
      else err('lease_held', 'the lease is held');
      return;
    case 'set_geometry': {
      if (mode === 'moving') return err('busy', 'moving');
      const mods = m.robot?.modules;
      if (!Array.isArray(mods) || !mods.length) return send(c, { type: 'error', code: 'invalid_geometry', message: 'modules: at least one', ref: 'set_geometry' });
      for (const [i, md] of mods.entries()) {
        if (!(md.actuators >= 3)) return send(c, { type: 'error', code: 'invalid_geometry', message: `modules[${i}].actuators: must be >= 3`, ref: 'set_geometry' });
        if (!(md.length_max_mm > md.length_min_mm)) return send(c, { type: 'error', code: 'invalid_geometry', message: `modules[${i}].length_max_mm: must be > length_min_mm`, ref: 'set_geometry' });
      }
      robot = m.robot; revision++; lengths = rest(); target = null;
      broadcast({ type: 'robot', robot, revision });
      event('geometry', `geometry revision ${revision}`);
      return;
    }
    case 'set_target': {
      const k = m.platform ?? null;
      if (k != null && (k < 1 || k > robot.modules.length)) return err('invalid_target', 'platform: out of range');
      if (!m.position_mm?.every(Number.isFinite)) return err('invalid_target', 'position_mm: finite numbers');
      setTarget(k, m.position_mm);
      return;
    }
    case 'move': {
      if (mode === 'estop') return err('fault', 'e-stop latched: reset first');
      if (m.position_mm) setTarget(m.platform ?? null, m.position_mm);
      if (!target) return err('invalid_target', 'no target');
      if (!target.reachable) return send(c, { type: 'error', code: 'unreachable', message: `closest reachable point ${target.closest_mm.map((v) => v.toFixed(1))}`, ref: 'move' });
      moveTol = m.tolerance_mm ?? 3; moveStart = now(); mode = 'moving';
      event('move_started', 'moving under closed loop');
      return;
    }
    case 'stop': if (mode === 'moving') { mode = 'stopped'; event('stopped', 'stopped by the operator'); } return;
    case 'estop': mode = 'estop'; event('estop', 'emergency stop: every actuator vents'); return;
    case 'reset': if (mode === 'estop') { mode = 'idle'; event('reset', 'faults cleared'); } return;
    case 'set_observer': if (!['cc', 'rigid'].includes(m.name)) return err('bad_message', 'unknown observer'); observer = m.name; event('observer', `observer ${observer}`); return;
    default: return send(c, { type: 'error', code: 'unknown_type', message: `unknown type ${m.type}` });
  }
}

const TYPES = { '.html': 'text/html; charset=utf-8', '.js': 'text/javascript', '.css': 'text/css', '.png': 'image/png', '.svg': 'image/svg+xml', '.json': 'application/json', '.map': 'application/json' };
const server = http.createServer((req, res) => {
  const u = new URL(req.url, 'http://x');
  let f = path.normalize(path.join(dist, decodeURIComponent(u.pathname)));
  if (!f.startsWith(dist)) { res.writeHead(403); return res.end(); }
  if (fs.existsSync(f) && fs.statSync(f).isDirectory()) f = path.join(f, 'index.html');
  if (!fs.existsSync(f)) { res.writeHead(404); return res.end('not found'); }
  res.writeHead(200, { 'content-type': TYPES[path.extname(f)] ?? 'application/octet-stream', 'cache-control': 'no-store' });
  fs.createReadStream(f).pipe(res);
});
const wss = new WebSocketServer({ noServer: true, maxPayload: 65536 });
server.on('upgrade', (req, sock, head) => {
  if (new URL(req.url, 'http://x').pathname !== '/ws') return sock.destroy();
  const origin = req.headers.origin;
  if (origin && new URL(origin).host !== req.headers.host) { sock.write('HTTP/1.1 403 Forbidden\r\n\r\n'); return sock.destroy(); }
  wss.handleUpgrade(req, sock, head, (ws) => {
    const c = { ws, authed: false, session: crypto.randomBytes(3).toString('hex'), lastRx: performance.now() };
    clients.add(c);
    ws.on('message', (data) => {
      c.lastRx = performance.now();
      let m;
      try { m = JSON.parse(String(data)); } catch { return send(c, { type: 'error', code: 'bad_json', message: 'not JSON' }); }
      if (!c.authed) {
        if (m.type !== 'hello' || m.token !== token) { send(c, { type: 'error', code: 'unauthorized', message: 'bad token' }); return ws.close(4001, 'unauthorized'); }
        c.authed = true;
        let role = m.role;
        if (role === 'operator') { if (!lease) lease = c.session; else role = 'viewer'; }
        send(c, { type: 'welcome', protocol: 1, server: 'softtwin mock', session: c.session, role, observers: ['cc', 'rigid'], observer, heartbeat_timeout_ms: 500, state_rate_hz: RATE_HZ, limits: { max_message_bytes: 65536, max_messages_per_s: 100 } });
        send(c, { type: 'robot', robot, revision });
        leaseState();
        return;
      }
      handle(c, m);
    });
    ws.on('close', () => {
      clients.delete(c);
      if (lease === c.session) { lease = null; if (mode === 'moving') { mode = 'stopped'; event('operator_lost', 'operator disconnected'); } leaseState(); }
    });
  });
});
server.listen(port, '127.0.0.1', () => {
  const a = server.address();
  console.log(`softtwin serve: listening on http://127.0.0.1:${a.port}/?token=${token}`);
});
process.on('SIGTERM', () => process.exit(0));
process.on('SIGINT', () => process.exit(0));
