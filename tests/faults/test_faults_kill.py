"""The server process killed (SIGKILL) mid-pulse: fault 15 (docs/safety.md).

Unlike the other fault tests, nothing runs in this process: the twin runs in its own process
(``python -m softtwin.server.sim --events``), so that it outlives the server, and reports every
valve change and every host line its firmware receives with their ``time.monotonic()``
(CLOCK_MONOTONIC is one clock for every process of the machine, so those times compare with
this process's). The server is a real ``python -m softtwin.serve --serial PTY`` subprocess,
killed with SIGKILL (no handler runs, no ``CLOSE`` is sent: only the firmware's host watchdog
can close the valves), then started again on the same serial port.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from faults_helpers import FAR_TARGETS, WsClient, figure, reachable_tip_mm, wait_for

from softtwin.model.robot import load_robot
from softtwin.serial import protocol as p

REPO = Path(__file__).resolve().parents[2]
ROBOT = REPO / "robots" / "peter.toml"
TOKEN = "f15-token"
WATCHDOG_S = 0.300  # the firmware's host watchdog (protocol default, announced in VER)
# The twin's firmware counts whole milliseconds (which can only make it close up to 1 ms
# *early*) and runs in a Python thread that sleeps in select() until its next event (the
# watchdog's deadline, a pulse's end): on this shared, loaded 2-core machine that thread can
# wake a few ms late. The real board checks its watchdog on every loop iteration (< 1 ms).
# This tolerance covers the twin's wake-up only; it is not a margin of the firmware's timing.
TWIN_TOL_S = 0.015
START_S = 40.0  # generous: process start-ups (imports, numpy) on a loaded machine


def _reap(proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """Wait for a process asked to stop; kill it if it does not within ``timeout_s``."""
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


class TwinProcess:
    """``python -m softtwin.server.sim --events``: the twin in its own process and its events.

    ``valves``: (t, actuator, state) with state one of ``-IV``; ``host``: (t, verb, line).
    """

    def __init__(self, robot) -> None:
        env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "softtwin.server.sim", "--robot", str(ROBOT), "--events"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env=env,
            cwd=str(REPO),
        )
        self.n = robot.n_actuators
        self.offsets = np.concatenate([[0], np.cumsum(robot.actuator_counts)[:-1]]).astype(int)
        self.valves: list[tuple[float, int, str]] = []
        self.host: list[tuple[float, str, str]] = []
        self._lock = threading.Lock()
        self._port: queue.SimpleQueue = queue.SimpleQueue()
        self._reader = threading.Thread(target=self._read, daemon=True, name="twin-events")
        self._reader.start()
        try:
            self.port = self._port.get(timeout=START_S)
        except queue.Empty:
            self.close()
            raise AssertionError("the twin did not print its port") from None

    def _read(self) -> None:
        for raw in self.proc.stdout:
            kind, _, rest = raw.rstrip("\n").partition(" ")
            if kind == "port:":
                self._port.put(rest.strip())
            elif kind == "valve":
                t, j, s = rest.split(" ")
                with self._lock:
                    self.valves.append((float(t), int(j), s))
            elif kind == "host":
                t, _, line = rest.partition(" ")
                with self._lock:
                    self.host.append((float(t), line.split(" ", 1)[0], line))

    def valve_events(self, t0: float = -np.inf, t1: float = np.inf):
        with self._lock:
            return [e for e in self.valves if t0 <= e[0] < t1]

    def host_lines(self, t0: float = -np.inf, t1: float = np.inf, verbs=None):
        with self._lock:
            return [h for h in self.host if t0 <= h[0] < t1 and (verbs is None or h[1] in verbs)]

    def states(self, t: float = np.inf) -> str:
        """The valve states (``-IV`` per actuator) after every event before ``t``."""
        v = ["-"] * self.n
        for tt, j, s in self.valve_events(t1=t):
            v[j] = s
        return "".join(v)

    def pulse(self, line: str):
        """(flat actuator, state I/V, ms) of an INF/VNT host line."""
        cmd = p.decode_frame(p.parse_line(line.encode("ascii") + b"\n"))
        return int(self.offsets[cmd.module - 1]) + cmd.actuator, "I" if cmd.VERB == "INF" else "V", cmd.ms

    def close(self) -> None:
        try:
            self.proc.stdin.close()  # the twin's way out: stdin closed
        except OSError:
            pass
        _reap(self.proc)
        self._reader.join(2)


class ServerProcess:
    """``python -m softtwin.serve --serial PORT --port 0 ...`` as a subprocess."""

    def __init__(self, serial_port: str) -> None:
        env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
        self.log = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "softtwin.serve",
                "--serial",
                serial_port,
                "--port",
                "0",
                "--robot",
                str(ROBOT),
                "--no-record",
                "--token",
                TOKEN,
                "--log-level",
                "WARNING",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self.log,
            text=True,
            env=env,
            cwd=str(REPO),
        )
        urls: queue.SimpleQueue = queue.SimpleQueue()

        def read():
            for line in self.proc.stdout:  # drained to the end: the pipe never fills
                m = re.search(r"listening on https?://([^/\s]+)/", line)
                if m:
                    urls.put(m.group(1))

        self._reader = threading.Thread(target=read, daemon=True, name="server-stdout")
        self._reader.start()
        try:
            self.ws_url = f"ws://{urls.get(timeout=START_S)}/ws"
        except queue.Empty:
            raise AssertionError(f"the server did not start: {self.stderr()}") from None

    def stderr(self) -> str:
        self.log.seek(0)
        return self.log.read()[-3000:]

    def kill(self) -> float:
        """SIGKILL; returns time.monotonic() just after the signal was sent."""
        os.kill(self.proc.pid, signal.SIGKILL)
        t = time.monotonic()
        self.proc.wait(10)
        return t

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()  # the clean stop: move stopped, CLOSE sent
            _reap(self.proc)
        self._reader.join(2)
        self.log.close()


def _far_target(robot, state: dict) -> list:
    """A reachable tip target [mm] a few seconds away from the observed lengths."""
    now = np.array([x if x is not None else 50.0 for x in state["lengths_mm"]], float)
    lengths = max(FAR_TARGETS, key=lambda L: float(np.abs(np.asarray(L) - now).max()))
    return reachable_tip_mm(robot, lengths)


def _ready_state(op: WsClient) -> dict:
    return op.state(lambda s: s["link"] == "ready" and s["valid"], timeout=20)


def _start_move(op: WsClient, robot, twin: TwinProcess) -> float:
    """Heartbeats on, a move to a far target; returns the time the move was sent."""
    s = _ready_state(op)
    assert s["mode"] in ("idle", "stopped"), s["mode"]
    assert wait_for(lambda: twin.states() == "-" * twin.n, 5)
    op.heartbeats(0.1)
    t = op.send({"type": "move", "position_mm": _far_target(robot, s)})
    ev = op.recv_until(lambda m: m["type"] in ("event", "error") and m.get("kind") != "geometry", 10)
    assert ev["type"] == "event" and ev["kind"] == "move_started", ev
    return t


def _openings(twin: TwinProcess, t1: float):
    """Every valve opening before ``t1``: (actuator, state, t_open, t_close or None, allowed
    end), where the allowed end is the last INF/VNT of that actuator and state received while
    it was open (latest command wins) plus its ms."""
    out = []
    cmds = [(t, *twin.pulse(line)) for t, _, line in twin.host_lines(t1=t1, verbs={"INF", "VNT"})]
    open_at: dict[int, tuple[str, float]] = {}
    for t, j, s in twin.valve_events(t1=t1) + [(t1, j, "end") for j in range(twin.n)]:
        if j in open_at:
            st, t_open = open_at.pop(j)
            mine = [(tc, ms) for tc, jc, sc, ms in cmds if jc == j and sc == st and tc <= t]
            started = [c for c in mine if c[0] <= t_open]
            assert started, f"actuator {j} opened ({st}) at {t_open:.4f} with no command for it"
            during = [c for c in mine if c[0] >= started[-1][0]]
            allowed = during[-1][0] + during[-1][1] / 1e3
            out.append((j, st, t_open, None if s == "end" else t, allowed))
        if s in ("I", "V"):
            open_at[j] = (s, t)
    return out


def test_f15_server_killed_mid_pulse_firmware_closes_valves_and_the_restart_is_disarmed():
    robot = load_robot(ROBOT)
    idle = "-" * robot.n_actuators
    twin = TwinProcess(robot)
    servers: list[ServerProcess] = []
    clients: list[WsClient] = []
    try:
        # ---------------------------------------------------------------- a move, then SIGKILL
        srv = ServerProcess(twin.port)
        servers.append(srv)
        op = WsClient(srv.ws_url, TOKEN, "operator", name="f15")
        clients.append(op)
        assert op.welcome["type"] == "welcome", op.welcome
        t_move = _start_move(op, robot, twin)
        inflating = wait_for(lambda: [e for e in twin.valve_events(t_move) if e[2] == "I"], 8, 0.001)
        assert inflating, f"no valve inflated after the move started: {twin.valve_events(t_move)}"
        t_kill = srv.kill()
        state_at_kill = twin.states(t_kill)
        op.stop_heartbeats()
        op.close()
        # the firmware, alone now: every valve closed (generous wait; the figure is asserted)
        assert wait_for(lambda: twin.states() == idle, 3, 0.005), f"valves open after the kill: {twin.states()}"
        time.sleep(0.3)  # ... and they stay closed
        t_restart = time.monotonic()
        assert twin.states() == idle
        after_kill = twin.valve_events(t_kill, t_restart)
        last_rx = twin.host_lines(t1=t_restart)[-1]  # the last host frame the firmware got
        late_rx = twin.host_lines(t_kill, t_restart)  # written before the kill, read after it
        # a valve may open after the kill only by a pulse the server wrote before it (still in
        # the pty, or read just before the kill with its valve change logged just after it: the
        # twin logs a valve at the firmware's next tick, a few ms); nothing else
        late_pulses = {
            twin.pulse(line)[:2] for _, v, line in twin.host_lines(t_kill - 0.05, t_restart) if v in ("INF", "VNT")
        }
        opened = [(j, s) for _, j, s in after_kill if s != "-"]
        assert all(o in late_pulses for o in opened), f"a valve opened after the kill: {after_kill}"
        t_closed = max([t for t, _, _ in after_kill], default=t_kill)
        dt_closed = t_closed - t_kill
        t_last_sent = max([t for t, _, _ in late_rx], default=t_kill)  # the killed server's last frame in
        dt_watchdog = t_closed - last_rx[0]
        openings = _openings(twin, t_restart)
        assert openings and all(tc is not None for _, _, _, tc, _ in openings)
        # what closed the valves open at the kill: their pulse's end, or the watchdog's cut
        at_kill = [(tc, allowed) for _, _, t_open, tc, allowed in openings if t_open < t_kill <= tc]
        by_pulse_end = all(tc >= allowed - 0.002 for tc, allowed in at_kill)
        cause = "their pulses ended" if by_pulse_end else "the firmware's watchdog cut the pulse"
        assert t_closed - t_last_sent <= WATCHDOG_S + TWIN_TOL_S, (
            f"{dt_closed * 1e3:.1f} ms from the kill to all closed ({(t_closed - t_last_sent) * 1e3:.1f} ms "
            "after the killed server's last frame reached the firmware)"
        )
        assert by_pulse_end or dt_watchdog <= WATCHDOG_S + TWIN_TOL_S, (
            f"the watchdog closed {dt_watchdog * 1e3:.1f} ms after the last host frame"
        )

        # ---------------------------------------------------------------- the restart: disarmed
        srv2 = ServerProcess(twin.port)
        servers.append(srv2)
        op2 = WsClient(srv2.ws_url, TOKEN, "operator", name="f15-restart")
        clients.append(op2)
        assert op2.welcome["type"] == "welcome", op2.welcome
        s = _ready_state(op2)
        t_ready = s["_t"]
        seen = [s]
        while time.monotonic() < t_ready + 1.0:
            m = op2.recv(3)
            if m["type"] == "state":
                seen.append(m)
        t_watch_end = time.monotonic()
        modes = {m["mode"] for m in seen}
        actuated = twin.host_lines(t_restart, t_watch_end, {"INF", "VNT"})
        opened = twin.valve_events(t_restart, t_watch_end)
        events = [m for m in op2.received if m["type"] == "event"]
        assert modes <= {"idle", "stopped"}, modes
        assert all(m["valves"] == idle for m in seen), {m["valves"] for m in seen}
        assert all(m["target"] is None for m in seen), "the restarted server knows the killed move's target"
        assert actuated == [] and opened == [], (actuated, opened)
        assert not [e for e in events if e["kind"] == "move_started"], events
        verbs_after = sorted({v for _, v, _ in twin.host_lines(t_restart, t_watch_end)})

        # ---------------------------------------------------------------- ... and it still works
        t_move2 = _start_move(op2, robot, twin)
        assert wait_for(lambda: twin.host_lines(t_move2, verbs={"INF", "VNT"}), 8), "the new move sent no pulse"
        op2.stop_heartbeats()
        op2.send({"type": "stop"})
        assert wait_for(lambda: twin.states() == idle, 5, 0.005)
        time.sleep(0.1)  # the last events through the twin's pipe
        # every pulse of the session, before the kill and after the restart, ended on time:
        # none ran longer than commanded
        openings = _openings(twin, time.monotonic())
        assert all(tc is not None for _, _, _, tc, _ in openings)
        overrun = max((tc - allowed) for _, _, _, tc, allowed in openings)

        figure(
            "15 server SIGKILL",
            f"valves at the kill {state_at_kill}; all closed by the firmware {dt_closed * 1e3:.1f} ms "
            f"after the SIGKILL (limit 300 ms), {dt_watchdog * 1e3:.1f} ms after the last host frame it "
            f"received ({last_rx[1]}; {len(late_rx)} frame(s) still in the pty at the kill): {cause}; "
            f"{len(openings)} valve openings in the session, longest overrun of a commanded pulse "
            f"{overrun * 1e3:+.1f} ms; restart: modes {sorted(modes)} for 1 s, frames at the firmware "
            f"{verbs_after}, no INF/VNT, no target; a new move is accepted and pulses",
        )
        assert overrun <= TWIN_TOL_S, f"a pulse ran {overrun * 1e3:.1f} ms longer than commanded"
    finally:
        for c in clients:
            c.close()
        for s in reversed(servers):
            s.close()
        twin.close()
