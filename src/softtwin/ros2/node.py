"""The ROS 2 node of ``softtwin ros2``: one robot namespace on the ROS graph (needs rclpy).

Published (``<ns>`` = the namespace, REP-103 units: m, rad, s; Z up):

========================  ==================================  ============================
topic                     type                                what
========================  ==================================  ============================
``/<ns>/joint_states``    sensor_msgs/JointState              actuator lengths [m], ``m1_a0``...
``/tf``                   tf2_msgs/TFMessage                  ``<ns>/world`` -> ``<ns>/platform_i``,
                                                              ``<ns>/tip``, ``<ns>/tof_i``
``/tf_static``            tf2_msgs/TFMessage                  ``--parent-frame`` -> ``<ns>/world``
``/<ns>/tip_pose``        geometry_msgs/PoseStamped           the tip in ``<ns>/world``
``/<ns>/tof_<i>``         sensor_msgs/Range                   each TOF reading [m], frame ``<ns>/tof_i``
``/<ns>/imu_<i>``         sensor_msgs/Imu                     roll/pitch as a quaternion, frame
                                                              ``<ns>/platform_i``
``/<ns>/markers``         visualization_msgs/MarkerArray      platform discs, actuators, target
``/<ns>/move_status``     std_msgs/String                     JSON: mode, error_m, reason, link
========================  ==================================  ============================

Subscribed: ``/<ns>/target`` (geometry_msgs/PointStamped: the position in the world frame, the
frame id naming the platform to move, ``<ns>/platform_i`` or ``<ns>/tip``) and ``/<ns>/estop``
(std_msgs/Empty). Services (std_srvs/Trigger): ``/<ns>/estop``, ``/<ns>/stop``, ``/<ns>/reset``.

The state messages go out at ``rate_hz`` from a timer; each TOF and IMU reading goes out once,
stamped with its arrival time.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time

import numpy as np
import rclpy
from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import Point, PointStamped, PoseStamped, TransformStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu, JointState, Range
from std_msgs.msg import ColorRGBA, Empty, String
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import Marker, MarkerArray

from softtwin.model import kinematics as kin
from softtwin.model.rotations import matrix_from_quaternion, quaternion_from_matrix
from softtwin.ros2 import convert as cv
from softtwin.ros2.source import Snapshot, Source
from softtwin.viz import scene

__all__ = ["BridgeNode", "TF_QOS", "TF_STATIC_QOS"]

log = logging.getLogger("softtwin.ros2")

#: QoS of tf2's broadcasters (``tf2_ros.TransformBroadcaster`` / ``StaticTransformBroadcaster``).
TF_QOS = QoSProfile(
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
)
TF_STATIC_QOS = QoSProfile(
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
)

#: VL53L0X-class time-of-flight sensor: 25 deg cone, 5 mm .. 2 m.
TOF_FIELD_OF_VIEW_RAD = math.radians(25.0)
TOF_MIN_RANGE_M = 0.005
TOF_MAX_RANGE_M = 2.0


def _stamp(ns: int) -> TimeMsg:
    return TimeMsg(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def _color(r, g, b, a=1.0) -> ColorRGBA:
    return ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a))


class BridgeNode(Node):
    """A :class:`~softtwin.ros2.source.Source` on the ROS graph (see the module docstring).

    Parameters
    ----------
    source : Source
        Started; ``source.robot`` is the description in force.
    namespace : str
        Robot namespace (sanitised: ``[a-z0-9_]`` tokens).
    rate_hz : float [Hz]
        Rate of the state messages (joint states, TF, tip pose, markers).
    world_frame : str, optional
        Frame id of the robot's base frame (default ``<ns>/world``).
    parent_frame : str, optional
        When given, ``/tf_static`` carries ``parent_frame`` -> world at ``base_xyz_m``
        (several robots in one scene).
    base_xyz_m : sequence of 3 floats [m]
    """

    def __init__(
        self,
        source: Source,
        namespace: str,
        rate_hz: float = 30.0,
        world_frame: str | None = None,
        parent_frame: str | None = None,
        base_xyz_m=(0.0, 0.0, 0.0),
    ) -> None:
        ns = cv.sanitize_namespace(namespace)
        super().__init__("softtwin_bridge", namespace=ns)
        if not 1.0 <= rate_hz <= 200.0:
            raise ValueError(f"rate {rate_hz} Hz must be within 1..200 Hz")
        self.source = source
        self.robot = source.robot
        self._geo: tuple | None = None  # (robot, its kinematics.Geometry) of the last markers
        self.names = cv.FrameNames(ns, world_frame or "")
        self.rate_hz = float(rate_hz)
        self._joint_names = cv.joint_names(self.robot)
        self._robot_key = self.robot.to_dict()
        sens = self.robot.table("sensors")
        self._imu_cov = cv.imu_orientation_covariance(
            math.radians(math.hypot(sens["imu_sigma_deg"], sens["imu_bias_deg"]))
        )
        self._tof_sigma_rel = float(sens["tof_sigma_rel"])
        self.published = 0
        t = self.names.topic
        self.pub_joints = self.create_publisher(JointState, t("joint_states"), 10)
        self.pub_tf = self.create_publisher(TFMessage, "/tf", TF_QOS)
        self.pub_tip = self.create_publisher(PoseStamped, t("tip_pose"), 10)
        self.pub_markers = self.create_publisher(MarkerArray, t("markers"), 10)
        self.pub_status = self.create_publisher(String, t("move_status"), 10)
        self._make_sensor_publishers()
        if parent_frame:
            self.pub_tf_static = self.create_publisher(TFMessage, "/tf_static", TF_STATIC_QOS)
            ts = TransformStamped()
            ts.header.stamp = self.get_clock().now().to_msg()
            ts.header.frame_id = parent_frame
            ts.child_frame_id = self.names.world
            x, y, z = (float(v) for v in base_xyz_m)
            ts.transform.translation.x, ts.transform.translation.y, ts.transform.translation.z = x, y, z
            ts.transform.rotation.w = 1.0
            self.pub_tf_static.publish(TFMessage(transforms=[ts]))
        self.create_subscription(PointStamped, t("target"), self._on_target, 10)
        self.create_subscription(Empty, t("estop"), self._on_estop_topic, 10)
        self.create_service(Trigger, t("estop"), self._srv(self.source.estop, "estop"))
        self.create_service(Trigger, t("stop"), self._srv(self.source.stop_move, "stop"))
        self.create_service(Trigger, t("reset"), self._srv(self.source.reset, "reset"))
        self.timer = self.create_timer(1.0 / self.rate_hz, self._tick)
        self.get_logger().info(
            f"robot {self.robot.name!r} ({self.robot.n_modules} modules) on /{ns}: "
            f"state at {self.rate_hz:g} Hz, frames under {self.names.world}"
        )

    def _make_sensor_publishers(self) -> None:
        t = self.names.topic
        M = self.robot.n_modules
        self.pub_tof = [self.create_publisher(Range, t(f"tof_{i + 1}"), 10) for i in range(M)]
        self.pub_imu = [self.create_publisher(Imu, t(f"imu_{i + 1}"), 10) for i in range(M)]

    # --- commands ------------------------------------------------------------------------------
    def _srv(self, fn, what: str):
        def handler(request, response):
            try:
                ok, message = fn()
            except Exception as exc:  # a failing command must not kill the node
                ok, message = False, f"{what} failed: {exc}"
            response.success = bool(ok)
            response.message = str(message)
            (self.get_logger().warning if not ok else self.get_logger().info)(f"{what}: {message}")
            return response

        return handler

    def _on_estop_topic(self, _msg: Empty) -> None:
        ok, message = self.source.estop()
        (self.get_logger().warning if not ok else self.get_logger().info)(f"estop (topic): {message}")

    def _on_target(self, msg: PointStamped) -> None:
        try:
            platform = cv.parse_target_frame(msg.header.frame_id, self.names, self.robot.n_modules)
        except ValueError as exc:
            self.get_logger().warning(str(exc))
            return
        target = np.array([msg.point.x, msg.point.y, msg.point.z], float)
        ok, message = self.source.move(target, platform)
        (self.get_logger().info if ok else self.get_logger().warning)(f"target: {message}")

    # --- publishing ----------------------------------------------------------------------------
    def _tick(self) -> None:
        src_robot = self.source.robot
        if src_robot is not self.robot and src_robot is not None:
            self._on_robot_change(src_robot)
        snap = self.source.snapshot()
        now = self.get_clock().now()
        now_ns = now.nanoseconds
        mono = time.monotonic()
        for ev in self.source.drain_events():
            self._publish_event(ev, now_ns - int((mono - ev.host_t_s) * 1e9), snap)
        stamp = now.to_msg()
        self.publish_snapshot(snap, stamp)

    def _on_robot_change(self, robot) -> None:
        """The server sent another description (``set_geometry``): new joints, new sensors."""
        self.robot = robot
        self._joint_names = cv.joint_names(robot)
        if len(self.pub_tof) != robot.n_modules:
            for p in self.pub_tof + self.pub_imu:
                self.destroy_publisher(p)
            self._make_sensor_publishers()
        self.get_logger().info(f"robot description changed: {robot.n_modules} modules")

    def publish_snapshot(self, snap: Snapshot, stamp: TimeMsg) -> None:
        """Joint states, TF, tip pose, markers and the move status of one snapshot.

        Parameters
        ----------
        snap : Snapshot
            the robot now.
        stamp : builtin_interfaces.msg.Time
            the messages' header stamp.
        """
        pose = snap.pose
        status = {
            "mode": snap.mode,
            "link": snap.link,
            "valid": snap.valid,
            "error_m": None if not math.isfinite(snap.error_m) else round(snap.error_m, 6),
            "reason": snap.reason,
            "valves": snap.valves,
            "faults": snap.faults,
        }
        if snap.target is not None:
            status["target"] = {"platform": snap.target[0], "position_m": [round(float(v), 6) for v in snap.target[1]]}
        self.pub_status.publish(String(data=json.dumps(status, separators=(",", ":"))))
        if pose is None:
            return
        js = JointState()
        js.header.stamp = stamp
        js.name = list(self._joint_names)
        lengths = np.asarray(pose.lengths, float)
        js.position = [float(v) for v in lengths] if lengths.size == len(js.name) else []
        if js.position:
            self.pub_joints.publish(js)
        tfs = []
        for child, xyz, q in cv.frame_transforms(pose, self.names):
            ts = TransformStamped()
            ts.header.stamp = stamp
            ts.header.frame_id = self.names.world
            ts.child_frame_id = child
            tr, rot = ts.transform.translation, ts.transform.rotation
            tr.x, tr.y, tr.z = (float(v) for v in xyz)
            rot.x, rot.y, rot.z, rot.w = (float(v) for v in q)
            tfs.append(ts)
        self.pub_tf.publish(TFMessage(transforms=tfs))
        tip = np.asarray(pose.p_tip, float)
        if np.all(np.isfinite(tip)):
            ps = PoseStamped()
            ps.header.stamp = stamp
            ps.header.frame_id = self.names.world
            ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(v) for v in tip)
            q = quaternion_from_matrix(np.asarray(pose.R_upper, float)[-1])
            o = ps.pose.orientation
            o.x, o.y, o.z, o.w = (float(v) for v in q)
            self.pub_tip.publish(ps)
        self.pub_markers.publish(self.markers(snap, stamp))
        self.published += 1

    def markers(self, snap: Snapshot, stamp: TimeMsg) -> MarkerArray:
        """Platform discs (cylinders), actuators (one line list), the target (a sphere).

        What is drawn, its sizes and colours: :mod:`softtwin.viz.scene` (the Foxglove scene's).

        Parameters
        ----------
        snap : Snapshot
            the robot now.
        stamp : builtin_interfaces.msg.Time
            the markers' header stamp.
        """
        out = MarkerArray()
        if self._geo is None or self._geo[0] is not self.robot:
            self._geo = (self.robot, kin.Geometry.of(self.robot))
        g = scene.scene_geometry(self._geo[1], snap.pose) if snap.pose is not None else None
        world = self.names.world
        ns = self.names.ns
        if g is None:
            return out

        def marker(mtype, mid, sub):
            m = Marker()
            m.header.stamp = stamp
            m.header.frame_id = world
            m.ns = f"{ns}/{sub}"
            m.id = mid
            m.type = mtype
            m.action = Marker.ADD
            m.pose.orientation.w = 1.0
            return m

        for k in range(g.n_discs):
            m = marker(Marker.CYLINDER, k, "platforms")
            m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in g.positions_m[k])
            m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = (
                float(v) for v in g.quaternions[k]
            )
            m.scale.x = m.scale.y = float(g.diameters_m[k])
            m.scale.z = scene.DISC_THICKNESS_M
            m.color = _color(*scene.disc_color(k))
            out.markers.append(m)
        lines = marker(Marker.LINE_LIST, 0, "actuators")
        lines.scale.x = scene.ACTUATOR_THICKNESS_M
        for (a, b), rgba in zip(g.segments_m, scene.actuator_colors(snap.valves or "", g.segments_m.shape[0])):
            lines.points.append(Point(x=float(a[0]), y=float(a[1]), z=float(a[2])))
            lines.points.append(Point(x=float(b[0]), y=float(b[1]), z=float(b[2])))
            c = _color(*rgba)
            lines.colors.extend([c, c])
        lines.color = _color(*scene.ACTUATOR_COLORS["-"])
        out.markers.append(lines)
        tgt = marker(Marker.SPHERE, 0, "target")
        if snap.target is not None:
            xyz = np.asarray(snap.target[1], float)
            tgt.pose.position.x, tgt.pose.position.y, tgt.pose.position.z = (float(v) for v in xyz)
            tgt.scale.x = tgt.scale.y = tgt.scale.z = scene.TARGET_DIAMETER_M
            tgt.color = _color(*scene.TARGET_COLOR)
        else:
            tgt.action = Marker.DELETE
        out.markers.append(tgt)
        return out

    def _publish_event(self, ev, stamp_ns: int, snap: Snapshot) -> None:
        i = ev.module - 1
        if not 0 <= i < self.robot.n_modules:
            return
        stamp = _stamp(max(stamp_ns, 0))
        if ev.kind == "tof":
            r = Range()
            r.header.stamp = stamp
            r.header.frame_id = self.names.tof(ev.module)
            r.radiation_type = Range.INFRARED
            r.field_of_view = TOF_FIELD_OF_VIEW_RAD
            r.min_range = TOF_MIN_RANGE_M
            r.max_range = TOF_MAX_RANGE_M
            # REP-117: NaN = an erroneous reading (the sensor's status was not OK)
            r.range = float(ev.distance_m) if ev.ok and math.isfinite(ev.distance_m) else math.nan
            if hasattr(r, "variance") and math.isfinite(r.range):
                r.variance = float((self._tof_sigma_rel * r.range) ** 2)
            self.pub_tof[i].publish(r)
        elif ev.kind == "imu":
            if not (ev.ok and math.isfinite(ev.roll_rad) and math.isfinite(ev.pitch_rad)):
                return
            q = cv.imu_orientation(ev.roll_rad, ev.pitch_rad)
            if self.robot.modules[i].imu_frame == "parent":
                if snap.pose is None:
                    return
                # relative to B_i -> relative to the world
                R = np.asarray(snap.pose.R_lower, float)[i] @ matrix_from_quaternion(q)
                q = quaternion_from_matrix(R)
            m = Imu()
            m.header.stamp = stamp
            m.header.frame_id = self.names.imu(ev.module)
            m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w = (float(v) for v in q)
            m.orientation_covariance = [float(v) for v in self._imu_cov]
            m.angular_velocity_covariance = [float(v) for v in cv.UNKNOWN_COVARIANCE]
            m.linear_acceleration_covariance = [float(v) for v in cv.UNKNOWN_COVARIANCE]
            self.pub_imu[i].publish(m)


def spin(node: BridgeNode, stop_event: threading.Event | None = None) -> None:
    """Spin until Ctrl-C / SIGTERM (rclpy's signal handlers) or ``stop_event``.

    Parameters
    ----------
    node : BridgeNode
        the node to spin.
    stop_event : threading.Event, optional
        set to stop spinning (checked every 0.1 s).
    """
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        while rclpy.ok() and (stop_event is None or not stop_event.is_set()):
            ex.spin_once(timeout_sec=0.1)
    finally:
        ex.remove_node(node)
