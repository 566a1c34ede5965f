"""`softtwin ros2 --sim` in a subprocess, a test node here: the robot as ROS sees it.

Measured rates are over 2 s of messages after the first one arrived; the bridge publishes its
state at 30 Hz, and the test asks for at least 20 Hz (two shared cores run the twin, the bridge
and this node).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip(
    "rclpy",
    exc_type=ImportError,
    reason="rclpy is not importable: the ros2 extra is not installed "
    "(pip install -e '.[ros2]' && python -m softtwin.ros2.msgbuild)",
)

from ros_helpers import MIN_RATE_HZ, Listener, bridge, ros_context  # noqa: E402,F401 (fixtures)


@pytest.fixture(scope="module")
def listener(ros_context, bridge):
    lis = Listener(ros_context, bridge.ns).wait_first(bridge)
    yield lis
    lis.close()


def test_joint_states_tf_and_tip_pose_arrive_at_20_hz_or_more(listener, bridge):
    rates = listener.measure_rates(2.0)
    print(f"measured rates [Hz]: {rates}")
    assert all(r >= MIN_RATE_HZ for r in rates.values()), (rates, bridge.output)


def test_joint_states_name_every_actuator_with_lengths_in_metres(listener):
    msg = listener.got["joints"][-1][1]
    assert list(msg.name) == ["m1_a0", "m1_a1", "m1_a2", "m2_a0", "m2_a1", "m2_a2"]
    lengths = np.array(msg.position)
    assert np.all((lengths > 0.030) & (lengths < 0.070)), lengths  # PETER: 46..60 mm, rest 45 mm


def test_tf_has_every_platform_the_tip_and_the_tofs_under_the_world_frame(listener, bridge):
    ns = bridge.ns
    frames = {}
    for _, m in listener.got["tf"][-5:]:
        for ts in m.transforms:
            if ts.header.frame_id == f"{ns}/world":
                frames[ts.child_frame_id] = ts
    assert {f"{ns}/platform_1", f"{ns}/platform_2", f"{ns}/tip", f"{ns}/tof_1", f"{ns}/tof_2"} <= set(frames)
    z1 = frames[f"{ns}/platform_1"].transform.translation.z
    z2 = frames[f"{ns}/platform_2"].transform.translation.z
    assert 0.03 < z1 < z2 < 0.15  # Z up, metres
    q = frames[f"{ns}/tof_1"].transform.rotation  # x axis of the TOF frame along the base z axis
    x_axis_z = 2 * (q.x * q.z - q.y * q.w)
    assert x_axis_z == pytest.approx(1.0, abs=0.05)


def test_the_parent_frame_places_the_robot_base_on_tf_static(listener, bridge):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from tf2_msgs.msg import TFMessage

    got = []
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    sub = listener.node.create_subscription(TFMessage, "/tf_static", got.append, qos)
    try:
        assert listener.spin_until(lambda: got, 5.0)  # latched: a late subscriber gets it
        (ts,) = got[-1].transforms
        assert (ts.header.frame_id, ts.child_frame_id) == (f"{bridge.ns}_map", f"{bridge.ns}/world")
        assert ts.transform.translation.x == pytest.approx(0.5)
    finally:
        listener.node.destroy_subscription(sub)


def test_tip_pose_matches_the_tip_frame(listener, bridge):
    _, pose = listener.got["tip"][-1]
    assert pose.header.frame_id == f"{bridge.ns}/world"
    assert 0.08 < pose.pose.position.z < 0.15


def test_tof_ranges_and_imus_carry_their_frames_and_covariances(listener, bridge):
    listener.spin_until(lambda: listener.got["tof"] and listener.got["imu"], 5.0)
    _, r = listener.got["tof"][-1]
    assert r.header.frame_id == f"{bridge.ns}/tof_1"
    assert 0.03 < r.range < 0.08 and r.min_range < r.range < r.max_range
    _, imu = listener.got["imu"][-1]
    assert imu.header.frame_id == f"{bridge.ns}/platform_2"
    assert imu.angular_velocity_covariance[0] == -1.0  # not measured (REP-145)
    assert imu.linear_acceleration_covariance[0] == -1.0
    assert imu.orientation_covariance[0] > 0
    q = np.array([imu.orientation.x, imu.orientation.y, imu.orientation.z, imu.orientation.w])
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-6)


def test_markers_draw_the_platforms_and_the_actuators(listener, bridge):
    _, ma = listener.got["markers"][-1]
    by_ns = {}
    for m in ma.markers:
        by_ns.setdefault(m.ns, []).append(m)
    assert len(by_ns[f"{bridge.ns}/platforms"]) == 4  # both ends of 2 modules (softtwin.viz.scene)
    (lines,) = by_ns[f"{bridge.ns}/actuators"]
    assert len(lines.points) == 2 * 6


def test_a_target_from_ros_moves_the_tip_towards_it(listener, ros_context, bridge):
    from geometry_msgs.msg import PointStamped

    ns = bridge.ns
    _, tip0 = listener.got["tip"][-1]
    p0 = np.array([tip0.pose.position.x, tip0.pose.position.y, tip0.pose.position.z])
    target = p0 + np.array([0.0, 0.0, 0.008])  # 8 mm up: inflate everything (reachable)
    pub = listener.node.create_publisher(PointStamped, f"/{ns}/target", 10)
    listener.spin_until(lambda: pub.get_subscription_count() > 0, 10.0)
    msg = PointStamped()
    msg.header.frame_id = f"{ns}/tip"
    msg.point.x, msg.point.y, msg.point.z = (float(v) for v in target)
    pub.publish(msg)

    def dist():
        _, t = listener.got["tip"][-1]
        return float(np.linalg.norm(np.array([t.pose.position.x, t.pose.position.y, t.pose.position.z]) - target))

    d0 = dist()
    moved = listener.spin_until(lambda: dist() < 0.5 * d0, 20.0)
    status = json.loads(listener.got["status"][-1][1].data)
    assert moved, (d0, dist(), status, bridge.output)
    assert status["target"]["platform"] is None


def test_the_estop_service_answers_and_latches_the_estop(listener, ros_context, bridge):
    from std_srvs.srv import Trigger

    cli = listener.node.create_client(Trigger, f"/{bridge.ns}/estop")
    assert cli.wait_for_service(timeout_sec=10.0)
    fut = cli.call_async(Trigger.Request())
    listener.spin_until(fut.done, 10.0)
    assert fut.done(), bridge.output
    res = fut.result()
    assert res.success, res.message
    assert listener.spin_until(lambda: json.loads(listener.got["status"][-1][1].data)["mode"] == "estop", 5.0)


def test_the_reset_service_clears_the_estop(listener, bridge):
    from std_srvs.srv import Trigger

    cli = listener.node.create_client(Trigger, f"/{bridge.ns}/reset")
    assert cli.wait_for_service(timeout_sec=10.0)
    fut = cli.call_async(Trigger.Request())
    listener.spin_until(fut.done, 10.0)
    assert fut.done() and fut.result().success, (fut.result(), bridge.output)
    assert listener.spin_until(lambda: json.loads(listener.got["status"][-1][1].data)["mode"] != "estop", 5.0)


def test_the_bridge_stops_cleanly_on_sigint(bridge):
    assert bridge.stop() == 0, bridge.output
    assert "valves closed" in bridge.output
