/** Frame and state timing of the page (the status bar's fps, the perf test's numbers). */

export class FrameStats {
  fps = 0;
  /** mean JS + render time of the last 120 frames [ms] */
  frameMs = 0;
  frameMsMax = 0;
  frames = 0;
  statesReceived = 0;
  statesDrawn = 0;
  /** arrival of a state -> start of the frame that draws it [ms] */
  stateLatencyMs = 0;
  stateLatencyMaxMs = 0;
  /** JS time of the frame before renderer.render (state -> scene, UI, XR input) [ms], smoothed */
  updateMs = 0;
  private readonly fpsWindow: number[] = [];
  private readonly frameMsWindow: number[] = [];

  stateReceived(): void {
    this.statesReceived++;
  }

  /** A state that arrived latencyMs ago is being drawn. */
  stateDrawn(latencyMs: number): void {
    this.statesDrawn++;
    this.stateLatencyMs = latencyMs;
    this.stateLatencyMaxMs = Math.max(this.stateLatencyMaxMs, latencyMs);
  }

  /** The frame's work before rendering took ms. */
  updated(ms: number): void {
    this.updateMs = 0.9 * this.updateMs + 0.1 * ms;
  }

  /** A frame at `time` (the animation clock [ms]) took dt ms in all. */
  frame(time: number, dt: number): void {
    this.frames++;
    this.fpsWindow.push(time);
    while (this.fpsWindow.length > 2 && time - this.fpsWindow[0] > 1000) this.fpsWindow.shift();
    if (this.fpsWindow.length > 1) this.fps = ((this.fpsWindow.length - 1) * 1000) / (time - this.fpsWindow[0]);
    this.frameMsWindow.push(dt);
    if (this.frameMsWindow.length > 120) this.frameMsWindow.shift();
    this.frameMs = this.frameMsWindow.reduce((a, b) => a + b, 0) / this.frameMsWindow.length;
    this.frameMsMax = Math.max(...this.frameMsWindow);
  }
}
