"""Where the bridge gets the robot's state from, and where its commands go (no ROS here).

:class:`LocalSource`
    The robot on a serial port (``--serial PORT``), or the digital twin behind a pseudo-terminal
    in this process (``--sim``: :class:`softtwin.twin.pty.PtyTwin`, the firmware emulator behind
    a real pty, reached through the same :class:`~softtwin.serial.link.SerialLink` as a robot). The source owns the
    :class:`~softtwin.serial.link.SerialLink`, the observer and the closed loop
    (:class:`softtwin.control.ClosedLoop`, behind the server's
    :class:`~softtwin.server.safety.GuardedDevice` arm switch: no valve opens unless a move runs).
:class:`ServerSource`
    A WebSocket client of ``softtwin serve`` (``--server URL --token T``): it watches as a
    viewer (``state`` messages -> snapshots); a target opens a second connection as operator
    (``move``, heartbeats every 150 ms while connected, as protocol/ws/README.md asks). The
    server keeps every safety rule; this side only asks.

Both give the bridge the same things: :meth:`snapshot` (the newest :class:`Snapshot`),
:meth:`drain_events` (each new TOF / IMU reading once, for ``sensor_msgs/Range`` and ``Imu``),
and the commands :meth:`move`, :meth:`stop_move`, :meth:`estop`, :meth:`reset` returning
``(ok, message)``. All of it is thread-safe. Times are ``time.monotonic()`` seconds.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import queue
import threading
import time
import urllib.parse
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from softtwin.estimation.health import SETTLE_AFTER_VENT_S, SensorHealth
from softtwin.model import kinematics as kin
from softtwin.model.robot import Robot, firmware_mismatch, robot_from_dict
from softtwin.server.safety import LoopWatchdog

if TYPE_CHECKING:
    from softtwin.control import ClosedLoop
    from softtwin.estimation.observers import Estimate
    from softtwin.serial.link import SerialLink
    from softtwin.server.safety import GuardedDevice
    from softtwin.server.sim import SimTwin
    from softtwin.twin.pty import PtyTwin

__all__ = ["SensorEvent", "Snapshot", "Source", "LocalSource", "ServerSource", "parse_server_url"]

log = logging.getLogger("softtwin.ros2")


@dataclass(frozen=True)
class SensorEvent:
    """One new sensor reading.

    Attributes
    ----------
    kind : str
        ``"tof"`` or ``"imu"``.
    module : int
        1-based.
    ok : bool
        The sensor's status was OK.
    host_t_s : float [s]
        ``time.monotonic()`` when it arrived.
    distance_m : float [m]
        TOF reading as the sensor gives it (offset included); NaN when not ok.
    roll_rad, pitch_rad : float [rad]
        IMU angles (docs/design.md); NaN for a TOF event.
    """

    kind: str
    module: int
    ok: bool
    host_t_s: float
    distance_m: float = math.nan
    roll_rad: float = math.nan
    pitch_rad: float = math.nan


@dataclass
class Snapshot:
    """The robot as the bridge publishes it.

    Attributes
    ----------
    t_mono : float [s]
        When it was made (``time.monotonic()``).
    pose : softtwin.model.kinematics.Pose or None
        Unbatched; None until the observer has seen every sensor.
    valid : bool
        Every sensor reports, fresh, and the link is ready.
    link : str
        ``connecting``, ``ready``, ``lost``/``unknown`` or ``closed``.
    mode : str
        ``idle``, ``moving``, ``reached``, ``timeout``, ``stopped``, ``failed``, ``estop``,
        ``unknown``.
    error_m : float [m]
        Distance of the moving platform to its target (NaN when none).
    reason : str
        Why the last move ended, or the last refusal.
    target : (platform or None, ndarray (3,)) or None
        The current or last target (platform None = the tip), world frame [m].
    valves : str
        One of ``-IV`` per actuator.
    faults : list of str
    """

    t_mono: float
    pose: kin.Pose | None = None
    valid: bool = False
    link: str = "connecting"
    mode: str = "idle"
    error_m: float = math.nan
    reason: str = ""
    target: tuple | None = None
    valves: str = ""
    faults: list = field(default_factory=list)


class Source:
    """Interface of the bridge's sources (see the module docstring)."""

    robot: Robot

    def start(self, timeout_s: float = 10.0) -> Source:
        """Connect to the robot; return self.

        Parameters
        ----------
        timeout_s : float [s]
            longest wait for the robot (handshake, or the server's robot description).
        """
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def snapshot(self) -> Snapshot:
        raise NotImplementedError

    def drain_events(self) -> list[SensorEvent]:
        raise NotImplementedError

    def move(self, target_m, platform: int | None) -> tuple[bool, str]:
        """Ask for a closed-loop move; the outcome shows in later snapshots (mode, reason).

        Parameters
        ----------
        target_m : array_like (3,) [m]
            target position, world frame.
        platform : int or None
            1-based platform to move there (None: the tip).
        """
        raise NotImplementedError

    def stop_move(self) -> tuple[bool, str]:
        raise NotImplementedError

    def estop(self) -> tuple[bool, str]:
        raise NotImplementedError

    def reset(self) -> tuple[bool, str]:
        raise NotImplementedError


def _where(platform: int | None) -> str:
    return "the tip" if platform is None else f"platform {platform}"


# =============================================================================================
# local: serial port or the twin in this process
# =============================================================================================


class LocalSource(Source):
    """The robot on a serial port, or the twin behind a pty in this process.

    Parameters
    ----------
    robot : Robot
    port : str or None
        Serial port or pyserial URL; None = run the digital twin (``SimTwin``) here.
    baud : int
        Serial speed of a real robot [bit/s].
    observer : str
        Observer name (``softtwin.estimation.observers.OBSERVERS``).
    tare_s : float [s]
        IMU tare window of the observer (0: off).
    tolerance_m : float [m]
        Acceptance of a move.
    move_timeout_s : float [s]
    sim_seed : int
        Seed of the twin's sensors.
    period_s : float [s]
        Period of the observe/control loop thread.
    """

    def __init__(
        self,
        robot: Robot,
        port: str | None = None,
        *,
        baud: int = 115200,
        observer: str | None = None,
        tare_s: float = 0.0,
        tolerance_m: float = 3e-3,
        move_timeout_s: float = 30.0,
        sim_seed: int = 0,
        period_s: float = 0.01,
    ) -> None:
        from softtwin.estimation.observers import DEFAULT_OBSERVER, make_observer

        self.robot = robot
        self.port = port
        self.baud = int(baud)
        self.observer = make_observer(observer or DEFAULT_OBSERVER, robot, tare_s)
        self.tolerance_m = float(tolerance_m)
        self.move_timeout_s = float(move_timeout_s)
        self.sim_seed = int(sim_seed)
        self.period_s = float(period_s)
        self.twin: PtyTwin | SimTwin | None = None
        self.link: SerialLink | None = None
        self.guard: GuardedDevice | None = None
        self.controller: ClosedLoop | None = None
        M = robot.n_modules
        self._inbox: collections.deque = collections.deque(maxlen=4096)
        self._events: collections.deque = collections.deque(maxlen=4096)
        self._commands: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._snap = Snapshot(time.monotonic(), valves="-" * robot.n_actuators)
        self._estimate: Estimate | None = None
        self._t_offset: float | None = None
        self._obs_last_t = -math.inf
        self.health = SensorHealth(M)  # the server's sensor rules (freshness, frozen sensors)
        self.robot_mismatch: str | None = None
        self._settle_until = -math.inf  # a move waits for the sensors until then (after an e-stop)
        self._pending_move: tuple | None = None
        self.watchdog = LoopWatchdog(self._on_stall, 0.3)
        self._link_state = "connecting"
        self._mode = "idle"
        self._reason = ""
        self._target: tuple | None = None
        self._valves = "-" * robot.n_actuators
        self._faults: list[str] = []
        self._estopped = False
        self._reset_t = -math.inf  # status frames older than the last RESET do not re-latch
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ros2-bridge-loop", daemon=True)

    # --- life cycle ----------------------------------------------------------------------------
    def start(self, timeout_s: float = 10.0) -> LocalSource:
        """Start the twin (``--sim``), the link and the loop; wait for ready.

        Parameters
        ----------
        timeout_s : float [s]
            longest wait for the handshake (the link keeps trying after it).
        """
        from softtwin.serial.link import SerialLink
        from softtwin.server.safety import GuardedDevice

        kw: dict[str, Any] = {}
        port = self.port
        if port is None:
            baud = 115200 if self.robot.n_actuators <= 9 else 1_000_000
            try:  # the twin behind a pty (softtwin.twin.pty), else the server's copy of it
                from softtwin.twin.pty import PtyTwin

                self.twin = PtyTwin(self.robot, self.sim_seed, firmware_args={"baud": baud}).start()
                port = self.twin.path
            except ImportError:
                from softtwin.server.sim import SimTwin

                self.twin = SimTwin(self.robot, seed=self.sim_seed, baud=baud).start()
                port = self.twin.port
            kw = {"boot_timeout_s": 0.3}
            log.info("digital twin of %s behind %s", self.robot.name, port)
        self.link = SerialLink(port, self.baud, on_telemetry=self._inbox.append, on_state=self._on_link_state, **kw)
        self.guard = GuardedDevice(self.link)
        self.watchdog.start()
        self._thread.start()
        if not self.link.open(wait_s=timeout_s):
            log.warning("%s: no handshake yet (%s); still trying", port, self.link.last_error or "no answer")
        return self

    def close(self) -> None:
        """Stop the move (valves closed), the loop, the link (``CLOSE``) and the twin."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.watchdog.stop()
        if self.controller is not None and self._mode == "moving":
            try:
                self.controller.stop("bridge stopped")
            except Exception:
                log.exception("stopping the move failed")
        if self.link is not None:
            self.link.close()
        if self.twin is not None:
            self.twin.stop()

    # --- reading -------------------------------------------------------------------------------
    def snapshot(self) -> Snapshot:
        with self._lock:
            return self._snap

    def drain_events(self) -> list[SensorEvent]:
        out = []
        while self._events:
            out.append(self._events.popleft())
        return out

    # --- commands ------------------------------------------------------------------------------
    def move(self, target_m, platform: int | None) -> tuple[bool, str]:
        """Queue a closed-loop move; the outcome shows in later snapshots (mode, reason).

        Parameters
        ----------
        target_m : array_like (3,) [m]
            target position, world frame.
        platform : int or None
            1-based platform to move there (None: the tip).
        """
        target = np.asarray(target_m, float).reshape(-1)
        if target.size != 3 or not np.all(np.isfinite(target)):
            return False, f"target must be 3 finite coordinates [m], got {target.tolist()}"
        if self._estopped:
            return False, "e-stop latched: call reset first"
        self._commands.put(("move", target, platform))
        return True, f"moving {_where(platform)} to {np.round(target * 1e3, 1).tolist()} mm"

    def stop_move(self) -> tuple[bool, str]:
        self._commands.put(("stop", None, None))
        return True, "stopping: valves closed"

    def estop(self) -> tuple[bool, str]:
        """Emergency stop now (from the calling thread): every actuator vents, fault latched."""
        if self.guard is None:
            return False, "no link"
        self._estopped = True
        res = self.guard.estop()
        self._commands.put(("estop", None, None))
        if res.ok:
            return True, "emergency stop: every actuator vents (reset to move again)"
        return False, f"ESTOP not confirmed ({res.reason or 'failed'}{': ' + res.detail if res.detail else ''})"

    def reset(self) -> tuple[bool, str]:
        """Clear latched faults (after an e-stop)."""
        if self.guard is None:
            return False, "no link"
        was = self._estopped
        res = self.guard.reset_faults()
        if res.ok:
            self._reset_t = time.monotonic()
            self._estopped = False
            if was:  # as the server: the loop starts again from the sensors (the guard's reset closed the valves)
                self._settle_until = time.monotonic() + SETTLE_AFTER_VENT_S
            self._commands.put(("reset", None, None))
            return True, "faults cleared"
        return False, f"RESET refused ({res.reason or 'failed'}{': ' + res.detail if res.detail else ''})"

    # --- loop thread ---------------------------------------------------------------------------
    def _on_link_state(self, state: str) -> None:
        self._link_state = state
        if state == "ready" and self.link is not None:
            self.robot_mismatch = firmware_mismatch(self.robot, self.link.info)
            if self.robot_mismatch:
                log.error("robot mismatch: %s", self.robot_mismatch)
        if state != "ready" and self.guard is not None:
            self.guard.disarm()

    def _guarded(self) -> GuardedDevice:
        """The link's guard: made by :meth:`start` before the loop and the watchdog run."""
        if self.guard is None:
            raise RuntimeError("LocalSource: not started")
        return self.guard

    def _on_stall(self, gap: float) -> None:
        """Watchdog thread: the loop thread is stuck while a move runs: close the valves now."""
        self._guarded().halt(f"bridge loop stalled {gap * 1e3:.0f} ms")
        self._mode, self._reason = "stopped", f"bridge loop stalled for {gap * 1e3:.0f} ms: valves closed"

    def _controller(self):
        if self.controller is None:
            from softtwin.control import ClosedLoop

            info = self.link.info if self.link is not None else None
            kw = {}
            if info is not None and getattr(info, "pulse_max_s", 0):
                kw = {"pulse_max_s": info.pulse_max_s, "fill_max_s": info.fill_max_s}
            self.controller = ClosedLoop(
                self.robot,
                self._guarded(),
                tolerance_m=self.tolerance_m,
                margin_m=min(1e-3, self.tolerance_m / 3),
                timeout_s=self.move_timeout_s,
                **kw,
            )
        return self.controller

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self._step()
            except Exception:
                log.exception("bridge loop step failed: valves closed")
                if self.guard is not None:
                    self.guard.halt("bridge loop error")
                self._mode, self._reason = "failed", "internal error (see the log)"

    def _step(self) -> None:
        self.watchdog.beat()
        now = time.monotonic()
        self._drain(now)
        est = self._estimate
        valid = self._valid(now)
        if est is not None and est.valid and not valid:
            est = replace(est, valid=False)
        while True:
            try:
                verb, target, platform = self._commands.get_nowait()
            except queue.Empty:
                break
            if verb == "move" and now < self._settle_until:
                self._pending_move = (target, platform)  # after the sensors caught up with the vent
                continue
            if verb in ("stop", "estop", "move"):
                self._pending_move = None  # the latest command wins
            self._command(verb, target, platform, now, est)
        if self._pending_move is not None and now >= self._settle_until:
            target, platform = self._pending_move
            self._pending_move = None
            self._command("move", target, platform, now, est)
        ctl = self.controller
        if ctl is None and self._link_state == "ready" and self.link is not None and self.link.info is not None:
            ctl = self._controller()
        error = math.nan
        if ctl is not None and est is not None and self._link_state == "ready":
            if self._mode == "moving":
                status = ctl.update(now, est)
                error = status.error_m
                if status.done:
                    self._guarded().disarm()
                    self._mode, self._reason = status.mode, status.reason
                    if self.health.mark_frozen(status.suspect):
                        log.warning(
                            "sensors marked frozen: IMU %s, TOF %s", self.health.imu_frozen, self.health.tof_frozen
                        )
                    log.info("move %s%s", status.mode, f": {status.reason}" if status.reason else "")
            elif not self._estopped:
                ctl.update(now, est)  # keeps observing at rest: the next move plans at once
        self.watchdog.armed = self._mode == "moving"
        if self._target is not None and est is not None and np.all(np.isfinite(est.pose.p_tip)):
            k = self.robot.n_modules if self._target[0] is None else self._target[0] - 1
            error = float(np.linalg.norm(est.pose.platform(k) - self._target[1]))
        mode = "estop" if self._estopped else self._mode
        if self._link_state not in ("ready",) and self._link_state != "connecting":
            mode = "unknown"
        snap = Snapshot(
            now,
            est.pose if est is not None and est.valid else None,
            valid,
            self._link_state,
            mode,
            error,
            self._reason,
            self._target,
            self._valves,
            list(self._faults),
        )
        with self._lock:
            self._snap = snap

    def _command(self, verb, target, platform, now, est) -> None:
        guard = self._guarded()
        if verb == "move":
            self._target = (platform, target)
            if self._link_state != "ready":
                self._mode, self._reason = "failed", "not ready: no link"
                return
            if self.robot_mismatch:
                self._mode, self._reason = "failed", f"not ready: {self.robot_mismatch}"
                return
            if est is None or not est.valid:
                self._mode, self._reason = "failed", "not ready: sensors invalid"
                return
            ctl = self._controller()
            guard.arm()
            res = ctl.start(target, platform, now, est)
            if res.ok:
                self._mode, self._reason = "moving", res.reason
                log.info("moving %s to %s mm", _where(platform), np.round(target * 1e3, 1).tolist())
            else:
                guard.disarm()
                self._mode, self._reason = "failed", res.reason
                log.warning("move refused: %s", res.reason)
        elif verb == "stop":
            guard.disarm()
            if self.controller is not None:
                self.controller.stop("stopped")
            else:
                guard.halt("stop")
            if self._mode == "moving":
                self._mode, self._reason = "stopped", "stopped"
        elif verb == "estop":
            if self.controller is not None and self._mode == "moving":
                self.controller.stop("emergency stop")  # GuardedDevice sends no CLOSE after ESTOP
            self._mode, self._reason = "stopped", "emergency stop"
        elif verb == "reset":
            self._mode, self._reason = "idle", ""
            if now < self._settle_until:
                self.controller = None  # a new loop: the vent went on behind the old one's back

    def _valid(self, now: float) -> bool:
        est = self._estimate
        return bool(
            self._link_state == "ready"
            and est is not None
            and est.valid
            and self.health.all_ok(now)
            and np.all(np.isfinite(est.pose.p_tip))
        )

    def _drain(self, now: float) -> None:
        from softtwin.serial.link import ImuSample, StatusSample, TofSample
        from softtwin.serial.protocol import Fault

        M = self.robot.n_modules
        tof: np.ndarray | None = None
        roll: np.ndarray | None = None
        pitch: np.ndarray | None = None
        t_max = -math.inf
        while self._inbox:
            s = self._inbox.popleft()
            if isinstance(s, StatusSample):
                N = self.robot.n_actuators
                self._valves = (s.valves + "-" * N)[:N]
                self._faults = [str(f.name) for f in Fault if int(s.faults) & f]
                if int(s.faults) & Fault.ESTOP and s.host_t_s > self._reset_t:
                    self._estopped = True  # also the robot's own e-stop input
                    self._guarded().mark_estopped()
                continue
            if self._t_offset is None:
                self._t_offset = s.host_t_s - s.t_s  # firmware clock -> host monotonic
            t_obs = s.t_s + self._t_offset
            i = s.module - 1
            if not 0 <= i < M:
                continue
            if isinstance(s, ImuSample):
                self._events.append(
                    SensorEvent("imu", s.module, s.ok, s.host_t_s, roll_rad=s.roll_rad, pitch_rad=s.pitch_rad)
                )
                if self.health.on_imu(i, s.ok, s.roll_rad, s.pitch_rad, s.host_t_s):
                    if roll is None or pitch is None:
                        roll, pitch = np.full(M, np.nan), np.full(M, np.nan)
                    roll[i], pitch[i] = s.roll_rad, s.pitch_rad
            elif isinstance(s, TofSample):
                usable = self.health.on_tof(i, s.ok, s.distance_m, s.host_t_s)
                d = s.distance_m if usable and s.distance_m is not None else math.nan
                self._events.append(SensorEvent("tof", s.module, s.ok, s.host_t_s, distance_m=d))
                if math.isfinite(d):
                    if tof is None:
                        tof = np.full(M, np.nan)
                    elif math.isfinite(tof[i]):  # a second reading of one sensor in a burst
                        self._observe(t_max, tof, roll, pitch)
                        tof = np.full(M, np.nan)
                        roll = pitch = None
                    tof[i] = d
            else:
                continue
            t_max = max(t_max, t_obs)
        if tof is not None or roll is not None:
            self._observe(t_max, tof, roll, pitch)

    def _observe(self, t, tof, roll, pitch) -> None:
        t = max(t, self._obs_last_t)
        self._obs_last_t = t
        self._estimate = self.observer.update(t, tof, roll, pitch)


# =============================================================================================
# WebSocket client of `softtwin serve`
# =============================================================================================


def parse_server_url(url: str, token: str | None = None) -> tuple[str, str]:
    """The ``ws[s]://host:port/ws`` endpoint and the token from what ``softtwin serve`` prints.

    Accepts ``http://127.0.0.1:8080/?token=T`` (the printed URL), ``ws://host:port/ws``,
    ``host:port``; an explicit ``token`` wins over the URL's.

    Parameters
    ----------
    url : str
        the server's address, in any of those forms.
    token : str, optional
        access token (default: the URL's ``?token=``).

    Raises
    ------
    ValueError
        Without a token.
    """
    u = url.strip()
    if "://" not in u:
        u = "http://" + u
    parts = urllib.parse.urlsplit(u)
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None:
        raise ValueError(f"--server {url!r}: scheme must be http, https, ws or wss")
    q = urllib.parse.parse_qs(parts.query)
    tok = token or (q.get("token") or [""])[0]
    if not tok:
        raise ValueError(f"--server {url!r}: no token (give --token T, or the URL with ?token=)")
    path = parts.path if parts.path.endswith("/ws") else parts.path.rstrip("/") + "/ws"
    return urllib.parse.urlunsplit((scheme, parts.netloc, path, "", "")), tok


class _Connection:
    """One WebSocket session with the server: a reader thread and a locked sender."""

    def __init__(self, url: str, token: str, role: str, on_message, name: str) -> None:
        from websockets.sync.client import connect

        # entered like a context manager (websockets >= 15 warns about bare connections)
        self.ws = connect(url, open_timeout=10, close_timeout=1, max_size=2**22).__enter__()
        self.lock = threading.Lock()
        self.closed = threading.Event()
        self.send({"type": "hello", "token": token, "role": role, "client": name, "protocol": 1})
        first = json.loads(self.ws.recv(timeout=10))
        if first.get("type") != "welcome":
            self.ws.close()
            raise ConnectionError(f"server refused hello: {first.get('message') or first}")
        self.welcome = first
        self.on_message = on_message
        self.thread = threading.Thread(target=self._read, name=f"ws-{role}", daemon=True)
        self.thread.start()

    def send(self, obj: dict) -> bool:
        try:
            with self.lock:
                self.ws.send(json.dumps(obj, separators=(",", ":")))
            return True
        except Exception:
            self.closed.set()
            return False

    def _read(self) -> None:
        try:
            for raw in self.ws:
                try:
                    msg = json.loads(raw)
                except ValueError:
                    continue
                self.on_message(msg)
        except Exception as exc:
            log.info("server connection ended: %s", exc)
        finally:
            self.closed.set()

    def close(self) -> None:
        self.closed.set()
        try:
            self.ws.close()
        except Exception:
            pass


class ServerSource(Source):
    """A client of ``softtwin serve`` (see the module docstring).

    Parameters
    ----------
    url : str
        What the server printed, or ``ws://host:port/ws``.
    token : str, optional
        Access token (default: the URL's ``?token=``).
    tolerance_m : float [m]
        Sent with every ``move``.
    name : str
        Client name shown to the server's other clients.
    heartbeat_s : float [s]
        Operator heartbeat period (100-200 ms as the API asks).

    Attributes
    ----------
    robot : Robot
        The server's robot description: set when it comes (:meth:`start` waits for it).
    """

    def __init__(
        self,
        url: str,
        token: str | None = None,
        *,
        tolerance_m: float = 3e-3,
        name: str = "softtwin-ros2",
        heartbeat_s: float = 0.15,
    ) -> None:
        self.url, self.token = parse_server_url(url, token)
        self.tolerance_m = float(tolerance_m)
        self.name = name
        self.heartbeat_s = float(heartbeat_s)
        self._robot_ev = threading.Event()  # set with self.robot
        self._lock = threading.Lock()
        self._snap = Snapshot(time.monotonic())
        self._events: collections.deque = collections.deque(maxlen=4096)
        self._last_sensors: list | None = None
        self._viewer: _Connection | None = None
        self._operator: _Connection | None = None
        self._op_lock = threading.Lock()
        self._reason = ""
        self._target: tuple | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self, timeout_s: float = 10.0) -> ServerSource:
        """Connect as a viewer and wait for the robot description (raises if none comes).

        Parameters
        ----------
        timeout_s : float [s]
            longest wait for the robot description.
        """
        self._viewer = _Connection(self.url, self.token, "viewer", self._on_message, self.name)
        for target, name in ((self._keep_viewer, "ws-viewer-keeper"), (self._heartbeat, "ws-heartbeat")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        if not self._robot_ev.wait(timeout_s):
            self.close()
            raise ConnectionError(f"{self.url}: no robot description within {timeout_s:g} s")
        return self

    def close(self) -> None:
        self._stop.set()
        for c in (self._operator, self._viewer):
            if c is not None:
                c.close()

    def snapshot(self) -> Snapshot:
        with self._lock:
            return self._snap

    def drain_events(self) -> list[SensorEvent]:
        out = []
        while self._events:
            out.append(self._events.popleft())
        return out

    # --- commands ------------------------------------------------------------------------------
    def _operator_conn(self) -> _Connection:
        with self._op_lock:
            c = self._operator
            if c is None or c.closed.is_set():
                c = _Connection(self.url, self.token, "operator", self._on_message, self.name)
                self._operator = c
            if c.welcome.get("role") != "operator":
                c.send({"type": "lease", "action": "acquire"})
            return c

    def _operator_send(self, obj: dict) -> tuple[bool, str]:
        try:
            c = self._operator_conn()
        except Exception as exc:
            return False, f"cannot connect as operator: {exc}"
        if not c.send(obj):
            return False, "the operator connection was lost"
        return True, ""

    def move(self, target_m, platform: int | None) -> tuple[bool, str]:
        target = np.asarray(target_m, float).reshape(-1)
        if target.size != 3 or not np.all(np.isfinite(target)):
            return False, f"target must be 3 finite coordinates [m], got {target.tolist()}"
        msg = {
            "type": "move",
            "position_mm": [round(float(v) * 1e3, 3) for v in target],
            "tolerance_mm": round(self.tolerance_m * 1e3, 3),
        }
        if platform is not None:
            msg["platform"] = int(platform)
        ok, why = self._operator_send(msg)
        if ok:
            self._target = (platform, target)
            return True, f"asked the server to move {_where(platform)} to {msg['position_mm']} mm"
        return False, why

    def stop_move(self) -> tuple[bool, str]:
        if self._operator is None:  # nothing of ours moves; a viewer may not stop
            return True, "no move of ours to stop"
        ok, why = self._operator_send({"type": "stop"})
        return ok, why or "asked the server to stop"

    def estop(self) -> tuple[bool, str]:
        c = self._viewer
        if c is None or not c.send({"type": "estop"}):
            ok, why = self._operator_send({"type": "estop"})
            return ok, why or "asked the server for an emergency stop"
        return True, "asked the server for an emergency stop (every actuator vents)"

    def reset(self) -> tuple[bool, str]:
        ok, why = self._operator_send({"type": "reset"})
        return ok, why or "asked the server to clear faults"

    # --- threads -------------------------------------------------------------------------------
    def _heartbeat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            c = self._operator
            if c is not None and not c.closed.is_set():
                c.send({"type": "heartbeat", "t_ms": round(time.monotonic() * 1e3, 1)})

    def _keep_viewer(self) -> None:
        while not self._stop.wait(0.5):
            c = self._viewer
            if c is not None and not c.closed.is_set():
                continue
            with self._lock:
                self._snap = replace(self._snap, link="unknown", mode="unknown", valid=False, pose=None)
            try:
                self._viewer = _Connection(self.url, self.token, "viewer", self._on_message, self.name)
                log.info("reconnected to %s", self.url)
            except Exception as exc:
                log.info("server not reachable (%s): retrying", exc)
                self._stop.wait(1.0)

    def _on_message(self, msg: dict) -> None:
        kind = msg.get("type")
        if kind == "robot":
            try:
                robot = robot_from_dict(msg["robot"], "server robot message")
            except Exception as exc:
                log.warning("unusable robot description from the server: %s", exc)
                return
            self.robot = robot
            self._last_sensors = None
            self._robot_ev.set()
        elif kind == "state" and self._robot_ev.is_set():
            self._on_state(msg)
        elif kind == "event":
            log.info("server: %s", msg.get("message") or msg.get("event"))
            if msg.get("event") in ("reached", "timeout", "stopped", "operator_lost", "move_failed"):
                self._reason = msg.get("message", "")
        elif kind == "error":
            self._reason = msg.get("message", "")
            log.warning("server refused: %s (%s)", msg.get("message"), msg.get("code"))

    def _on_state(self, msg: dict) -> None:
        robot = self.robot
        now = time.monotonic()
        M = robot.n_modules
        pose = None
        plats = msg.get("platforms") or []
        try:
            if msg.get("tip_mm") is not None and len(plats) == M:
                from softtwin.ros2.convert import pose_from_state

                P = np.array([p["position_mm"] for p in plats], float) * 1e-3
                Nn = np.array([p["normal"] for p in plats], float)
                L = np.array([np.nan if v is None else v for v in msg.get("lengths_mm", [])], float) * 1e-3
                pose = pose_from_state(robot, P, Nn, L, np.asarray(msg["tip_mm"], float) * 1e-3)
        except (KeyError, TypeError, ValueError) as exc:
            log.debug("state without a usable pose: %s", exc)
        sensors = msg.get("sensors") or []
        last = self._last_sensors or [{} for _ in sensors]
        for i, s in enumerate(sensors[:M]):
            prev = last[i] if i < len(last) else {}
            if s.get("tof_mm") != prev.get("tof_mm") or s.get("tof_ok") != prev.get("tof_ok"):
                d = s.get("tof_mm")
                self._events.append(
                    SensorEvent(
                        "tof", i + 1, bool(s.get("tof_ok")), now, distance_m=math.nan if d is None else d * 1e-3
                    )
                )
            if (s.get("roll_deg"), s.get("pitch_deg"), s.get("imu_ok")) != (
                prev.get("roll_deg"),
                prev.get("pitch_deg"),
                prev.get("imu_ok"),
            ):
                r, p = s.get("roll_deg"), s.get("pitch_deg")
                self._events.append(
                    SensorEvent(
                        "imu",
                        i + 1,
                        bool(s.get("imu_ok")) and r is not None and p is not None,
                        now,
                        roll_rad=math.nan if r is None else math.radians(r),
                        pitch_rad=math.nan if p is None else math.radians(p),
                    )
                )
        self._last_sensors = sensors
        tgt = msg.get("target")
        target = self._target
        if isinstance(tgt, dict) and tgt.get("position_mm") is not None:
            target = (tgt.get("platform"), np.asarray(tgt["position_mm"], float) * 1e-3)
        err = msg.get("error_mm")
        snap = Snapshot(
            now,
            pose,
            bool(msg.get("valid")),
            str(msg.get("link", "unknown")),
            str(msg.get("mode", "unknown")),
            math.nan if err is None else err * 1e-3,
            self._reason,
            target,
            str(msg.get("valves", "")),
            list(msg.get("faults") or []),
        )
        with self._lock:
            self._snap = snap
