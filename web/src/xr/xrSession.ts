/**
 * WebXR: `immersive-ar` (Quest passthrough, Android) or the `immersive-vr` fallback (HoloLens 2's
 * Edge: an additive display where black is transparent, so we clear to black), 3D panels for the
 * menu and the sliders, controllers or hands to point (select = press a 3D button / pick a
 * platform) and to grab (squeeze, or pinch on the hologram: the paper's drag), rotate and place
 * the hologram; hit-test placement on real surfaces and an XRAnchor when the hologram is locked,
 * where the device supports them (otherwise the placed pose is kept as it is).
 */
import {
  Box3, Color, Euler, Group, Intersection, Matrix4, Mesh, MeshBasicMaterial, Object3D, Quaternion, Raycaster, RingGeometry,
  Vector3,
} from 'three';
import { XRHandModelFactory } from 'three/examples/jsm/webxr/XRHandModelFactory.js';
import type { App } from '../app';
import { State, locked } from '../stateMachine';
import { rayLine } from '../scene/extras';
import { detectXR, type XRSupport } from '../support';
import { buildControlPanel, buildMenuPanel } from './menus';
import type { Panel, Widget } from './panel';

interface Hand {
  index: number;
  ray: Group;
  grip: Group;
  line: ReturnType<typeof rayLine>;
  hoverPanel: Panel | null;
  hoverWidget: Widget | null;
  slider: { panel: Panel; widget: Widget } | null;
  grabbing: Object3D | null;
  grabbedBySelect: boolean;
  connected: boolean;
}

const _m = new Matrix4();
const _v = new Vector3();
const _q = new Quaternion();
const _e = new Euler();

export class XRManager {
  support: XRSupport | null = null;
  session: XRSession | null = null;
  mode: 'immersive-ar' | 'immersive-vr' | null = null;
  blendMode: string = '';
  readonly menu: Panel;
  readonly control: Panel;
  readonly panels: Panel[];
  readonly hands: Hand[] = [];
  readonly raycaster = new Raycaster();
  readonly reticle: Mesh;
  private placed = false;
  private hitTestSource: XRHitTestSource | null = null;
  private anchor: XRAnchor | null = null;
  /** the state the anchor logic last saw (null: none yet this session) */
  private lastState: State | null = null;
  private savedBackground: Color | null = null;
  /** frames rendered in the current XR session (the XR test reads it) */
  xrFrames = 0;
  lastSelect: string = '';

  constructor(private readonly app: App) {
    this.menu = buildMenuPanel(app, () => this.exit());
    this.control = buildControlPanel(app);
    this.panels = [this.menu, this.control];
    for (const p of this.panels) {
      p.mesh.visible = false;
      app.stage.scene.add(p.mesh);
    }
    this.reticle = new Mesh(new RingGeometry(0.04, 0.05, 32).rotateX(-Math.PI / 2), new MeshBasicMaterial({ color: 0x7dd3fc }));
    this.reticle.matrixAutoUpdate = false;
    this.reticle.visible = false;
    app.stage.scene.add(this.reticle);
    const r = app.stage.renderer;
    const handFactory = new XRHandModelFactory();
    for (let i = 0; i < 2; i++) {
      const ray = r.xr.getController(i);
      const grip = r.xr.getControllerGrip(i);
      const line = rayLine(1, 0x9cc3ff);
      line.scale.z = 0.6;
      ray.add(line);
      const h: Hand = { index: i, ray, grip, line, hoverPanel: null, hoverWidget: null, slider: null, grabbing: null, grabbedBySelect: false, connected: false };
      ray.addEventListener('connected', () => (h.connected = true));
      ray.addEventListener('disconnected', () => {
        h.connected = false;
        this.release(h);
      });
      ray.addEventListener('selectstart', () => this.onSelectStart(h));
      ray.addEventListener('selectend', () => this.onSelectEnd(h));
      ray.addEventListener('squeezestart', () => this.onSqueezeStart(h));
      ray.addEventListener('squeezeend', () => this.release(h));
      const hand = r.xr.getHand(i);
      hand.add(handFactory.createHandModel(hand, 'spheres'));
      app.stage.scene.add(ray, grip, hand);
      this.hands.push(h);
    }
    app.frameHooks.push((t, f) => this.update(t, f));
  }

  async detect(): Promise<XRSupport> {
    this.support = await detectXR({
      isSecureContext: window.isSecureContext,
      hostname: location.hostname,
      xr: (navigator as Navigator & { xr?: XRSystem }).xr,
    });
    this.app.changed();
    return this.support;
  }

  /** the locked hologram is held by an XRAnchor */
  get anchored(): boolean {
    return !!this.anchor;
  }

  get presenting(): boolean {
    return !!this.session;
  }

  async enter(): Promise<void> {
    const sup = this.support ?? (await this.detect());
    if (!sup.mode) {
      this.app.note(sup.message, 'warn');
      return;
    }
    const xr = (navigator as Navigator & { xr?: XRSystem }).xr!;
    const init: XRSessionInit = {
      optionalFeatures: ['local-floor', 'hand-tracking', ...(sup.mode === 'immersive-ar' ? ['hit-test', 'anchors'] : [])],
    };
    let session: XRSession;
    try {
      session = await xr.requestSession(sup.mode, init);
    } catch (e) {
      this.app.note(`could not start ${sup.mode}: ${(e as Error).message}`, 'error');
      return;
    }
    // local-floor where the device has it (Quest), else local (HoloLens 2 may lack local-floor)
    let refType: XRReferenceSpaceType = 'local';
    try {
      await session.requestReferenceSpace('local-floor');
      refType = 'local-floor';
    } catch {
      /* local */
    }
    const r = this.app.stage.renderer;
    r.xr.setReferenceSpaceType(refType);
    this.session = session;
    this.mode = sup.mode;
    this.placed = false;
    this.lastState = null;
    this.xrFrames = 0;
    session.addEventListener('end', () => this.onEnd());
    // background: passthrough (alpha-blend) and additive displays need a transparent / black clear
    this.savedBackground = this.app.stage.scene.background as Color | null;
    this.app.stage.scene.background = null;
    r.setClearColor(0x000000, 0);
    await r.xr.setSession(session);
    this.blendMode = (session as XRSession & { environmentBlendMode?: string }).environmentBlendMode ?? 'opaque';
    this.app.stage.grid.visible = this.blendMode === 'opaque';
    this.app.stage.transform.detach();
    for (const p of this.panels) p.mesh.visible = true;
    document.body.classList.add('xr-presenting');
    if (sup.mode === 'immersive-ar') this.setupHitTest(session);
    this.app.note(`${sup.mode} started (${this.blendMode}, ${refType})`, 'ok');
  }

  exit(): void {
    this.session?.end().catch(() => undefined);
  }

  private onEnd(): void {
    this.session = null;
    this.hitTestSource?.cancel();
    this.hitTestSource = null;
    this.anchor?.delete();
    this.anchor = null;
    this.reticle.visible = false;
    for (const p of this.panels) p.mesh.visible = false;
    document.body.classList.remove('xr-presenting');
    for (const h of this.hands) this.release(h);
    const a = this.app;
    a.stage.scene.background = this.savedBackground;
    a.stage.renderer.setClearColor(0x0b1020, 1);
    a.stage.grid.visible = true;
    a.stage.placement.position.set(0, 0, 0);
    a.stage.placement.quaternion.identity();
    a.stage.resize();
    a.stage.frameCamera(a.session.robot);
    if (a.sm.state === State.Place) a.stage.transform.attach(a.stage.placement);
    a.note('XR session ended', 'info');
  }

  private async setupHitTest(session: XRSession): Promise<void> {
    try {
      const viewer = await session.requestReferenceSpace('viewer');
      this.hitTestSource = (await session.requestHitTestSource?.({ space: viewer })) ?? null;
    } catch {
      this.hitTestSource = null;
    }
  }

  /** Place the panels and the hologram in front of the user on the first XR frame. */
  private placeInFront(frame: XRFrame): boolean {
    const ref = this.app.stage.renderer.xr.getReferenceSpace();
    const pose = ref ? frame.getViewerPose(ref) : null;
    if (!pose) return false;
    const p = pose.transform.position, o = pose.transform.orientation;
    const head = new Vector3(p.x, p.y, p.z);
    _q.set(o.x, o.y, o.z, o.w);
    _e.setFromQuaternion(_q, 'YXZ');
    const yaw = new Quaternion().setFromAxisAngle(new Vector3(0, 1, 0), _e.y);
    const at = (x: number, y: number, z: number) => new Vector3(x, y, z).applyQuaternion(yaw).add(head);
    const place = (obj: Object3D, pos: Vector3, turn = 0) => {
      obj.position.copy(pos);
      obj.quaternion.copy(yaw).multiply(new Quaternion().setFromAxisAngle(new Vector3(0, 1, 0), turn));
    };
    // hologram 0.75 m ahead, 0.45 m below the eyes; menu to the left, sliders to the right, both angled towards the user
    const pl = this.app.stage.placement;
    place(pl, at(0, -0.32, -0.6));
    place(this.menu.mesh, at(-0.45, -0.1, -0.62), 0.6);
    place(this.control.mesh, at(0.45, -0.1, -0.62), -0.6);
    for (const pm of [this.menu.mesh, this.control.mesh]) pm.rotateX(-0.12);
    return true;
  }

  private update(time: number, frame: XRFrame | undefined): void {
    if (!this.session || !frame) return;
    this.xrFrames++;
    const app = this.app;
    app.conn?.beat(); // heartbeat also from the XR frame loop (window timers may be throttled)
    if (!this.placed) this.placed = this.placeInFront(frame);
    // state changes: anchor on lock, free on unlock
    const s = app.sm.state;
    if (s !== this.lastState && this.placed) {
      // locked (or entering XR already locked): anchor it where it now is
      if (locked(s) && (this.lastState === null || !locked(this.lastState)) && !this.anchor && this.placed) this.createAnchor(frame);
      if (s === State.Place && this.anchor) {
        this.anchor.delete();
        this.anchor = null;
      }
      this.lastState = s;
    }
    const ref = app.stage.renderer.xr.getReferenceSpace();
    if (this.anchor && ref && locked(s)) {
      const ap = frame.trackedAnchors?.has(this.anchor) !== false ? frame.getPose(this.anchor.anchorSpace, ref) : null;
      if (ap) {
        _m.fromArray(ap.transform.matrix);
        _m.decompose(app.stage.placement.position, app.stage.placement.quaternion, _v);
      }
    }
    // hit test reticle (State 1 only, AR only)
    this.reticle.visible = false;
    if (this.hitTestSource && s === State.Place && ref) {
      const hit = frame.getHitTestResults(this.hitTestSource)[0];
      const hp = hit?.getPose(ref);
      if (hp) {
        this.reticle.matrix.fromArray(hp.transform.matrix);
        this.reticle.visible = true;
      }
    }
    // rays
    for (const h of this.hands) this.updateRay(h);
    for (const p of this.panels) p.update(time, 150);
  }

  private updateRay(h: Hand): void {
    h.ray.updateMatrixWorld();
    this.raycaster.ray.origin.setFromMatrixPosition(h.ray.matrixWorld);
    this.raycaster.ray.direction.set(0, 0, -1).transformDirection(h.ray.matrixWorld);
    const hits = this.raycaster.intersectObjects(this.panels.map((p) => p.mesh), false);
    const hit = hits[0];
    const panel = (hit?.object.userData.panel as Panel | undefined) ?? null;
    const widget = panel && hit?.uv ? panel.widgetAt(hit.uv.x, hit.uv.y) : null;
    if (h.hoverPanel && (h.hoverPanel !== panel || h.hoverWidget !== widget)) h.hoverPanel.hover = null;
    h.hoverPanel = panel;
    h.hoverWidget = widget;
    if (panel) panel.hover = widget?.id ?? null;
    if (h.slider) {
      // keep dragging along the slider's panel plane even off the widget
      const phit = this.raycaster.intersectObject(h.slider.panel.mesh, false)[0];
      if (phit?.uv) h.slider.widget.slider!.onChange(h.slider.panel.sliderValue(h.slider.widget, phit.uv.x), false);
    }
    h.line.scale.z = hit ? Math.max(0.02, hit.distance) : 0.6;
  }

  private intersectHologram(): Intersection | null {
    return this.raycaster.intersectObjects(this.app.stage.hologram.pickables, false)[0] ?? null;
  }

  private rayNearHologram(h: Hand): boolean {
    const box = new Box3().setFromObject(this.app.stage.hologram.group).expandByScalar(0.05);
    if (box.isEmpty()) return false;
    this.setRay(h);
    return box.containsPoint(this.raycaster.ray.origin) || this.raycaster.ray.intersectsBox(box);
  }

  private setRay(h: Hand): void {
    h.ray.updateMatrixWorld();
    this.raycaster.ray.origin.setFromMatrixPosition(h.ray.matrixWorld);
    this.raycaster.ray.direction.set(0, 0, -1).transformDirection(h.ray.matrixWorld);
  }

  private onSelectStart(h: Hand): void {
    if (!this.session) return;
    this.updateRay(h);
    const app = this.app;
    if (h.hoverPanel && h.hoverWidget) {
      const w = h.hoverWidget;
      this.lastSelect = w.id;
      if (w.kind === 'slider') {
        if (w.enabled && !w.enabled()) return;
        h.slider = { panel: h.hoverPanel, widget: w };
        const phit = this.raycaster.intersectObject(h.hoverPanel.mesh, false)[0];
        if (phit?.uv) w.slider!.onChange(h.hoverPanel.sliderValue(w, phit.uv.x), false);
      } else h.hoverPanel.press(w);
      return;
    }
    if (h.hoverPanel) return; // the panel's background
    const s = app.sm.state;
    if (s === State.Locked) {
      const hit = this.intersectHologram();
      if (hit) {
        const k = hit.object.userData.platform as number;
        app.selectPlatform(k === 0 ? null : k);
        this.lastSelect = `platform-${k}`;
      }
      return;
    }
    if (s === State.Place) {
      if (this.rayNearHologram(h)) {
        this.grab(h, app.stage.placement, true); // a pinch on the hologram grabs it (hands have no squeeze)
      } else if (this.reticle.visible) {
        // place the hologram on the real surface the reticle shows
        this.reticle.matrix.decompose(app.stage.placement.position, _q, _v);
        _e.setFromQuaternion(app.stage.placement.quaternion, 'YXZ');
        app.stage.placement.quaternion.setFromEuler(_e.set(0, _e.y, 0));
      }
    }
  }

  private onSelectEnd(h: Hand): void {
    if (h.slider) {
      const { panel, widget } = h.slider;
      h.slider = null;
      this.setRay(h);
      const phit = this.raycaster.intersectObject(panel.mesh, false)[0];
      const v = phit?.uv ? panel.sliderValue(widget, phit.uv.x) : widget.slider!.value();
      widget.slider!.onChange(v, true);
    }
    if (h.grabbing && h.grabbedBySelect) this.release(h);
  }

  private onSqueezeStart(h: Hand): void {
    if (!this.session) return;
    this.updateRay(h);
    if (h.hoverPanel) {
      this.grab(h, h.hoverPanel.mesh, false);
      return;
    }
    if (this.app.sm.state === State.Place && this.rayNearHologram(h)) this.grab(h, this.app.stage.placement, false);
    else if (locked(this.app.sm.state) && this.rayNearHologram(h)) this.app.note('the hologram is locked: press Drag in the menu to move it', 'info');
  }

  private grab(h: Hand, obj: Object3D, bySelect: boolean): void {
    if (this.hands.some((o) => o.grabbing === obj)) return;
    h.grabbing = obj;
    h.grabbedBySelect = bySelect;
    h.ray.attach(obj); // keeps the world pose: the object now follows (and turns with) the hand
  }

  private release(h: Hand): void {
    const obj = h.grabbing;
    if (!obj) return;
    h.grabbing = null;
    this.app.stage.scene.attach(obj);
    if (obj === this.app.stage.placement) {
      // the robot stands upright: keep only the rotation about the vertical
      _e.setFromQuaternion(obj.quaternion, 'YXZ');
      obj.quaternion.setFromEuler(_e.set(0, _e.y, 0));
    }
  }

  private createAnchor(frame: XRFrame): void {
    const ref = this.app.stage.renderer.xr.getReferenceSpace();
    if (!ref || typeof frame.createAnchor !== 'function') return;
    const p = this.app.stage.placement;
    try {
      const t = new XRRigidTransform(
        { x: p.position.x, y: p.position.y, z: p.position.z },
        { x: p.quaternion.x, y: p.quaternion.y, z: p.quaternion.z, w: p.quaternion.w },
      );
      frame.createAnchor(t, ref)?.then(
        (a) => {
          if (locked(this.app.sm.state) && this.session) this.anchor = a;
          else a.delete();
        },
        () => undefined, // no anchors here: the placed pose is kept
      );
    } catch {
      /* not supported */
    }
  }

  /** The world position of a panel widget: "panel:widget" or "panel:widget@fraction" (along a slider). */
  widgetWorldPosition(id: string): [number, number, number] | null {
    const [ref, frac] = id.split('@');
    const [pname, wid] = ref.includes(':') ? ref.split(':') : ['', ref];
    for (const p of this.panels) {
      if (pname && p.name !== pname) continue;
      const v = p.widgetWorldPosition(wid, undefined, frac ? Number(frac) : 0.5);
      if (v) return [v.x, v.y, v.z];
    }
    return null;
  }
}
