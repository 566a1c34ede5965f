/**
 * The app's link to the server: the Connection (connection.ts) run in a Web Worker (worker.ts)
 * where the browser has workers, else on the main thread. Same small API either way.
 */
import { Connection, type ConnStatus, type ConnectionOptions } from '../connection';
import type * as P from '../protocol';

export type LinkOptions = Omit<ConnectionOptions, 'WebSocketImpl' | 'now' | 'alive'>;
type WorkerOptions = Omit<LinkOptions, 'onMessage' | 'onStatus'>;

export type ToWorker =
  | { kind: 'connect'; opts: WorkerOptions }
  | { kind: 'close' }
  | { kind: 'send'; m: P.ClientMessage }
  | { kind: 'alive' };

export type FromWorker =
  | { kind: 'msg'; m: P.ServerMessage }
  | { kind: 'status'; s: ConnStatus; d: string; operator: boolean }
  | { kind: 'unsent'; type: string };

export interface Link {
  readonly url: string;
  readonly inWorker: boolean;
  connect(): void;
  close(): void;
  /** false if it certainly could not be sent (not connected) */
  send(m: P.ClientMessage): boolean;
  /** the page is alive: heartbeat if due */
  beat(): void;
}

class WorkerLink implements Link {
  readonly inWorker = true;
  private worker: Worker | null = null;
  private status: ConnStatus = 'idle';
  private welcomed = false;
  constructor(private readonly o: LinkOptions) {}
  get url() {
    return this.o.url;
  }
  connect(): void {
    this.worker = new Worker(new URL('./worker.ts', import.meta.url), { type: 'module', name: 'softtwin-link' });
    this.worker.onmessage = (ev: MessageEvent<FromWorker>) => {
      const d = ev.data;
      if (d.kind === 'msg') {
        if (d.m.type === 'welcome') this.welcomed = true;
        this.o.onMessage(d.m);
      } else if (d.kind === 'status') {
        this.status = d.s;
        if (d.s !== 'open') this.welcomed = false;
        this.o.onStatus(d.s, d.d);
      }
    };
    this.worker.onerror = (e) => this.o.onStatus('closed', `network worker failed: ${e.message}`);
    const { onMessage: _m, onStatus: _s, ...opts } = this.o;
    this.post({ kind: 'connect', opts });
  }
  close(): void {
    if (!this.worker) return;
    this.post({ kind: 'close' });
    const w = this.worker;
    this.worker = null;
    setTimeout(() => w.terminate(), 200); // let it send the lease release and close the socket
    this.o.onStatus('closed', 'disconnected');
  }
  send(m: P.ClientMessage): boolean {
    if (!this.worker || this.status !== 'open' || !this.welcomed) return false;
    this.post({ kind: 'send', m });
    return true;
  }
  beat(): void {
    this.post({ kind: 'alive' });
  }
  private post(m: ToWorker): void {
    this.worker?.postMessage(m);
  }
}

class MainThreadLink implements Link {
  readonly inWorker = false;
  private readonly c: Connection;
  constructor(o: LinkOptions) {
    this.c = new Connection(o);
  }
  get url() {
    return this.c.url;
  }
  connect() {
    this.c.connect();
  }
  close() {
    this.c.close();
  }
  send(m: P.ClientMessage) {
    return this.c.send(m);
  }
  beat() {
    this.c.beat();
  }
}

export function createLink(o: LinkOptions, preferWorker = true): Link {
  if (preferWorker && typeof Worker !== 'undefined') {
    try {
      return new WorkerLink(o);
    } catch {
      /* fall back */
    }
  }
  return new MainThreadLink(o);
}
