// Start the server the e2e tests run against: the REAL `softtwin serve --sim --port 0` (from
// /work/main/.venv, or $SOFTTWIN), or, only while that does not exist yet, the mock in this folder.
// E2E_SERVER=real refuses the fallback; E2E_SERVER=mock forces the mock.
import { spawn, spawnSync } from 'node:child_process';
import path from 'node:path';
import fs from 'node:fs';
import { fileURLToPath } from 'node:url';

const here = path.dirname(fileURLToPath(import.meta.url));
export const REPO = path.resolve(here, '../..');
const SOFTTWIN = process.env.SOFTTWIN ?? path.join(REPO, '.venv/bin/softtwin');
const LINE = /softtwin serve: listening on (https?:\/\/[^\s/]+)\/\?token=(\S+)/;

const PYTHON = path.join(path.dirname(SOFTTWIN), 'python');
let realCmd = null; // [cmd, ...args before the options] of the real server, or false

/** 'real' (softtwin serve, or python -m softtwin.serve from the same venv) or 'mock'. */
export function serverKind() {
  const want = process.env.E2E_SERVER ?? 'auto';
  if (want === 'mock') return 'mock';
  if (realCmd === null) {
    realCmd = false;
    let why = `${SOFTTWIN} not found`;
    for (const c of [[SOFTTWIN, 'serve'], [PYTHON, '-m', 'softtwin.serve']]) {
      if (!fs.existsSync(c[0])) continue;
      const r = spawnSync(c[0], [...c.slice(1), '--help'], { cwd: REPO, timeout: 30000, encoding: 'utf8' });
      if (r.status === 0) { realCmd = c; break; }
      why = `${c.join(' ')} --help: ${(r.stderr || r.stdout || '').trim().split('\n').slice(-1)[0]}`;
    }
    if (!realCmd) {
      if (want === 'real') throw new Error(`E2E_SERVER=real but the real server does not start (${why})`);
      console.warn(`WARNING: the real server is not available (${why}); the e2e tests run against e2e/mock-server.mjs`);
    } else if (realCmd[0] !== SOFTTWIN) console.warn(`note: \`softtwin serve\` fails, using ${realCmd.join(' ')} (the same server)`);
  }
  return realCmd ? 'real' : 'mock';
}

/** Start a server; resolves to { kind, origin, token, url, stop }. */
export async function startServer({ robot = null, modules = 2, timeoutMs = 40000 } = {}) {
  const kind = serverKind();
  let cmd, args;
  if (kind === 'real') {
    [cmd, ...args] = realCmd;
    args.push('--sim', '--port', '0', '--no-record', '--log-level', 'WARNING');
    if (robot) args.push('--robot', path.join(REPO, 'robots', robot));
  } else {
    cmd = process.execPath;
    args = [path.join(here, 'mock-server.mjs'), '--port', '0', '--modules', String(modules)];
  }
  const proc = spawn(cmd, args, { cwd: REPO, stdio: ['ignore', 'pipe', 'pipe'] });
  let out = '', err = '';
  const found = await new Promise((resolve, reject) => {
    const timer = setTimeout(() => reject(new Error(`no "listening on" line from ${cmd} ${args.join(' ')} in ${timeoutMs} ms\nstdout: ${out}\nstderr: ${err}`)), timeoutMs);
    proc.stdout.on('data', (d) => {
      out += d;
      const m = LINE.exec(out);
      if (m) { clearTimeout(timer); resolve(m); }
    });
    proc.stderr.on('data', (d) => { err += d; if (err.length > 20000) err = err.slice(-10000); });
    proc.on('exit', (code) => { clearTimeout(timer); reject(new Error(`${cmd} exited (${code}) before listening\nstdout: ${out}\nstderr: ${err}`)); });
  });
  const [, origin, token] = found;
  const stop = () => new Promise((resolve) => {
    if (proc.exitCode !== null) return resolve(proc.exitCode);
    proc.once('exit', (c) => resolve(c));
    proc.kill('SIGTERM');
    setTimeout(() => proc.exitCode === null && proc.kill('SIGKILL'), 5000).unref();
  });
  return { kind, origin, token, url: `${origin}/?token=${token}`, proc, stop, logs: () => err };
}
