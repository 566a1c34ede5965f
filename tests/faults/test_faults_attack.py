"""The holes found by attacking the server from outside (docs/safety.md, "Attacks"): each test
failed on the server before its fix. A real server on the twin, real sockets."""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import pytest
from attack_trials import estop_reset_trials, orphan_move_trials
from faults_helpers import WsClient, fault_clients, fault_server, figure, start_actuating_move, wait_for  # noqa: F401
from websockets.sync.client import connect


# ------------------------------------------------------------------ A1. a move outlives its operator
def test_a01_no_move_starts_or_runs_after_its_operator_left(fault_server):
    """Move, then leave 0-50 ms later (TCP drop, WebSocket close, lease release), 12 trials
    here (``benchmarks/bench_attacks.py`` runs 200): no pulse reaches the robot later than one
    telemetry period after the operator left, and no move runs without its operator."""
    fig = orphan_move_trials(fault_server, 12, seed=1)
    figure(
        "A1 orphaned moves",
        f"{fig.trials} trials, {fig.started} with a pulse after the leave: "
        f"{fig.openings_after} pulses after leave + 20 ms, {fig.ownerless} moves without an owner, "
        f"latest pulse {fig.worst_last_pulse_ms:.1f} ms after the leave",
    )
    assert fig.openings_after == 0 and fig.ownerless == 0, fig.failures


# ------------------------------------------------------------------ A9. e-stop, reset, then moves fail
def test_a09_after_an_estop_and_a_reset_the_next_move_reaches_its_target(fault_server):
    """E-stop at a random time during a random move, reset 0-0.3 s later (while the e-stop
    still vents), then a move: 5 trials here (``benchmarks/bench_attacks.py`` runs 100, reset
    0-1 s later); every one reaches its target."""
    fig = estop_reset_trials(fault_server, 5, seed=5, reset_max_s=0.3)
    figure("A9 e-stop, reset, move", f"{fig.reached} of {fig.trials} reached: {fig.outcomes}")
    assert fig.reached == fig.trials, fig.outcomes


def test_a09_a_reset_ends_the_estop_venting_and_the_loop_starts_afresh(fault_server, fault_clients):
    """The cause of the failed moves: the e-stop's venting went on behind a loop that kept what
    it had learned before it. A reset now closes the valves and starts a new loop."""
    srv = fault_server
    op = fault_clients("operator")
    start_actuating_move(op, srv)
    before = srv.service.controller
    op.send({"type": "estop"})
    assert wait_for(lambda: srv.twin.valve_states() == "VVVVVV", 0.5)
    time.sleep(0.1)
    op.stop_heartbeats()
    op.send({"type": "reset"})
    op.recv_until(lambda m: m["type"] == "event" and m["kind"] == "reset", 3)
    assert wait_for(lambda: srv.twin.valve_states() == "------", 0.2), srv.twin.valve_states()
    assert srv.service.controller is not before


# ------------------------------------------------------------------ A2. edits past the robot's limits
def _geometry(srv, **module0) -> dict:
    robot = srv.service.robot.to_dict()
    robot["modules"][0].update(module0)
    return {"type": "set_geometry", "robot": robot}


def _refusal(op, msg) -> dict:
    op.send(msg)
    return op.recv_until(lambda m: m["type"] in ("error", "event") and m.get("kind") != "move_started", 3)


@pytest.mark.parametrize(
    "edit, says",
    [
        ({"length_max_mm": 89.0}, "modules[0].length_max_mm: 89 mm is past this robot's hard limit of 60 mm"),
        ({"length_min_mm": 30.0}, "modules[0].length_min_mm: 30 mm is past this robot's hard limit of 46 mm"),
        ({"length_max_mm": 1e299}, "modules[0].length_max_mm: 1e+299 mm is outside the sane range"),
        ({"radius_mm": 1e-300}, "modules[0].radius_mm: 1e-300 mm is outside the sane range"),
    ],
)
def test_a02_a_geometry_edit_cannot_widen_the_hard_limits(fault_server, fault_clients, edit, says):
    srv = fault_server
    op = fault_clients("operator")
    before = srv.service.robot
    reply = _refusal(op, _geometry(srv, **edit))
    assert reply["type"] == "error" and reply["code"] == "invalid_geometry", reply
    assert says in reply["message"], reply["message"]
    assert srv.service.robot is before


def test_a02_the_twin_and_actuator_tables_are_not_a_client_s_to_change(fault_server, fault_clients):
    srv = fault_server
    op = fault_clients("operator")
    msg = _geometry(srv, length_max_mm=59.0)
    msg["robot"]["actuator"] = {"burst_length_mm": 1e300}
    reply = _refusal(op, msg)
    assert reply["code"] == "invalid_geometry" and "actuator: the model's parameters" in reply["message"], reply


def test_a02_an_edit_inside_the_limits_is_taken(fault_server, fault_clients):
    srv = fault_server
    op = fault_clients("operator")
    reply = _refusal(op, _geometry(srv, length_max_mm=58.0, radius_mm=31.0))
    assert reply["type"] == "event" and reply["kind"] == "geometry", reply
    assert srv.service.robot.modules[0].length_max == pytest.approx(0.058)


def test_a02_a_limits_file_narrows_what_a_client_may_set(tmp_path):
    from faults_helpers import ServerThread

    text = (Path(__file__).resolve().parents[2] / "robots" / "peter.toml").read_text()
    limits = tmp_path / "limits.toml"
    limits.write_text(text.replace("length_max_mm = 60.0", "length_max_mm = 62.0"))
    srv = ServerThread(["--no-record", "--limits", str(limits)]).start()
    try:
        op = WsClient(srv.ws_url, srv.token, "operator")
        assert _refusal(op, _geometry(srv, length_max_mm=61.5))["kind"] == "geometry"
        reply = _refusal(op, _geometry(srv, length_max_mm=63.0))
        assert "hard limit of 62 mm (from " in reply["message"] and "limits.toml" in reply["message"], reply
        op.close()
    finally:
        srv.stop()


# ------------------------------------------------------------------ A3. never a NaN on the wire
def test_a03_no_message_carries_a_non_finite_number(fault_server, fault_clients):
    from softtwin.server.api import dumps as _dumps

    assert _dumps({"a": float("nan"), "b": [float("inf")]}) == '{"a":null,"b":[null]}'
    op = fault_clients("operator")
    _refusal(op, _geometry(fault_server, radius_mm=1e-300))
    _refusal(op, _geometry(fault_server, radius_mm=29.0))
    op.state(lambda s: True)
    raw = [op.ws.recv(timeout=2) for _ in range(10)]
    for text in raw:
        json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in a message"))
    robots = [m for m in op.received if m["type"] == "robot"]
    assert len(robots) == 2 and all(v is not None for ws in robots[-1]["workspace_mm"] for p in ws for v in p)


# ------------------------------------------------------------------ A4. e-stop flood
def test_a04_an_estop_flood_drops_no_client_and_never_stalls_the_loop(fault_server):
    import subprocess
    import sys

    srv = fault_server
    svc = srv.service
    svc.watchdog.longest_s = 0.0
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).with_name("flood_clients.py")), srv.ws_url, srv.token, "20", "1600", "3"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    flood = out.pop("flooder")
    closed = {k: v["closed"] for k, v in out.items() if v["closed"]}
    echoes = max(v["estop_events"] for v in out.values())
    figure(
        "A4 e-stop flood",
        f"{flood['sent']} e-stops in {flood['seconds']:.1f} s from one viewer, 21 other "
        f"clients: {len(closed)} dropped, at most {echoes} estop events each, longest event-loop gap "
        f"{svc.watchdog.longest_s * 1e3:.0f} ms, loop watchdog stalls {svc.watchdog.stalls}",
    )
    assert flood["sent"] >= 4000
    assert closed == {}
    assert svc.watchdog.longest_s < 0.1 and svc.watchdog.stalls == 0
    assert 1 <= echoes <= 6  # the first, then at most one a second
    assert svc.mode_api == "estop" and srv.twin.valve_states() in ("VVVVVV", "------")


# ------------------------------------------------------------------ A5. refusals fill the disk
def test_a05_refused_messages_are_recorded_bounded(tmp_path):
    from faults_helpers import ServerThread

    from softtwin.recording import read_recording

    srv = ServerThread(["--record", str(tmp_path)]).start()
    try:
        op = WsClient(srv.ws_url, srv.token, "operator")
        junk = _geometry(srv)
        junk["robot"]["twin"] = {f"k{i}": "x" * 50 for i in range(1000)}  # 60 KB, refused
        text = json.dumps(junk)
        assert len(text) > 50_000
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 3.0:
            op.send(text)
            n += 1
            time.sleep(1 / 76)
        op.close()
    finally:
        srv.stop()
    (path,) = tmp_path.glob("*.mcap")
    commands = [m for topic, _, m in read_recording(path, ["/commands"]) if m.get("type") == "set_geometry"]
    size = sum(len(json.dumps(m)) for m in commands)
    figure(
        "A5 refusals recorded",
        f"{n} refused 60 KB edits in 3 s: {len(commands)} recorded, {size} bytes, "
        f"file {path.stat().st_size / 1e3:.0f} kB",
    )
    assert n >= 150
    assert len(commands) <= 30 and size < 20_000
    assert all("refused" in m and "robot" not in m.get("message", {}) for m in commands)
    assert path.stat().st_size < 1_000_000


def test_a05_a_recording_stops_at_its_cap_and_says_so(tmp_path):
    from faults_helpers import ServerThread

    srv = ServerThread(["--record", str(tmp_path), "--record-max-mb", "0.02"]).start()
    try:
        op = WsClient(srv.ws_url, srv.token, "viewer")
        s = op.state(lambda s: s.get("recording") == "stopped", timeout=20)
        ev = op.seen(lambda m: m["type"] == "event" and m["kind"] == "recording_stopped", 2)
        assert "its size cap (0.02 MB)" in ev["message"], ev
        assert s["mode"] in ("idle", "stopped")  # the session goes on
        (path,) = tmp_path.glob("*.mcap")
        # the writer's last chunk (flushed every 2 s) is out once the size held for a flush period
        deadline, size, since = time.monotonic() + 15.0, -1, time.monotonic()
        while time.monotonic() < deadline and time.monotonic() - since < 2.1:
            if path.stat().st_size != size:
                size, since = path.stat().st_size, time.monotonic()
            time.sleep(0.1)
        time.sleep(2.5)
        assert path.stat().st_size == size < 200_000
        op.close()
    finally:
        srv.stop()


# ------------------------------------------------------------------ A6. a clear refusal, no traceback
def test_a06_a_huge_number_gets_a_refusal_not_a_traceback(fault_server, fault_clients, caplog):
    op = fault_clients("operator")
    huge = int("9" * 400)
    for msg in (
        {"type": "move", "position_mm": [huge, 0, 100]},
        {"type": "set_target", "position_mm": [0, huge, 0]},
        {"type": "move", "position_mm": [0, 0, 100], "id": huge},
        {"type": "heartbeat", "t_ms": huge},
    ):
        op.send(json.dumps(msg))
        reply = op.recv_until(lambda m: m["type"] == "error", 3)
        assert (
            reply["code"] in ("invalid_target", "bad_message")
            and "400 digits" in reply["message"]
            or "2^53" in reply["message"]
        ), reply
    assert not [r for r in caplog.records if r.exc_info or "Traceback" in r.getMessage()]


def _http(srv, head: str) -> int:
    port = int(srv.ws_url.rsplit(":", 1)[1].split("/")[0])
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(head.encode("latin-1") + b"\r\n")
        return int(s.recv(4096).split(b" ", 2)[1])


@pytest.mark.parametrize(
    "request_, status",
    [
        ("GET /{long} HTTP/1.1\r\nHost: {host}\r\n", 400),
        (
            "GET /ws HTTP/1.1\r\nHost: {host}\r\nOrigin: http://127.0.0.1:99999\r\nUpgrade: websocket\r\n"
            "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n",
            400,
        ),
        (
            "GET /ws HTTP/1.1\r\nHost: {host}\r\nOrigin: http://{host}\r\nOrigin: http://{host}\r\nUpgrade: "
            "websocket\r\n"
            "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n",
            400,
        ),
        ("GET / HTTP/1.1\r\nHost: evil.example:{port}\r\n", 421),
        (
            "GET /ws HTTP/1.1\r\nHost: evil.example:{port}\r\nOrigin: http://evil.example:{port}\r\nUpgrade: "
            "websocket\r\n"
            "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n",
            421,
        ),
        ("GET / HTTP/1.1\r\nHost: {host}\r\n", 200),
        ("GET / HTTP/1.1\r\nHost: localhost:{port}\r\n", 200),
    ],
)
def test_a06_a08_bad_requests_get_a_4xx_and_foreign_hosts_421(fault_server, caplog, request_, status):
    port = int(fault_server.ws_url.rsplit(":", 1)[1].split("/")[0])
    head = request_.format(long="a" * 300, host=f"127.0.0.1:{port}", port=port)
    assert _http(fault_server, head) == status
    assert not [r for r in caplog.records if r.exc_info]


# ------------------------------------------------------------------ A7. log injection
def test_a07_a_client_s_name_cannot_forge_a_log_line(fault_server, fault_clients, caplog):
    import logging

    from softtwin.serve import OneLineFormatter

    caplog.set_level(logging.INFO, logger="softtwin.server")
    forged = "x\n2026-12-21 14:00:00,000 WARNING softtwin.server: ESTOP acknowledged"
    c = fault_clients("viewer", name=forged)
    assert c.welcome["type"] == "welcome"
    fmt = OneLineFormatter("%(levelname)s %(name)s: %(message)s")
    lines = [fmt.format(r) for r in caplog.records if "connected as" in r.getMessage()]
    assert lines and all("\n" not in line for line in lines), lines
    assert any("x\\n2026" in line for line in lines)


# ------------------------------------------------------------------ A8. guessing the token
def test_a08_repeated_wrong_tokens_are_slowed_and_the_right_one_still_works(fault_server):
    srv = fault_server
    times = []
    for _ in range(10):
        t = time.monotonic()
        with connect(srv.ws_url, open_timeout=5) as ws:
            ws.send(json.dumps({"type": "hello", "token": "guess", "role": "viewer"}))
            assert json.loads(ws.recv(timeout=10))["code"] == "unauthorized"
        times.append(time.monotonic() - t)
    figure(
        "A8 token guessing",
        f"10 wrong tokens: the first 5 took {sum(times[:5]):.2f} s, the next 5 {sum(times[5:]):.2f} s",
    )
    assert sum(times[:5]) < 1.0 and sum(times[5:]) >= 1.0
    ok = WsClient(srv.ws_url, srv.token, "viewer")
    assert ok.welcome["type"] == "welcome"
    ok.close()
