"""``softtwin move``: one closed-loop move, on the digital twin's virtual clock.

    softtwin move --sim [--robot FILE] --target-mm X,Y,Z [--platform N] [--tolerance-mm T]
                  [--seed N] [--controller model|pid] [--json]

Runs :class:`softtwin.control.ClosedLoop` (or the paper's PID, ``--controller pid``) against a
:class:`softtwin.twin.device.VirtualDevice`: the twin's firmware emulator and simulated robot,
spoken to through the serial protocol, with the ``cc`` observer fed by the device's telemetry,
exactly as the server does it. The robot starts at rest and is observed for ``PREROLL_S`` (3 s)
before the move starts; ``time_s`` counts from the start of the move.

Prints ``{"reached": bool, "time_s": ..., "true_error_mm": ..., "observed_error_mm": ...,
"pulses": n, "mode": ..., "reason": "..."}`` with ``--json``, a readable line otherwise.
``true_error_mm`` is the distance from the twin's *true* platform position (its
variable-curvature ground truth, which the observer does not know) to the target, when the
move ends; ``mode`` is how it ended (``reached``, ``timeout``, ``failed``, ``stopped``, or
``refused`` when it did not start) and ``reason`` why (the loop's text; "" for a plain
reach). Exit code 0 when reached, 1 when not, 2 on bad arguments. ``--target-mm -5,3,108``
works as written: a value that starts with a minus and a digit is taken as the option's value.

:class:`SensorFeed` (telemetry -> observer, with sensor validity) and :class:`SimSession`
(one twin, any number of moves; geometry edits applied as the server applies them,
:meth:`SimSession.set_geometry`) are reused by the tests and ``benchmarks/bench_closed_loop.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from softtwin.control import ClosedLoop, MoveStatus, PIDLoop
from softtwin.model.robot import Robot

if TYPE_CHECKING:
    from softtwin.estimation.observers import Estimate

__all__ = [
    "TARE_S",
    "NEGATIVE_VALUE_OPTIONS",
    "SensorFeed",
    "SimSession",
    "MoveResult",
    "parse_target_mm",
    "register",
    "run",
    "main",
]

#: The twin is observed this long before a move starts [s].
PREROLL_S = 3.0
#: The twin starts vented and straight, its IMUs' calibration pose: the observer takes the mean
#: IMU reading of the first TARE_S of telemetry as straight (inside the pre-roll) [s].
TARE_S = 1.5
#: Loop period of the simulated server [s] (the controller's update rate).
LOOP_PERIOD_S = 0.02


class SensorFeed:
    """Device telemetry -> observer updates, and the validity of every sensor.

    The validity rules are the server's (:class:`softtwin.estimation.health.SensorHealth`): a
    sensor is invalid when its last frame had a non-OK status, when it has been silent longer
    than its freshness bound, or while the loop has found it frozen (:meth:`mark_frozen`). The
    estimate is marked invalid (``valid=False``) while any sensor is; the observer then holds
    its last values, and the loop stops inflating.

    Parameters
    ----------
    robot : Robot
    observer : softtwin.estimation.observers.Observer, optional
        Default ``make_observer("cc", robot)``.
    """

    def __init__(self, robot: Robot, observer=None):
        from softtwin.estimation.health import SensorHealth
        from softtwin.estimation.observers import make_observer

        self.robot = robot
        self.observer = observer if observer is not None else make_observer("cc", robot)
        M = robot.n_modules
        self.M = M
        self.health = SensorHealth(M)
        self._estimate: Estimate | None = None
        # the latest OK readings as they came (TOF with its offset), and their sample time:
        # what a new observer is primed with (:meth:`replace_observer`, as the server does)
        self.tof_raw = np.full(M, np.nan)
        self.roll_raw = np.full(M, np.nan)
        self.pitch_raw = np.full(M, np.nan)
        self.t_raw = -math.inf

    def on_sample(self, s) -> None:
        """Telemetry callback: feed the observer one valid reading.

        Parameters
        ----------
        s : softtwin.serial.link.TofSample or ImuSample or StatusSample
            One telemetry frame (a ``StatusSample`` is ignored).
        """
        from softtwin.serial.link import ImuSample, TofSample

        if isinstance(s, TofSample):
            m = s.module - 1
            if not 0 <= m < self.M:
                return
            if self.health.on_tof(m, s.ok, s.distance_m, s.host_t_s):
                self.tof_raw[m], self.t_raw = s.distance_m, max(self.t_raw, s.t_s)
                tof = np.full(self.M, np.nan)
                tof[m] = s.distance_m
                self._estimate = self.observer.update(s.t_s, tof=tof)
        elif isinstance(s, ImuSample):
            m = s.module - 1
            if not 0 <= m < self.M:
                return
            if self.health.on_imu(m, s.ok, s.roll_rad, s.pitch_rad, s.host_t_s):
                self.roll_raw[m], self.pitch_raw[m] = s.roll_rad, s.pitch_rad
                self.t_raw = max(self.t_raw, s.t_s)
                r = np.full(self.M, np.nan)
                q = np.full(self.M, np.nan)
                r[m], q[m] = s.roll_rad, s.pitch_rad
                self._estimate = self.observer.update(s.t_s, roll=r, pitch=q)

    def replace_observer(self, robot: Robot, observer=None) -> None:
        """Observe with a new robot description (same modules) from now on, as the server does
        after a ``set_geometry`` (``RobotService._rebuild_observer``): a new observer (default:
        one of the same kind, ``make_observer(name, robot)``), primed with the old filters' heights
        (where they have one; else the latest readings) and the latest IMU angles, so that the pose
        stays known; the sensors' validity and freshness are kept.

        Parameters
        ----------
        robot : Robot
            The new description (the same number of modules).
        observer : softtwin.estimation.observers.Observer, optional
            The new observer (default: one of the same kind for ``robot``).
        """
        from softtwin.estimation.observers import OBSERVERS, make_observer

        if robot.n_modules != self.M:
            raise ValueError(f"replace_observer: {robot.n_modules} modules, the feed has {self.M}")
        if observer is None:
            name = getattr(self.observer, "name", "cc")
            observer = make_observer(name if name in OBSERVERS else "cc", robot)
        old = self.observer
        observer.adopt_tare(old)  # the same IMUs: not calibrated again on a robot that may be bent
        self.robot = robot
        self.observer = observer
        self._estimate = None
        if math.isfinite(self.t_raw):
            tof = old.filtered_readings(fallback=self.tof_raw)  # not one noisy reading
            self._estimate = self.observer.update(
                self.t_raw, tof=tof, roll=self.roll_raw.copy(), pitch=self.pitch_raw.copy()
            )

    def estimate(self, now_s: float):
        """The latest estimate, ``valid`` only when every sensor is OK and fresh (None before any).

        Parameters
        ----------
        now_s : float [s]
            Host time now (sensor freshness is judged at it).
        """
        est = self._estimate
        if est is None:
            return None
        ok = bool(est.valid and self.health.all_ok(now_s))
        return est if ok == est.valid else replace(est, valid=ok)

    def mark_frozen(self, suspect) -> bool:
        """The loop stopped a move for a sensor: that sensor is invalid until its reading changes,
        as on the server; whether one was marked.

        Parameters
        ----------
        suspect : (str, int) or None
            ``MoveStatus.suspect``: ``("imu", m)`` or ``("module", m)``, m 1-based; None: nothing to mark.
        """
        return self.health.mark_frozen(suspect)


@dataclass(frozen=True)
class MoveResult:
    """One simulated move.

    Attributes
    ----------
    reached : bool
    time_s : float [s]
        Simulated time from the start of the move to its end (reached or not).
    true_error_m : float [m]
        Twin's true platform position to the target, at the end.
    observed_error_m : float [m]
        The loop's observed error at the end.
    pulses : int
    status : MoveStatus
    start_reason : str
        Why the move was refused ("" when it started).
    true_error_after_m : float [m]
        True error ``settle_after_s`` after the end (creep), NaN when not measured.
    max_length_m, min_length_m : float [m]
        Extremes of the true actuator lengths during the move.
    """

    reached: bool
    time_s: float
    true_error_m: float
    observed_error_m: float
    pulses: int
    status: MoveStatus | None
    start_reason: str = ""
    true_error_after_m: float = math.nan
    max_length_m: float = math.nan
    min_length_m: float = math.nan

    def as_json(self) -> dict:
        """The CLI's JSON object."""
        r = lambda v: None if not math.isfinite(v) else round(v, 3)  # noqa: E731
        return {
            "reached": bool(self.reached),
            "time_s": r(self.time_s),
            "true_error_mm": r(self.true_error_m * 1e3),
            "observed_error_mm": r(self.observed_error_m * 1e3),
            "pulses": int(self.pulses),
            "mode": self.status.mode if self.status is not None else "refused",
            "reason": self.status.reason if self.status is not None else self.start_reason,
        }


class SimSession:
    """A twin (``VirtualDevice`` on a ``VirtualClock``), its observer and one loop, for moves.

    Parameters
    ----------
    robot : Robot
    seed : int
    controller : {"model", "pid"}
    loop_args : dict, optional
        Keyword arguments of :class:`~softtwin.control.ClosedLoop` / :class:`~softtwin.control.PIDLoop`.
    sim_args : dict, optional
        Keyword arguments of :class:`~softtwin.twin.robot.SimulatedRobot` (``actuator_params``, ``skew``, ...).
    device_args : dict, optional
        Keyword arguments of :class:`~softtwin.twin.device.VirtualDevice` (``firmware_args``, ...).
    preroll_s : float [s]
        Observation before the first move.
    tare_s : float [s]
        IMU calibration window at the start, the twin resting straight (capped at ``preroll_s``; 0: none).
    """

    def __init__(
        self,
        robot: Robot,
        seed: int = 0,
        controller: str = "model",
        loop_args: dict | None = None,
        sim_args: dict | None = None,
        preroll_s: float = PREROLL_S,
        device_args: dict | None = None,
        tare_s: float = TARE_S,
    ):
        from softtwin.estimation.observers import make_observer
        from softtwin.server.sim import default_sim_baud, default_sim_tx_buffer
        from softtwin.twin.clock import VirtualClock
        from softtwin.twin.device import VirtualDevice
        from softtwin.twin.robot import SimulatedRobot

        self.robot = robot
        self.clock = VirtualClock()
        sim = SimulatedRobot(robot, seed, t0_s=self.clock.now(), **(sim_args or {}))
        self.feed = SensorFeed(robot, make_observer("cc", robot, min(tare_s, preroll_s)))
        device_args = dict(device_args or {})
        # the line speed and transmit buffer that fit the robot's 50 Hz telemetry, as `serve --sim`
        fw = {
            "baud": default_sim_baud(robot),
            "tx_buffer_bytes": default_sim_tx_buffer(robot),
            **device_args.pop("firmware_args", {}),
        }
        self.device = VirtualDevice(
            robot, seed, self.clock, sim=sim, on_telemetry=self.feed.on_sample, firmware_args=fw, **device_args
        )
        if not self.device.open():
            raise RuntimeError(f"virtual device: no handshake ({self.device.last_error})")
        cls = {"model": ClosedLoop, "pid": PIDLoop}[controller]
        info = self.device.info
        args = {"pulse_max_s": info.pulse_max_s, "fill_max_s": info.fill_max_s, "clock": self.clock}
        args.update(loop_args or {})
        self._loop_cls, self._loop_args = cls, args
        self.loop = cls(robot, self.device, **args)
        self.sim = self.device.sim
        self.run_for(preroll_s)

    @property
    def now(self) -> float:
        return self.clock.now()

    def set_geometry(self, robot) -> Robot:
        """Replace the robot description the loop and the observer use, the way the server
        applies a ``set_geometry`` message (``RobotService._set_geometry`` / ``_apply_robot`` in
        :mod:`softtwin.server.core`); the twin keeps the physical robot (its actuators, limits
        and burst length: ``self.sim``, ``self.device``).

        Parameters
        ----------
        robot : Robot or mapping
            A mapping (TOML-shaped, ``_mm`` keys, as the API sends it) is validated first with
            ``robot_from_dict(robot, "set_geometry")``.

        Returns
        -------
        Robot
            The description now in force.

        Raises
        ------
        RobotError
            An invalid description (the message names the key), or modules/actuators that are
            not the connected robot's (the server's ``invalid_geometry``). Nothing changes.
        RuntimeError
            While a move runs (the server's ``busy``: stop first). Nothing changes.

        As the server: a new observer primed with the latest readings (the pose stays known),
        a new loop built with the same arguments (what it learned is gone; its fill budget
        taken from the firmware's last ``STA``, which the server syncs at every update).
        """
        from softtwin.model.robot import RobotError, robot_from_dict

        if self.loop.mode == "moving" or self.loop._active:
            raise RuntimeError("set_geometry: refused while moving (stop first)")
        if not isinstance(robot, Robot):
            robot = robot_from_dict(robot, "set_geometry")
        info = self.device.info
        if info is not None and tuple(info.actuators) != robot.actuator_counts:
            raise RobotError(
                f"set_geometry: modules: the connected robot has {info.modules} modules with "
                f"{','.join(map(str, info.actuators))} actuators; the description has "
                f"{robot.n_modules} with {','.join(map(str, robot.actuator_counts))}"
            )
        self.robot = robot
        self.feed.replace_observer(robot)
        self.loop = self._loop_cls(robot, self.device, **self._loop_args)
        self._sync_budget()
        return robot

    def _sync_budget(self) -> None:
        """The loop's fill budget takes the firmware's counters of the last ``STA`` when higher,
        as the server does before every update (``RobotService._control_job``): the loop's own
        mirror counts a pulse whole when it is sent, so a vent cut short by a stop would leave
        it believing in room the firmware does not have (its next ``INF`` refused)."""
        status = self.device.last_status
        if status is not None and hasattr(self.loop, "budget"):
            self.loop.budget.sync(np.asarray(status.fills_s, float))

    def _update(self, est) -> MoveStatus:
        """One ``loop.update`` at now, as the server runs it (fill budget synced first)."""
        self._sync_budget()
        return self.loop.update(self.now, est)

    def run_for(self, duration_s: float, period_s: float = LOOP_PERIOD_S) -> MoveStatus | None:
        """Run the twin and the loop's ``update``; the last status (None when no estimate came).

        Parameters
        ----------
        duration_s : float [s]
            How long, on the virtual clock.
        period_s : float [s]
            Loop period.
        """
        end = self.now + duration_s
        status = None
        # the virtual clock counts whole nanoseconds: a remainder below 1 ns would advance by 0
        # and never end the loop
        while self.now < end - 1e-9:
            self.device.advance(min(period_s, end - self.now))
            est = self.feed.estimate(self.now)
            if est is not None:
                status = self._update(est)
        return status

    def true_error(self, target_m, platform: int | None) -> float:
        """Distance [m] of the twin's true platform position to a target.

        Parameters
        ----------
        target_m : array_like (3,) [m]
            The target, world frame.
        platform : int or None
            Upper platform of module ``platform`` (1..M); None: the tip.
        """
        pose = self.sim.truth(self.now)
        k = self.robot.n_modules if platform is None else platform - 1
        return float(np.linalg.norm(pose.platform(k) - np.asarray(target_m, float)))

    def move(
        self, target_m, platform: int | None = None, settle_after_s: float = 0.0, period_s: float = LOOP_PERIOD_S
    ) -> MoveResult:
        """One move: start, update every ``period_s`` until it ends; optionally keep running
        ``settle_after_s`` to measure the drift after the end.

        Parameters
        ----------
        target_m : array_like (3,) [m]
            The target, world frame.
        platform : int, optional
            Upper platform of module ``platform`` (1..M); default the tip.
        settle_after_s : float [s]
            Keep running this long after the end (0: not).
        period_s : float [s]
            Loop period.
        """
        est = self.feed.estimate(self.now)
        res = self.loop.start(target_m, platform, self.now, est)
        if not res.ok:
            return MoveResult(False, 0.0, self.true_error(target_m, platform), math.nan, 0, None, res.reason)
        t0 = self.now
        lmax, lmin = -math.inf, math.inf
        status = self.loop.status()
        while status.mode == "moving":
            self.device.advance(period_s)
            L = self.sim.lengths()
            moved = self.loop.model.busy_until() > t0  # the loop has commanded something
            if moved:
                lmax, lmin = max(lmax, float(L.max())), min(lmin, float(L.min()))
            est = self.feed.estimate(self.now)
            status = self._update(est)
            if self.now - t0 > self.loop.timeout_s + 5.0:  # the loop must end itself; a guard only
                status = self.loop.stop("guard: the loop did not end")
        self.feed.mark_frozen(status.suspect)
        true_err = self.true_error(target_m, platform)
        after = math.nan
        if settle_after_s > 0:
            self.run_for(settle_after_s, period_s)
            after = self.true_error(target_m, platform)
        return MoveResult(
            status.mode == "reached",
            status.elapsed_s,
            true_err,
            status.error_m,
            status.pulses,
            status,
            status.reason,
            after,
            lmax,
            lmin,
        )


def parse_target_mm(text: str) -> np.ndarray:
    """``"X,Y,Z"`` in mm -> (3,) [m]; ValueError with the CLI's message otherwise.

    Parameters
    ----------
    text : str
        Three comma-separated numbers [mm].
    """
    parts = [p.strip() for p in str(text).split(",")]
    try:
        if len(parts) != 3:
            raise ValueError
        v = np.array([float(p) for p in parts])
        if not np.all(np.isfinite(v)):
            raise ValueError
    except ValueError:
        raise ValueError(f"--target-mm: expected X,Y,Z in mm, got '{text}'") from None
    return v * 1e-3


#: options whose value may start with a minus (a negative X): ``softtwin.cli`` joins
#: ``--target-mm -5,3,108`` into ``--target-mm=-5,3,108`` before argparse, which would
#: otherwise read ``-5,3,108`` as an option ("expected one argument")
NEGATIVE_VALUE_OPTIONS = ("--target-mm",)


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``softtwin move`` to the CLI's subparsers (``set_defaults(func=run)``).

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers`` returned.
    """
    p = subparsers.add_parser(
        "move",
        help="move a platform to a position in closed loop (on the twin: --sim)",
        description="Closed-loop move of a platform (the tip by default) to a position, on the digital "
        "twin's virtual clock. Prints reached, simulated time, true and observed error, pulses.",
    )
    p.add_argument("--sim", action="store_true", help="run on the digital twin (required: no real robot here)")
    p.add_argument("--robot", help="robot description (TOML; default robots/peter.toml)")
    p.add_argument(
        "--target-mm", required=True, metavar="X,Y,Z", help="target position in the world frame [mm], e.g. -5,3,108"
    )
    p.add_argument(
        "--platform", type=int, default=None, metavar="N", help="upper platform of module N (1..M); default the tip"
    )
    p.add_argument("--tolerance-mm", type=float, default=3.0, metavar="T", help="tolerance [mm] (default 3)")
    p.add_argument("--timeout-s", type=float, default=30.0, metavar="S", help="time-out [s] (default 30)")
    p.add_argument("--seed", type=int, default=0, help="twin seed (default 0)")
    p.add_argument(
        "--tare-s",
        type=float,
        default=TARE_S,
        metavar="S",
        help=f"IMU calibration window at the start, the twin resting straight (default {TARE_S}; 0: none)",
    )
    p.add_argument(
        "--controller",
        choices=("model", "pid"),
        default="model",
        help="model (default: feed-forward + feedback) or pid (the paper's)",
    )
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """Run ``softtwin move``; returns the exit code (0 reached, 1 not, 2 bad arguments).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed by the parser of :func:`register`.
    """
    from softtwin.model.robot import RobotError, default_robot_path, load_robot

    def bad(msg: str) -> int:
        print(f"softtwin move: error: {msg}", file=sys.stderr)
        return 2

    if not args.sim:
        return bad("only the digital twin is supported here: add --sim (a real robot moves through `softtwin serve`)")
    try:
        target = parse_target_mm(args.target_mm)
    except ValueError as e:
        return bad(str(e))
    if not (math.isfinite(args.tolerance_mm) and args.tolerance_mm > 0):
        return bad(f"--tolerance-mm: must be > 0, got {args.tolerance_mm}")
    if not (math.isfinite(args.timeout_s) and args.timeout_s > 0):
        return bad(f"--timeout-s: must be > 0, got {args.timeout_s}")
    if not (math.isfinite(args.tare_s) and 0 <= args.tare_s < PREROLL_S):
        return bad(f"--tare-s: must be within [0, {PREROLL_S:g}) s (the rest before the move), got {args.tare_s}")
    try:
        robot = load_robot(args.robot or default_robot_path())
    except RobotError as e:
        return bad(str(e))
    if args.platform is not None and not 1 <= args.platform <= robot.n_modules:
        return bad(f"--platform: expected 1..{robot.n_modules} (omit it for the tip), got {args.platform}")
    session = SimSession(
        robot,
        args.seed,
        args.controller,
        {"tolerance_m": args.tolerance_mm * 1e-3, "timeout_s": args.timeout_s},
        tare_s=args.tare_s,
    )
    result = session.move(target, args.platform)
    if args.json:
        print(json.dumps(result.as_json()))
    else:
        d = result.as_json()
        where = "tip" if args.platform is None else f"platform {args.platform}"
        if result.status is None:
            print(f"not started: {result.start_reason}")
        else:
            verdict = "reached" if result.reached else f"NOT reached ({result.status.mode}: {result.status.reason})"
            print(
                f"{where} {verdict} in {d['time_s']:.2f} s simulated, {d['pulses']} pulses; "
                f"true error {d['true_error_mm']:.2f} mm, observed "
                f"{d['observed_error_mm'] if d['observed_error_mm'] is not None else float('nan'):.2f} mm"
            )
    return 0 if result.reached else 1


def main(argv: list[str] | None = None) -> int:
    """Standalone entry point (``python -m softtwin.move``; ``softtwin move`` is the same).

    Parameters
    ----------
    argv : list of str, optional
        The arguments after ``move`` (default ``sys.argv[1:]``).
    """
    from softtwin.cli import join_negative_values

    ap = argparse.ArgumentParser(prog="softtwin")
    sub = ap.add_subparsers(dest="command", required=True)
    register(sub)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = ap.parse_args(["move", *join_negative_values(argv, NEGATIVE_VALUE_OPTIONS)])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
