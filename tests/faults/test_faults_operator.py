"""Operator-side faults on a real server (twin behind a pty, the full serial path).

Faults 1, 2, 3, 18, 12, 14, 9, 16, 11, 13, 17 of the fault list (docs/safety.md)."""

from __future__ import annotations

import json
import socket
import time
import tracemalloc

import pytest
from faults_helpers import (  # noqa: F401
    FAR,
    NEAR,
    WsClient,
    actuation_after,
    fault_clients,
    fault_server,
    figure,
    lines_after,
    reachable_tip_mm,
    start_actuating_move,
    start_move,
    wait_actuating,
    wait_for,
    wait_lines,
)
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

IDLE = "------"


def _no_resume(srv, t_from: float, watch_s: float = 0.6) -> None:
    time.sleep(watch_s)
    assert actuation_after(srv.twin, t_from) == [], "a pulse was sent after the stop"
    assert srv.twin.valve_states() == IDLE
    assert srv.service.move is None


# ------------------------------------------------------------------ 1. link drops mid-move
def test_f01_operator_link_drops_mid_move(fault_server, fault_clients):
    srv = fault_server
    op = fault_clients("operator")
    start_actuating_move(op, srv)
    time.sleep(0.2)
    op.stop_heartbeats()
    t_drop = time.monotonic()
    op.ws.socket.shutdown(socket.SHUT_RDWR)  # the TCP connection dies (Wi-Fi gone, app killed)
    op.ws.socket.close()
    closes = wait_lines(srv.twin, t_drop, {"CLOSE"}, 1.0)
    assert closes, "no CLOSE reached the robot"
    dt = closes[0][0] - t_drop
    figure("1 operator link drop", f"CLOSE at the firmware {dt * 1e3:.1f} ms after the TCP drop (limit 500 ms)")
    assert dt <= 0.5
    assert wait_for(lambda: srv.twin.valve_states() == IDLE, 0.3)
    _no_resume(srv, closes[0][0] + 0.01)
    # a new operator gets the lease; nothing moves until it sends a move
    op2 = fault_clients("operator", name="op2")
    assert op2.welcome["role"] == "operator"
    s = op2.state(lambda s: True)
    assert s["mode"] in ("stopped", "idle")
    _no_resume(srv, closes[0][0] + 0.01, 0.3)


# ------------------------------------------------------------------ 2. socket open, operator silent
def test_f02_operator_socket_open_but_silent(fault_server, fault_clients):
    srv = fault_server
    op = fault_clients("operator")
    start_actuating_move(op, srv)
    op.stop_heartbeats()
    t_last = op.send({"type": "heartbeat"})  # last word; the socket stays open and answers pings
    ev = op.recv_until(lambda m: m["type"] == "event" and m["kind"] != "move_started", 3)
    assert ev["kind"] == "operator_lost", ev
    closes = wait_lines(srv.twin, t_last, {"CLOSE"})
    dt = closes[0][0] - t_last
    figure(
        "2 silent operator",
        f"CLOSE at the firmware {dt * 1e3:.1f} ms after the last message "
        "(limit 500 ms of silence + 100 ms; the WebSocket ping time-out is 20 s)",
    )
    assert 0.5 <= dt <= 0.6
    assert not op.ws.protocol.state.name == "CLOSED"  # the socket is still open: not the 20 s ping
    _no_resume(srv, closes[0][0] + 0.01)


# ------------------------------------------------------------------ 3. only the "stop" is lost
def test_f03_stop_lost_and_the_client_stops_heartbeating(fault_server, fault_clients):
    """A client that stops its heartbeat when the user presses stop: the lost stop is covered."""
    srv = fault_server
    op = fault_clients("operator")
    start_actuating_move(op, srv)
    op.stop_heartbeats()
    t_stop = time.monotonic()  # the user pressed stop; the "stop" frame is lost (never sent)
    closes = wait_lines(srv.twin, t_stop, {"CLOSE"}, 1.0)
    assert closes
    dt = closes[0][0] - t_stop
    figure("3 stop lost (client stops heartbeating)", f"CLOSE {dt * 1e3:.1f} ms after the lost stop (limit 600 ms)")
    assert dt <= 0.6
    _no_resume(srv, closes[0][0] + 0.01)


def test_f03_stop_lost_while_the_web_client_keeps_heartbeating(fault_server, fault_clients):
    """The web client heartbeats on after its stop, naming the move it believes runs (none):
    the server stops the move it does not name (web/src/connection.ts)."""
    srv = fault_server
    op = fault_clients("operator")
    op.heartbeats(0.1, move=41)  # the page names move 41 from the moment it sends it
    start_actuating_move(op, srv, heartbeat_s=None, id=41)
    time.sleep(0.3)
    assert srv.service.move is not None, "the heartbeat naming the running move stopped it"
    t_stop = time.monotonic()  # the user pressed stop: the "stop" frame is lost, heartbeats go on
    op.hb_fields = {"move": None}
    closes = wait_lines(srv.twin, t_stop, {"CLOSE"}, 1.0)
    assert closes, "no CLOSE reached the robot"
    dt = closes[0][0] - t_stop
    figure(
        "3 stop lost (web client heartbeats on)",
        f"CLOSE {dt * 1e3:.1f} ms after the lost stop (the next heartbeat names no move; limit 500 ms)",
    )
    assert dt <= 0.5
    ev = op.recv_until(lambda m: m["type"] == "event" and m["kind"] == "stopped", 2)
    assert ev["data"]["move_id"] == 41 and ev["data"]["heartbeat_move"] is None
    _no_resume(srv, closes[0][0] + 0.01)


# ------------------------------------------------------------------ 18. emergency stop
def _nothing_after_the_estop_but_a_pulse_already_on_its_way(twin) -> None:
    """The host frames after the last move's first ``ESTOP``: no ``CLOSE`` (it would end the
    venting); a pulse is allowed only if it had passed the arm check before the e-stop (it may
    reach the firmware just after the ``ESTOP``, which refuses it) and an ``ESTOP`` follows it."""

    def after_estop():
        verbs = [line.split(b" ", 1)[0].decode("ascii", "replace") for _, line in list(twin.lines_in)]
        start = max(i for i, v in enumerate(verbs) if v == "RESET") + 1 if "RESET" in verbs else 0
        return verbs[verbs.index("ESTOP", start) + 1 :]

    def settled(after):  # no pulse, or the ESTOP sent again after it has arrived
        pulses = [i for i, v in enumerate(after) if v in ("INF", "VNT")]
        return not pulses or "ESTOP" in after[pulses[-1] + 1 :]

    wait_for(lambda: settled(after_estop()), 1.0)
    after = after_estop()
    assert "CLOSE" not in after, after
    assert sum(v in ("INF", "VNT") for v in after) <= 1, after
    assert settled(after), after


def test_f18_estop_vents_every_valve_within_100_ms_on_the_twin(fault_server, fault_clients):
    srv = fault_server
    n = srv.service.robot.n_actuators
    op = fault_clients("operator")
    viewer = fault_clients("viewer", name="viewer")
    figures = []
    for who in (viewer, op):  # either client can e-stop
        start_actuating_move(op, srv)
        if not wait_for(lambda: srv.twin.valve_states() != "V" * n, 1):
            pytest.fail("every valve already venting before the e-stop: the figure would be void")
        t0 = who.send({"type": "estop"})
        ok = wait_for(lambda: srv.twin.valve_states() == "V" * n, 0.5, 0.0005)
        dt_vent = time.monotonic() - t0
        assert ok, srv.twin.valve_states()
        esc = wait_lines(srv.twin, t0, {"ESTOP"})
        figures.append((who.welcome["role"], (esc[0][0] - t0) * 1e3, dt_vent * 1e3))
        assert dt_vent <= 0.1
        _nothing_after_the_estop_but_a_pulse_already_on_its_way(srv.twin)
        op.stop_heartbeats()
        op.send({"type": "move", "position_mm": reachable_tip_mm(srv.service.robot, NEAR)})
        assert op.recv_until(lambda m: m["type"] == "error")["code"] == "fault"
        time.sleep(0.05)
        op.send({"type": "reset"})
        assert op.recv_until(lambda m: m["type"] == "event" and m["kind"] == "reset", 5)
    figure(
        "18 e-stop",
        "; ".join(
            f"from the {r}: ESTOP at the firmware {w:.1f} ms, every valve venting "
            f"on the twin {v:.1f} ms after the send (limit 100 ms)"
            for r, w, v in figures
        ),
    )


# ------------------------------------------------------------------ 12. two operators
def test_f12_two_operators_one_lease_no_interleaving_either_can_estop(fault_server, fault_clients):
    srv = fault_server
    a = fault_clients("operator", name="A")
    b = fault_clients("operator", name="B")
    assert a.welcome["role"] == "operator" and b.welcome["role"] == "viewer"
    target_a = start_actuating_move(a, srv)
    refused = []
    tgt_b = reachable_tip_mm(srv.service.robot, NEAR)
    for msg in (
        {"type": "move", "position_mm": tgt_b},
        {"type": "set_target", "position_mm": tgt_b},
        {"type": "stop"},
        {"type": "reset"},
        {"type": "set_observer", "name": "rigid"},
        {"type": "set_geometry", "robot": srv.service.robot.to_dict()},
        {"type": "lease", "action": "acquire"},
        {"type": "lease", "action": "release"},
    ):
        b.send(msg)
        e = b.recv_until(lambda m: m["type"] == "error", 3)
        refused.append(e["code"])
    assert all(c in ("lease_held", "forbidden") for c in refused), refused
    s = a.state()
    assert s["mode"] == "moving" and s["observer"] != "rigid"
    tgt = srv.call(lambda: srv.service.target.position * 1e3)
    assert list(tgt) == pytest.approx(target_a, abs=1e-6)  # B's target never got in
    t0 = b.send({"type": "estop"})  # B can e-stop A's move
    assert wait_for(lambda: srv.twin.valve_states() == "VVVVVV", 0.5)
    dt = time.monotonic() - t0
    figure(
        "12 two operators",
        f"B welcomed as viewer, {len(refused)}/{len(refused)} of B's operator "
        f"messages refused ({sorted(set(refused))}), B's e-stop vented in {dt * 1e3:.1f} ms",
    )
    a.stop_heartbeats()


# ------------------------------------------------------------------ 14. auth / origin
def test_f14_no_token_wrong_token_foreign_origin_reach_nothing(fault_server):
    srv = fault_server
    t0 = time.monotonic()
    attempts = 0
    for first in (
        {"type": "hello", "role": "operator"},
        {"type": "hello", "token": "nope", "role": "operator"},
        {"type": "hello", "token": srv.token[:-1], "role": "operator"},
        {"type": "hello", "token": None, "role": "operator"},
        {"type": "estop"},
        {"type": "move", "position_mm": [0, 0, 100]},
        "not json",
    ):
        attempts += 1
        with connect(srv.ws_url, open_timeout=5) as ws:
            ws.send(first if isinstance(first, str) else json.dumps(first))
            for follow in ({"type": "move", "position_mm": [0, 0, 100]}, {"type": "estop"}):
                try:
                    ws.send(json.dumps(follow))
                except ConnectionClosed:
                    pass
            assert json.loads(ws.recv(timeout=3))["code"] == "unauthorized"
            with pytest.raises(ConnectionClosed):
                while True:
                    ws.recv(timeout=3)
            assert ws.close_code == 4001
    for origin in ("http://evil.example", "null", f"http://localhost.evil.example:{srv.handle.app.port}"):
        attempts += 1
        with pytest.raises(InvalidStatus) as e:
            connect(srv.ws_url, origin=origin, open_timeout=5)
        assert e.value.response.status_code == 403
    time.sleep(0.2)
    reached = [v for _, v in lines_after(srv.twin, t0) if v not in ("HB",)]
    figure(
        "14 auth",
        f"{attempts} refused attempts (4001 / HTTP 403); host frames other than the link's "
        f"own HB at the firmware meanwhile: {len(reached)}",
    )
    assert reached == []
    assert srv.service.mode_api in ("idle", "stopped") and not srv.service.clients


# ------------------------------------------------------------------ 9. invalid targets
BAD_TARGETS = [
    ('{"type": "%s", "position_mm": [NaN, 0, 100]}', "bad_json"),
    ('{"type": "%s", "position_mm": [Infinity, 0, 100]}', "bad_json"),
    ('{"type": "%s", "position_mm": [-Infinity, 0, 100]}', "bad_json"),
    ('{"type": "%s", "position_mm": [1e999, 0, 100]}', None),
    ('{"type": "%s", "position_mm": [1e308, 0, 100]}', "invalid_target"),
    ('{"type": "%s", "position_mm": [0, 0, 1e9]}', "invalid_target"),
    ('{"type": "%s", "position_mm": [0, 0, -1e9]}', "invalid_target"),
    ('{"type": "%s", "position_mm": ["0", "0", "100"]}', "invalid_target"),
    ('{"type": "%s", "position_mm": "0,0,100"}', None),
    ('{"type": "%s", "position_mm": [0, 0]}', None),
    ('{"type": "%s", "position_mm": [0, 0, 100, 1]}', None),
    ('{"type": "%s", "position_mm": [true, 0, 100]}', None),
    ('{"type": "%s", "position_mm": [null, 0, 100]}', None),
    ('{"type": "%s", "position_mm": [[0], 0, 100]}', None),
    ('{"type": "%s", "position_mm": {"x": 0}}', None),
    ('{"type": "%s", "position_mm": [0, 0, 100], "platform": 0}', None),
    ('{"type": "%s", "position_mm": [0, 0, 100], "platform": 3}', None),
    ('{"type": "%s", "position_mm": [0, 0, 100], "platform": -1}', None),
    ('{"type": "%s", "position_mm": [0, 0, 100], "platform": 1.5}', None),
    ('{"type": "%s", "position_mm": [0, 0, 100], "platform": "1"}', None),
    ('{"type": "%s", "position_mm": [0, 0, 100], "platform": 1e300}', None),
    ('{"type": "%s", "position_mm": [0, 0, 100], "platform": true}', None),
]


def test_f09_invalid_targets_are_refused_and_nothing_is_sent(fault_server, fault_clients):
    srv = fault_server
    op = fault_clients("operator")
    op.state(lambda s: s["valid"], 5)
    before = srv.call(lambda: srv.service.target)
    t0 = time.monotonic()
    codes = {}
    n = 0
    for mtype in ("set_target", "move"):
        for text, code in BAD_TARGETS:
            msg = text % mtype
            op.send(msg)
            e = op.recv_until(lambda m: m["type"] in ("error", "event"), 3)
            assert e["type"] == "error", (msg, e)
            assert e["code"] in ("bad_json", "bad_message", "invalid_target", "unreachable"), (msg, e)
            if code is not None:
                assert e["code"] == code, (msg, e)
            codes[e["code"]] = codes.get(e["code"], 0) + 1
            n += 1
            time.sleep(0.005)  # stay inside the rate limit
    assert srv.call(lambda: srv.service.target) is before  # no bad target was stored
    # negative but sane: stored as a preview that says unreachable; a move to it is refused
    below = [0.0, 0.0, -100.0]
    op.send({"type": "set_target", "position_mm": below})
    s = op.state(lambda s: s["target"] is not None and s["target"].get("reachable") is not None, 3)
    assert s["target"]["reachable"] is False
    op.send({"type": "move", "position_mm": below})
    e = op.recv_until(lambda m: m["type"] in ("error", "event"), 3)
    assert e["type"] == "error" and e["code"] == "unreachable", e
    n += 2
    time.sleep(0.3)
    sent = actuation_after(srv.twin, t0)
    s = op.state()
    figure(
        "9 invalid targets",
        f"{n} bad set_target/move refused {codes} (+ z=-100 mm: preview unreachable, "
        f"move unreachable); pulses sent on serial: {len(sent)}",
    )
    assert sent == [] and s["mode"] in ("idle", "stopped")


# ------------------------------------------------------------------ 16. clocks
def test_f16_wall_clock_jumps_and_a_headset_clock_off_by_10_s(fault_server, fault_clients, monkeypatch):
    srv = fault_server
    op = fault_clients("operator")
    real_time = time.time
    skew = {"wall": 0.0}
    monkeypatch.setattr(time, "time", lambda: real_time() + skew["wall"])
    t_move = time.monotonic()
    start_move(op, srv, heartbeat_s=None)
    stop_hb = {"v": False}

    import threading

    def beats():  # heartbeats whose t_ms is 10 s off, then -10 s, while the wall clock jumps
        k = 0
        while not stop_hb["v"]:
            off = 10_000 if k % 2 == 0 else -10_000
            try:
                op.send({"type": "heartbeat", "t_ms": time.time() * 1e3 + off})
            except Exception:
                return
            k += 1
            time.sleep(0.1)

    th = threading.Thread(target=beats, daemon=True)
    th.start()
    assert wait_actuating(srv, t_move)
    for jump in (3600.0, -3600.0, 0.0):  # +1 h, -1 h, back (short: the move must still run after)
        skew["wall"] = jump
        time.sleep(0.25)
    false_stop = [m for m in op.received if m["type"] == "event" and m["kind"] == "operator_lost"]
    moving = srv.service.move is not None
    stop_hb["v"] = True
    th.join(1)
    skew["wall"] = -3600.0
    t_last = op.send({"type": "heartbeat", "t_ms": time.time() * 1e3 + 10_000})
    ev = op.recv_until(lambda m: m["type"] == "event" and m["kind"] != "move_started", 3)
    assert ev["kind"] == "operator_lost", f"the move ended {ev['kind']} first: the test is void"
    closes = wait_lines(srv.twin, t_last, {"CLOSE"}, 1.0)
    dt = closes[0][0] - t_last if closes else float("nan")
    figure(
        "16 clocks",
        f"0.75 s of heartbeats with t_ms +-10 s off and wall-clock jumps of +-1 h: "
        f"{len(false_stop)} false time-outs; then silence -> CLOSE after {dt * 1e3:.1f} ms (limit 600)",
    )
    assert not false_stop and moving
    assert closes and 0.5 <= dt <= 0.6


# ------------------------------------------------------------------ 11. flood
def test_f11_1000_messages_per_s_are_rate_limited_latest_wins_queue_bounded(fault_server, fault_clients):
    srv = fault_server
    op = fault_clients("operator")
    start_actuating_move(op, srv)
    rng_targets = [reachable_tip_mm(srv.service.robot, [50 + (i % 5), 50, 51, 50, 52, 50]) for i in range(5)]
    t0 = time.monotonic()
    sent = 0
    max_pending = 0
    link = srv.service.link
    for i in range(300):  # 1000 messages/s for 0.3 s
        op.send({"type": "move", "position_mm": rng_targets[i % 5]})
        sent += 1
        max_pending = max(max_pending, len(getattr(link, "_pending", {}) or {}))
        while time.monotonic() < t0 + (i + 1) / 1000:
            pass
    dt_flood = time.monotonic() - t0
    last = reachable_tip_mm(srv.service.robot, NEAR)
    t_end = time.monotonic() + 0.8  # read what came back while the bucket refills
    while time.monotonic() < t_end:
        try:
            op.recv(max(0.01, t_end - time.monotonic()))
        except TimeoutError:
            break
    op.send({"type": "move", "position_mm": last})
    time.sleep(0.3)
    op.state()
    tgt = srv.call(lambda: srv.service.target.position * 1e3)
    errors = [m for m in op.received if m["type"] == "error" and m["code"] == "rate_limited"]
    superseded = [m for m in op.received if m["type"] == "error" and m["code"] == "busy"]
    pulses = actuation_after(srv.twin, t0)
    frames = [v for _, v in lines_after(srv.twin, t0) if v != "HB"]
    t_span = max(time.monotonic() - t0, 1e-3)
    figure(
        "11 flood",
        f"{sent} messages in {dt_flood * 1e3:.0f} ms ({sent / dt_flood:.0f}/s): "
        f"{len(errors)} rate_limited answers, {len(superseded)} accepted moves superseded before they "
        f"started, the latest move's target is the target; pulses on serial "
        f"{len(pulses)} in {t_span:.2f} s ({len(pulses) / t_span:.0f}/s), host frames (not HB) {len(frames)}, "
        f"link pending commands max {max_pending}",
    )
    assert errors and list(tgt) == pytest.approx(last, abs=1e-6)
    from collections import Counter

    figure("11 flood", f"host frames by verb: {dict(Counter(frames))}")
    assert len(frames) <= 100 + 100 * t_span + 20  # bounded by the rate limit, not the client's 1000/s
    assert max_pending <= 16
    op.stop_heartbeats()
    op.send({"type": "stop"})


# ------------------------------------------------------------------ 13. oversized / nested / compressed
def test_f13_huge_nested_and_compressed_messages_close_only_that_connection(fault_server, fault_clients):
    srv = fault_server
    other = fault_clients("viewer", name="other")
    results = {}
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        # 2 MiB message
        c = WsClient(srv.ws_url, srv.token, "viewer", name="big")
        c.send(json.dumps({"type": "ping", "id": "x" * (2 * 1024 * 1024)}))
        with pytest.raises(ConnectionClosed) as e:
            c.recv_until(lambda m: False, 3)
        results["2 MiB"] = e.value.rcvd.code if e.value.rcvd else None
        c.close()
        # deeply nested JSON within the size limit
        c = WsClient(srv.ws_url, srv.token, "viewer", name="nested")
        c.send("[" * 30000 + "]" * 30000)
        m = c.recv_until(lambda m: m["type"] == "error", 3)
        results["nested 30000"] = m["code"]
        c.send('{"type": "ping", "id": "alive"}')
        assert c.recv_until(lambda m: m["type"] == "pong", 3)
        c.send('{"type": "ping", "id": ' + '{"a": ' * 5000 + "1" + "}" * 5000 + "}")
        m = c.recv_until(lambda m: m["type"] == "error", 3)
        results["nested object 5000"] = m["code"]
        c.close()
        # compression bomb: the client offers permessage-deflate (the server does not accept it)
        ws = connect(srv.ws_url, open_timeout=5, compression="deflate")
        ext = ws.response.headers.get("Sec-WebSocket-Extensions")
        ws.send(json.dumps({"type": "hello", "token": srv.token, "role": "viewer"}))
        bomb = json.dumps({"type": "ping", "id": "0" * (8 * 1024 * 1024)})
        try:
            ws.send(bomb)  # without the extension it goes out uncompressed: 8 MiB > 64 KiB
            ws.recv(timeout=3)
            while True:
                ws.recv(timeout=3)
        except ConnectionClosed:
            pass
        results["8 MiB (deflate offered)"] = (ws.close_code, ext)
        ws.close()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    other.state(timeout=2)  # the others keep their stream
    extra_mib = (peak - base) / 2**20
    figure(
        "13 big messages",
        f"{results}; the viewer beside kept its stream; peak Python memory of "
        f"the whole test process above its start {extra_mib:.1f} MiB (the 8 MiB bomb's own copies "
        "is the test's own allocation)",
    )
    assert results["2 MiB"] == 1009
    assert results["nested 30000"] in ("bad_json", "bad_message")
    assert results["nested object 5000"] in ("bad_json", "bad_message")
    assert results["8 MiB (deflate offered)"][0] == 1009 and results["8 MiB (deflate offered)"][1] is None
    assert extra_mib < 8 * 5 + 16  # the client's own copies of the bomb and little more


# ------------------------------------------------------------------ 17. blocked event loop
def test_f17_event_loop_blocked_stops_actuation(fault_server, fault_clients):
    srv = fault_server
    op = fault_clients("operator")
    start_actuating_move(op, srv)
    stalls = srv.service.watchdog.stalls
    t0 = time.monotonic()
    srv.service.loop.call_soon_threadsafe(time.sleep, 0.5)  # block the server's loop
    time.sleep(0.6)
    closes = wait_lines(srv.twin, t0, {"CLOSE"})
    assert closes
    dt = closes[0][0] - t0
    s = op.state(lambda s: s["mode"] != "moving", 2)
    late = [v for tt, v in actuation_after(srv.twin, closes[0][0] + 0.001)]
    figure(
        "17 blocked loop",
        f"loop blocked 500 ms: CLOSE from the watchdog thread {dt * 1e3:.1f} ms after "
        f"the block began (stall limit 300 ms), mode {s['mode']}, pulses after it {len(late)}",
    )
    assert dt <= 0.3 + 0.08 and s["mode"] == "stopped" and srv.service.watchdog.stalls > stalls
    assert late == []
    op.stop_heartbeats()
