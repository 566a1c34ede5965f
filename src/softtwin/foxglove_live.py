"""Live view of the robot in Foxglove (``softtwin serve --foxglove PORT``), with foxglove-sdk.

:class:`FoxgloveLive` runs the SDK's WebSocket server (Foxglove WebSocket protocol; open
Foxglove, *Open connection*, ``ws://HOST:PORT``) on its own :class:`foxglove.Context`, and
publishes, every time :meth:`FoxgloveLive.publish` is called (throttled to ``max_rate_hz``):

=================  ==============================  ===========================================
topic              schema                          what
=================  ==============================  ===========================================
``/scene``         foxglove.SceneUpdate            platform discs (cylinders), actuators
                                                   (lines), tip and target (spheres)
``/tf``            foxglove.FrameTransforms        ``world`` -> ``platform_i``, ``tip``
``/tip_pose``      foxglove.PoseInFrame            the tip in ``world``
``/sensors``       JSON (schema below)             raw and filtered TOF, roll/pitch, lengths,
                                                   tip, move error and mode, for the Plot panel
=================  ==============================  ===========================================

Frames and units are docs/design.md's: ``world`` is the robot base, Z up, metres in the scene and
transforms, explicit ``_mm`` / ``_deg`` in ``/sensors``. ``docs/foxglove-layout.json`` is a
layout with a 3D panel and plots of these topics.

The lead wires it into the server: create it with the robot, :meth:`~FoxgloveLive.start` it
with the port, call :meth:`~FoxgloveLive.publish` with each new estimate, :meth:`~FoxgloveLive.stop`
at shutdown. ``foxglove-sdk`` is imported only in :meth:`~FoxgloveLive.start`.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

from .robot import Robot

__all__ = ["FoxgloveLive", "SENSORS_SCHEMA", "TOPICS"]

log = logging.getLogger("softtwin.foxglove")

TOPICS = ("/scene", "/tf", "/tip_pose", "/sensors")

#: JSON schema of ``/sensors`` (lists have one entry per module, or per actuator for lengths).
SENSORS_SCHEMA = {
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "estimate time [s]"},
        "valid": {"type": "boolean"},
        "mode": {"type": "string"},
        "tof_mm": {"type": "array", "items": {"type": ["number", "null"]}},
        "height_mm": {"type": "array", "items": {"type": ["number", "null"]},
                      "description": "filtered TOF heights (reading - offset)"},
        "roll_deg": {"type": "array", "items": {"type": ["number", "null"]}},
        "pitch_deg": {"type": "array", "items": {"type": ["number", "null"]}},
        "lengths_mm": {"type": "array", "items": {"type": ["number", "null"]}},
        "tip_mm": {"type": "array", "items": {"type": ["number", "null"]}},
        "error_mm": {"type": ["number", "null"]},
    },
}


def _num(v, scale=1.0, digits=3):
    v = float(v) * scale
    return round(v, digits) if math.isfinite(v) else None


def _rotation_to_quat(R) -> tuple[float, float, float, float]:
    from .ros2.convert import quat_from_matrix

    q = quat_from_matrix(np.asarray(R, float))
    return tuple(float(v) for v in q)


class FoxgloveLive:
    """The robot's live scene, transforms, tip pose and sensor plots for Foxglove.

    Parameters
    ----------
    robot : Robot
        The description drawn (replace it with ``publish(..., robot=new)``).
    host : str
        Address the WebSocket server listens on (default loopback).
    name : str
        Server name Foxglove shows.
    max_rate_hz : float [Hz]
        ``publish`` calls closer than ``1 / max_rate_hz`` are dropped (0: no throttle).
    frame_prefix : str
        Prepended to the frame ids (``"peter/"`` -> ``peter/world``), for several robots.
    """

    def __init__(self, robot: Robot, host: str = "127.0.0.1", name: str = "softtwin",
                 max_rate_hz: float = 30.0, frame_prefix: str = "") -> None:
        self.robot = robot
        self.host = host
        self.name = name
        self.max_rate_hz = float(max_rate_hz)
        self.prefix = frame_prefix
        self.server = None
        self.context = None
        self.channels: dict = {}
        self.published = 0
        self._last_t = -math.inf
        self._lock = threading.Lock()

    # --- life cycle ----------------------------------------------------------------------------
    def start(self, port: int = 8765) -> int:
        """Start the WebSocket server on ``port`` (0 = any free one); return the port used.

        Raises
        ------
        ImportError
            Without ``foxglove-sdk`` (``pip install foxglove-sdk``).
        OSError
            When the port is taken.
        """
        import foxglove
        from foxglove.channels import FrameTransformsChannel, PoseInFrameChannel, SceneUpdateChannel

        if self.server is not None:
            return self.port
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=self.name, host=self.host, port=int(port),
                                                context=self.context)
        except Exception as exc:  # the SDK raises its own error type for a taken port
            raise OSError(f"foxglove: cannot listen on {self.host}:{port}: {exc}") from exc
        ctx = self.context
        self.channels = {
            "/scene": SceneUpdateChannel("/scene", context=ctx),
            "/tf": FrameTransformsChannel("/tf", context=ctx),
            "/tip_pose": PoseInFrameChannel("/tip_pose", context=ctx),
            "/sensors": foxglove.Channel("/sensors", schema=SENSORS_SCHEMA, context=ctx),
        }
        log.info("foxglove: live view on ws://%s:%d", self.host, self.port)
        return self.port

    @property
    def port(self) -> int:
        return int(self.server.port) if self.server is not None else 0

    @property
    def url(self) -> str:
        """``ws://host:port`` to open in Foxglove."""
        return f"ws://{self.host}:{self.port}"

    def stop(self) -> None:
        """Close the channels and stop the server. Idempotent."""
        with self._lock:
            for ch in self.channels.values():
                try:
                    ch.close()
                except Exception:
                    pass
            self.channels = {}
            if self.server is not None:
                try:
                    self.server.stop()
                finally:
                    self.server = None

    # --- publishing ----------------------------------------------------------------------------
    def frame(self, name: str) -> str:
        return f"{self.prefix}{name}"

    def publish(self, estimate, robot: Robot | None = None, *, tof_m=None, target=None,
                error_m: float | None = None, mode: str = "", valves: str = "",
                t_ns: int | None = None, force: bool = False) -> bool:
        """Publish one estimate on every channel.

        Parameters
        ----------
        estimate : softtwin.observers.Estimate
            ``pose`` (unbatched), ``height``, ``roll``, ``pitch``, ``t``, ``valid``.
        robot : Robot, optional
            The description in force (after a geometry edit).
        tof_m : array_like (M,) [m], optional
            The latest raw TOF readings (None entries allowed).
        target : (platform or None, array_like (3,) [m]), optional
            Drawn as a green sphere.
        error_m : float [m], optional
        mode : str
        valves : str
            One of ``-IV`` per actuator: inflating actuators red, venting blue.
        t_ns : int, optional
            Log time [ns since the epoch] (default now).
        force : bool
            Ignore the rate limit.

        Returns
        -------
        bool
            False when throttled, not started, or the pose is unknown.
        """
        if robot is not None:
            self.robot = robot
        now = time.monotonic()
        with self._lock:
            if not self.channels:
                return False
            if not force and self.max_rate_hz > 0 and now - self._last_t < 1.0 / self.max_rate_hz:
                return False
            self._last_t = now
            t_ns = time.time_ns() if t_ns is None else int(t_ns)
            self._publish_sensors(estimate, tof_m, error_m, mode, t_ns)
            pose = estimate.pose
            if pose is None or not np.all(np.isfinite(np.asarray(pose.p_upper, float))):
                return False
            self._publish_tf(pose, t_ns)
            self._publish_scene(pose, target, valves, t_ns)
            self.published += 1
            return True

    def _publish_sensors(self, est, tof_m, error_m, mode, t_ns) -> None:
        M = self.robot.n_modules
        tof = [None] * M
        if tof_m is not None:
            tof = [None if v is None else _num(v, 1e3, 2) for v in list(tof_m)[:M]]
        pose = est.pose
        msg = {
            "t_s": _num(est.t, 1.0, 4), "valid": bool(est.valid), "mode": mode,
            "tof_mm": tof,
            "height_mm": [_num(v, 1e3, 3) for v in np.asarray(est.height, float)],
            "roll_deg": [_num(v, 180 / math.pi, 3) for v in np.asarray(est.roll, float)],
            "pitch_deg": [_num(v, 180 / math.pi, 3) for v in np.asarray(est.pitch, float)],
            "lengths_mm": [] if pose is None else [_num(v, 1e3, 3) for v in np.asarray(pose.lengths, float)],
            "tip_mm": [] if pose is None else [_num(v, 1e3, 3) for v in np.asarray(pose.p_tip, float)],
            "error_mm": None if error_m is None else _num(error_m, 1e3, 3),
        }
        self.channels["/sensors"].log(msg, log_time=t_ns)

    def _publish_tf(self, pose, t_ns) -> None:
        from foxglove.messages import (FrameTransform, FrameTransforms, Pose, PoseInFrame, Quaternion,
                                       Timestamp, Vector3)

        ts = Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)
        world = self.frame("world")
        R_up = np.asarray(pose.R_upper, float)
        P = np.asarray(pose.p_upper, float)
        frames = []
        for i in range(P.shape[0]):
            q = _rotation_to_quat(R_up[i])
            frames.append(FrameTransform(
                timestamp=ts, parent_frame_id=world, child_frame_id=self.frame(f"platform_{i + 1}"),
                translation=Vector3(x=float(P[i, 0]), y=float(P[i, 1]), z=float(P[i, 2])),
                rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])))
        tip = np.asarray(pose.p_tip, float)
        q = _rotation_to_quat(R_up[-1])
        frames.append(FrameTransform(
            timestamp=ts, parent_frame_id=world, child_frame_id=self.frame("tip"),
            translation=Vector3(x=float(tip[0]), y=float(tip[1]), z=float(tip[2])),
            rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])))
        self.channels["/tf"].log(FrameTransforms(transforms=frames), log_time=t_ns)
        self.channels["/tip_pose"].log(PoseInFrame(
            timestamp=ts, frame_id=world,
            pose=Pose(position=Vector3(x=float(tip[0]), y=float(tip[1]), z=float(tip[2])),
                      orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))), log_time=t_ns)

    def _publish_scene(self, pose, target, valves, t_ns) -> None:
        from foxglove.messages import (Color, CylinderPrimitive, LinePrimitive, LinePrimitiveLineType, Point3,
                                       Pose, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, Timestamp,
                                       Vector3)

        from .ros2.convert import marker_geometry

        geo = marker_geometry(pose, self.robot)
        if geo is None:
            return
        ts = Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)

        def vec(p):
            return Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))

        cylinders = []
        for k, (xyz, q, diameter, thickness) in enumerate(geo.discs):
            cylinders.append(CylinderPrimitive(
                pose=Pose(position=vec(xyz), orientation=Quaternion(x=float(q[0]), y=float(q[1]),
                                                                    z=float(q[2]), w=float(q[3]))),
                size=Vector3(x=float(diameter), y=float(diameter), z=float(thickness)),
                bottom_scale=1.0, top_scale=1.0,
                color=Color(r=0.55, g=0.57, b=0.6, a=0.9) if k == 0 else Color(r=0.85, g=0.85, b=0.88, a=0.9)))
        points, colors = [], []
        for j, (a, b) in enumerate(geo.segments):
            v = valves[j] if j < len(valves) else "-"
            c = (Color(r=0.9, g=0.35, b=0.2, a=1.0) if v == "I" else Color(r=0.2, g=0.5, b=0.95, a=1.0)
                 if v == "V" else Color(r=0.95, g=0.75, b=0.2, a=1.0))
            points += [Point3(x=float(a[0]), y=float(a[1]), z=float(a[2])),
                       Point3(x=float(b[0]), y=float(b[1]), z=float(b[2]))]
            colors += [c, c]
        lines = [LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=0.006, scale_invariant=False,
                               points=points, colors=colors, color=Color(r=0.95, g=0.75, b=0.2, a=1.0))]
        spheres = [SpherePrimitive(pose=Pose(position=vec(geo.tip), orientation=Quaternion(x=0, y=0, z=0, w=1)),
                                   size=Vector3(x=0.01, y=0.01, z=0.01), color=Color(r=0.9, g=0.1, b=0.1, a=1.0))]
        if target is not None:
            spheres.append(SpherePrimitive(
                pose=Pose(position=vec(np.asarray(target[1], float)), orientation=Quaternion(x=0, y=0, z=0, w=1)),
                size=Vector3(x=0.008, y=0.008, z=0.008), color=Color(r=0.1, g=0.8, b=0.2, a=0.8)))
        entity = SceneEntity(timestamp=ts, frame_id=self.frame("world"), id="robot", frame_locked=False,
                             cylinders=cylinders, lines=lines, spheres=spheres)
        self.channels["/scene"].log(SceneUpdate(entities=[entity]), log_time=t_ns)
