/**
 * Replay of the last move: keep the states of the last move (move_started .. its end) and play
 * them back on the hologram with their own timing (the server's t_s).
 */
import type { StateMsg } from './protocol';

export const MAX_FRAMES = 6000; // 200 s at 30 Hz

export class MoveRecorder {
  private current: StateMsg[] | null = null;
  /** the last complete move */
  last: StateMsg[] = [];
  lastOutcome = '';

  get recording(): boolean {
    return this.current !== null;
  }

  start(first?: StateMsg | null): void {
    this.current = first ? [first] : [];
  }

  push(s: StateMsg): void {
    if (!this.current) return;
    if (this.current.length >= MAX_FRAMES) this.current.shift();
    this.current.push(s);
  }

  /** End the move; it becomes the one to replay if it has at least two states. */
  stop(outcome = ''): void {
    if (this.current && this.current.length >= 2) {
      this.last = this.current;
      this.lastOutcome = outcome;
    }
    this.current = null;
  }

  get duration(): number {
    return this.last.length >= 2 ? this.last[this.last.length - 1].t_s - this.last[0].t_s : 0;
  }
}

export class Player {
  private i = 0;
  constructor(readonly frames: StateMsg[], readonly speed = 1) {}

  get duration(): number {
    return this.frames.length >= 2 ? (this.frames[this.frames.length - 1].t_s - this.frames[0].t_s) / this.speed : 0;
  }

  /** The state to show `elapsed` seconds into the playback (the last one at or before it). */
  at(elapsed: number): StateMsg | null {
    const f = this.frames;
    if (!f.length) return null;
    const t = f[0].t_s + elapsed * this.speed;
    if (this.i >= f.length || f[this.i].t_s > t) this.i = 0;
    while (this.i + 1 < f.length && f[this.i + 1].t_s <= t) this.i++;
    return f[this.i];
  }

  done(elapsed: number): boolean {
    return elapsed >= this.duration;
  }
}
