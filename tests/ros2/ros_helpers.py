"""Helpers and fixtures of the ROS 2 tests: an isolated ROS domain on loopback, a listening
test node, the bridge and the server in subprocesses.

The ROS tests skip only when rclpy itself is missing (the ``ros2`` extra is not installed:
``pytest.importorskip`` in each module); with rclpy but without ``tf2_msgs`` they fail, saying
how to build it. The conversion tests (test_convert.py) need no ROS at all.

There is no conftest.py here on purpose: tests elsewhere import names from ``conftest``, and a
second module of that name would shadow theirs. The test modules import these fixtures.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

#: a domain of our own (0..101 are safe on Linux), loopback only: parallel runs do not meet
DOMAIN_ID = str(1 + os.getpid() % 100)
ROS_ENV = {"ROS_DOMAIN_ID": DOMAIN_ID, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}

#: what the tests ask of every state topic (the bridge publishes at 30 Hz)
MIN_RATE_HZ = 20.0


class Listener:
    """A test node that keeps every message of the bridge's topics."""

    def __init__(self, ctx, ns: str) -> None:
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Imu, JointState, Range
        from std_msgs.msg import String
        from tf2_msgs.msg import TFMessage
        from visualization_msgs.msg import MarkerArray

        self.ns = ns
        self.node = rclpy.create_node(f"listener_{ns}", context=ctx)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        self.got: dict[str, list] = {k: [] for k in ("joints", "tf", "tip", "tof", "imu", "markers", "status")}
        tf_qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
        sub = self.node.create_subscription
        sub(JointState, f"/{ns}/joint_states", self._keep("joints"), 50)
        sub(TFMessage, "/tf", self._keep("tf"), tf_qos)
        sub(PoseStamped, f"/{ns}/tip_pose", self._keep("tip"), 50)
        sub(Range, f"/{ns}/tof_1", self._keep("tof"), 50)
        sub(Imu, f"/{ns}/imu_2", self._keep("imu"), 50)
        sub(MarkerArray, f"/{ns}/markers", self._keep("markers"), 10)
        sub(String, f"/{ns}/move_status", self._keep("status"), 10)

    def _keep(self, key):
        def cb(msg):
            self.got[key].append((time.monotonic(), msg))

        return cb

    def spin_until(self, cond, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.ex.spin_once(timeout_sec=0.05)
            if cond():
                return True
        return cond()

    def rate_hz(self, key: str, since: float) -> float:
        t = [s for s, _ in self.got[key] if s >= since]
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 else 0.0

    def measure_rates(self, duration_s: float = 2.0, keys=("joints", "tf", "tip")) -> dict[str, float]:
        """Spin for ``duration_s`` and return the rate [Hz] of each topic over that time."""
        t0 = time.monotonic()
        self.spin_until(lambda: False, duration_s)
        return {k: self.rate_hz(k, t0) for k in keys}

    def close(self) -> None:
        self.ex.remove_node(self.node)
        self.node.destroy_node()

    def wait_first(self, bridge, timeout_s: float = 40.0) -> Listener:
        """Spin until joint states, TF and the tip pose have arrived (fail with the bridge's output)."""
        ok = self.spin_until(lambda: all(self.got[k] for k in ("joints", "tf", "tip")), timeout_s)
        if not ok:
            self.close()
            pytest.fail(f"no joint states / TF / tip pose from the bridge within {timeout_s:g} s:\n{bridge.output}")
        return self

    def tip(self):
        """The newest tip position [m]."""
        import numpy as np

        p = self.got["tip"][-1][1].pose.position
        return np.array([p.x, p.y, p.z])


class Bridge:
    """``softtwin ros2 ...`` in a subprocess; its output collected for failure messages."""

    module = "softtwin.ros2_cli"

    def __init__(self, *argv: str) -> None:
        env = dict(os.environ, **ROS_ENV)
        env.pop("ROS_STATIC_PEERS", None)
        env["PYTHONUNBUFFERED"] = "1"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", self.module, *argv],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    @property
    def output(self) -> str:
        return "\n".join(self.lines[-40:])

    def wait_line(self, text: str, timeout_s: float) -> str | None:
        """The first output line containing ``text`` (None if none within ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if text in line:
                    return line
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        return None

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(2)
        return self.proc.returncode


class Server(Bridge):
    """``softtwin serve --sim`` in a subprocess, on a free port, with a known token."""

    module = "softtwin.serve"

    def __init__(self, token: str) -> None:
        super().__init__("--sim", "--port", "0", "--no-record", "--token", token)
        line = self.wait_line("listening on", 30.0)
        if line is None:
            self.stop()
            pytest.fail(f"softtwin serve did not start:\n{self.output}")
        self.url = line.split("listening on", 1)[1].strip()


@pytest.fixture(scope="module")
def ros_context():
    """rclpy initialised for a test module (in this process), in its own context."""
    try:
        import tf2_msgs.msg  # noqa: F401
    except ImportError:
        pytest.fail(
            "tf2_msgs is not installed: run `python -m softtwin.ros2.msgbuild` "
            "(make setup does it after installing the ros2 extra)"
        )
    import rclpy

    os.environ.update(ROS_ENV)  # before rclpy.init: read by the middleware then
    os.environ.pop("ROS_STATIC_PEERS", None)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.fixture(scope="module")
def bridge(ros_context):
    """The bridge on the twin, namespace ``t<pid>`` (so no other run's robot is seen)."""
    ns = f"t{os.getpid()}"
    b = Bridge(
        "--sim",
        "--namespace",
        ns,
        "--rate-hz",
        "30",
        "--log-level",
        "WARNING",
        "--parent-frame",
        f"{ns}_map",
        "--base-xyz-m",
        "0.5",
        "0",
        "0",
    )
    b.ns = ns
    yield b
    b.stop()
