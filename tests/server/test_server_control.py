"""Control and safety on a real server driving the twin through a pty (the full serial path)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from server_helpers import reachable_tip_mm

FAR = [55, 50, 52, 50, 56, 51]  # actuator lengths [mm] of a target a few seconds away
NEAR = [50, 52, 49, 51, 50, 50]


def lines_after(twin, t: float, verbs=None) -> list[tuple[float, str]]:
    """Host frames the twin received after monotonic time ``t``: (time, verb)."""
    out = []
    for tt, line in list(twin.lines_in):
        verb = line.split(b" ", 1)[0].decode()
        if tt >= t and (verbs is None or verb in verbs):
            out.append((tt, verb))
    return out


def wait_lines(twin, t: float, verbs, timeout: float = 0.5) -> list[tuple[float, str]]:
    """Like :func:`lines_after`, waiting up to ``timeout`` for at least one."""
    deadline = time.monotonic() + timeout
    while True:
        out = lines_after(twin, t, verbs)
        if out or time.monotonic() > deadline:
            return out
        time.sleep(0.005)


def start_move(op, srv, lengths_mm, **kw):
    op.state(lambda s: s["valid"], timeout=5)
    target = reachable_tip_mm(srv.service.robot, lengths_mm)
    op.heartbeats(0.1)
    op.send({"type": "move", "position_mm": target, **kw})
    ev = op.recv_until(lambda m: m["type"] in ("event", "error") and m.get("kind") != "geometry", 5)
    assert ev["type"] == "event" and ev["kind"] == "move_started", ev
    return target


def test_a_move_on_the_twin_reaches_the_target_within_tolerance(server, clients):
    op = clients(server, "operator")
    viewer = clients(server, "viewer")
    target = start_move(op, server, NEAR, tolerance_mm=3.0)
    assert op.state()["mode"] == "moving"
    ev = op.recv_until(lambda m: m["type"] == "event" and m["kind"] != "move_started", 20)
    assert ev["kind"] == "reached", ev
    assert ev["data"]["error_mm"] <= 3.0 and ev["data"]["pulses"] >= 1
    s = op.state()
    assert s["mode"] == "idle" and s["valves"] == "------"
    assert s["error_mm"] <= 3.0
    truth = server.twin.truth().p_tip * 1e3
    assert np.linalg.norm(truth - np.asarray(target)) < 4.5  # observed within 3 mm, truly close too
    assert viewer.recv_until(lambda m: m["type"] == "event" and m["kind"] == "reached")
    assert any(v in ("INF", "VNT") for _, v in lines_after(server.twin, 0))


def test_heartbeat_loss_stops_the_move_within_500_ms(server, clients):
    op = clients(server, "operator")
    start_move(op, server, FAR)
    time.sleep(0.3)
    op.stop_heartbeats()
    t_last = op.send({"type": "heartbeat"})  # the operator's last word
    ev = op.recv_until(lambda m: m["type"] == "event" and m["kind"] != "move_started", 3)
    assert ev["kind"] == "operator_lost", ev
    closes = wait_lines(server.twin, t_last, {"CLOSE"})
    assert closes, "no CLOSE reached the robot"
    dt = closes[0][0] - t_last
    print(
        f"heartbeat loss: CLOSE {dt * 1e3:.0f} ms after the last message "
        f"({(dt - 0.5) * 1e3:.1f} ms after the 500 ms limit)"
    )
    assert 0.5 <= dt <= 0.6
    op.state(lambda s: s["mode"] == "stopped")
    time.sleep(0.6)
    later = closes[0][0] + 0.5
    s = op.state(lambda s: server.service.t0 + s["t_s"] > later)  # a state from 0.5 s after the stop
    assert s["mode"] == "stopped" and s["valves"] == "------"  # never resumed by itself
    assert server.twin.valve_states() == "------"
    assert not lines_after(server.twin, closes[0][0] + 0.01, {"INF", "VNT"})


def test_an_estop_from_a_viewer_vents_every_actuator_within_100_ms(server, clients):
    op = clients(server, "operator")
    viewer = clients(server, "viewer")
    start_move(op, server, FAR)
    time.sleep(0.4)
    t0 = viewer.send({"type": "estop"})
    s = viewer.state(lambda s: s["valves"] == "VVVVVV", 1)
    dt_state = s["_t"] - t0
    esc = wait_lines(server.twin, t0, {"ESTOP"})
    dt_wire = esc[0][0] - t0
    print(
        f"e-stop: ESTOP at the robot after {dt_wire * 1e3:.1f} ms, all vents open in the "
        f"state after {dt_state * 1e3:.1f} ms"
    )
    assert dt_state < 0.1 and dt_wire < 0.1
    assert server.twin.valve_states() == "VVVVVV"
    assert s["mode"] == "estop" and "ESTOP" in s["faults"]
    assert not lines_after(server.twin, esc[0][0], {"CLOSE", "INF", "VNT"})  # nothing cuts the venting
    op.send({"type": "move", "position_mm": reachable_tip_mm(server.service.robot, NEAR)})
    assert op.recv_until(lambda m: m["type"] == "error")["code"] == "fault"
    op.send({"type": "reset"})
    assert op.recv_until(lambda m: m["type"] == "event" and m["kind"] == "reset")
    s = op.state(lambda s: s["mode"] == "idle" and "ESTOP" not in s["faults"], 2)


def test_serial_unplug_mid_move_gives_link_unknown_then_recovers_without_replay(server, clients):
    op = clients(server, "operator")
    start_move(op, server, FAR)
    time.sleep(0.4)
    server.twin.unplug()
    s = op.state(lambda s: s["link"] == "unknown", 3)
    assert s["mode"] == "unknown" and s["valid"] is False
    assert op.seen(lambda m: m["type"] == "event" and m["kind"] == "link_lost", 2)
    time.sleep(0.3)
    t_plug = time.monotonic()
    server.twin.replug()
    s = op.state(lambda s: s["link"] == "ready", 5)
    assert op.seen(lambda m: m["type"] == "event" and m["kind"] == "link_ready", 2)
    s = op.state(lambda s: s["valid"], 3)
    assert s["mode"] == "stopped"
    time.sleep(0.5)
    sent = [v for _, v in lines_after(server.twin, t_plug) if v not in ("HELLO", "HB")]
    assert not {"INF", "VNT"} & set(sent), sent  # nothing replayed
    assert server.twin.valve_states() == "------"


def test_a_board_reset_mid_move_aborts_the_move_and_nothing_is_replayed(server, clients):
    op = clients(server, "operator")
    start_move(op, server, FAR)
    time.sleep(0.4)
    t_reset = time.monotonic()
    server.twin.reset_board()
    assert op.recv_until(lambda m: m["type"] == "event" and m["kind"] == "link_lost", 3)
    assert op.recv_until(lambda m: m["type"] == "event" and m["kind"] == "link_ready", 5)
    s = op.state(lambda s: s["link"] == "ready" and s["valid"], 3)
    assert s["mode"] == "stopped"
    time.sleep(0.3)
    assert not lines_after(server.twin, t_reset, {"INF", "VNT"})


def test_a_stalled_event_loop_closes_the_valves_from_the_watchdog(server, clients):
    op = clients(server, "operator")
    start_move(op, server, FAR)
    time.sleep(0.3)
    t0 = time.monotonic()
    server.service.loop.call_soon_threadsafe(time.sleep, 0.7)  # block the server's loop
    time.sleep(0.8)
    closes = wait_lines(server.twin, t0, {"CLOSE"})
    assert closes and closes[0][0] - t0 < 0.3 + 0.08, closes
    s = op.state(lambda s: s["mode"] != "moving", 2)
    assert s["mode"] == "stopped"
    assert server.service.watchdog.stalls >= 1


def test_stopping_the_server_mid_move_closes_the_valves(make_server, clients):
    srv = make_server()
    op = clients(srv, "operator")
    start_move(op, srv, FAR)
    time.sleep(0.3)
    t0 = time.monotonic()
    srv.stop()
    verbs = [v for _, v in lines_after(srv.twin, t0)]
    assert "CLOSE" in verbs and not {"INF", "VNT"} & set(verbs[verbs.index("CLOSE") :])
    assert srv.rc == 0
    assert srv.twin.valve_states() == "------"


def test_move_refusals_name_the_reason(server, clients):
    op = clients(server, "operator")
    op.state(lambda s: s["valid"])
    op.send({"type": "move"})
    e = op.recv_until(lambda m: m["type"] == "error")
    assert e["code"] == "invalid_target" and "no target" in e["message"]
    op.send({"type": "move", "position_mm": [80.0, 0.0, 90.0]})
    e = op.recv_until(lambda m: m["type"] == "error")
    assert e["code"] == "unreachable" and "closest reachable point" in e["message"]
    assert not lines_after(server.twin, 0, {"INF", "VNT"})


def test_a_geometry_edit_is_refused_while_moving(server, clients):
    op = clients(server, "operator")
    start_move(op, server, FAR)
    op.send({"type": "set_geometry", "robot": server.service.robot.to_dict()})
    e = op.recv_until(lambda m: m["type"] == "error")
    assert e["code"] == "busy"
    op.send({"type": "stop"})
    assert op.recv_until(lambda m: m["type"] == "event" and m["kind"] == "stopped")
    assert op.state(lambda s: s["mode"] != "moving")["mode"] == "stopped"


def _hold_command_lock(server, seconds: float):
    """Hold the server's command lock (as a move that takes long to start would); returns when held."""
    import asyncio
    import threading

    held = threading.Event()

    async def hold():
        async with server.service._cmd_lock:
            held.set()
            await asyncio.sleep(seconds)

    asyncio.run_coroutine_threadsafe(hold(), server.service.loop)
    assert held.wait(2)


def _moves_waiting_to_start(server, clients):
    """An operator (heartbeating) sends three moves (ids 0, 1, 2) while the command lock is held."""
    op = clients(server, "operator")
    op.state(lambda s: s["valid"] and s["mode"] in ("idle", "stopped"), timeout=5)
    op.heartbeats(0.1)
    targets = [reachable_tip_mm(server.service.robot, L) for L in (FAR, NEAR, FAR)]
    _hold_command_lock(server, 0.3)
    for k, t in enumerate(targets):
        op.send({"type": "move", "position_mm": t, "id": k})
    return op


def test_of_the_moves_waiting_to_start_only_the_latest_starts(server, clients):
    op = _moves_waiting_to_start(server, clients)
    ev = op.recv_until(lambda m: m["type"] == "event" and m["kind"] == "move_started", 3)
    assert ev["data"]["move_id"] == 2  # the latest
    busy = [m for m in op.received if m["type"] == "error" and m["code"] == "busy"]
    assert len(busy) == 2 and "superseded" in busy[0]["message"]
    op.send({"type": "stop"})


def test_a_stop_cancels_moves_still_waiting_to_start(server, clients):
    """Moves wait behind one starting; a stop sent after them must win: nothing moves."""
    op = _moves_waiting_to_start(server, clients)
    t_stop = time.monotonic()
    op.send({"type": "stop"})
    time.sleep(1.0)
    assert server.service.move is None and server.service.mode_api in ("stopped", "idle")
    late = [v for t, v in lines_after(server.twin, t_stop, {"INF", "VNT"})]
    assert late == [], f"pulses after the stop: {late}"
    for _ in range(3):  # every waiting move answered
        op.recv_until(lambda m: m["type"] == "error" and m["code"] == "busy", 2)


def test_a_heartbeat_naming_another_move_stops_the_running_one(server, clients):
    op = clients(server, "operator")
    op.heartbeats(0.1, move="a")
    start_move(op, server, FAR, id="a")
    time.sleep(0.4)
    assert server.service.move is not None  # heartbeats naming it keep it going
    op.hb_fields = {"move": "b"}
    ev = op.recv_until(lambda m: m["type"] == "event" and m["kind"] != "move_started", 2)
    assert ev["kind"] == "stopped" and ev["data"] == {"move_id": "a", "heartbeat_move": "b"}
    assert wait_lines(server.twin, time.monotonic() - 0.5, {"CLOSE"})


def test_the_twin_is_tared_before_a_move_and_the_tare_survives_a_geometry_edit(make_server, clients):
    """``serve --sim`` tares the IMUs on the first 1.5 s of telemetry (the twin starts vented
    and straight): the state is not valid and moves are refused until then; a new observer
    (after an edit) keeps that calibration."""
    srv = make_server("--tare-s", "1.0")
    op = clients(srv, "operator")
    t_ready = time.monotonic()
    first = op.state(lambda s: s["link"] == "ready")
    assert not first["valid"] and srv.service.observer.taring
    op.send({"type": "move", "position_mm": reachable_tip_mm(srv.service.robot, NEAR)})
    e = op.recv_until(lambda m: m["type"] in ("error", "event") and m.get("kind") != "geometry")
    assert e["type"] == "error" and e["code"] == "not_ready", e
    op.state(lambda s: s["valid"], timeout=5)
    assert time.monotonic() - t_ready > 0.5 and not srv.service.observer.taring
    R = srv.service.observer.R_tare.copy()
    robot = srv.service.robot.to_dict()
    robot["modules"][1]["radius_mm"] = 32.0
    op.send({"type": "set_geometry", "robot": robot})
    op.recv_until(lambda m: m["type"] == "event" and m["kind"] == "geometry")
    assert srv.service.observer.robot.modules[1].radius == pytest.approx(0.032)  # the new observer
    assert not srv.service.observer.taring and np.array_equal(srv.service.observer.R_tare, R)
    assert op.state()["valid"]  # not calibrating again: valid at once


def test_the_imu_calibration_survives_a_reconnection_and_replays_as_recorded(make_server, clients, tmp_path):
    """After a serial unplug the observer starts again but keeps its calibration (the robot may
    be bent by then); ``softtwin replay`` does the same and gives the recorded estimates."""
    from pathlib import Path

    from softtwin.replay import replay_file

    srv = make_server("--tare-s", "0.8", record=True)
    op = clients(srv, "operator")
    op.state(lambda s: s["valid"], timeout=5)
    R = srv.service.observer.R_tare.copy()
    start_move(op, srv, FAR)
    time.sleep(0.8)  # bent
    srv.twin.unplug()
    op.state(lambda s: s["link"] == "unknown", 3)
    time.sleep(0.2)
    srv.twin.replug()
    op.state(lambda s: s["valid"], 5)  # valid again without a new calibration window
    assert np.array_equal(srv.service.observer.R_tare, R)
    time.sleep(0.5)
    op.close()
    srv.stop()
    (rec,) = sorted(Path(tmp_path / "rec").glob("*.mcap"))
    st = replay_file(rec).stats()
    assert st["segments"] >= 2 and st["vs_recorded_mm"]["max"] < 1e-6  # the reconnection: a new one
