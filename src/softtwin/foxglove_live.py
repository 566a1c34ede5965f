"""Live view of the robot in Foxglove (``softtwin serve --foxglove PORT``), with foxglove-sdk.

:class:`FoxgloveLive` runs the SDK's WebSocket server (Foxglove WebSocket protocol; open
Foxglove, *Open connection*, ``ws://HOST:PORT``) on its own :class:`foxglove.Context`, and
publishes, every time :meth:`FoxgloveLive.publish` is called (throttled to ``max_rate_hz``):

=================  ==============================  ===========================================
topic              schema                          what
=================  ==============================  ===========================================
``/scene``         foxglove.SceneUpdate            platform discs (cylinders), actuators
                                                   (lines), the target (a sphere)
``/tf``            foxglove.FrameTransforms        ``world`` -> ``platform_i``, ``tip``
``/tip_pose``      foxglove.PoseInFrame            the tip in ``world``
``/sensors``       JSON (schema below)             raw and filtered TOF, roll/pitch, lengths,
                                                   tip, move error and mode, for the Plot panel
=================  ==============================  ===========================================

Frames and units are docs/design.md's: ``world`` is the robot base, Z up, metres in the scene and
transforms, explicit ``_mm`` / ``_deg`` in ``/sensors``. ``docs/foxglove-layout.json`` is a
layout with a 3D panel and plots of these topics. The scene, transforms and tip pose are built by
:mod:`softtwin.viz.foxglove`, as the recordings' are (the same scene, sizes and colours), and sent
as foxglove-sdk messages.

The lead wires it into the server: create it with the robot, :meth:`~FoxgloveLive.start` it
with the port, call :meth:`~FoxgloveLive.publish` with each new estimate, :meth:`~FoxgloveLive.stop`
at shutdown. ``foxglove-sdk`` is imported only in :meth:`~FoxgloveLive.start`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from softtwin.model import kinematics as kin
from softtwin.model.robot import Robot
from softtwin.viz import foxglove as viz

if TYPE_CHECKING:
    import foxglove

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
        "height_mm": {
            "type": "array",
            "items": {"type": ["number", "null"]},
            "description": "filtered TOF heights (reading - offset)",
        },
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


#: Which foxglove-sdk message class a field of the dicts of :mod:`softtwin.viz.foxglove` holds.
_SDK_FIELDS = {
    "timestamp": "Timestamp",
    "lifetime": "Duration",
    "pose": "Pose",
    "position": "Vector3",
    "orientation": "Quaternion",
    "rotation": "Quaternion",
    "translation": "Vector3",
    "size": "Vector3",
    "color": "Color",
    "colors": "Color",
    "points": "Point3",
    "cylinders": "CylinderPrimitive",
    "spheres": "SpherePrimitive",
    "lines": "LinePrimitive",
    "entities": "SceneEntity",
    "deletions": "SceneEntityDeletion",
    "transforms": "FrameTransform",
    "metadata": "KeyValuePair",
}
#: Integer ``type`` fields: the SDK's enum of each message.
_SDK_ENUMS = {"LinePrimitive": "LinePrimitiveLineType", "SceneEntityDeletion": "SceneEntityDeletionType"}


def _sdk(name: str, d: dict):
    """foxglove-sdk message ``name`` from its dict in Foxglove's JSON layout (:mod:`softtwin.viz.foxglove`)."""
    import foxglove.messages as fm

    kwargs = {}
    for key, v in d.items():
        sub = _SDK_FIELDS.get(key)
        if sub is not None:
            v = [_sdk(sub, x) for x in v] if isinstance(v, list) else _sdk(sub, v)
        elif key == "type" and name in _SDK_ENUMS:  # an integer in the JSON layout, an enum in the SDK
            enum = getattr(fm, _SDK_ENUMS[name])
            v = next(m for m in (getattr(enum, a) for a in dir(enum)) if isinstance(m, enum) and m.value == int(v))
        kwargs[key] = v
    return getattr(fm, name)(**kwargs)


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

    def __init__(
        self,
        robot: Robot,
        host: str = "127.0.0.1",
        name: str = "softtwin",
        max_rate_hz: float = 30.0,
        frame_prefix: str = "",
    ) -> None:
        self.robot = robot
        self.host = host
        self.name = name
        self.max_rate_hz = float(max_rate_hz)
        self.prefix = frame_prefix
        self.server: foxglove.WebSocketServer | None = None
        self.context: foxglove.Context | None = None
        self.channels: dict = {}
        self.published = 0
        self._last_t = -math.inf
        self._lock = threading.Lock()
        self._geo: tuple | None = None  # (robot, its kinematics.Geometry) of the last scene

    # --- life cycle ----------------------------------------------------------------------------
    def start(self, port: int = 8765) -> int:
        """Start the WebSocket server; return the port used.

        Parameters
        ----------
        port : int
            TCP port to listen on (0: any free one).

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
            self.server = foxglove.start_server(name=self.name, host=self.host, port=int(port), context=self.context)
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
        """The frame id of ``name`` for this robot (``frame_prefix`` + ``name``).

        Parameters
        ----------
        name : str
            Frame name, e.g. ``"world"``.
        """
        return f"{self.prefix}{name}"

    def publish(
        self,
        estimate,
        robot: Robot | None = None,
        *,
        tof_m=None,
        target=None,
        error_m: float | None = None,
        mode: str = "",
        valves: str = "",
        t_ns: int | None = None,
        force: bool = False,
    ) -> bool:
        """Publish one estimate on every channel.

        Parameters
        ----------
        estimate : softtwin.estimation.observers.Estimate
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
            "t_s": _num(est.t, 1.0, 4),
            "valid": bool(est.valid),
            "mode": mode,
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
        from foxglove.messages import FrameTransforms

        frames = [_sdk("FrameTransform", f) for f in viz.frame_transforms(pose, t_ns, self.prefix)]
        self.channels["/tf"].log(FrameTransforms(transforms=frames), log_time=t_ns)
        self.channels["/tip_pose"].log(_sdk("PoseInFrame", viz.tip_pose(pose, t_ns, self.prefix)), log_time=t_ns)

    def _publish_scene(self, pose, target, valves, t_ns) -> None:
        if self._geo is None or self._geo[0] is not self.robot:
            self._geo = (self.robot, kin.Geometry.of(self.robot))
        target_m = None if target is None else np.asarray(target[1], float)
        scene = viz.scene_update(self._geo[1], pose, t_ns, target_m, valves, self.prefix)
        if scene is not None:
            self.channels["/scene"].log(_sdk("SceneUpdate", scene), log_time=t_ns)
