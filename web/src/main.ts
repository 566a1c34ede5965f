/** Entry point: the scene, the HTML UI, XR, the keyboard, and the connection from the page URL. */
import './style.css';
import { App } from './app';
import { State } from './stateMachine';
import { DomUI } from './ui/dom';
import { XRManager } from './xr/xrSession';

const app = new App(document.getElementById('viewport')!);
const xr = new XRManager(app);
const ui = new DomUI(app, document.getElementById('ui')!, {
  enterXR: () => void xr.enter(),
  xrSupport: () => xr.support,
});
void xr.detect().then((s) => {
  if (s.mode !== 'immersive-ar') app.note(s.message, 'warn');
});

// keyboard: Space or Escape = emergency stop (Space is left to text fields), M = move
window.addEventListener('keydown', (e) => {
  const t = e.target as HTMLElement | null;
  const typing = !!t && (t.tagName === 'INPUT' && !['range', 'button', 'checkbox'].includes((t as HTMLInputElement).type) || t.tagName === 'TEXTAREA' || t.tagName === 'SELECT');
  if (e.key === 'Escape' || (e.code === 'Space' && !typing)) {
    e.preventDefault();
    e.stopPropagation();
    app.estop();
  } else if (!typing && (e.key === 'm' || e.key === 'M') && !e.ctrlKey && !e.metaKey && !e.altKey) {
    e.preventDefault();
    app.move();
  } else if (!typing && app.sm.state === State.Place && (e.key === 'r' || e.key === 't')) {
    app.setTransformMode(e.key === 'r' ? 'rotate' : 'translate');
  }
}, { capture: true });

// a focused button must not also be "clicked" by the Space that pressed the e-stop
window.addEventListener('keyup', (e) => {
  const t = e.target as HTMLElement | null;
  if (e.code === 'Space' && t && (t.tagName === 'BUTTON' || (t.tagName === 'INPUT' && (t as HTMLInputElement).type === 'range'))) e.preventDefault();
}, { capture: true });

// the token from the URL the server printed (?token=...); optional ?server=host:port and ?role=viewer
const q = new URLSearchParams(location.search);
const token = q.get('token');
const role = q.get('role') === 'viewer' ? 'viewer' : 'operator';
if (token) {
  app.connect(q.get('server') ?? '', token, role);
  // keep the token out of the address bar (and of screenshots); it stays in memory for reconnects
  history.replaceState(null, '', location.pathname + location.hash);
} else {
  ui.openConnectDialog();
}

declare global {
  interface Window { __softtwin: { app: App; xr: XRManager; ui: DomUI } }
}
window.__softtwin = { app, xr, ui };
