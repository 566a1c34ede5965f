/**
 * The X/Y/Z target sliders of the selected platform: their value [mm, robot frame, one decimal],
 * their range (the platform's workspace with a margin), and the sending of `set_target` for the
 * server's IK preview: the latest value wins, at most one message every `intervalMs`.
 */
import type { Vec3 } from './geometry';
import { bounds } from './kinematics';

export const TARGET_SEND_INTERVAL_MS = 100;

/** One decimal of a mm, never -0. */
export function round1(v: number): number {
  return Math.round(v * 10) / 10 + 0;
}

export class TargetSliders {
  value: Vec3 = [0, 0, 0];
  range: { min: Vec3; max: Vec3 } = { min: [-50, -50, 0], max: [50, 50, 150] };
  private lastSent = -1e9;
  private timer: ReturnType<typeof setTimeout> | null = null;

  constructor(
    private readonly send: (value: Vec3) => void,
    private readonly intervalMs = TARGET_SEND_INTERVAL_MS,
    private readonly now: () => number = () => performance.now(),
  ) {}

  /** The sliders span these points [mm, flat x,y,z,...] with a margin. */
  fit(points: ArrayLike<number>): void {
    const b = bounds(points);
    const pad = (b.max[2] - b.min[2]) * 0.15 + 5;
    this.range = {
      min: [b.min[0] - pad, b.min[1] - pad, b.min[2] - pad],
      max: [b.max[0] + pad, b.max[1] + pad, b.max[2] + pad],
    };
  }

  /** Put the sliders at p without sending anything (a platform was selected: its observed position). */
  place(p: ArrayLike<number>): void {
    this.value = [round1(p[0]), round1(p[1]), round1(p[2])];
  }

  /** The user set the target; `final` (a slider let go) sends at once when allowed. */
  set(p: ArrayLike<number>, final = true): void {
    this.place(p);
    this.schedule(final);
  }

  setAxis(axis: 0 | 1 | 2, valueMm: number, final = true): void {
    const v: Vec3 = [...this.value];
    v[axis] = valueMm;
    this.set(v, final);
  }

  /** Drop a pending send (a move takes the target with it). */
  cancel(): void {
    if (this.timer) clearTimeout(this.timer);
    this.timer = null;
  }

  private schedule(now: boolean): void {
    const go = () => {
      this.timer = null;
      this.lastSent = this.now();
      this.send(this.value);
    };
    const wait = this.intervalMs - (this.now() - this.lastSent);
    if (now && wait <= 0) {
      this.cancel();
      go();
    } else if (!this.timer) this.timer = setTimeout(go, Math.max(0, wait));
  }
}
