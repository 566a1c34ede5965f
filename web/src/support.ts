/** What this browser can do, and what to tell the user when it cannot. */

export const MSG_HTTPS = 'WebXR needs HTTPS: start the server with --tls-self-signed';
export const MSG_NO_AR = 'AR not supported here';

export interface XREnv {
  isSecureContext: boolean;
  hostname: string;
  xr: { isSessionSupported(mode: string): Promise<boolean> } | undefined | null;
}

export interface XRSupport {
  ar: boolean;
  vr: boolean;
  /** the mode the "Enter" button starts, or null */
  mode: 'immersive-ar' | 'immersive-vr' | null;
  message: string;
}

export function isLocalhost(hostname: string): boolean {
  return hostname === 'localhost' || hostname === '::1' || hostname === '[::1]' || /^127\./.test(hostname) || hostname.endsWith('.localhost');
}

export async function detectXR(env: XREnv): Promise<XRSupport> {
  if (!env.isSecureContext && !isLocalhost(env.hostname)) return { ar: false, vr: false, mode: null, message: MSG_HTTPS };
  if (!env.xr) return { ar: false, vr: false, mode: null, message: `${MSG_NO_AR}: this browser has no WebXR (the desktop view works).` };
  const q = async (m: string) => {
    try {
      return await env.xr!.isSessionSupported(m);
    } catch {
      return false;
    }
  };
  const [ar, vr] = await Promise.all([q('immersive-ar'), q('immersive-vr')]);
  if (ar) return { ar, vr, mode: 'immersive-ar', message: 'AR ready: press Enter AR.' };
  if (vr) return { ar, vr, mode: 'immersive-vr', message: `${MSG_NO_AR}: immersive-vr fallback (HoloLens 2 / VR headsets): press Enter XR.` };
  return { ar, vr, mode: null, message: `${MSG_NO_AR}: no immersive session on this device (the desktop view works).` };
}
