/**
 * The WebSocket session with `softtwin serve`: hello with the token, automatic reconnection with
 * exponential backoff (a move is never resumed: the state machine leaves State 3 on a lost link),
 * the 100 ms heartbeat while we hold the operator lease, and a watchdog on the server's state stream.
 *
 * Every move we send gets an id (our counter); the heartbeat names the move we believe is running
 * (null after our stop, or once the server reported the move's end). A running move that the
 * heartbeat does not name is stopped by the server at once: a lost stop cannot leave the robot
 * moving while the page heartbeats on.
 */
import * as P from './protocol';

export type ConnStatus = 'idle' | 'connecting' | 'open' | 'reconnecting' | 'unauthorized' | 'closed';

export interface ConnectionOptions {
  url: string;
  token: string;
  role?: P.Role;
  client?: string;
  onMessage: (m: P.ServerMessage) => void;
  onStatus: (s: ConnStatus, detail: string) => void;
  WebSocketImpl?: { new (url: string): WebSocket };
  heartbeatMs?: number;
  backoffInitialMs?: number;
  backoffMaxMs?: number;
  /** no message from the server for this long while open -> the link is considered lost */
  silenceMs?: number;
  now?: () => number;
  /**
   * Heartbeats go out only while this says the UI is alive (the page's main thread checked in
   * recently): a frozen page must let the server's 500 ms dead-man stop the robot.
   */
  alive?: () => boolean;
}

/** ws[s]://host:port/ws from what the user typed ('' = the page's own server). */
export function wsUrl(address: string, page: { protocol: string; host: string }): string {
  let a = address.trim();
  const secure = page.protocol === 'https:';
  if (!a) a = page.host;
  if (/^https?:\/\//i.test(a)) a = a.replace(/^http/i, 'ws');
  if (!/^wss?:\/\//i.test(a)) a = (secure ? 'wss://' : 'ws://') + a;
  const u = new URL(a);
  if (u.pathname === '/' || u.pathname === '') u.pathname = '/ws';
  u.search = '';
  u.hash = '';
  return u.toString();
}

/** Events that end a move (their data.move_id names it). */
const END_KINDS: ReadonlySet<string> = new Set(['reached', 'timeout', 'stopped', 'operator_lost', 'estop']);

export class Connection {
  status: ConnStatus = 'idle';
  /** welcome received on the current socket */
  welcomed = false;
  operator = false;
  attempts = 0;
  lastRxMs = 0;
  sent = 0;
  /** the move we believe is running (its id), or null */
  moveId: P.MoveId | null = null;
  private moveSeq = 0;
  private ws: WebSocket | null = null;
  private hbTimer: ReturnType<typeof setInterval> | null = null;
  private retryTimer: ReturnType<typeof setTimeout> | null = null;
  private watchdog: ReturnType<typeof setInterval> | null = null;
  private stopped = false;
  private lastHbMs = 0;
  private readonly o: Required<Omit<ConnectionOptions, 'WebSocketImpl'>> & { WebSocketImpl?: ConnectionOptions['WebSocketImpl'] };

  /** The subset of the API the app uses (also implemented by the worker proxy, net.ts). */
  static readonly API = ['connect', 'close', 'send', 'setOperator', 'beat'] as const;

  constructor(opts: ConnectionOptions) {
    this.o = {
      role: 'operator',
      client: 'softtwin-web',
      heartbeatMs: 100,
      backoffInitialMs: 500,
      backoffMaxMs: 8000,
      silenceMs: 3000,
      now: () => (typeof performance !== 'undefined' ? performance.now() : Date.now()),
      alive: () => true,
      ...opts,
    };
  }

  get url(): string {
    return this.o.url;
  }

  connect(): void {
    this.stopped = false;
    this.open();
  }

  /** Close for good (no reconnection). */
  close(): void {
    this.stopped = true;
    this.clearTimers();
    const ws = this.ws;
    this.ws = null;
    if (ws) {
      try {
        if (this.operator && ws.readyState === 1) ws.send(P.encode(P.lease('release')));
        ws.close(1000, 'bye');
      } catch {
        /* already closed */
      }
    }
    this.welcomed = false;
    this.setOperator(false);
    this.setStatus('closed', 'disconnected');
  }

  /** Send a message now; false if the socket is not open (nothing is queued: stale commands are dangerous). */
  send(m: P.ClientMessage): boolean {
    const ws = this.ws;
    if (!ws || ws.readyState !== 1 || !this.welcomed) return false;
    if (m.type === 'move') {
      m = { ...m, id: m.id ?? ++this.moveSeq };
      this.moveId = m.id ?? null;
    } else if (m.type === 'stop' || m.type === 'estop') {
      this.moveId = null;
    }
    ws.send(P.encode(m));
    this.sent++;
    return true;
  }

  /** Heartbeat while we hold the operator lease. */
  setOperator(op: boolean): void {
    this.operator = op;
    if (op && !this.hbTimer && this.status === 'open') {
      this.hbTimer = setInterval(() => this.beat(), this.o.heartbeatMs);
      this.beat();
    } else if (!op && this.hbTimer) {
      clearInterval(this.hbTimer);
      this.hbTimer = null;
    }
  }

  /** Also called from the XR frame loop: a heartbeat if the last one is >= heartbeatMs old. */
  beat(): void {
    const t = this.o.now();
    if (!this.operator || t - this.lastHbMs < this.o.heartbeatMs * 0.9 || !this.o.alive()) return;
    if (this.send(P.heartbeat(Math.round(t), this.moveId))) this.lastHbMs = t;
  }

  private open(): void {
    this.clearTimers();
    this.setStatus(this.attempts === 0 ? 'connecting' : 'reconnecting', this.o.url);
    let ws: WebSocket;
    try {
      const Impl = this.o.WebSocketImpl ?? WebSocket;
      ws = new Impl(this.o.url);
    } catch (e) {
      this.setStatus('closed', `cannot open ${this.o.url}: ${(e as Error).message}`);
      this.scheduleRetry();
      return;
    }
    this.ws = ws;
    this.welcomed = false;
    ws.onopen = () => {
      if (this.ws !== ws) return;
      ws.send(P.encode(P.hello(this.o.token, this.o.role, this.o.client)));
      this.lastRxMs = this.o.now();
    };
    ws.onmessage = (ev: MessageEvent) => {
      if (this.ws !== ws) return;
      this.lastRxMs = this.o.now();
      const m = P.decode(typeof ev.data === 'string' ? ev.data : '');
      if (!m) return;
      if (m.type === 'welcome') {
        this.welcomed = true;
        this.attempts = 0;
        this.setStatus('open', `connected to ${this.o.url}`);
        this.startWatchdog();
      } else if (m.type === 'error' && m.code === 'unauthorized') {
        this.stopped = true;
        this.setStatus('unauthorized', m.message || 'token refused');
      }
      if (m.type === 'event' && END_KINDS.has(m.kind) && m.data?.move_id === this.moveId) this.moveId = null;
      if (m.type === 'lease_state') this.setOperator(m.you);
      if (m.type === 'welcome') this.setOperator(m.role === 'operator');
      this.o.onMessage(m);
    };
    ws.onclose = (ev: CloseEvent) => {
      if (this.ws !== ws) return;
      this.ws = null;
      this.moveId = null; // the server stops a move whose operator is gone
      this.welcomed = false;
      this.setOperator(false);
      if (ev.code === 4001) {
        this.stopped = true;
        this.setStatus('unauthorized', 'the server refused the token');
        return;
      }
      if (this.stopped) return;
      this.scheduleRetry(ev.code ? `connection lost (code ${ev.code})` : 'connection lost');
    };
    ws.onerror = () => {
      /* onclose follows */
    };
  }

  private scheduleRetry(why = 'connection lost'): void {
    if (this.stopped) return;
    this.clearTimers();
    const base = Math.min(this.o.backoffMaxMs, this.o.backoffInitialMs * 2 ** Math.min(this.attempts, 10));
    const delay = Math.round(base * (0.8 + 0.4 * Math.random()));
    this.attempts++;
    this.setStatus('reconnecting', `${why}: reconnecting in ${(delay / 1000).toFixed(1)} s (try ${this.attempts})`);
    this.retryTimer = setTimeout(() => this.open(), delay);
  }

  private startWatchdog(): void {
    if (this.watchdog) clearInterval(this.watchdog);
    this.watchdog = setInterval(() => {
      if (this.status === 'open' && this.o.now() - this.lastRxMs > this.o.silenceMs) {
        const ws = this.ws;
        this.ws = null;
        this.welcomed = false;
        this.setOperator(false);
        try {
          ws?.close(4000, 'server silent');
        } catch {
          /* ignore */
        }
        this.scheduleRetry('the server went silent');
      }
    }, 250);
  }

  private clearTimers(): void {
    if (this.hbTimer) clearInterval(this.hbTimer);
    if (this.retryTimer) clearTimeout(this.retryTimer);
    if (this.watchdog) clearInterval(this.watchdog);
    this.hbTimer = this.retryTimer = this.watchdog = null;
  }

  private setStatus(s: ConnStatus, detail: string): void {
    this.status = s;
    this.o.onStatus(s, detail);
  }
}
