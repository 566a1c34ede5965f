"""The server's core: robot, link, observer, closed loop, safety rules, clients, state stream.

:class:`RobotService` owns everything the WebSocket layer (:mod:`softtwin.server.app`) talks
about. It runs on one asyncio event loop and never blocks it:

- **telemetry** arrives from the link's reader thread (``on_telemetry``), is handed to the loop
  with one ``call_soon_threadsafe`` per burst, fed to the observer (one update per burst, at
  the newest sample time), recorded, and a ``state`` goes out right away when one is due (a
  credit of ``state_rate_hz``: at 50 Hz telemetry and 30 Hz states, 3 of 5 telemetry cycles
  push a state, each as soon as its frames are in). Without telemetry a timer keeps the state
  rate.
- **control**: while a move runs, each new estimate is given to the closed loop
  (:class:`softtwin.control.ClosedLoop`) on the *control thread* (its device calls wait for
  ACKs); estimates that arrive while it works are coalesced (the newest wins).
- **safety**: stop / e-stop / reset go to the *safety thread* at once (never queued behind the
  control thread); the heartbeat timer, the lease, the link state, the sensor validity and the
  loop watchdog (:class:`softtwin.server.safety.LoopWatchdog`) stop a move by themselves. No
  move is ever resumed by itself, and a restarted server comes up idle.

Every time-out uses ``time.monotonic()``; a client's clock is never used. SI inside; ``_mm``,
``_deg`` and ``_ms`` only in the messages.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import gc
import hmac
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson

from softtwin import __version__
from softtwin.estimation.health import SETTLE_AFTER_VENT_S, SensorHealth
from softtwin.estimation.observers import OBSERVERS, Estimate, make_observer
from softtwin.model import kinematics as kin
from softtwin.model.robot import Robot, RobotError, check_within_envelope, firmware_mismatch, robot_from_dict
from softtwin.serial.link import CLOSED, CONNECTING, READY, ImuSample, StatusSample, TofSample
from softtwin.serial.protocol import Fault
from softtwin.server.api import EventKind, LinkApi, Mode, dumps, fault_names, printable, rounded
from softtwin.server.config import ServerConfig
from softtwin.server.latency import LatencyLog
from softtwin.server.record import SessionRecord
from softtwin.server.safety import GuardedDevice, LoopWatchdog
from softtwin.server.session import Client, Lease, new_session_id, text_frame
from softtwin.server.validate import OPERATOR_TYPES, MessageError, parse_json, validate_client_message

__all__ = ["ServerConfig", "RobotService", "LatencyLog", "PROTOCOL"]

log = logging.getLogger("softtwin.server")

PROTOCOL = 1
MM = 1e-3


class _GcTrigger:
    """A tracked object whose allocation lets the collector run (:meth:`RobotService._cycle_done`)."""


@dataclass
class _Target:
    platform: int | None  # 1..M or None (tip)
    position: np.ndarray  # (3,) [m]
    rev: int
    preview: dict | None = None  # the state's target object (mm)


@dataclass
class _Move:
    gen: int
    target: np.ndarray
    platform: int | None
    tolerance_m: float
    started_t: float
    session: str
    last_status: Any = None
    client_id: Any = None  # the operator's id of this move (move.id), echoed in its events


class RobotService:
    """The robot, its safety rules and its clients, on one event loop.

    Parameters
    ----------
    robot : softtwin.model.robot.Robot
    link : SerialLink or LegacyLink (or a device with the same API)
        Created with ``on_telemetry=service.on_telemetry, on_state=service.on_link_state``
        (or attached later with :meth:`attach_link`); opened by :meth:`start`.
    config : ServerConfig
    recorder : softtwin.recording.Recorder, optional
    truth : callable () -> softtwin.model.kinematics.Pose, optional
        The twin's ground truth now (``--sim``): recorded under ``/truth``.
    controller_factory : callable (robot, device, info) -> ClosedLoop, optional
        Default :class:`softtwin.control.ClosedLoop` with the firmware's limits.
    envelope : softtwin.model.robot.Robot, optional
        The hard limits no client edit can widen: each module's ``length_min_mm`` ..
        ``length_max_mm`` (default: ``robot``, the description the server started with).
    """

    def __init__(
        self,
        robot: Robot,
        link: Any = None,
        config: ServerConfig | None = None,
        *,
        recorder: Any = None,
        truth: Callable[[], Any] | None = None,
        controller_factory: Callable | None = None,
        envelope: Robot | None = None,
    ) -> None:
        if config is None:
            import secrets

            config = ServerConfig(token=secrets.token_urlsafe(24))
        self.config = config
        self.recorder = recorder
        self.truth = truth
        self.controller_factory = controller_factory or _default_controller
        self.t0 = time.monotonic()
        self.rec = SessionRecord(recorder, self.t0, truth)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.latency = LatencyLog()
        # robot & models
        self.envelope = envelope if envelope is not None else robot
        check_within_envelope(robot, self.envelope, robot.source)
        self.robot = robot
        self.revision = 0
        self.geo = kin.Geometry.of(robot)
        self.observer_name = self.config.observer
        self.observer = make_observer(self.observer_name, robot, self.config.tare_s)
        self._taring = self.observer.taring
        if self._taring:
            log.info(
                "IMU calibration: keep the robot vented and straight for the first %.1f s of telemetry",
                self.config.tare_s,
            )
        self._workspace = self._compute_workspace()
        # link
        self.link: Any = None  # SerialLink, VirtualDevice, LegacyLink: duck-typed
        self.guard: GuardedDevice | None = None
        self.link_state = CONNECTING
        self._ever_ready = False
        self.controller: Any = None  # what controller_factory makes
        self.robot_mismatch: str | None = None
        if link is not None:
            self.attach_link(link)
        # telemetry inbox (link threads -> loop)
        import collections

        self._inbox: collections.deque = collections.deque(maxlen=20000)  # bounded: a stalled loop
        self._wake_pending = False
        self._wake_module = robot.n_modules
        self._t_offset: float | None = None
        self._obs_last_t = -math.inf
        self._epoch = 0
        self.sensors = SensorHealth(robot.n_modules)
        self.valves = "-" * robot.n_actuators
        self.fw_faults = 0
        self.fills_s: tuple | None = None
        self.estimate: Estimate | None = None
        self.valid = False
        self._was_valid = False
        self._last_telemetry_t = -math.inf
        self._reset_ack_t = -math.inf
        # modes
        self.mode = Mode.IDLE
        self.estop_latched = False
        self._estop_busy = False  # an ESTOP is on its way to the firmware
        self._estop_sent_t = -math.inf
        self._estop_echo_t = -math.inf
        self._estop_repeats = 0
        self._aborted_by_link = False
        self.move: _Move | None = None
        self._move_gen = 0
        self._move_req = 0  # move requests so far: one waiting for the command lock runs only if still the latest
        self._starting: int | None = None  # the generation of a move whose loop is starting now
        self._settle_until = -math.inf  # moves wait for the sensors until then (after an e-stop)
        self._control_busy = False
        self._control_pending = False
        self.target: _Target | None = None
        self._target_rev = 0
        self._ik_busy = False
        # clients
        self.clients: dict[str, Client] = {}
        self.lease = Lease(timeout_s=self.config.lease_timeout_s)
        self.seq = 0
        self._last_state_t = -math.inf
        self._state_credit = 1.0
        self._credit_t = time.monotonic()
        self._force_push = False
        self._oldest_unsent = math.inf
        self._pend_roll: np.ndarray | None = None  # IMU angles of the cycle not yet complete
        self._pend_pitch: np.ndarray | None = None
        self._pend_t = -math.inf
        self._pend_since: float | None = None
        self._fed = False  # TOF readings fed since the last estimate
        # threads
        self._control_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="control")
        self._safety_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="safety")
        self._compute_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="compute")
        self.watchdog = LoopWatchdog(self._on_stall, self.config.stall_s)
        self._stall_flag: float | None = None
        self._tasks: list[asyncio.Task] = []
        self._hb_timer: asyncio.TimerHandle | None = None
        self._cmd_lock: asyncio.Lock | None = None
        self._closing = False
        self._told_recording_stopped = False
        #: callables ``(service, estimate)`` run on the loop after each telemetry burst's state
        #: went out (live views: ``--foxglove``); keep them short, exceptions are logged
        self.estimate_listeners: list[Callable[[Any, Any], None]] = []

    # ================================================================== lifecycle
    def attach_link(self, link: Any) -> None:
        """Drive the robot through a link.

        Parameters
        ----------
        link : SerialLink, VirtualDevice or LegacyLink
            its callbacks must point at :meth:`on_telemetry` / :meth:`on_link_state`.
        """
        self.link = link
        self.guard = GuardedDevice(link, on_command=self._on_command)
        self.controller = self.controller_factory(self.robot, self.guard, getattr(link, "info", None))

    def _guarded(self) -> GuardedDevice:
        """The link's guard: every path to a command runs after :meth:`attach_link`."""
        if self.guard is None:
            raise RuntimeError("RobotService: no link attached")
        return self.guard

    def _running_loop(self) -> asyncio.AbstractEventLoop:
        """The event loop of :meth:`start`: callbacks and requests come after it."""
        if self.loop is None:
            raise RuntimeError("RobotService: not started")
        return self.loop

    def _command_lock(self) -> asyncio.Lock:
        """The lock that serialises move and reset requests (made by :meth:`start`)."""
        if self._cmd_lock is None:
            raise RuntimeError("RobotService: not started")
        return self._cmd_lock

    def now_s(self) -> float:
        """Server time [s]: monotonic, since the server started."""
        return time.monotonic() - self.t0

    async def start(self) -> None:
        """Start the loop tasks, the watchdog and the link (non-blocking)."""
        self.loop = asyncio.get_running_loop()
        self._cmd_lock = asyncio.Lock()
        self.watchdog.start()
        self._tasks.append(asyncio.create_task(self._ticker(), name="ticker"))
        self._tasks.append(asyncio.create_task(self._state_timer(), name="state-timer"))
        self._record(
            "/robot",
            {
                "revision": self.revision,
                "robot": self.robot.to_dict(),
                "source": self.robot.source,
                "tare_s": self.config.tare_s,
            },
        )
        self._record_event(
            "server",
            f"softtwin {__version__} started: {self.robot.name}, "
            f"{self.robot.n_modules} modules, observer {self.observer_name}",
        )
        if self.inbox_pending():
            self.loop.call_soon(self._drain)
        if self.link is not None:
            state = getattr(self.link, "state", CONNECTING)
            self.loop.call_soon(self._on_link_state, state)
            await self.loop.run_in_executor(self._safety_pool, self._open_link)

    def inbox_pending(self) -> bool:
        return bool(self._inbox)

    def _open_link(self) -> None:
        try:
            self.link.open(0.0)
        except Exception as exc:  # incompatible firmware: stay up, say so
            log.error("link: %s", exc)

    async def shutdown(self) -> None:
        """Stop: abort any move, close the valves (CLOSE), close clients, link and recording."""
        if self._closing:
            return
        self._closing = True
        log.info("shutting down: closing the valves")
        if self.move is not None:
            self._end_move(Mode.STOPPED, EventKind.STOPPED, "the server is shutting down", close=False)
        loop = asyncio.get_running_loop()
        if self.guard is not None and self.guard.estopped:
            # the link's close sends CLOSE: let the e-stop's venting (pulse_max) finish first
            info = getattr(self.link, "info", None)
            left = (getattr(info, "pulse_max_s", 2.0) or 2.0) - (time.monotonic() - self.guard.estop_t)
            if left > 0:
                log.info("waiting %.1f s for the e-stop venting to end", left)
                await asyncio.sleep(min(left, 2.5))
        elif self.guard is not None and self.link_state == READY:
            try:
                await asyncio.wait_for(loop.run_in_executor(self._safety_pool, self.guard.halt, "shutdown"), 2.0)
            except (TimeoutError, Exception):
                log.error("shutdown: CLOSE not confirmed")
        for c in list(self.clients.values()):
            c.close_sender()
            try:
                await asyncio.wait_for(c.ws.close(1001, "server shutting down"), 1.0)
            except Exception:
                pass
        for t in self._tasks:
            t.cancel()
        if self._hb_timer is not None:
            self._hb_timer.cancel()
        self.watchdog.stop()
        if self.link is not None:
            await loop.run_in_executor(self._safety_pool, self.link.close)
        self._record_event("server", "stopped")
        for pool in (self._control_pool, self._compute_pool, self._safety_pool):
            pool.shutdown(wait=False, cancel_futures=True)
        if self.recorder is not None:
            await loop.run_in_executor(None, self.recorder.close)

    # ================================================================== link callbacks (threads)
    def on_telemetry(self, sample) -> None:
        """Link reader thread: queue a sample, wake the loop once per burst.

        The frames of a cycle are taken in as they come, so that the cycle's last frame finds
        little to do.

        Parameters
        ----------
        sample : TofSample, ImuSample or StatusSample
            the link's telemetry.
        """
        self._inbox.append(sample)
        if not self._wake_pending and self.loop is not None:
            self._wake_pending = True
            try:
                self.loop.call_soon_threadsafe(self._drain)
            except RuntimeError:  # loop closed (shutdown)
                pass

    def on_link_state(self, state: str) -> None:
        """Link threads: a state change, handled on the loop.

        Parameters
        ----------
        state : str
            ``connecting``, ``ready``, ``lost`` or ``closed``.
        """
        if self.loop is not None:
            try:
                self.loop.call_soon_threadsafe(self._on_link_state, state)
            except RuntimeError:
                pass

    # ================================================================== link state (loop)
    @property
    def link_api_state(self) -> LinkApi:
        """``connecting`` (never ready yet), ``ready``, or ``unknown`` (lost)."""
        if self.link_state == READY:
            return LinkApi.READY
        return LinkApi.UNKNOWN if self._ever_ready else LinkApi.CONNECTING

    def _on_link_state(self, state: str) -> None:
        prev = self.link_state
        if state == prev:
            return
        self.link_state = state
        log.info("link %s -> %s", prev, state)
        if state == READY:
            first = not self._ever_ready
            self._ever_ready = True
            self._t_offset = None
            self._pend_roll = self._pend_pitch = None
            self._pend_t, self._pend_since = -math.inf, None
            self._fed = False
            self.observer.reset(keep_tare=True)  # the same IMUs: a robot bent by now is not "straight"
            self._epoch += 1
            self.sensors = SensorHealth(self.robot.n_modules)
            self.estimate = None
            self.valid = self._was_valid = False
            self._check_robot_matches()
            self.controller = self.controller_factory(self.robot, self.guard, self.link.info)
            if not first:
                if self.estop_latched:
                    self.mode = Mode.ESTOP
                elif self._aborted_by_link or self.mode == Mode.UNKNOWN:
                    self.mode = Mode.STOPPED if self._aborted_by_link else Mode.IDLE
                self._aborted_by_link = False
                self._event(EventKind.LINK_READY, "serial link ready again; nothing was replayed")
            else:
                info = self.link.info
                self._record_event("link_ready", f"serial link ready: firmware {getattr(info, 'fw_version', '?')}")
        elif prev == READY and state != CLOSED and not self._closing:
            self._guarded().disarm()
            self.valid = self._was_valid = False
            if self.move is not None:
                self._aborted_by_link = True
                self._end_move(
                    Mode.STOPPED,
                    EventKind.LINK_LOST,
                    "serial link lost: move aborted",
                    close=False,
                    event=False,
                    halt=False,
                )
            self.mode = Mode.UNKNOWN
            self.valid = self._was_valid = False
            self._event(
                EventKind.LINK_LOST,
                f"serial link lost ({getattr(self.link, 'last_error', '') or state}); "
                "the firmware watchdog closes the valves",
            )
        self._push_state()

    def _check_robot_matches(self) -> None:
        self.robot_mismatch = firmware_mismatch(self.robot, getattr(self.link, "info", None))
        if self.robot_mismatch:
            log.error("robot mismatch: %s", self.robot_mismatch)

    # ================================================================== telemetry (loop)
    def _drain(self) -> None:
        """Loop: take in a burst of telemetry.

        TOF readings go to the observer's filters as they come (at their own sample time);
        IMU angles wait for the end of their cycle (the firmware sends STA, then IMU 1..M) and
        meanwhile the observer computes the kinematic chain of the modules already in
        (:meth:`Observer.prime`), so the frame that completes a cycle finds one module's work
        left before the state goes out. One estimate per cycle."""
        self.latency.cpu0 = time.thread_time()
        self.latency.t_drain = time.monotonic()
        self._wake_pending = False
        inbox = self._inbox
        if not inbox:
            return
        samples = []
        while inbox:
            samples.append(inbox.popleft())
        M = self.robot.n_modules
        roll, pitch = self._pend_roll, self._pend_pitch
        t_max = self._pend_t
        probe = -math.inf
        sensor_data = False
        cycle_end = False
        s_ = self.sensors
        rec = self.recorder is not None
        raw: list = []
        for s in samples:
            if self._t_offset is None:
                self._t_offset = (s.host_t_s - self.t0) - s.t_s
            t_obs = s.t_s + self._t_offset
            if isinstance(s, ImuSample):
                i = s.module - 1
                if not 0 <= i < M:
                    continue
                if i == M - 1:
                    cycle_end = True  # the firmware sends STA, then IMU 1..M: a cycle is complete
                if s_.on_imu(i, s.ok, s.roll_rad, s.pitch_rad, s.host_t_s):
                    if roll is None or pitch is None:
                        roll = np.full(M, np.nan)
                        pitch = np.full(M, np.nan)
                    elif math.isfinite(roll[i]):  # a second reading before its cycle ended: feed the first
                        self._observe(t_max, None, roll, pitch, estimate=False)
                        roll = np.full(M, np.nan)
                        pitch = np.full(M, np.nan)
                    roll[i] = s.roll_rad
                    pitch[i] = s.pitch_rad
                sensor_data = True
                if rec:
                    raw.append(s)
            elif isinstance(s, TofSample):
                i = s.module - 1
                if not 0 <= i < M:
                    continue
                if s_.on_tof(i, s.ok, s.distance_m, s.host_t_s):
                    tof = np.full(M, np.nan)
                    tof[i] = s.distance_m
                    self._observe(t_obs, tof, None, None, estimate=False)
                    self._fed = True
                sensor_data = True
                if rec:
                    raw.append(s)
            elif isinstance(s, StatusSample):
                self._on_status(s)
                if rec:
                    raw.append(s)
            else:
                continue
            if t_obs > t_max:
                t_max = t_obs
            if s.host_t_s > probe:
                probe = s.host_t_s
            if s.host_t_s < self._oldest_unsent:
                self._oldest_unsent = s.host_t_s
        now = time.monotonic()
        self._last_telemetry_t = now
        if raw:  # recorded after this callback: the state goes out first
            self._record_later(self._record_samples, raw, self._t_offset)
        pending = roll is not None or self._fed
        if pending and self._pend_since is None:
            self._pend_since = now
        since = self._pend_since if self._pend_since is not None else now
        if pending and (cycle_end or now - since > self.PENDING_MAX_S):
            # one estimate per telemetry cycle (its frames may come in several reads)
            self._pend_roll = self._pend_pitch = None
            self._pend_t, self._pend_since = -math.inf, None
            self._observe(t_max, None, roll, pitch)
            self._after_estimate(probe if math.isfinite(probe) else None, True)
            return
        self._pend_roll, self._pend_pitch, self._pend_t = roll, pitch, t_max
        if roll is not None:  # the modules whose angles are in: their part of the chain now
            k = 0
            while k < M and roll[k] == roll[k]:  # NaN != NaN
                k += 1
            self.observer.prime(roll, pitch, k)
        if sensor_data:
            self._update_validity()
        if self._force_push:  # a valve change: at once
            self._after_estimate(probe if math.isfinite(probe) else None, False)

    #: Readings wait at most this long for the end of their telemetry cycle [s].
    PENDING_MAX_S = 0.025

    def _flush_pending(self) -> None:
        """Feed readings still waiting for their cycle's end (no cycle end came)."""
        if self._pend_since is not None and time.monotonic() - self._pend_since > self.PENDING_MAX_S:
            roll, pitch, t = self._pend_roll, self._pend_pitch, self._pend_t
            self._pend_roll = self._pend_pitch = None
            self._pend_t, self._pend_since = -math.inf, None
            self._observe(t, None, roll, pitch)
            if self.move is not None and self.mode == Mode.MOVING:
                self._control_step()

    def _observe(self, t: float, tof, roll, pitch, estimate: bool = True) -> None:
        """Feed the observer (and record exactly what it was fed); with ``estimate``, take its
        estimate (also when only TOF readings came since the last one)."""
        t = max(t, self._obs_last_t)
        self._obs_last_t = t
        est = self.observer.update(t, tof, roll, pitch, estimate=estimate)
        if self.recorder is not None:  # the row is built after the state went out (these
            # arrays are never changed once fed)
            self._record_later(
                self._record_input,
                t,
                self._epoch,
                estimate,
                self.robot.n_modules,
                tof,
                roll,
                pitch,
                self.recorder.now_ns(),
            )
        if not estimate:
            return
        self._fed = False
        self.estimate = est
        if self.recorder is not None:
            self._record_later(self._record_estimate, est)
        self._update_validity()

    def _record_later(self, fn, *args) -> None:
        """Record after the state went out (on the loop), or now without one."""
        if self.loop is not None:
            self.loop.call_soon(fn, *args)
        else:
            fn(*args)

    def _update_validity(self) -> None:
        now = time.monotonic()
        s = self.sensors
        est = self.estimate
        taring = self.observer.taring
        if taring != self._taring:
            self._taring = taring
            if not taring:
                log.info("IMU calibration pose taken (the first %.1f s of telemetry at rest)", self.config.tare_s)
        ok = (
            self.link_state == READY
            and est is not None
            and est.valid
            and not taring
            and s.all_ok(now)
            and bool(np.all(np.isfinite(est.pose.p_tip)))
        )
        self.valid = ok
        if self._was_valid and not ok and self.link_state == READY:
            bad = s.bad_modules(now)
            log.warning(
                "sensors invalid: %s",
                [
                    (i + 1, s.tof_ok[i], s.imu_ok[i], round(now - s.tof_t[i], 3), round(now - s.imu_t[i], 3))
                    for i in range(self.robot.n_modules)
                ],
            )
            msg = s.describe(now) or "the estimate is not valid"
            if self.move is not None:
                self._end_move(Mode.STOPPED, EventKind.SENSOR_INVALID, msg + ": move stopped, valves closed")
            else:
                self._event(EventKind.SENSOR_INVALID, msg, {"modules": bad})
        self._was_valid = ok

    def _on_status(self, s: StatusSample) -> None:
        N = self.robot.n_actuators
        valves = s.valves if len(s.valves) == N else (s.valves + "-" * N)[:N]
        if valves != self.valves:
            self._force_push = True  # a valve change goes out at once (e-stop venting, stops)
        self.valves = valves
        self.fills_s = tuple(s.fills_s)
        flags = int(s.faults)
        self.fw_faults = flags
        if flags & Fault.ESTOP and not self.estop_latched and s.host_t_s > self._reset_ack_t:
            self.estop_latched = True
            if self.move is not None:
                self._end_move(
                    Mode.ESTOP, EventKind.ESTOP, "emergency stop (robot): move aborted", close=False, event=False
                )
            guard = self._guarded()
            guard.disarm()
            guard.mark_estopped()
            self.mode = Mode.ESTOP
            self._event(
                EventKind.ESTOP,
                "emergency stop latched by the robot (e-stop input or firmware)",
                {"source": "firmware"},
            )

    def _after_estimate(self, probe_t: float | None, cycle_end: bool) -> None:
        """After new telemetry: drive the closed loop; push a state at the end of a telemetry
        cycle when one is due (a credit of ``state_rate_hz``), or at once for a valve change."""
        now = time.monotonic()
        credit = min(2.0, self._state_credit + (now - self._credit_t) * self.config.state_rate_hz)
        if (cycle_end and credit >= 1.0) or self._force_push:
            self._force_push = False
            self._take_credit()
            self._push_state(probe_t)
        if self.move is not None and self.mode == Mode.MOVING:
            self._control_step()  # after the state: the control thread then competes for the GIL
        if self.estimate_listeners and self.estimate is not None:
            for fn in list(self.estimate_listeners):
                try:
                    fn(self, self.estimate)
                except Exception:
                    log.exception("estimate listener failed")
        if self.loop is not None:
            self.loop.call_soon(self._cycle_done)  # after this cycle's recording callbacks

    def _cycle_done(self) -> None:
        """Loop, once per telemetry cycle, after its state and its recording: the work that
        used to fall at random times, sometimes while a state was on its way, now falls in
        the quiet part of the cycle (until the next cycle's frames, about 15 ms later).

        - the recording's batch goes to its writer process now (pickled by its feeder thread,
          which holds the GIL meanwhile; then encoded by the writer process, which takes a
          CPU), not on the feeder's free-running timer;
        - the collector's next young collection runs now when it is at least half due (it
          used to run in the middle of a state, 0.3-0.6 ms).
        """
        flush = getattr(self.recorder, "flush_soon", None)
        if flush is not None:
            flush()
        c0 = gc.get_count()[0]
        t0, t1, t2 = gc.get_threshold()
        if t0 > 1 and c0 > t0 // 2 and gc.isenabled():
            # the collection the next allocations would start, with the collector's own choice
            # of generation: lower the threshold to the count, allocate one tracked object
            # (it starts the collection), restore the threshold
            gc.set_threshold(c0, t1, t2)
            try:
                _GcTrigger()
            finally:
                gc.set_threshold(t0, t1, t2)

    # ================================================================== state
    def _build_state(self) -> dict:
        """The state message without its per-client ``lease``."""
        est = self.estimate
        M = self.robot.n_modules
        valid = self.valid
        platforms: list = []
        lengths: list = [None] * self.robot.n_actuators
        tip = None
        heights = [None] * M
        if est is not None:
            pose = est.pose
            if np.isfinite(pose.p_upper).all() and np.isfinite(pose.lengths).all():
                P = np.round(pose.p_upper * 1e3, 3).tolist()
                Nrm = np.round(pose.R_upper[:, :, 2], 5).tolist()
                platforms = [{"position_mm": p, "normal": n} for p, n in zip(P, Nrm)]
                lengths = np.round(pose.lengths * 1e3, 3).tolist()
                if valid:
                    tip = np.round(pose.p_tip * 1e3, 3).tolist()
            h = (est.height + self.geo.tof_offset) * 1e3
            heights = [round(v, 2) if v == v else None for v in h.tolist()]  # NaN != NaN
        s = self.sensors
        tof_ok, imu_ok = s.ok_now()  # a sensor found frozen is not OK until its reading changes
        bad = getattr(est, "tof_implausible", None)
        if bad is not None and bad.any():  # a reading no module can give: not OK either
            tof_ok = [ok and not b for ok, b in zip(tof_ok, bad.tolist())]
        sensors = [
            {
                "tof_mm": None if tof is None else round(tof * 1e3, 1),
                "tof_filtered_mm": h,
                "roll_deg": None if r is None else round(math.degrees(r), 2),
                "pitch_deg": None if p is None else round(math.degrees(p), 2),
                "tof_ok": tok,
                "imu_ok": iok,
            }
            for tof, h, r, p, tok, iok in zip(s.tof_m, heights, s.roll, s.pitch, tof_ok, imu_ok)
        ]
        faults = fault_names(self.fw_faults) if self.link_state == READY else []
        if self.estop_latched and "ESTOP" not in faults:
            faults.append("ESTOP")
        if self.robot_mismatch:
            faults.append("ROBOT_MISMATCH")
        tgt = self.target
        target = tgt.preview if tgt is not None else None
        error = None
        if tgt is not None and target is not None and valid and est is not None:
            k = M if tgt.platform is None else tgt.platform - 1
            error = round(float(np.linalg.norm(est.pose.platform(k) - tgt.position)) * 1e3, 2)
        self.seq += 1
        return {
            "type": "state",
            "seq": self.seq,
            "t_s": round(self.now_s(), 4),
            "link": self.link_api_state,
            "mode": self.mode_api,
            "valid": valid,
            "tip_mm": tip,
            "platforms": platforms,
            "lengths_mm": lengths,
            "sensors": sensors,
            "valves": self.valves if self.link_state == READY else "-" * self.robot.n_actuators,
            "faults": faults,
            "target": target,
            "error_mm": error,
            "observer": self.observer_name,
            "recording": self.recording_api,
        }

    @property
    def recording_api(self) -> str:
        """``on``, ``off`` (not asked for) or ``stopped`` (its size cap or a full disk)."""
        if self.recorder is None:
            return "off"
        return "stopped" if getattr(self.recorder, "stopped", None) else "on"

    @property
    def mode_api(self) -> Mode:
        """The mode the clients see: ``unknown`` while a link that was ready is lost."""
        if self.link_state != READY and self._ever_ready:
            return Mode.UNKNOWN
        return self.mode

    def _push_state(self, probe_t: float | None = None) -> None:
        """Build one state and queue it for every client (encoded once)."""
        self._last_state_t = time.monotonic()
        if not self.clients:
            self._oldest_unsent = math.inf
            return
        # orjson: the same compact JSON as json.dumps, in a tenth of the time (this is on the
        # path from the sensor frame to the headsets)
        body = orjson.dumps(self._build_state(), option=orjson.OPT_SERIALIZE_NUMPY)[:-1]
        h = orjson.dumps(self.lease.holder)
        holder = self.lease.holder
        mine_b = b'%s,"lease":{"holder":%s,"you":true}}' % (body, h)
        other_b = b'%s,"lease":{"holder":%s,"you":false}}' % (body, h)
        mine, other = mine_b.decode(), other_b.decode()
        clients = list(self.clients.values())
        oldest, self._oldest_unsent = self._oldest_unsent, math.inf
        if probe_t is not None:
            self.latency.add_probe(probe_t, min(oldest, probe_t), len(clients))
        mine_f, other_f = text_frame(mine_b), text_frame(other_b)
        for c in clients:
            if c.session == holder:
                c.enqueue(mine, is_state=True, probe_t=probe_t, frame=mine_f)
            else:
                c.enqueue(other, is_state=True, probe_t=probe_t, frame=other_f)

    async def _state_timer(self) -> None:
        """Keep at least 1 / 1.2 of the state rate when telemetry does not drive it (no link,
        slow or irregular telemetry)."""
        period = 1.0 / self.config.state_rate_hz
        while True:
            now = time.monotonic()
            due = self._last_state_t + 1.2 * period
            if now < due:
                await asyncio.sleep(due - now)
                continue
            if self._inbox:
                self._drain()
            self._flush_pending()
            self._update_validity()
            self._take_credit()
            self._push_state()

    def _take_credit(self) -> bool:
        """Spend one state credit (earned at ``state_rate_hz``); True if one was there."""
        now = time.monotonic()
        self._state_credit = min(2.0, self._state_credit + (now - self._credit_t) * self.config.state_rate_hz)
        self._credit_t = now
        had = self._state_credit >= 1.0
        self._state_credit = max(-1.0, self._state_credit - 1.0)
        return had

    # ================================================================== periodic checks
    async def _ticker(self) -> None:
        period = 0.02
        while True:
            await asyncio.sleep(period)
            self.watchdog.beat()
            now = time.monotonic()
            if self._stall_flag is not None:
                gap, self._stall_flag = self._stall_flag, None
                if self.move is not None:
                    self._end_move(
                        Mode.STOPPED,
                        EventKind.STOPPED,
                        f"event loop stalled for {gap * 1e3:.0f} ms: valves closed",
                        close=False,
                    )
            for c in list(self.clients.values()):
                if not c.closed and c.stalled(now):
                    c.drop(f"its socket took nothing for {c.send_timeout_s:g} s")
            if self.link is not None and hasattr(self.link, "telemetry"):
                self.link.telemetry.drain()  # the callback already has them
            why = getattr(self.recorder, "stopped", None) if self.recorder is not None else None
            if why and not self._told_recording_stopped:
                self._told_recording_stopped = True
                self._event(EventKind.RECORDING_STOPPED, f"recording stopped: {why}; the session goes on unrecorded")
                self._push_state()
            self.watchdog.armed = self.move is not None

    def _on_stall(self, gap: float) -> None:
        """Watchdog thread: the loop is stuck while a move runs: close the valves now."""
        if self.guard is not None:
            self.guard.halt(f"event loop stalled {gap * 1e3:.0f} ms")
        self._stall_flag = gap

    # ================================================================== recording
    def _record(self, topic: str, obj: dict, t_ns: int | None = None) -> None:
        self.rec.write(topic, obj, t_ns)

    def _record_event(self, kind: str, message: str, data: dict | None = None) -> None:
        self.rec.event(kind, message, self.now_s(), data)

    def _record_input(self, t, epoch, estimate, M, tof, roll, pitch, t_ns) -> None:
        self.rec.observer_input(t, epoch, estimate, M, tof, roll, pitch, t_ns)

    def _record_samples(self, samples: list, offset: float) -> None:
        self.rec.samples(samples, offset)

    def _record_estimate(self, est) -> None:
        target = self.target.position if self.target is not None else None
        self.rec.estimate(est, self.observer_name, self._epoch, self.geo, target, self.valves)

    def _on_command(self, verb: str, args: tuple, result, t: float) -> None:
        """Any thread: a command went to the robot."""
        self.rec.command(verb, args, result, t)
        if not result.ok and result.reason in ("not ready", "link lost", "closed"):
            log.info("%s %s: %s %s", verb, args, result.reason, result.detail)
        elif not result.ok and result.reason not in ("disarmed",):
            log.warning("%s %s: %s %s", verb, args, result.reason, result.detail)

    # ================================================================== clients
    def check_token(self, token: Any) -> bool:
        """Constant-time comparison with the server's token.

        Parameters
        ----------
        token : Any
            what the client sent (anything but a str is refused).
        """
        if not isinstance(token, str):
            return False
        return hmac.compare_digest(token.encode("utf-8"), self.config.token.encode("utf-8"))

    def add_client(self, ws: Any, hello: dict) -> Client:
        """Register an authenticated client; queue welcome, robot and lease_state.

        Parameters
        ----------
        ws : websockets.asyncio.server.ServerConnection
            its connection.
        hello : dict
            its validated ``hello`` message (``role``, ``client``).
        """
        session = new_session_id()
        while session in self.clients:
            session = new_session_id()
        name = printable(hello.get("client") or f"client-{session}")
        c = Client(
            ws,
            session,
            name,
            rate_per_s=self.config.max_messages_per_s,
            send_queue_max=self.config.send_queue_max,
            send_timeout_s=self.config.send_timeout_s,
            on_sent=self.latency.sent,
        )
        self.clients[session] = c
        c.task = asyncio.create_task(c.run_sender(), name=f"send-{session}")
        role = "viewer"
        if hello["role"] == "operator" and self.lease.holder is None:
            self._set_holder(session, announce=False)
            role = "operator"
        log.info(
            "client %s (%s) connected as %s%s",
            session,
            name,
            role,
            "" if role == hello["role"] else " (the lease is held)",
        )
        self._record(
            "/commands",
            {
                "source": "client",
                "session": session,
                "type": "hello",
                "message": {"role": hello["role"], "client": name},
                "t_s": self.now_s(),
            },
        )
        cfg = self.config
        c.enqueue(
            dumps(
                {
                    "type": "welcome",
                    "protocol": PROTOCOL,
                    "server": f"softtwin {__version__}",
                    "session": session,
                    "role": role,
                    "observers": list(OBSERVERS),
                    "observer": self.observer_name,
                    "heartbeat_timeout_ms": cfg.heartbeat_timeout_s * 1e3,
                    "state_rate_hz": cfg.state_rate_hz,
                    "limits": {
                        "max_message_bytes": cfg.max_message_bytes,
                        "max_messages_per_s": cfg.max_messages_per_s,
                    },
                }
            )
        )
        c.enqueue(self._robot_message())
        if role == "operator":
            self._broadcast_lease()
        else:
            c.enqueue(self._lease_message(session))
        return c

    def remove_client(self, c: Client) -> None:
        """A client left (closed, dropped, refused).

        Parameters
        ----------
        c : Client
            the client.
        """
        c.close_sender()
        if self.clients.pop(c.session, None) is None:
            return
        log.info(
            "client %s (%s) disconnected%s", c.session, c.name, f" ({c.dropped_reason})" if c.dropped_reason else ""
        )
        if self.lease.holder == c.session:
            self._abandon_moves("the operator disconnected: move stopped, valves closed")
            self._set_holder(None)

    def _robot_message(self) -> str:
        msg = {"type": "robot", "robot": self.robot.to_dict(), "revision": self.revision}
        if self._workspace is not None:
            msg["workspace_mm"] = self._workspace
        return dumps(msg)

    def _compute_workspace(self, geo: kin.Geometry | None = None):
        """Reachable upper-platform positions, (M, n, 3) [mm] rounded to 0.1 (None: none asked)."""
        n = self.config.workspace_samples
        if n <= 0:
            return None
        geo = geo or self.geo
        rng = np.random.default_rng(0)
        lo, hi = geo.flat_limits()
        L = lo + (hi - lo) * rng.uniform(0.0, 1.0, (n, lo.size))
        pose = kin.fk_lengths(geo, L)
        return np.ascontiguousarray(np.round(pose.p_upper * 1e3, 1).transpose(1, 0, 2))  # (M, n, 3)

    def _lease_message(self, session: str) -> str:
        return dumps({"type": "lease_state", "holder": self.lease.holder, "you": self.lease.holder == session})

    def _broadcast_lease(self) -> None:
        for s, c in self.clients.items():
            c.enqueue(self._lease_message(s))

    def _set_holder(self, session: str | None, announce: bool = True) -> None:
        self.lease.holder = session
        self.lease.since = time.monotonic()
        log.info("lease: %s", f"held by {session}" if session else "free")
        self._record_event("lease", f"lease {'held by ' + session if session else 'free'}")
        if announce:
            self._broadcast_lease()

    def _broadcast(self, msg: dict) -> None:
        text = dumps(msg)
        for c in list(self.clients.values()):
            c.enqueue(text)

    def _event(self, kind: EventKind, message: str, data: dict | None = None) -> None:
        msg: dict = {"type": "event", "kind": kind, "message": message}
        if data:
            msg["data"] = data
        log.info("event %s: %s", kind, message)
        self._record_event(kind, message, data)
        self._broadcast(msg)

    @staticmethod
    def _error(c: Client, code: str, message: str, ref: str | None) -> None:
        msg = {"type": "error", "code": code, "message": message}
        if ref:
            msg["ref"] = ref
        c.enqueue(dumps(msg))

    # ================================================================== messages
    def handle_text(self, c: Client, text: str | bytes) -> str | None:
        """Handle one message of an authenticated client.

        Parameters
        ----------
        c : Client
            the client.
        text : str or bytes
            the message, JSON text.

        Returns
        -------
        str or None
            ``"flood"`` when the connection must be closed (1008), else None.
        """
        now = time.monotonic()
        c.last_rx = now
        if self.move is not None and self.move.session == c.session:
            self._arm_heartbeat()
        if isinstance(text, (bytes, bytearray, memoryview)):
            self._error(c, "bad_message", "binary messages are not accepted: send JSON text", None)
            return None
        try:
            msg = parse_json(text)
            mtype = validate_client_message(msg)
        except MessageError as e:
            if not self._rate_ok(c, now, None):
                return "flood" if c.flood.score > 2 * self.config.max_messages_per_s else None
            self._refused(c, now, e, len(text))
            return None
        if mtype == "estop":  # never rate limited
            c.bucket.take(now)
            self.estop(c)
            return None
        if not self._rate_ok(c, now, mtype):
            return "flood" if c.flood.score > 2 * self.config.max_messages_per_s else None
        try:
            self._dispatch(c, mtype, msg)
        except MessageError as e:
            e.ref = e.ref or mtype
            self._refused(c, now, e, len(text))
        except Exception as exc:  # a bug must not drop the connection or the server
            log.exception("handling %s", mtype)
            self._error(c, "bad_message", f"internal error handling {mtype}: {exc}", mtype)
        return None

    #: A refused message is never recorded whole: its reason at most this long, and at most
    #: as many a second as the client's ``refusals_recorded`` bucket lets through.
    REFUSAL_TEXT_MAX = 300

    def _refused(self, c: Client, now: float, e: MessageError, size: int) -> None:
        """Answer a refused message, and record a bounded summary of it."""
        self._error(c, e.code, e.message, e.ref)
        if self.recorder is None:
            return
        if not c.refusals_recorded.take(now):
            c.refusals_unrecorded += 1
            return
        self._record(
            "/commands",
            {
                "source": "client",
                "session": c.session,
                "type": e.ref or "?",
                "refused": e.code,
                "reason": e.message[: self.REFUSAL_TEXT_MAX],
                "bytes": size,
                "unrecorded_before": c.refusals_unrecorded,
                "t_s": self.now_s(),
            },
        )
        c.refusals_unrecorded = 0

    def _rate_ok(self, c: Client, now: float, mtype: str | None) -> bool:
        if c.bucket.take(now):
            return True
        c.flood.add(now)
        if now - c.last_rate_error >= 0.1:  # at most 10 refusals a second are answered
            c.last_rate_error = now
            self._error(
                c, "rate_limited", f"more than {self.config.max_messages_per_s:g} messages per second: refused", mtype
            )
        return False

    def _dispatch(self, c: Client, mtype: str, msg: dict) -> None:
        if mtype == "heartbeat":
            mv = self.move
            if "move" in msg and mv is not None and c.session == mv.session and msg["move"] != mv.client_id:
                # the operator's client says which move it believes runs: not this one (its
                # stop, or the end of this move, was lost on the way): stop now
                self._end_move(
                    Mode.STOPPED,
                    EventKind.STOPPED,
                    "stopped: the operator's client is not running "
                    f"this move (its heartbeat names move {msg['move']!r}): valves closed",
                    data={"heartbeat_move": msg["move"]},
                )
            return
        if mtype == "ping":
            out = {"type": "pong", "t_s": round(self.now_s(), 4)}
            if "id" in msg:
                out["id"] = msg["id"]
            c.enqueue(dumps(out))
            return
        if mtype == "hello":
            raise MessageError("bad_message", "hello: already authenticated", "hello")
        if mtype == "lease":
            self._lease_request(c, msg["action"])
            return
        if mtype in OPERATOR_TYPES and self.lease.holder != c.session:
            if self.lease.holder is None:
                raise MessageError(
                    "forbidden", f"{mtype}: only the operator may do this; take the lease first (lease acquire)", mtype
                )
            holder = self.clients.get(self.lease.holder)
            raise MessageError(
                "lease_held",
                f"{mtype}: the lease is held by {self.lease.holder}{f' ({holder.name})' if holder else ''}",
                mtype,
            )
        if mtype == "set_target":
            self._set_target(msg.get("platform"), msg["position_mm"], mtype)
        elif mtype == "move":
            self._move_req += 1  # numbered as it comes in: a later move or stop supersedes it
            asyncio.create_task(self._move_request(c, msg, self._move_req))
        elif mtype == "stop":
            self.stop(c)
        elif mtype == "reset":
            asyncio.create_task(self._reset_request(c))
        elif mtype == "set_geometry":
            self._set_geometry(msg["robot"])
        elif mtype == "set_observer":
            self._set_observer(msg["name"])
        # recorded once acted on (a refusal is recorded, bounded, by handle_text); a geometry
        # edit's description is recorded under /robot with its revision
        rec = {"revision": self.revision} if mtype == "set_geometry" else msg
        self._record(
            "/commands", {"source": "client", "session": c.session, "type": mtype, "message": rec, "t_s": self.now_s()}
        )

    # --- lease ------------------------------------------------------------------------------
    def _lease_request(self, c: Client, action: str) -> None:
        holder = self.lease.holder
        if action == "release":
            if holder != c.session:
                raise MessageError("forbidden", "lease release: you do not hold the lease", "lease")
            self._abandon_moves("the operator released the lease: move stopped, valves closed", EventKind.STOPPED)
            self._set_holder(None)
            return
        if holder == c.session:
            c.enqueue(self._lease_message(c.session))
            return
        if holder is not None:
            h = self.clients.get(holder)
            silent = time.monotonic() - (h.last_rx if h else -math.inf)
            if h is not None and silent < self.lease.timeout_s:
                raise MessageError(
                    "lease_held",
                    f"lease acquire: held by {holder} ({h.name}), "
                    f"active {silent:.1f} s ago (take-over after "
                    f"{self.lease.timeout_s:g} s of silence)",
                    "lease",
                )
            self._abandon_moves("the operator was silent: lease taken over")
            log.info("lease taken over from %s (silent %.1f s) by %s", holder, silent, c.session)
        self._set_holder(c.session)

    # --- target -----------------------------------------------------------------------------
    def _check_target(self, platform, position_mm, ref: str) -> tuple[int | None, np.ndarray]:
        M = self.robot.n_modules
        if platform is not None:
            platform = int(platform)
            if not 1 <= platform <= M:
                raise MessageError(
                    "invalid_target",
                    f"platform: this robot has {M} platforms (1..{M}; null = the tip), got {platform}",
                    ref,
                )
        pos = np.asarray(position_mm, float) * MM
        limit = max(1.0, 5.0 * self.robot.rest_height())
        for i, v in enumerate(pos):
            if not math.isfinite(v):
                raise MessageError("invalid_target", f"position_mm[{i}]: must be a finite number", ref)
            if abs(v) > limit:
                raise MessageError(
                    "invalid_target",
                    f"position_mm[{i}]: {v / MM:g} mm is outside the sane range (+-{limit / MM:g} mm)",
                    ref,
                )
        return platform, pos

    def _set_target(self, platform, position_mm, ref: str) -> _Target:
        platform, pos = self._check_target(platform, position_mm, ref)
        self._target_rev += 1
        prev = self.target
        # the preview of a previous target is not this one's (it comes when the IK is done);
        # the same target again (a slider's press and release) keeps it: no flicker
        same = prev is not None and prev.platform == platform and np.array_equal(prev.position, pos)
        self.target = _Target(platform, pos, self._target_rev, prev.preview if prev is not None and same else None)
        self._schedule_ik()
        return self.target

    def _schedule_ik(self) -> None:
        loop = self.loop
        if self._ik_busy or self.target is None or loop is None:
            return
        tgt = self.target
        self._ik_busy = True
        est = self.estimate
        initial = est.pose.lengths if est is not None and np.all(np.isfinite(est.pose.lengths)) else None
        geo = self.geo
        fut = self._compute_pool.submit(_ik_preview, geo, tgt.position, tgt.platform, initial)
        fut.add_done_callback(lambda f: loop.call_soon_threadsafe(self._ik_done, tgt, geo, f))

    def _ik_done(self, tgt: _Target, geo, fut) -> None:
        self._ik_busy = False
        try:
            preview = fut.result()
        except Exception:
            log.exception("IK preview failed")
            preview = None
        if self.target is tgt and geo is self.geo:
            tgt.preview = preview
        elif self.target is not None:
            self._schedule_ik()  # latest set_target wins

    # --- move -------------------------------------------------------------------------------
    async def _move_request(self, c: Client, msg: dict, mine: int) -> None:
        async with self._command_lock():
            wait = self._settle_until - time.monotonic()
            if wait > 0 and mine == self._move_req:
                await asyncio.sleep(wait)
            if mine != self._move_req:  # a newer move, or a stop, came while this one waited
                self._error(c, "busy", "move: superseded before it started (the latest move, or a stop, wins)", "move")
                return
            try:
                await self._start_move(c, msg)
            except MessageError as e:
                self._error(c, e.code, e.message, "move")
            except Exception as exc:  # a bug: the move does not start, the client hears why
                log.exception("starting a move")
                if self.move is None and self.guard is not None:
                    self.guard.disarm()
                self._error(c, "not_ready", f"move: internal error: {exc}", "move")

    async def _start_move(self, c: Client, msg: dict) -> None:
        if not self._owns_lease(c):
            raise MessageError("lease_held", "move: you no longer hold the lease", "move")
        if "position_mm" in msg:
            self._set_target(msg.get("platform"), msg["position_mm"], "move")
        elif "platform" in msg and (self.target is None or msg["platform"] != self.target.platform):
            raise MessageError(
                "invalid_target",
                "platform: not the platform of the current target; "
                "give position_mm with it (or set the target with set_target)",
                "move",
            )
        if self.estop_latched or self.mode == Mode.ESTOP:
            raise MessageError("fault", "move: the emergency stop is latched; send reset first", "move")
        if self.link_state != READY:
            raise MessageError("not_ready", f"move: the serial link is {self.link_api_state}", "move")
        if self.robot_mismatch:
            raise MessageError("not_ready", f"move: {self.robot_mismatch}", "move")
        if not self.valid or self.estimate is None:
            raise MessageError("not_ready", "move: the sensors are not all valid (the pose is unknown)", "move")
        if self.target is None:
            raise MessageError("invalid_target", "move: no target (send set_target, or position_mm here)", "move")
        tol_m = float(msg.get("tolerance_mm", self.config.tolerance_mm)) * MM
        tgt = self.target
        if self.move is not None:  # a new target while moving: the old move ends here
            self._end_move(Mode.STOPPED, None, "replaced by a new move", close=False, event=False, halt=False)
        self._move_gen += 1
        gen = self._move_gen
        est = self._estimate_for_control()
        guard = self._guarded()
        guard.arm()
        self.watchdog.armed = True
        self._starting = gen
        try:
            res = await self._running_loop().run_in_executor(
                self._control_pool, self._start_job, gen, tgt.position.copy(), tgt.platform, tol_m, est
            )
        except Exception as exc:
            log.exception("move start failed")
            guard.disarm()
            raise MessageError("not_ready", f"move: {exc}", "move") from None
        finally:
            self._starting = None
        if gen != self._move_gen or res is None or not self._owns_lease(c):
            # stopped, or its operator gone, while starting: make sure it is really stopped
            # (no other move can have started meanwhile: they wait for the command lock)
            if self.move is None:
                guard.disarm()
                self.watchdog.armed = False
                if self.link_state == READY:
                    self._safety_pool.submit(guard.halt, "move cancelled while it started")
            self._control_pool.submit(self._stop_job, "stopped", self.controller)
            if gen == self._move_gen:
                self._move_gen += 1
            return
        if not res.ok:
            guard.disarm()
            self.watchdog.armed = self.move is not None
            reason = res.reason or "refused"
            if res.ik is not None and reason.startswith("unreachable"):
                raise MessageError("unreachable", f"move: {reason}", "move") from None
            if reason.startswith("sensor"):
                raise MessageError("not_ready", f"move: {reason}", "move")
            raise MessageError("invalid_target", f"move: {reason}", "move")
        self.move = _Move(
            gen, tgt.position.copy(), tgt.platform, tol_m, time.monotonic(), c.session, client_id=msg.get("id")
        )
        self.mode = Mode.MOVING
        p = (tgt.position * 1e3).round(2).tolist()
        where = "the tip" if tgt.platform is None else f"platform {tgt.platform}"
        self._event(
            EventKind.MOVE_STARTED,
            f"moving {where} to ({p[0]:g}, {p[1]:g}, {p[2]:g}) mm within {tol_m * 1e3:g} mm",
            {
                "target_mm": p,
                "platform": tgt.platform,
                "tolerance_mm": tol_m * 1e3,
                **({"move_id": msg["id"]} if "id" in msg else {}),
            },
        )
        self._arm_heartbeat()
        self._push_state()

    def _start_job(self, gen, target_m, platform, tol_m, est):
        """Control thread: start the closed loop."""
        if gen != self._move_gen:
            return None
        ctl = self.controller
        ctl.tolerance_m = tol_m
        ctl.margin_m = tol_m / 2  # the controller's own default: reached means observed <= tol / 2
        ctl.timeout_s = self.config.move_timeout_s
        return ctl.start(target_m, platform, time.monotonic(), est)

    def _stop_job(self, reason: str, controller):
        """Control thread: stop the closed loop (it closes the valves through the guard)."""
        try:
            controller.stop(reason)
        except Exception:
            log.exception("controller stop failed")

    def _estimate_for_control(self):
        est = self.estimate
        if est is not None and est.valid and not self.valid:
            est = dataclasses.replace(est, valid=False)
        return est

    def _control_step(self) -> None:
        if self._control_busy:
            self._control_pending = True
            return
        self._control_busy = True
        self._control_pending = False
        gen = self._move_gen
        est = self._estimate_for_control()
        fills = self.fills_s
        fut = self._control_pool.submit(self._control_job, gen, est, fills)
        loop = self._running_loop()
        fut.add_done_callback(lambda f: loop.call_soon_threadsafe(self._control_done, gen, f))

    def _control_job(self, gen, est, fills):
        """Control thread: one closed-loop update."""
        if gen != self._move_gen:
            return None
        ctl = self.controller
        if fills is not None and hasattr(ctl, "budget"):
            ctl.budget.sync(np.asarray(fills, float))
        return ctl.update(time.monotonic(), est)

    def _control_done(self, gen: int, fut) -> None:
        self._control_busy = False
        try:
            status = fut.result()
        except Exception as exc:
            log.exception("closed loop failed")
            status = None
            if gen == self._move_gen and self.move is not None:
                self._end_move(Mode.STOPPED, EventKind.STOPPED, f"closed loop error: {exc}: valves closed")
        if gen == self._move_gen and self.move is not None and status is not None:
            self.move.last_status = status
            self._handle_status(status)
        if self._control_pending and self.move is not None and self.mode == Mode.MOVING:
            self._control_step()

    def _handle_status(self, st) -> None:
        if st.mode == "moving":
            return
        data = {
            "error_mm": round(st.error_m * 1e3, 2) if math.isfinite(st.error_m) else None,
            "time_s": round(st.elapsed_s, 2),
            "pulses": st.pulses,
        }
        if st.mode == "reached":
            assert self.move is not None  # statuses are handled only while their move runs
            tol = self.move.tolerance_m * 1e3
            self._end_move(
                Mode.IDLE,
                EventKind.REACHED,
                f"reached within {tol:g} mm in {st.elapsed_s:.1f} s",
                close=False,
                data=data,
                halt=False,
            )
        elif st.mode == "timeout":
            self._end_move(Mode.STOPPED, EventKind.TIMEOUT, st.reason or "time-out", data=data)
        elif st.reason.startswith("sensor"):
            self._end_move(Mode.STOPPED, EventKind.SENSOR_INVALID, st.reason, data=data)
            self._mark_frozen(st.suspect)
        else:
            self._end_move(Mode.STOPPED, EventKind.STOPPED, st.reason or st.mode, data=data)

    def _mark_frozen(self, suspect) -> None:
        """After the loop stopped a move for a sensor (``MoveStatus.suspect``): that sensor is
        marked frozen (:meth:`SensorHealth.mark_frozen`), invalid until its reading changes."""
        s = self.sensors
        if s.mark_frozen(suspect):
            log.warning("sensors marked frozen: IMU %s, TOF %s", s.imu_frozen, s.tof_frozen)
            self._update_validity()

    def _end_move(
        self,
        mode: Mode,
        kind: EventKind | None,
        message: str,
        *,
        close: bool = True,
        event: bool = True,
        data: dict | None = None,
        halt: bool = True,
    ) -> None:
        """End the running move: disarm, close the valves (safety thread), set the mode."""
        if self.move is not None and self.move.client_id is not None:
            data = {**(data or {}), "move_id": self.move.client_id}
        self._move_gen += 1
        self.move = None
        self.watchdog.armed = False
        if self._hb_timer is not None:
            self._hb_timer.cancel()
            self._hb_timer = None
        if self.guard is not None:
            self.guard.disarm()
            if halt and self.link_state == READY:
                self._safety_pool.submit(self.guard.halt, kind or "stop")
            if self.controller is not None:
                self._control_pool.submit(self._stop_job, message, self.controller)
        self.mode = Mode.ESTOP if self.estop_latched else mode
        if kind and event:
            self._event(kind, message, data)
        self._push_state()

    # --- heartbeat ----------------------------------------------------------------------
    def _arm_heartbeat(self) -> None:
        if self._hb_timer is None and self.loop is not None:
            self._hb_timer = self.loop.call_later(self.config.heartbeat_timeout_s, self._heartbeat_check)

    def _heartbeat_check(self) -> None:
        self._hb_timer = None
        if self.move is None:
            return
        owner = self.clients.get(self.move.session)
        if owner is None or self.lease.holder != self.move.session:
            self._end_move(
                Mode.STOPPED,
                EventKind.OPERATOR_LOST,
                "the operator who started this move is gone: move stopped, valves closed",
            )
            return
        now = time.monotonic()
        last = owner.last_rx
        left = last + self.config.heartbeat_timeout_s - now
        if left > 0:
            self._hb_timer = self._running_loop().call_later(left, self._heartbeat_check)
            return
        silent_ms = (now - last) * 1e3 if math.isfinite(last) else None
        self._end_move(
            Mode.STOPPED,
            EventKind.OPERATOR_LOST,
            f"no message from the operator for {self.config.heartbeat_timeout_s * 1e3:.0f} ms: "
            "move stopped, valves closed",
            data={"silent_ms": round(silent_ms, 1) if silent_ms else None},
        )

    # --- stop / estop / reset -----------------------------------------------------------
    def _cancel_pending_moves(self) -> None:
        """Moves still waiting to start, or starting now, never will (a stop or an e-stop came).

        A move starting now (its loop may already send pulses) is disarmed at once: no pulse
        passes from here on, and the valves are closed once its start returns."""
        self._move_req += 1
        self._move_gen += 1
        if self._starting is not None and self.move is None and self.guard is not None:
            self.guard.disarm()

    def _owns_lease(self, c: Client) -> bool:
        """``c`` is still connected and holds the lease."""
        return self.clients.get(c.session) is c and self.lease.holder == c.session

    def _abandon_moves(self, message: str, kind: EventKind = EventKind.OPERATOR_LOST) -> None:
        """The lease holder is gone (disconnected, released, taken over): every move it started
        or queued ends now, valves closed, and none of them starts afterwards."""
        starting = self._starting is not None and self.move is None
        self._cancel_pending_moves()
        if self.move is not None:
            self._end_move(Mode.STOPPED, kind, message)
        elif starting and self.guard is not None and self.link_state == READY:
            self._safety_pool.submit(self.guard.halt, "its operator left while the move started")

    def stop(self, c: Client | None = None) -> None:
        """Stop the move (or just close every valve): mode stopped.

        Parameters
        ----------
        c : Client, optional
            the client asking (unused: the caller checked its right to).
        """
        self._cancel_pending_moves()
        if self.move is not None:
            self._end_move(Mode.STOPPED, EventKind.STOPPED, "stopped by the operator: valves closed")
        else:
            if self.guard is not None and self.link_state == READY:
                self._safety_pool.submit(self.guard.halt, "stop")
            self._event(EventKind.STOPPED, "valves closed (no move was running)")

    #: While the e-stop is latched, a repeated e-stop sends ESTOP to the firmware again at most
    #: this often [s] (one at a time), and is echoed to the clients and the log at most once
    #: per ``ESTOP_ECHO_S``: an e-stop always works, a flood of them costs nothing.
    ESTOP_RESEND_S = 0.1
    ESTOP_ECHO_S = 1.0

    def estop(self, c: Client | None = None) -> None:
        """Emergency stop from any client: ESTOP to the firmware now, mode estop until reset.

        Parameters
        ----------
        c : Client, optional
            the client asking, for the log (None: the server).
        """
        t_rx = time.monotonic()
        who = f"{c.session} ({c.name})" if c is not None else "server"
        if self.estop_latched and self.move is None and self._starting is None:
            self._estop_again(who, t_rx)
            return
        self._record(
            "/commands",
            {
                "source": "client",
                "session": c.session if c else None,
                "type": "estop",
                "message": {},
                "t_s": self.now_s(),
            },
        )
        if self.guard is not None:
            self.guard.mark_estopped()  # from now on no CLOSE cuts the venting
            self._send_estop(t_rx)
        self._estop_echo_t = t_rx
        was_moving = self.move is not None
        self._cancel_pending_moves()
        self.estop_latched = True
        if was_moving:
            self._end_move(Mode.ESTOP, None, "emergency stop", close=False, event=False, halt=False)
        self.mode = Mode.ESTOP
        self._event(EventKind.ESTOP, f"emergency stop by {who}: every actuator vents", {"source": who})

    def _send_estop(self, t_rx: float, repeat: bool = False) -> None:
        """ESTOP to the firmware on the safety thread (never two queued)."""
        self._estop_busy = True
        self._estop_sent_t = t_rx
        fut = self._safety_pool.submit(self._guarded().estop)
        fut.add_done_callback(lambda f: self._estop_sent(f, t_rx, repeat))

    def _estop_again(self, who: str, t_rx: float) -> None:
        """An e-stop while latched: sent again now and then, echoed now and then, counted."""
        self._estop_repeats += 1
        if self.guard is not None and not self._estop_busy and t_rx - self._estop_sent_t >= self.ESTOP_RESEND_S:
            self.guard.mark_estopped()
            self._send_estop(t_rx, repeat=True)
        if t_rx - self._estop_echo_t >= self.ESTOP_ECHO_S:
            n, self._estop_repeats = self._estop_repeats, 0
            self._estop_echo_t = t_rx
            self._record(
                "/commands",
                {"source": "client", "session": None, "type": "estop", "message": {"repeated": n}, "t_s": self.now_s()},
            )
            self._event(
                EventKind.ESTOP,
                f"emergency stop still latched ({n} more e-stop(s), the latest by {who}); send reset to release it",
                {"source": who, "repeated": n},
            )

    def _estop_sent(self, fut, t_rx: float, repeat: bool = False) -> None:
        """Safety thread: log the ESTOP outcome."""
        self._estop_busy = False
        try:
            r = fut.result()
        except Exception as exc:
            log.error("ESTOP failed: %s", exc)
            return
        dt = (time.monotonic() - t_rx) * 1e3
        if r.ok:
            log.log(logging.DEBUG if repeat else logging.WARNING, "ESTOP acknowledged %.1f ms after the request", dt)
        else:
            log.error("ESTOP not confirmed (%s %s): the firmware watchdog closes the valves", r.reason, r.detail)

    async def _reset_request(self, c: Client) -> None:
        async with self._command_lock():
            if self.link_state != READY:
                self._error(c, "not_ready", f"reset: the serial link is {self.link_api_state}", "reset")
                return
            loop, guard = self._running_loop(), self._guarded()
            r = await loop.run_in_executor(self._safety_pool, guard.reset_faults)
            if not r.ok:
                if r.reason == "FAULT":
                    self._error(c, "fault", "reset: refused, the emergency-stop input is still pressed", "reset")
                else:
                    self._error(c, "not_ready", f"reset: {r.reason} {r.detail}".strip(), "reset")
                return
            self._reset_ack_t = time.monotonic()
            was = self.estop_latched
            self.estop_latched = False
            if was:
                # the e-stop vented every actuator behind the loop's back (the guard's reset
                # ended the venting): the next move starts from what the sensors say, with a
                # loop that has learned nothing from before the e-stop
                self.controller = self.controller_factory(self.robot, guard, getattr(self.link, "info", None))
                self._settle_until = time.monotonic() + SETTLE_AFTER_VENT_S
            if self.mode in (Mode.ESTOP, Mode.STOPPED):
                self.mode = Mode.IDLE
            self._event(
                EventKind.RESET,
                "faults cleared"
                + (" (emergency stop released: valves closed, the loop starts again from the sensors)" if was else ""),
            )
            self._push_state()

    # --- geometry / observer ------------------------------------------------------------
    def _set_geometry(self, data: dict) -> None:
        if self.move is not None or self.mode == Mode.MOVING:
            raise MessageError("busy", "set_geometry: refused while moving (stop first)", "set_geometry")
        try:
            robot = robot_from_dict(data, "set_geometry")
            check_within_envelope(robot, self.envelope, "set_geometry")
            for table in ("actuator", "sensors", "twin"):
                if dict(robot.params.get(table, {})) != dict(self.robot.params.get(table, {})):
                    raise RobotError(
                        f"set_geometry: {table}: the model's parameters are the robot's "
                        f"(from {self.envelope.source}), not editable from a client: send them "
                        "unchanged"
                    )
            workspace = self._compute_workspace(kin.Geometry.of(robot))
            if workspace is not None and not np.isfinite(workspace).all():
                raise RobotError("set_geometry: the description gives no finite pose (check radius_mm and the lengths)")
        except RobotError as e:
            raise MessageError("invalid_geometry", str(e), "set_geometry") from None
        info = getattr(self.link, "info", None) if self.link is not None else None
        if info is not None and tuple(info.actuators) != robot.actuator_counts:
            raise MessageError(
                "invalid_geometry",
                (
                    f"set_geometry: modules: the connected robot has {info.modules} modules with "
                    f"{','.join(map(str, info.actuators))} actuators; the description has "
                    f"{robot.n_modules} with {','.join(map(str, robot.actuator_counts))}"
                ),
                "set_geometry",
            )
        self._apply_robot(robot, workspace)
        self._event(
            EventKind.GEOMETRY, f"robot description replaced (revision {self.revision})", {"revision": self.revision}
        )

    def _apply_robot(self, robot: Robot, workspace: Any = None) -> None:
        self.robot = robot
        self._wake_module = robot.n_modules
        self.revision += 1
        self.geo = kin.Geometry.of(robot)
        self._rebuild_observer()
        self._check_robot_matches()
        if self.guard is not None:
            self.controller = self.controller_factory(robot, self.guard, getattr(self.link, "info", None))
        self._workspace = workspace if workspace is not None else self._compute_workspace()
        if self.target is not None:
            if self.target.platform is not None and self.target.platform > robot.n_modules:
                self.target = None
            else:
                self.target.preview = None
                self._schedule_ik()
        self._record(
            "/robot",
            {
                "revision": self.revision,
                "robot": robot.to_dict(),
                "source": "set_geometry",
                "tare_s": self.config.tare_s,
            },
        )
        text = self._robot_message()
        for c in list(self.clients.values()):
            c.enqueue(text)

    def _rebuild_observer(self) -> None:
        """A new observer, primed with the latest readings (the pose stays known): the old
        filters' heights where they have one (a raw reading is 1.5 mm noisy), the IMU angles."""
        old = self.observer
        self.observer = make_observer(self.observer_name, self.robot, self.config.tare_s)
        if old is not None and old.geo.n_modules == self.robot.n_modules:
            self.observer.adopt_tare(old)  # the same IMUs: not calibrated again on a bent robot
        self._epoch += 1
        s = self.sensors
        M = self.robot.n_modules
        if len(s.tof_m) != M:
            self.sensors = SensorHealth(M)
            self.estimate = None
            return
        f = lambda v: np.nan if v is None else v  # noqa: E731
        tof = np.array([f(v) for v in s.tof_m])
        if old is not None and old.geo.n_modules == M:
            tof = old.filtered_readings(fallback=tof)
        roll = np.array([f(v) for v in s.roll])
        pitch = np.array([f(v) for v in s.pitch])
        self._observe(self._obs_last_t if math.isfinite(self._obs_last_t) else 0.0, tof, roll, pitch)

    def _set_observer(self, name: str) -> None:
        if name not in OBSERVERS:
            raise MessageError(
                "bad_message", f"name: unknown observer {name!r} (known: {', '.join(OBSERVERS)})", "set_observer"
            )
        if name == self.observer_name:
            return
        self.observer_name = name
        self._rebuild_observer()
        self._event(EventKind.OBSERVER, f"observer {name}", {"observer": name})


def _ik_preview(geo, position_m, platform, initial) -> dict:
    """Compute thread: the state's target object (mm) with the IK preview."""
    from softtwin.control import solve_target

    ik = solve_target(geo, position_m, platform, initial if initial is not None else np.mean(geo.flat_limits(), axis=0))
    out = {
        "platform": platform,
        "position_mm": rounded(position_m * 1e3),
        "reachable": bool(ik.success),
        "lengths_mm": rounded(ik.lengths * 1e3),
        "residual_mm": round(float(ik.residual) * 1e3, 3),
    }
    if not ik.success:
        out["closest_mm"] = rounded(ik.position * 1e3)
    return out


def _default_controller(robot: Robot, device: Any, info: Any):
    from softtwin.control import ClosedLoop

    kw: dict[str, Any] = {"clock": time.monotonic}  # commands stamped when they are really sent
    if info is not None and getattr(info, "pulse_max_s", None):
        kw["pulse_max_s"] = info.pulse_max_s
        kw["fill_max_s"] = info.fill_max_s
    return ClosedLoop(robot, device, **kw)
