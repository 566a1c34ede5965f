import { describe, expect, it } from 'vitest';
import { MoveRecorder, Player } from '../../src/replay';
import { detectXR, MSG_HTTPS, MSG_NO_AR, isLocalhost } from '../../src/support';
import type { StateMsg } from '../../src/protocol';

const st = (seq: number, t_s: number) => ({ type: 'state', seq, t_s } as unknown as StateMsg);

describe('replay of the last move', () => {
  it('records from move start to its end, and keeps the last complete move', () => {
    const r = new MoveRecorder();
    r.push(st(0, 0)); // not recording: ignored
    r.start(st(1, 1));
    r.push(st(2, 1.1));
    r.push(st(3, 1.5));
    r.stop('reached');
    expect(r.last.map((s) => s.seq)).toEqual([1, 2, 3]);
    expect(r.duration).toBeCloseTo(0.5);
    r.start();
    r.push(st(9, 5));
    r.stop('estop'); // one state: not a replayable move
    expect(r.last.map((s) => s.seq)).toEqual([1, 2, 3]);
    expect(r.lastOutcome).toBe('reached');
  });

  it('plays back with the recorded timing', () => {
    const p = new Player([st(1, 10), st(2, 10.1), st(3, 10.5)]);
    expect(p.at(0)!.seq).toBe(1);
    expect(p.at(0.05)!.seq).toBe(1);
    expect(p.at(0.1)!.seq).toBe(2);
    expect(p.at(0.49)!.seq).toBe(2);
    expect(p.at(2)!.seq).toBe(3);
    expect(p.at(0)!.seq).toBe(1); // rewinds
    expect(p.done(0.4)).toBe(false);
    expect(p.done(0.5)).toBe(true);
  });
});

describe('feature detection messages', () => {
  const xr = (ar: boolean, vr: boolean) => ({ isSessionSupported: async (m: string) => (m === 'immersive-ar' ? ar : vr) });
  it('insecure and not localhost: HTTPS needed', async () => {
    expect((await detectXR({ isSecureContext: false, hostname: '192.168.1.5', xr: undefined })).message).toBe(MSG_HTTPS);
  });
  it('localhost is fine without TLS', () => {
    expect(isLocalhost('localhost')).toBe(true);
    expect(isLocalhost('127.0.0.1')).toBe(true);
    expect(isLocalhost('10.0.0.1')).toBe(false);
  });
  it('no navigator.xr: AR not supported', async () => {
    const s = await detectXR({ isSecureContext: true, hostname: 'x', xr: undefined });
    expect(s.message.startsWith(MSG_NO_AR)).toBe(true);
    expect(s.mode).toBeNull();
  });
  it('AR first, VR (HoloLens 2) as fallback', async () => {
    expect((await detectXR({ isSecureContext: true, hostname: 'x', xr: xr(true, true) })).mode).toBe('immersive-ar');
    const vr = await detectXR({ isSecureContext: true, hostname: 'x', xr: xr(false, true) });
    expect(vr.mode).toBe('immersive-vr');
    expect(vr.message.startsWith(MSG_NO_AR)).toBe(true);
    expect((await detectXR({ isSecureContext: true, hostname: 'x', xr: xr(false, false) })).mode).toBeNull();
  });
});
