"""The live Foxglove stream: a real WebSocket client subscribes and receives what is published."""

from __future__ import annotations

import json
import struct
import time

import numpy as np
import pytest

pytest.importorskip("foxglove", exc_type=ImportError, reason="foxglove-sdk is not installed (pip install foxglove-sdk)")

from websockets.sync.client import connect  # noqa: E402

from softtwin.estimation.observers import Estimate  # noqa: E402
from softtwin.foxglove_live import TOPICS, FoxgloveLive  # noqa: E402
from softtwin.model import kinematics as kin  # noqa: E402
from softtwin.model.robot import default_robot_path, load_robot  # noqa: E402

#: what foxglove-sdk 0.30 speaks (it refuses the older "foxglove.websocket.v1" with HTTP 400)
SUBPROTOCOL = "foxglove.sdk.v1"


@pytest.fixture(scope="module")
def robot():
    return load_robot(default_robot_path())


@pytest.fixture
def live(robot):
    lv = FoxgloveLive(robot, max_rate_hz=0)
    lv.start(0)
    yield lv
    lv.stop()


def estimate(robot) -> Estimate:
    geo = kin.Geometry.of(robot)
    pose = kin.fk_lengths(geo, np.array([0.058, 0.049, 0.047, 0.050, 0.056, 0.048]))
    M = robot.n_modules
    return Estimate(1.5, pose, np.full(M, 0.05), np.full(M, 0.01), np.full(M, -0.02), True)


def recv_json_until(ws, op: str, timeout_s: float = 5.0) -> list[dict]:
    deadline = time.monotonic() + timeout_s
    out = []
    while time.monotonic() < deadline:
        raw = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        if isinstance(raw, str):
            msg = json.loads(raw)
            out.append(msg)
            if msg.get("op") == op:
                return out
    raise AssertionError(f"no {op!r} within {timeout_s} s: got {[m.get('op') for m in out]}")


def test_the_server_listens_on_a_free_port_when_asked_for_port_0(live):
    assert live.port > 0
    assert live.url == f"ws://127.0.0.1:{live.port}"


def test_a_client_gets_every_channel_advertised_and_a_subscribed_message(live, robot):
    with connect(live.url, subprotocols=[SUBPROTOCOL], open_timeout=5) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        msgs = recv_json_until(ws, "advertise")
        assert msgs[0]["op"] == "serverInfo"
        channels = {c["topic"]: c for c in msgs[-1]["channels"]}
        assert set(TOPICS) <= set(channels)
        assert channels["/scene"]["schemaName"] == "foxglove.SceneUpdate"
        assert channels["/tf"]["schemaName"] == "foxglove.FrameTransforms"
        assert channels["/sensors"]["encoding"] == "json"
        ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [
                        {"id": 7, "channelId": channels["/sensors"]["id"]},
                        {"id": 8, "channelId": channels["/scene"]["id"]},
                    ],
                }
            )
        )
        got = {}
        deadline = time.monotonic() + 5
        while len(got) < 2 and time.monotonic() < deadline:
            live.publish(estimate(robot), tof_m=[0.051, None], mode="idle", force=True)
            try:
                raw = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(raw, bytes) and raw[0] == 0x01:  # MessageData: op, subscription, log time, payload
                sub_id, log_ns = struct.unpack_from("<IQ", raw, 1)
                got[sub_id] = raw[13:]
        assert set(got) == {7, 8}
        sensors = json.loads(got[7])
        assert sensors["tof_mm"] == [51.0, None]
        assert sensors["height_mm"] == [50.0, 50.0]
        assert sensors["roll_deg"][0] == pytest.approx(np.degrees(0.01), abs=1e-3)
        assert len(sensors["lengths_mm"]) == 6 and sensors["valid"] is True
        assert len(got[8]) > 100  # a protobuf SceneUpdate with the robot's primitives


def test_publishing_is_throttled_to_the_rate_limit(robot):
    lv = FoxgloveLive(robot, max_rate_hz=10)
    lv.start(0)
    try:
        est = estimate(robot)
        sent = sum(lv.publish(est) for _ in range(50))  # within a few ms
        assert sent == 1
    finally:
        lv.stop()


def test_publishing_before_start_or_after_stop_does_nothing(robot):
    lv = FoxgloveLive(robot)
    assert lv.publish(estimate(robot)) is False
    lv.start(0)
    lv.stop()
    lv.stop()
    assert lv.publish(estimate(robot)) is False


def _panels(node):
    return [node] if isinstance(node, str) else _panels(node["first"]) + _panels(node["second"])


def test_the_foxglove_layout_shows_every_panel_and_only_published_topics():
    import re
    from pathlib import Path

    from softtwin.foxglove_live import SENSORS_SCHEMA

    layout = json.loads((Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    assert sorted(_panels(layout["layout"])) == sorted(panels)
    view = panels["3D!robot"]
    assert view["followTf"] == "world" and set(view["topics"]) <= set(TOPICS)
    for cfg in panels.values():
        for path in cfg.get("paths", []):
            topic, field = path["value"].split(".", 1)
            assert topic in TOPICS, path
            if topic == "/sensors":
                assert re.sub(r"\[\d+\]$", "", field) in SENSORS_SCHEMA["properties"], path
    assert panels["RawMessages!sensors"]["topicPath"] in TOPICS
