"""What the server writes into its session recording (MCAP, :class:`softtwin.recording.Recorder`).

:class:`SessionRecord` turns the server's inputs and outputs into the recording's topics: raw
telemetry (``/sensors/*``), the exact rows the observer was fed (``/observer/input``), each
estimate (``/estimate``, ``/truth`` with the twin, and the Foxglove ``/tf``, ``/tip_pose``,
``/scene`` of :mod:`softtwin.viz.foxglove`), events and commands. Every method is a no-op
without a recorder. SI units; ``t_s`` on the observer's time axis, ``host_t_s`` since the server
started.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from softtwin.serial.link import ImuSample, TofSample
from softtwin.server.api import fault_names
from softtwin.viz.foxglove import frame_transforms, scene_update, tip_pose

__all__ = ["SessionRecord"]

log = logging.getLogger("softtwin.server")

#: Every how many estimates the scene is recorded (about 10 Hz at 50 Hz telemetry).
SCENE_EVERY = 5


class SessionRecord:
    """The server's side of a recording.

    Parameters
    ----------
    recorder : softtwin.recording.Recorder or None
    t0 : float [s]
        The server's start on ``time.monotonic``.
    truth : callable () -> softtwin.model.kinematics.Pose, optional
        The twin's ground truth now (``--sim``).
    """

    def __init__(self, recorder: Any, t0: float, truth: Callable[[], Any] | None = None) -> None:
        self.recorder = recorder
        self.t0 = t0
        self.truth = truth
        self._estimates = 0

    def write(self, topic: str, obj: dict, t_ns: int | None = None) -> None:
        """One message on a topic (:meth:`softtwin.recording.Recorder.write`).

        Parameters
        ----------
        topic : str
            one of :data:`softtwin.recording.TOPICS`.
        obj : dict
            the message (not modified afterwards).
        t_ns : int, optional
            log time [ns] (default: now).
        """
        if self.recorder is not None:
            self.recorder.write(topic, obj, t_ns)

    def event(self, kind: str, message: str, t_s: float, data: dict | None = None) -> None:
        """A server event (``/events``).

        Parameters
        ----------
        kind : str
            the event's name (as in the WebSocket ``event`` message).
        message : str
            for the operator.
        t_s : float [s]
            on the observer's time axis.
        data : dict, optional
            details.
        """
        obj: dict = {"kind": str(kind), "message": message, "t_s": t_s}
        if data:
            obj["data"] = data
        self.write("/events", obj)

    def samples(self, samples: list, offset: float) -> None:
        """Raw telemetry samples (``/sensors/*``).

        Parameters
        ----------
        samples : list of Sample
            TOF, IMU and status samples of the link.
        offset : float [s]
            maps the firmware's clock to the observer's: ``t_s = sample.t_s + offset``.
        """
        t0 = self.t0
        for s in samples:
            t_obs = s.t_s + offset
            host = s.host_t_s - t0
            if isinstance(s, ImuSample):
                self.write(
                    "/sensors/imu",
                    {
                        "module": s.module,
                        "roll_rad": s.roll_rad,
                        "pitch_rad": s.pitch_rad,
                        "calib": s.calib,
                        "status": s.status,
                        "fw_t_s": s.t_s,
                        "t_s": t_obs,
                        "host_t_s": host,
                        "seq": s.seq,
                    },
                )
            elif isinstance(s, TofSample):
                self.write(
                    "/sensors/tof",
                    {
                        "module": s.module,
                        "distance_m": s.distance_m,
                        "status": s.status,
                        "fw_t_s": s.t_s,
                        "t_s": t_obs,
                        "host_t_s": host,
                        "seq": s.seq,
                    },
                )
            else:
                self.write(
                    "/sensors/status",
                    {
                        "faults": int(s.faults),
                        "fault_names": fault_names(int(s.faults)),
                        "valves": s.valves,
                        "fills_s": list(s.fills_s),
                        "rx_bad": s.rx_bad,
                        "fw_t_s": s.t_s,
                        "t_s": t_obs,
                        "host_t_s": host,
                        "seq": s.seq,
                    },
                )

    def observer_input(self, t: float, epoch: int, estimate: bool, M: int, tof, roll, pitch, t_ns: int) -> None:
        """One observer update's input row (``/observer/input``).

        Parameters
        ----------
        t : float [s]
            the update's time, observer axis.
        epoch : int
            the observer's epoch (counts its resets and replacements).
        estimate : bool
            whether the update asked for an estimate.
        M : int
            number of modules.
        tof : ndarray (M,) [m] or None
            TOF readings (NaN: none from that module).
        roll, pitch : ndarray (M,) [rad] or None
            IMU angles.
        t_ns : int [ns]
            log time.
        """
        nan = [None] * M
        self.write(
            "/observer/input",
            {
                "t_s": t,
                "epoch": epoch,
                "estimate": estimate,
                "tof_m": nan if tof is None else tof.tolist(),
                "roll_rad": nan if roll is None else roll.tolist(),
                "pitch_rad": nan if pitch is None else pitch.tolist(),
            },
            t_ns,
        )

    def estimate(self, est, observer: str, epoch: int, geo, target_m, valves: str) -> None:
        """An estimate, the twin's truth beside it, and its Foxglove frames.

        The scene is recorded for 1 estimate in :data:`SCENE_EVERY`.

        Parameters
        ----------
        est : softtwin.estimation.observers.Estimate
            the estimate.
        observer : str
            the observer's name.
        epoch : int
            the observer's epoch (counts its resets and replacements).
        geo : softtwin.model.kinematics.Geometry
            the robot's geometry (for the scene).
        target_m : array_like (3,) [m] or None
            the current target, world frame.
        valves : str
            one of ``-IV`` per actuator.
        """
        if self.recorder is None:
            return
        pose = est.pose
        finite = bool(np.all(np.isfinite(pose.p_upper)))
        t_ns = self.recorder.now_ns()
        self.write(
            "/estimate",
            {
                "t_s": est.t,
                "observer": observer,
                "valid": bool(est.valid),
                "tip_m": pose.p_tip.tolist() if finite else None,
                "upper_m": pose.p_upper.tolist() if finite else [],
                "normals": pose.normals.tolist() if finite else [],
                "height_m": est.height.tolist(),
                "lengths_m": pose.lengths.tolist(),
                "epoch": epoch,
            },
            t_ns,
        )
        if self.truth is not None:
            try:
                tp = self.truth()
                self.write(
                    "/truth",
                    {
                        "t_s": est.t,
                        "tip_m": tp.p_tip.tolist(),
                        "upper_m": tp.p_upper.tolist(),
                        "lengths_m": tp.lengths.tolist(),
                    },
                    t_ns,
                )
            except Exception:
                log.debug("truth unavailable", exc_info=True)
        if not finite:
            return
        for tf in frame_transforms(pose, t_ns):
            self.write("/tf", tf, t_ns)
        self.write("/tip_pose", tip_pose(pose, t_ns), t_ns)
        self._estimates += 1
        if self._estimates % SCENE_EVERY == 1:
            scene = scene_update(geo, pose, t_ns, target_m, valves)
            if scene is not None:
                self.write("/scene", scene, t_ns)

    def command(self, verb: str, args: tuple, result, t: float) -> None:
        """A command the server sent to the robot, with its result (``/commands``).

        Parameters
        ----------
        verb : str
            the wire verb (``INF``, ``VNT``, ``CLOSE``, ...).
        args : tuple
            its arguments.
        result : CommandResult
            what came of it.
        t : float [s]
            when, on ``time.monotonic``.
        """
        self.write(
            "/commands",
            {
                "source": "server",
                "session": None,
                "type": verb,
                "message": {"args": list(args)},
                "ok": bool(result.ok),
                "reason": result.reason,
                "t_s": t - self.t0,
            },
        )
