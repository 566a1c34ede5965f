import { afterEach, beforeEach, describe, expect, it, vi } from 'vitest';
import { TARGET_SEND_INTERVAL_MS, TargetSliders, round1 } from '../../src/target';
import { FrameStats } from '../../src/stats';

describe('the target sliders', () => {
  let t = 0;
  let sent: number[][];
  let sliders: TargetSliders;
  beforeEach(() => {
    vi.useFakeTimers();
    t = 10_000;
    sent = [];
    sliders = new TargetSliders((v) => sent.push([...v]), TARGET_SEND_INTERVAL_MS, () => t);
  });
  afterEach(() => vi.useRealTimers());
  const advance = (ms: number) => {
    t += ms;
    vi.advanceTimersByTime(ms);
  };

  it('a released slider sends at once; values are kept to 0.1 mm', () => {
    sliders.setAxis(2, 110.26, true);
    expect(sent).toEqual([[0, 0, 110.3]]);
    expect(sliders.value).toEqual([0, 0, 110.3]);
  });

  it('while dragging, at most one set_target every 100 ms goes out, and the latest value wins', () => {
    sliders.setAxis(0, 1, true);
    for (let k = 2; k <= 6; k++) {
      advance(10);
      sliders.setAxis(0, k, false);
    }
    expect(sent).toEqual([[1, 0, 0]]);
    advance(TARGET_SEND_INTERVAL_MS);
    expect(sent).toEqual([[1, 0, 0], [6, 0, 0]]);
  });

  it('cancel drops a pending send (the move carries the target itself)', () => {
    sliders.set([1, 2, 3], true);
    sliders.set([4, 5, 6], false);
    sliders.cancel();
    advance(1000);
    expect(sent).toEqual([[1, 2, 3]]);
  });

  it('placing the sliders at a platform sends nothing', () => {
    sliders.place([12.345, -0.04, 99.99]);
    advance(1000);
    expect(sliders.value).toEqual([12.3, 0, 100]);
    expect(Object.is(sliders.value[1], -0)).toBe(false);
    expect(sent).toEqual([]);
  });

  it('the range spans the workspace with a margin of 15 % of its height plus 5 mm', () => {
    sliders.fit([-10, -20, 50, 10, 20, 150]);
    expect(sliders.range).toEqual({ min: [-30, -40, 30], max: [30, 40, 170] });
  });

  it('round1 never gives -0', () => expect(Object.is(round1(-0.04), 0)).toBe(true));
});

describe('the frame statistics', () => {
  it('fps from the frame times of the last second, the mean and the worst frame, state latency', () => {
    const st = new FrameStats();
    for (let k = 0; k <= 60; k++) st.frame(k * 20, k === 30 ? 9 : 3);
    expect(st.fps).toBeCloseTo(50, 5);
    expect(st.frames).toBe(61);
    expect(st.frameMsMax).toBe(9);
    expect(st.frameMs).toBeCloseTo((60 * 3 + 9) / 61, 9);
    st.stateReceived();
    st.stateDrawn(7);
    st.stateDrawn(2);
    expect([st.statesReceived, st.statesDrawn, st.stateLatencyMs, st.stateLatencyMaxMs]).toEqual([1, 2, 2, 7]);
  });
});
