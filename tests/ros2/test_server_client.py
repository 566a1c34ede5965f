"""`softtwin ros2 --server URL`: the bridge as a client of `softtwin serve` (both subprocesses).

The bridge watches as a viewer (state at the server's 30 Hz, republished at the bridge's 30 Hz)
and sends targets as the operator, with heartbeats: the server's closed loop moves its twin.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

pytest.importorskip(
    "rclpy",
    exc_type=ImportError,
    reason="rclpy is not importable: the ros2 extra is not installed "
    "(pip install -e '.[ros2]' && python -m softtwin.ros2.msgbuild)",
)

from ros_helpers import MIN_RATE_HZ, Bridge, Listener, Server, ros_context  # noqa: E402,F401 (fixture)


@pytest.fixture(scope="module")
def server():
    s = Server(token="ros2-test-token")
    yield s
    s.stop()


@pytest.fixture(scope="module")
def client_bridge(ros_context, server):
    ns = f"s{os.getpid()}"
    b = Bridge("--server", server.url, "--namespace", ns, "--log-level", "WARNING")
    b.ns = ns
    yield b
    b.stop()


@pytest.fixture(scope="module")
def listener(ros_context, client_bridge):
    lis = Listener(ros_context, client_bridge.ns).wait_first(client_bridge)
    yield lis
    lis.close()


def test_a_server_client_bridge_publishes_the_servers_robot_at_20_hz_or_more(listener, client_bridge):
    rates = listener.measure_rates(2.0)
    print(f"measured rates via the server [Hz]: {rates}")
    assert all(r >= MIN_RATE_HZ for r in rates.values()), (rates, client_bridge.output)
    assert len(listener.got["joints"][-1][1].name) == 6


def test_a_target_through_the_server_moves_its_twin(listener, client_bridge):
    from geometry_msgs.msg import PointStamped

    ns = client_bridge.ns
    target = listener.tip() + np.array([0.0, 0.0, 0.008])
    pub = listener.node.create_publisher(PointStamped, f"/{ns}/target", 10)
    listener.spin_until(lambda: pub.get_subscription_count() > 0, 10.0)
    msg = PointStamped()
    msg.header.frame_id = f"{ns}/tip"
    msg.point.x, msg.point.y, msg.point.z = (float(v) for v in target)
    pub.publish(msg)
    d0 = float(np.linalg.norm(listener.tip() - target))
    moved = listener.spin_until(lambda: np.linalg.norm(listener.tip() - target) < 0.5 * d0, 20.0)
    status = json.loads(listener.got["status"][-1][1].data)
    assert moved, (d0, listener.tip(), status, client_bridge.output)


def test_an_estop_through_the_server_latches_its_estop(listener, client_bridge):
    from std_srvs.srv import Trigger

    cli = listener.node.create_client(Trigger, f"/{client_bridge.ns}/estop")
    assert cli.wait_for_service(timeout_sec=10.0)
    fut = cli.call_async(Trigger.Request())
    listener.spin_until(fut.done, 10.0)
    assert fut.done() and fut.result().success, client_bridge.output
    assert listener.spin_until(lambda: json.loads(listener.got["status"][-1][1].data)["mode"] == "estop", 5.0)
