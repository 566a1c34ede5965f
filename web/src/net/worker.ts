/**
 * The WebSocket lives in this worker, so that the 100 ms heartbeat does not wait for the page's
 * main thread (a long render, a slow XR frame, a software GPU). It still stops when the page
 * stops checking in (no `alive` for ALIVE_MS = 1 s): a frozen page lets the server stop the robot
 * (its 500 ms dead-man) within 1.5 s, while short stalls (GC, a slow frame) do not stop a move.
 */
import { Connection } from '../connection';
import type { ToWorker } from './net';

export const ALIVE_MS = 1000;

let conn: Connection | null = null;
let lastAlive = performance.now();
const post = (m: unknown) => (self as unknown as Worker).postMessage(m);

self.onmessage = (ev: MessageEvent<ToWorker>) => {
  const m = ev.data;
  switch (m.kind) {
    case 'connect':
      conn?.close();
      lastAlive = performance.now();
      conn = new Connection({
        ...m.opts,
        onMessage: (msg) => post({ kind: 'msg', m: msg }),
        onStatus: (s, d) => post({ kind: 'status', s, d, operator: conn?.operator ?? false }),
        alive: () => performance.now() - lastAlive < ALIVE_MS,
      });
      conn.connect();
      break;
    case 'close':
      conn?.close();
      conn = null;
      break;
    case 'send':
      if (!conn?.send(m.m)) post({ kind: 'unsent', type: m.m.type });
      break;
    case 'alive':
      lastAlive = performance.now();
      conn?.beat();
      break;
  }
};
