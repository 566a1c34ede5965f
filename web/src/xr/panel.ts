/**
 * 3D panels for XR: a canvas drawn with buttons, sliders and text, shown as a texture on a plane,
 * hit by controller / hand rays (uv -> widget). Sized to be readable at arm's length: a 0.44 m
 * wide panel at 0.6 m shows 26 px text (of 1024 px) about 11 mm high.
 */
import { CanvasTexture, DoubleSide, Mesh, MeshBasicMaterial, PlaneGeometry, SRGBColorSpace, Vector3 } from 'three';

export type WidgetStyle = 'normal' | 'primary' | 'danger' | 'toggle';

export interface Widget {
  id: string;
  x: number; y: number; w: number; h: number;
  kind: 'button' | 'slider' | 'label';
  text: () => string;
  visible?: () => boolean;
  enabled?: () => boolean;
  active?: () => boolean;
  style?: WidgetStyle;
  font?: number;
  onPress?: () => void;
  slider?: { min: () => number; max: () => number; value: () => number; onChange: (v: number, final: boolean) => void; unit?: string };
}

export class Panel {
  readonly mesh: Mesh;
  readonly widgets: Widget[] = [];
  hover: string | null = null;
  pressed: string | null = null;
  private readonly canvas: HTMLCanvasElement;
  private readonly ctx: CanvasRenderingContext2D;
  private readonly texture: CanvasTexture;
  private signature = '';
  private lastDraw = -1e9;

  constructor(readonly name: string, readonly px: { w: number; h: number }, readonly widthM: number, readonly title = '') {
    this.canvas = document.createElement('canvas');
    this.canvas.width = px.w;
    this.canvas.height = px.h;
    this.ctx = this.canvas.getContext('2d')!;
    this.texture = new CanvasTexture(this.canvas);
    this.texture.colorSpace = SRGBColorSpace;
    const heightM = (widthM * px.h) / px.w;
    this.mesh = new Mesh(
      new PlaneGeometry(widthM, heightM),
      new MeshBasicMaterial({ map: this.texture, transparent: true, side: DoubleSide, depthWrite: true, toneMapped: false }),
    );
    this.mesh.name = `panel-${name}`;
    this.mesh.userData.panel = this;
    this.mesh.renderOrder = 10;
  }

  add(w: Widget): Widget {
    this.widgets.push(w);
    return w;
  }

  /** The widget under a uv hit, if visible. */
  widgetAt(u: number, v: number): Widget | null {
    const x = u * this.px.w, y = (1 - v) * this.px.h;
    for (const w of this.widgets) {
      if (w.kind === 'label' || (w.visible && !w.visible())) continue;
      if (x >= w.x && x <= w.x + w.w && y >= w.y && y <= w.y + w.h) return w;
    }
    return null;
  }

  /** Slider value for a uv hit on slider w. */
  sliderValue(w: Widget, u: number): number {
    const s = w.slider!;
    const x = u * this.px.w;
    const t = Math.min(1, Math.max(0, (x - w.x - 14) / (w.w - 28)));
    return s.min() + t * (s.max() - s.min());
  }

  /** World position of a widget's centre (for tests and for aiming). */
  widgetWorldPosition(id: string, out = new Vector3(), fx = 0.5): Vector3 | null {
    const w = this.widgets.find((x) => x.id === id);
    if (!w) return null;
    const hm = (this.widthM * this.px.h) / this.px.w;
    // sliders: fx along the track, at the track's height; buttons: the centre
    const x = w.kind === 'slider' ? w.x + 14 + fx * (w.w - 28) : w.x + w.w * fx;
    const y = w.kind === 'slider' ? w.y + w.h - 26 : w.y + w.h / 2;
    out.set((x / this.px.w - 0.5) * this.widthM, (0.5 - y / this.px.h) * hm, 0.001);
    return this.mesh.localToWorld(out);
  }

  press(w: Widget): boolean {
    if ((w.visible && !w.visible()) || (w.enabled && !w.enabled())) return false;
    w.onPress?.();
    this.signature = ''; // redraw
    return true;
  }

  /** Redraw if anything shown changed (at most every minIntervalMs). */
  update(nowMs: number, minIntervalMs = 100): void {
    if (nowMs - this.lastDraw < minIntervalMs) return;
    const sig = this.computeSignature();
    if (sig === this.signature) return;
    this.signature = sig;
    this.lastDraw = nowMs;
    this.draw();
  }

  private computeSignature(): string {
    let s = `${this.hover}|${this.pressed}|`;
    for (const w of this.widgets) {
      const vis = !w.visible || w.visible();
      s += vis ? `${w.text()}${w.enabled && !w.enabled() ? '0' : '1'}${w.active?.() ? 'a' : ''}${w.slider ? w.slider.value().toFixed(1) + w.slider.min().toFixed(0) + w.slider.max().toFixed(0) : ''};` : '-;';
    }
    return s;
  }

  draw(): void {
    const c = this.ctx;
    const { w: W, h: H } = this.px;
    c.clearRect(0, 0, W, H);
    c.fillStyle = 'rgba(16, 22, 34, 0.88)';
    roundRect(c, 0, 0, W, H, 28);
    c.fill();
    c.strokeStyle = 'rgba(120, 180, 255, 0.8)';
    c.lineWidth = 4;
    c.stroke();
    c.textBaseline = 'middle';
    for (const w of this.widgets) {
      if (w.visible && !w.visible()) continue;
      const enabled = !w.enabled || w.enabled();
      const font = w.font ?? (w.kind === 'label' ? 26 : 30);
      c.font = `${w.kind === 'label' ? '' : '600 '}${font}px system-ui, sans-serif`;
      if (w.kind === 'label') {
        c.fillStyle = '#e8eef7';
        c.textAlign = 'left';
        wrapText(c, w.text(), w.x, w.y, w.w, w.h, font * 1.2);
        continue;
      }
      if (w.kind === 'button') {
        const active = w.active?.() ?? false;
        let bg = '#2b3a55';
        if (w.style === 'primary') bg = '#1f7a45';
        if (w.style === 'danger') bg = '#c0131b';
        if (w.style === 'toggle' && active) bg = '#2f6fd0';
        if (!enabled) bg = '#2a2f38';
        if (this.hover === w.id && enabled) bg = lighten(bg);
        c.fillStyle = bg;
        roundRect(c, w.x, w.y, w.w, w.h, 16);
        c.fill();
        if (active || this.hover === w.id) {
          c.strokeStyle = this.hover === w.id ? '#ffffff' : '#9cc3ff';
          c.lineWidth = 4;
          c.stroke();
        }
        c.fillStyle = enabled ? '#ffffff' : '#7a8291';
        c.textAlign = 'center';
        c.fillText(w.text(), w.x + w.w / 2, w.y + w.h / 2, w.w - 12);
        continue;
      }
      // slider
      const s = w.slider!;
      const lo = s.min(), hi = s.max(), v = s.value();
      const t = hi > lo ? Math.min(1, Math.max(0, (v - lo) / (hi - lo))) : 0.5;
      c.fillStyle = '#e8eef7';
      c.textAlign = 'left';
      c.fillText(`${w.text()}  ${v.toFixed(1)} ${s.unit ?? ''}`, w.x, w.y + 16);
      const ty = w.y + w.h - 26;
      c.fillStyle = enabled ? '#3b4c6b' : '#2a2f38';
      roundRect(c, w.x + 14, ty - 8, w.w - 28, 16, 8);
      c.fill();
      c.fillStyle = enabled ? '#5aa0ff' : '#555c68';
      roundRect(c, w.x + 14, ty - 8, (w.w - 28) * t, 16, 8);
      c.fill();
      c.beginPath();
      c.arc(w.x + 14 + (w.w - 28) * t, ty, this.hover === w.id ? 22 : 18, 0, Math.PI * 2);
      c.fillStyle = enabled ? '#ffffff' : '#8890a0';
      c.fill();
      c.font = '22px system-ui, sans-serif';
      c.fillStyle = '#9aa6b8';
      c.fillText(lo.toFixed(0), w.x + 14, ty + 30);
      c.textAlign = 'right';
      c.fillText(hi.toFixed(0), w.x + w.w - 14, ty + 30);
    }
    this.texture.needsUpdate = true;
  }

  dispose(): void {
    this.texture.dispose();
    (this.mesh.material as MeshBasicMaterial).dispose();
    this.mesh.geometry.dispose();
  }
}

function roundRect(c: CanvasRenderingContext2D, x: number, y: number, w: number, h: number, r: number): void {
  c.beginPath();
  c.moveTo(x + r, y);
  c.arcTo(x + w, y, x + w, y + h, r);
  c.arcTo(x + w, y + h, x, y + h, r);
  c.arcTo(x, y + h, x, y, r);
  c.arcTo(x, y, x + w, y, r);
  c.closePath();
}

function lighten(hex: string): string {
  const n = parseInt(hex.slice(1), 16);
  const f = (s: number) => Math.min(255, ((n >> s) & 255) + 40);
  return `rgb(${f(16)}, ${f(8)}, ${f(0)})`;
}

function wrapText(c: CanvasRenderingContext2D, text: string, x: number, y: number, w: number, h: number, lh: number): void {
  let line = '';
  let yy = y + lh / 2;
  for (const para of text.split('\n')) {
    for (const word of para.split(' ')) {
      const test = line ? `${line} ${word}` : word;
      if (c.measureText(test).width > w && line) {
        c.fillText(line, x, yy);
        line = word;
        yy += lh;
        if (yy > y + h) return;
      } else line = test;
    }
    c.fillText(line, x, yy);
    line = '';
    yy += lh;
    if (yy > y + h) return;
  }
}
