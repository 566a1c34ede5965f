import { afterEach, beforeEach, describe, expect, it, vi } from 'vitest';
import { Connection, wsUrl, type ConnStatus } from '../../src/connection';

class FakeWS {
  static all: FakeWS[] = [];
  readyState = 0;
  sent: any[] = [];
  onopen: (() => void) | null = null;
  onmessage: ((e: { data: string }) => void) | null = null;
  onclose: ((e: { code: number }) => void) | null = null;
  onerror: (() => void) | null = null;
  constructor(public url: string) { FakeWS.all.push(this); }
  send(t: string) { this.sent.push(JSON.parse(t)); }
  close() { this.readyState = 3; }
  // test helpers
  open() { this.readyState = 1; this.onopen?.(); }
  rx(m: object) { this.onmessage?.({ data: JSON.stringify(m) }); }
  drop(code = 1006) { this.readyState = 3; this.onclose?.({ code }); }
}

const WELCOME = { type: 'welcome', protocol: 1, session: 's1', role: 'operator', observers: ['cc'], observer: 'cc' };

describe('wsUrl', () => {
  const page = { protocol: 'http:', host: 'robot.local:8080' };
  it('defaults to the page\'s own server', () => expect(wsUrl('', page)).toBe('ws://robot.local:8080/ws'));
  it('takes host:port, http(s) and ws(s) addresses', () => {
    expect(wsUrl('10.0.0.2:9000', page)).toBe('ws://10.0.0.2:9000/ws');
    expect(wsUrl('https://h:1/', page)).toBe('wss://h:1/ws');
    expect(wsUrl('wss://h:1/ws?token=x', page)).toBe('wss://h:1/ws');
  });
  it('uses wss from an https page', () => expect(wsUrl('h:1', { protocol: 'https:', host: 'x' })).toBe('wss://h:1/ws'));
});

describe('Connection', () => {
  let statuses: ConnStatus[];
  let msgs: any[];
  let conn: Connection;
  let t = 0;
  beforeEach(() => {
    vi.useFakeTimers();
    vi.spyOn(Math, 'random').mockReturnValue(0.5);
    FakeWS.all = [];
    statuses = [];
    msgs = [];
    t = 0;
    conn = new Connection({
      url: 'ws://h/ws', token: 'tok', WebSocketImpl: FakeWS as any,
      onMessage: (m) => msgs.push(m), onStatus: (s) => statuses.push(s), now: () => t,
    });
  });
  afterEach(() => {
    conn.close();
    vi.useRealTimers();
    vi.restoreAllMocks();
  });
  const advance = (ms: number) => {
    for (let k = 0; k < ms; k++) { t += 1; vi.advanceTimersByTime(1); }
  };

  it('says hello with the token first', () => {
    conn.connect();
    FakeWS.all[0].open();
    expect(FakeWS.all[0].sent[0]).toMatchObject({ type: 'hello', token: 'tok', role: 'operator', protocol: 1 });
  });

  it('sends nothing before welcome, then heartbeats every 100 ms while operator', () => {
    conn.connect();
    const ws = FakeWS.all[0];
    ws.open();
    expect(conn.send({ type: 'stop' })).toBe(false);
    ws.rx(WELCOME);
    expect(statuses).toContain('open');
    advance(1000);
    const hb = ws.sent.filter((m) => m.type === 'heartbeat');
    expect(hb.length).toBeGreaterThanOrEqual(9);
    expect(hb.length).toBeLessThanOrEqual(11);
    ws.rx({ type: 'lease_state', holder: 'other', you: false });
    const n = ws.sent.length;
    advance(500);
    expect(ws.sent.length).toBe(n); // a viewer does not heartbeat
  });

  it('no heartbeat while the page is not alive (a frozen UI lets the server stop the robot)', () => {
    let alive = true;
    const c2 = new Connection({
      url: 'ws://h/ws', token: 'tok', WebSocketImpl: FakeWS as any, onMessage: () => {}, onStatus: () => {}, now: () => t,
      alive: () => alive,
    });
    c2.connect();
    const ws = FakeWS.all.at(-1)!;
    ws.open();
    ws.rx(WELCOME);
    advance(300);
    const n = ws.sent.filter((m) => m.type === 'heartbeat').length;
    expect(n).toBeGreaterThanOrEqual(3);
    alive = false;
    advance(1000);
    expect(ws.sent.filter((m) => m.type === 'heartbeat').length).toBe(n);
    alive = true;
    advance(150);
    expect(ws.sent.filter((m) => m.type === 'heartbeat').length).toBeGreaterThan(n);
    c2.close();
  });

  it('reconnects with exponential backoff and says hello again', () => {
    conn.connect();
    FakeWS.all[0].open();
    FakeWS.all[0].rx(WELCOME);
    FakeWS.all[0].drop();
    expect(statuses.at(-1)).toBe('reconnecting');
    advance(499);
    expect(FakeWS.all.length).toBe(1);
    advance(2);
    expect(FakeWS.all.length).toBe(2); // 500 ms
    FakeWS.all[1].drop();
    advance(999);
    expect(FakeWS.all.length).toBe(2);
    advance(2);
    expect(FakeWS.all.length).toBe(3); // 1 s
    FakeWS.all[2].open();
    expect(FakeWS.all[2].sent[0].type).toBe('hello');
    FakeWS.all[2].rx(WELCOME);
    expect(conn.attempts).toBe(0);
    // only hello and heartbeats go out on reconnect: no command is replayed
    advance(300);
    expect(new Set(FakeWS.all[2].sent.map((m) => m.type))).toEqual(new Set(['hello', 'heartbeat']));
  });

  it('a refused token stops reconnecting', () => {
    conn.connect();
    FakeWS.all[0].open();
    FakeWS.all[0].rx({ type: 'error', code: 'unauthorized', message: 'bad token' });
    FakeWS.all[0].drop(4001);
    advance(20000);
    expect(FakeWS.all.length).toBe(1);
    expect(statuses.at(-1)).toBe('unauthorized');
  });

  it('a silent server counts as a lost connection', () => {
    conn.connect();
    FakeWS.all[0].open();
    FakeWS.all[0].rx(WELCOME);
    advance(3500);
    expect(statuses).toContain('reconnecting');
    advance(1000);
    expect(FakeWS.all.length).toBe(2);
  });

  it('heartbeats name the move we believe runs: its id after a move, null after our stop', () => {
    conn.connect();
    const ws = FakeWS.all[0];
    ws.open();
    ws.rx(WELCOME);
    const lastHb = () => ws.sent.filter((m) => m.type === 'heartbeat').at(-1);
    advance(150);
    expect(lastHb().move).toBeNull();
    conn.send({ type: 'move', position_mm: [0, 0, 100] });
    const mv = ws.sent.at(-1);
    expect(mv.type).toBe('move');
    expect(mv.id).toBe(1);
    advance(150);
    expect(lastHb().move).toBe(1);
    conn.send({ type: 'stop' }); // even if this stop is lost, the next heartbeat says "no move"
    advance(150);
    expect(lastHb().move).toBeNull();
  });

  it('the end of our move clears its id; the end of an older move does not', () => {
    conn.connect();
    const ws = FakeWS.all[0];
    ws.open();
    ws.rx(WELCOME);
    conn.send({ type: 'move' });
    conn.send({ type: 'move' }); // replaces move 1
    ws.rx({ type: 'event', kind: 'stopped', message: 'x', data: { move_id: 1 } });
    expect(conn.moveId).toBe(2);
    ws.rx({ type: 'event', kind: 'reached', message: 'x', data: { move_id: 2 } });
    expect(conn.moveId).toBeNull();
    conn.send({ type: 'move' });
    ws.drop();
    expect(conn.moveId).toBeNull(); // a new socket starts with no move (the server stopped it)
  });
});
