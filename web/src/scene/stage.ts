/**
 * The three.js scene of the page: renderer, camera, orbit and transform controls, the user's
 * placement of the robot, and in it the hologram (live state), the ghost (the IK preview of the
 * target), the preview of the geometry draft, the workspace cloud and the target markers.
 * It shows what it is told: the app calls it with the session's robot, machine and states.
 */
import {
  AmbientLight, DirectionalLight, GridHelper, Group, PerspectiveCamera, Raycaster, Scene, Vector2, WebGLRenderer,
} from 'three';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
import { TransformControls } from 'three/examples/jsm/controls/TransformControls.js';
import type { Vec3 } from '../geometry';
import { actuatorCount, distance, fkLengths, platformPosition, poseFromPlatforms, restLengths, type RobotDescription } from '../kinematics';
import type * as P from '../protocol';
import { samePlatform } from '../session';
import { State, generated, locked, type PlatformSel, type Snapshot } from '../stateMachine';
import { TargetMarkers, WorkspaceCloud } from './extras';
import { RobotView } from './robotView';

export type TransformMode = 'translate' | 'rotate';

/** How close [mm] the server's preview must be to the slider target to colour the marker by it. */
const PREVIEW_MATCH_MM = 0.5;

export class Stage {
  readonly renderer: WebGLRenderer;
  readonly scene = new Scene();
  readonly camera = new PerspectiveCamera(50, 1, 0.01, 50);
  readonly orbit: OrbitControls;
  readonly transform: TransformControls;
  /** the user's placement of the hologram (drag / rotate / lock) */
  readonly placement = new Group();
  readonly hologram = new RobotView();
  readonly ghost = new RobotView({ ghost: true });
  readonly preview = new RobotView({ ghost: true, color: 0xc8d6e5, opacity: 0.35 });
  readonly cloud = new WorkspaceCloud();
  readonly markers = new TargetMarkers();
  readonly grid = new GridHelper(1, 20, 0x44536b, 0x2a3345);
  readonly raycaster = new Raycaster();
  private ghostKey = '';

  constructor(readonly host: HTMLElement) {
    this.renderer = new WebGLRenderer({ antialias: true, alpha: true, powerPreference: 'high-performance' });
    this.renderer.setPixelRatio(Math.min(2, window.devicePixelRatio || 1));
    this.renderer.xr.enabled = true;
    this.renderer.setClearColor(0x0b1020, 1);
    host.appendChild(this.renderer.domElement);
    this.renderer.domElement.id = 'view';

    this.scene.add(new AmbientLight(0xffffff, 0.9));
    const sun = new DirectionalLight(0xffffff, 1.6);
    sun.position.set(0.5, 1.5, 0.8);
    this.scene.add(sun);
    this.scene.add(this.grid);
    this.placement.name = 'placement';
    this.scene.add(this.placement);
    this.placement.add(this.hologram.group, this.ghost.group, this.preview.group, this.cloud.points,
      this.markers.target, this.markers.closest, this.markers.errorLine);
    this.hologram.group.visible = this.ghost.group.visible = false;

    this.camera.position.set(0.28, 0.22, 0.34);
    this.orbit = new OrbitControls(this.camera, this.renderer.domElement);
    this.orbit.target.set(0, 0.07, 0);
    this.orbit.enableDamping = true;
    this.orbit.update();
    this.transform = new TransformControls(this.camera, this.renderer.domElement);
    this.transform.setSize(0.8);
    this.transform.addEventListener('dragging-changed', (e) => {
      this.orbit.enabled = !(e as unknown as { value: boolean }).value;
    });
    this.scene.add(this.transform.getHelper());
    this.setTransformMode('translate');
    this.resize();
    window.addEventListener('resize', () => this.resize());
  }

  get presenting(): boolean {
    return this.renderer.xr.isPresenting;
  }

  setTransformMode(mode: TransformMode): void {
    this.transform.setMode(mode);
    this.transform.showX = mode === 'translate';
    this.transform.showZ = mode === 'translate';
    this.transform.showY = true;
  }

  /** A click (a press and release within 5 px) on the canvas calls fn with its screen point. */
  onClick(fn: (clientX: number, clientY: number) => void): void {
    const el = this.renderer.domElement;
    let down: { x: number; y: number } | null = null;
    el.addEventListener('pointerdown', (e) => (down = { x: e.clientX, y: e.clientY }));
    el.addEventListener('pointerup', (e) => {
      if (!down || Math.hypot(e.clientX - down.x, e.clientY - down.y) > 5) return;
      down = null;
      fn(e.clientX, e.clientY);
    });
  }

  /** The platform of the hologram under a screen point: 1..M, null = tip, undefined = none. */
  pickAt(clientX: number, clientY: number): PlatformSel | undefined {
    const r = this.renderer.domElement.getBoundingClientRect();
    const ndc = new Vector2(((clientX - r.left) / r.width) * 2 - 1, -((clientY - r.top) / r.height) * 2 + 1);
    this.raycaster.setFromCamera(ndc, this.camera);
    const hits = this.raycaster.intersectObjects(this.hologram.pickables, false);
    if (!hits.length) return undefined;
    // the tip wins when it is under the pointer (with no tool offset it sits on the last platform)
    const hit = hits.find((h) => h.object.userData.platform === 0) ?? hits[0];
    const k = hit.object.userData.platform as number;
    return k === 0 ? null : k;
  }

  resize(): void {
    const w = this.host.clientWidth || window.innerWidth;
    const h = this.host.clientHeight || window.innerHeight;
    this.camera.aspect = w / Math.max(1, h);
    this.camera.updateProjectionMatrix();
    if (!this.presenting) this.renderer.setSize(w, h);
  }

  /** Fit the desktop camera to the robot. */
  frameCamera(robot: RobotDescription | null): void {
    if (!robot || this.presenting) return;
    const hMm = robot.modules.reduce((s, m) => s + m.length_max_mm + m.platform_height_mm, 0) + (robot.tool_offset_mm ?? 0);
    const h = hMm / 1000;
    const r = Math.max(...robot.modules.map((m) => m.radius_mm)) / 1000;
    const d = Math.max(0.3, 2.3 * Math.max(h, 4 * r));
    const p = this.placement.position;
    this.orbit.target.set(p.x, p.y + h * 0.5, p.z);
    this.camera.position.set(this.orbit.target.x + d * 0.6, this.orbit.target.y + d * 0.35, this.orbit.target.z + d * 0.75);
    this.grid.scale.setScalar(Math.max(0.5, h * 2));
    this.orbit.update();
  }

  /** A new geometry: rebuild the hologram and the ghost. */
  build(robot: RobotDescription): void {
    this.hologram.build(robot);
    this.ghost.build(robot);
    this.ghostKey = '';
  }

  /** The draft at rest, shown in State 0 (not drawn while it has problems). */
  showDraft(draft: RobotDescription | null, ok: boolean, state: State): void {
    if (!draft || !ok) return;
    this.preview.build(draft);
    this.preview.applyPose(fkLengths(draft, restLengths(draft)));
    this.preview.group.visible = state === State.Configure;
  }

  /** What each state shows; `entered` when the state itself changed (not only the selection). */
  showMachine(m: Snapshot, entered: boolean, hasDraft: boolean, workspaceVisible: boolean): void {
    const s = m.state;
    const target = locked(s) && m.selected;
    this.hologram.group.visible = generated(s);
    this.preview.group.visible = s === State.Configure && hasDraft;
    this.hologram.setSelected(target ? m.platform : undefined);
    if (s === State.Place && !this.presenting) this.transform.attach(this.placement);
    else this.transform.detach();
    if (entered && !locked(s)) this.cloud.set(null);
    if (!target) this.markers.hide();
    this.ghost.group.visible = target;
    this.cloud.points.visible = target && workspaceVisible;
  }

  /** Draw a state on the hologram, the ghost of its IK preview, and the markers of the target. */
  drawState(robot: RobotDescription | null, st: P.StateMsg, m: Snapshot, target: Vec3): void {
    if (!robot || !this.hologram.built || st.platforms.length !== robot.modules.length) return;
    const pose = poseFromPlatforms(robot, st.platforms, st.lengths_mm, st.tip_mm);
    this.hologram.applyPose(pose);
    // the ghost: the IK preview of the target, with the same CC kinematics as the server
    const selected = locked(m.state) && m.selected;
    const tg = selected ? st.target : null;
    const ghostRobot = this.ghost.built;
    if (tg?.lengths_mm && ghostRobot && tg.lengths_mm.length === actuatorCount(ghostRobot)) {
      const key = tg.lengths_mm.join(',');
      if (key !== this.ghostKey) {
        this.ghostKey = key;
        this.ghost.applyPose(fkLengths(robot, tg.lengths_mm));
      }
      this.ghost.group.visible = true;
    } else this.ghost.group.visible = false;
    if (selected) {
      const from = platformPosition(pose, m.platform);
      // the slider target at once; reachable / closest from the server's preview of that same target
      const preview = tg && samePlatform(tg.platform, m.platform) && distance(tg.position_mm, target) < PREVIEW_MATCH_MM ? tg : null;
      this.markers.set(target, preview ? preview.reachable : true, preview?.closest_mm ?? null, from);
    }
  }

  render(): void {
    if (!this.presenting) this.orbit.update();
    this.renderer.render(this.scene, this.camera);
  }
}
