"""Sessions on a real server (the twin behind a pty): roles, lease, geometry, targets, limits."""

from __future__ import annotations

import json
import socket
import time

import pytest
from server_helpers import reachable_tip_mm
from websockets.exceptions import ConnectionClosed

MOTION_VERBS = {"INF", "VNT"}


def errors(c, ref=None):
    return [m for m in c.received if m["type"] == "error" and (ref is None or m.get("ref") == ref)]


def test_a_client_gets_welcome_robot_lease_state_and_states_that_follow_the_schema(server, clients, schema_validator):
    c = clients(server, "operator")
    w = c.welcome
    assert w["type"] == "welcome" and w["role"] == "operator" and w["protocol"] == 1
    assert set(w["observers"]) >= {"cc", "rigid"} and w["heartbeat_timeout_ms"] == 500
    robot = c.recv_until(lambda m: m["type"] == "robot")
    assert robot["revision"] == 0 and len(robot["robot"]["modules"]) == 2
    lease = c.recv_until(lambda m: m["type"] == "lease_state")
    assert lease == {"type": "lease_state", "holder": w["session"], "you": True, "_t": lease["_t"]}
    first = c.state(lambda s: s["valid"], timeout=5)
    t0 = first["_t"]
    states = [c.state() for _ in range(30)]
    rate = 30 / (states[-1]["_t"] - t0)
    assert 20 <= rate <= 40, rate  # 30 Hz nominal, >= 20 Hz by contract
    for m in [w, robot, lease, first, *states]:
        m = {k: v for k, v in m.items() if k != "_t"}
        assert schema_validator.is_valid(m), (m["type"], list(schema_validator.iter_errors(m))[:1])
    s = states[-1]
    assert s["link"] == "ready" and s["mode"] == "idle" and s["lease"] == {"holder": w["session"], "you": True}
    assert len(s["platforms"]) == 2 and len(s["lengths_mm"]) == 6 and len(s["valves"]) == 6
    assert 85 < s["tip_mm"][2] < 125
    assert [m["seq"] for m in states] == sorted(m["seq"] for m in states)


def test_viewer_cannot_move_the_robot(server, clients):
    op = clients(server, "operator")
    viewer = clients(server, "viewer", name="watcher")
    assert viewer.welcome["role"] == "viewer"
    target = reachable_tip_mm(server.service.robot, [50] * 6)
    for msg in (
        {"type": "move", "position_mm": target},
        {"type": "set_target", "position_mm": target},
        {"type": "reset"},
        {"type": "set_geometry", "robot": server.service.robot.to_dict()},
    ):
        viewer.send(msg)
        e = viewer.recv_until(lambda m: m["type"] == "error")
        assert e["code"] == "lease_held" and e["ref"] == msg["type"], e
    s = viewer.state()
    assert s["mode"] == "idle" and s["target"] is None and s["lease"]["you"] is False
    assert not MOTION_VERBS & set(server.twin.host_verbs())
    op.close()
    time.sleep(0.1)
    viewer.send({"type": "move", "position_mm": target})  # nobody holds the lease now
    assert viewer.recv_until(lambda m: m["type"] == "error")["code"] == "forbidden"


def test_an_operator_hello_while_the_lease_is_held_gives_a_viewer(server, clients):
    a = clients(server, "operator", name="a")
    b = clients(server, "operator", name="b")
    assert a.welcome["role"] == "operator" and b.welcome["role"] == "viewer"
    ls = b.recv_until(lambda m: m["type"] == "lease_state")
    assert ls["holder"] == a.welcome["session"] and ls["you"] is False


def test_lease_take_over_needs_a_release_or_the_holders_silence(make_server, clients):
    srv = make_server(lease_timeout_s=0.6)
    a = clients(srv, "operator", name="a")
    b = clients(srv, "viewer", name="b")
    a.send({"type": "heartbeat"})
    b.send({"type": "lease", "action": "acquire"})
    e = b.recv_until(lambda m: m["type"] == "error")
    assert e["code"] == "lease_held" and a.welcome["session"] in e["message"]
    # the holder's silence
    time.sleep(0.7)
    b.send({"type": "lease", "action": "acquire"})
    ls = b.recv_until(lambda m: m["type"] == "lease_state" and m["you"])
    assert ls["holder"] == b.welcome["session"]
    assert a.recv_until(lambda m: m["type"] == "lease_state" and m["holder"] == b.welcome["session"])["you"] is False
    a.send({"type": "stop"})
    assert a.recv_until(lambda m: m["type"] == "error")["code"] == "lease_held"
    # a release
    b.send({"type": "lease", "action": "release"})
    assert a.recv_until(lambda m: m["type"] == "lease_state")["holder"] is None
    a.send({"type": "lease", "action": "acquire"})
    assert a.recv_until(lambda m: m["type"] == "lease_state" and m["you"])["holder"] == a.welcome["session"]


def test_a_geometry_edit_is_validated_accepted_and_broadcast(server, clients):
    op = clients(server, "operator")
    viewer = clients(server, "viewer")
    op.recv_until(lambda m: m["type"] == "robot")
    viewer.recv_until(lambda m: m["type"] == "robot")
    robot = server.service.robot.to_dict()
    robot["modules"][1]["radius_mm"] = 32.0
    robot["tool_offset_mm"] = 10.0
    op.send({"type": "set_geometry", "robot": robot})
    for c in (op, viewer):
        r = c.recv_until(lambda m: m["type"] == "robot")
        assert r["revision"] == 1 and r["robot"]["modules"][1]["radius_mm"] == 32.0
        ev = c.recv_until(lambda m: m["type"] == "event")
        assert ev["kind"] == "geometry"
    s = op.state(lambda s: s["valid"])
    assert s["tip_mm"][2] > 100  # the tool offset moved the tip
    assert server.service.observer.robot.tool_offset == pytest.approx(0.010)


@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda r: r["modules"][0].update(length_max_mm=40.0), "modules[0].length_max_mm"),
        (lambda r: r["modules"][1].update(radius_mm=-3.0), "modules[1].radius_mm"),
        (lambda r: r["modules"][0].update(colour="red"), "modules[0].colour"),
        (lambda r: r["modules"].append(dict(r["modules"][0])), "modules"),
    ],
)
def test_a_geometry_edit_is_refused_naming_the_key(server, clients, edit, key):
    op = clients(server, "operator")
    robot = server.service.robot.to_dict()
    edit(robot)
    op.send({"type": "set_geometry", "robot": robot})
    e = op.recv_until(lambda m: m["type"] == "error")
    assert e["code"] == "invalid_geometry" and e["ref"] == "set_geometry"
    assert key in e["message"], e["message"]
    assert server.service.revision == 0
    op.send({"type": "ping", "id": 1})
    assert op.recv_until(lambda m: m["type"] == "pong")["id"] == 1  # still connected


def test_set_target_answers_with_an_ik_preview_and_the_latest_wins(server, clients):
    op = clients(server, "operator")
    op.state(lambda s: s["valid"])
    near = reachable_tip_mm(server.service.robot, [50, 52, 49, 51, 50, 50])
    for x in (-20.0, -10.0, 0.0):
        op.send({"type": "set_target", "position_mm": [x, 0, 60]})
    op.send({"type": "set_target", "position_mm": near})
    s = op.state(lambda s: s["target"] is not None and s["target"]["position_mm"] == pytest.approx(near, abs=1e-3))
    t = s["target"]
    assert t["reachable"] is True and t["platform"] is None and len(t["lengths_mm"]) == 6
    assert all(46 - 1e-6 <= v <= 60 + 1e-6 for v in t["lengths_mm"]) and s["error_mm"] > 0
    op.send({"type": "set_target", "platform": 1, "position_mm": [0, 0, 200]})
    s = op.state(lambda s: s["target"] is not None and s["target"]["platform"] == 1)
    assert s["target"]["reachable"] is False and s["target"]["closest_mm"][2] < 61
    op.send({"type": "set_target", "platform": 3, "position_mm": [0, 0, 50]})
    e = op.recv_until(lambda m: m["type"] == "error")
    assert e["code"] == "invalid_target" and "platform" in e["message"]
    op.send({"type": "set_target", "position_mm": [0, 0, 1e9]})
    e = op.recv_until(lambda m: m["type"] == "error")
    assert e["code"] == "invalid_target" and e["message"].startswith("position_mm[2]")


def test_the_same_target_sent_again_keeps_its_preview(server, clients):
    """A slider's press and release send the same target twice: the preview stays (it was
    cleared until the IK ran again, and a browser test read a state without it); another
    target clears it at once (no stale preview)."""
    import asyncio

    op = clients(server, "operator")
    op.state(lambda s: s["valid"])
    svc = server.service
    near = reachable_tip_mm(svc.robot, [51, 50, 52, 50, 49, 51])
    op.send({"type": "set_target", "position_mm": near})
    op.state(lambda s: s["target"] is not None and s["target"]["position_mm"] == pytest.approx(near, abs=1e-3))

    async def preview_after(position_mm):  # on the server's loop: nothing runs in between
        svc._set_target(None, position_mm, "test")
        return svc.target.preview is not None

    def on_loop(position_mm):
        return asyncio.run_coroutine_threadsafe(preview_after(position_mm), svc.loop).result(5)

    assert on_loop(near)
    assert not on_loop([near[0] + 1.0, near[1], near[2]])


def test_malformed_messages_get_an_error_and_keep_the_connection(server, clients):
    c = clients(server, "viewer")
    cases = [
        ("{not json", "bad_json"),
        ("[1, 2]", "bad_message"),
        ('{"type": "fly"}', "unknown_type"),
        ('{"type": "welcome"}', "unknown_type"),
        ('{"no": "type"}', "bad_message"),
        ('{"type": "stop", "now": true}', "bad_message"),
        ('{"type": "set_target", "position_mm": ["1", "2", "3"]}', "invalid_target"),
        ('{"type": "heartbeat", "t_ms": NaN}', "bad_json"),
        (b"\x00\x01binary", "bad_message"),
        ('{"type": "set_observer", "name": "magic"}', "lease_held"),
    ]
    op = clients(server, "operator")
    op.state(lambda s: s["valid"])
    for text, code in cases:
        c.send(text)
        e = c.recv_until(lambda m: m["type"] == "error")
        assert e["code"] == code, (text, e)
    op.send({"type": "set_observer", "name": "magic"})
    assert op.recv_until(lambda m: m["type"] == "error")["code"] == "bad_message"
    op.send({"type": "set_observer", "name": "rigid"})
    assert op.state(lambda s: s["observer"] == "rigid")["valid"]
    c.send({"type": "ping", "id": "still-there"})
    assert c.recv_until(lambda m: m["type"] == "pong")["id"] == "still-there"


def test_an_oversized_message_closes_the_connection_with_1009(server, clients):
    c = clients(server, "viewer")
    other = clients(server, "viewer")
    c.send(json.dumps({"type": "ping", "id": "x" * (2 * 1024 * 1024)}))
    with pytest.raises(ConnectionClosed) as e:
        c.recv_until(lambda m: False, 3)
    assert e.value.rcvd is not None and e.value.rcvd.code == 1009
    other.state()  # the others keep their stream


def test_the_rate_limit_refuses_and_a_sustained_flood_closes_with_1008(server, clients):
    c = clients(server, "viewer")
    for _ in range(140):
        c.send({"type": "ping"})
    e = c.recv_until(lambda m: m["type"] == "error", 3)
    assert e["code"] == "rate_limited"
    time.sleep(1.2)
    c.send({"type": "ping", "id": 2})
    assert c.recv_until(lambda m: m["type"] == "pong" and m.get("id") == 2)
    flood = clients(server, "viewer")
    with pytest.raises(ConnectionClosed) as e:
        for _ in range(3000):
            flood.send({"type": "ping"})
        flood.recv_until(lambda m: False, 3)
    assert e.value.rcvd is not None and e.value.rcvd.code == 1008


def test_a_client_that_never_reads_is_dropped_and_the_others_keep_their_stream(make_server, clients):
    srv = make_server("--state-rate", "100", send_timeout_s=0.5, socket_sndbuf_bytes=16384)
    reader = clients(srv, "viewer", name="reader")
    # a raw client with a tiny receive buffer that completes the handshake, then never reads
    host, port = "127.0.0.1", srv.handle.app.port
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, port))
    sock.sendall(
        (
            f"GET /ws HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    hello = json.dumps({"type": "hello", "token": srv.token, "role": "viewer", "client": "sleeper"}).encode()
    mask = b"\x01\x02\x03\x04"
    sock.sendall(bytes([0x81, 0x80 | len(hello)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(hello)))
    deadline = time.monotonic() + 8
    while len(srv.service.clients) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert any(c.name == "sleeper" for c in srv.service.clients.values())
    t_in = time.monotonic()
    gaps, last = [], time.monotonic()
    while any(c.name == "sleeper" for c in srv.service.clients.values()) and time.monotonic() < deadline:
        reader.state(timeout=2)  # the reader keeps getting states meanwhile
        now = time.monotonic()
        gaps.append(now - last)
        last = now
    t_drop = time.monotonic() - t_in
    assert not any(c.name == "sleeper" for c in srv.service.clients.values()), "the sleeper was not dropped"
    t = time.monotonic()
    n = 0
    while time.monotonic() - t < 0.3:
        reader.state(timeout=1)
        n += 1
    print(
        f"\n[FAULT 17 slow client] a client that never reads was dropped {t_drop:.2f} s after it joined "
        f"(send time-out 0.5 s once its socket filled); the other viewer's longest gap meanwhile "
        f"{max(gaps, default=0) * 1e3:.0f} ms, then {n / 0.3:.0f} states/s (stream 100/s)",
        flush=True,
    )
    assert n >= 15  # 100 Hz stream to the reader
    sock.close()


def test_refused_clients_reach_nothing_on_the_serial_line(server):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    for first in (
        {"type": "estop"},
        {"type": "hello", "token": "nope", "role": "operator"},
        {"type": "hello", "role": "operator"},
    ):
        with connect(server.ws_url, open_timeout=5) as ws:
            ws.send(json.dumps(first))
            assert json.loads(ws.recv(timeout=3))["code"] == "unauthorized"
            with pytest.raises(ConnectionClosed):
                ws.recv(timeout=3)
            assert ws.close_code == 4001
    with pytest.raises(InvalidStatus):
        connect(server.ws_url, origin="http://evil.example", open_timeout=5)
    time.sleep(0.2)
    assert set(server.twin.host_verbs()) <= {"HELLO", "HB"}
    assert server.service.mode_api == "idle" and not server.service.clients


def test_the_young_collection_runs_between_cycles_once_half_due_and_the_thresholds_are_kept():
    """``RobotService._cycle_done`` (after a cycle's state is out): a young collection that is at
    least half due runs now, not in the middle of the next state; the collector's thresholds
    are left as they were, and a collection less than half due is left alone."""
    import gc
    from types import SimpleNamespace

    from softtwin.server.core import RobotService

    svc = SimpleNamespace(recorder=None)
    thresholds = gc.get_threshold()
    t0 = thresholds[0]
    gc.collect()
    keep = [[] for _ in range(t0 // 4)]  # a quarter due: left alone
    before = gc.get_count()[0]
    RobotService._cycle_done(svc)
    assert gc.get_count()[0] >= before and gc.get_threshold() == thresholds
    keep += [[] for _ in range(t0 // 2)]  # three quarters due: collected now
    assert gc.get_count()[0] > t0 // 2
    RobotService._cycle_done(svc)
    assert gc.get_count()[0] < t0 // 4 and gc.get_threshold() == thresholds
    del keep
