"""Helpers of the fault-injection suite (tests/faults/).

Re-uses the server tests' ServerThread / WsClient (tests/server/server_helpers.py) and adds the
measuring bits every fault test shares. No conftest fixtures: each module builds what it needs
from here, so nothing shadows the fixtures of the other suites.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
_SERVER_TESTS = _HERE.parent / "server"
if str(_SERVER_TESTS) not in sys.path:
    sys.path.insert(0, str(_SERVER_TESTS))

from server_helpers import ServerThread, WsClient, reachable_tip_mm  # noqa: E402

__all__ = [
    "ServerThread",
    "WsClient",
    "reachable_tip_mm",
    "FAR",
    "NEAR",
    "lines_after",
    "wait_lines",
    "start_move",
    "start_actuating_move",
    "wait_for",
    "figure",
    "ensure_idle",
    "actuation_after",
]

FAR = [55, 50, 52, 50, 56, 51]  # actuator lengths [mm] of a target a few seconds away
FAR_TARGETS = [FAR, [50, 55, 50, 56, 50, 52], [52, 51, 56, 50, 51, 55], [57, 53, 50, 52, 57, 50]]
NEAR = [50, 52, 49, 51, 50, 50]
ACTUATION = {"INF", "VNT"}


def figure(fault: str, text: str) -> None:
    """Print the measured figure of a fault test (pytest -s shows it; -rP too)."""
    print(f"\n[FAULT {fault}] {text}", flush=True)


def wait_for(cond, timeout_s: float = 2.0, step_s: float = 0.002):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(step_s)
    return cond()


def lines_after(twin, t: float, verbs=None) -> list[tuple[float, str]]:
    """Host frames the twin (SimTwin) received after monotonic time ``t``: (time, verb)."""
    out = []
    for tt, line in list(twin.lines_in):
        verb = line.split(b" ", 1)[0].decode("ascii", "replace")
        if tt >= t and (verbs is None or verb in verbs):
            out.append((tt, verb))
    return out


def actuation_after(twin, t: float) -> list[tuple[float, str]]:
    return lines_after(twin, t, ACTUATION)


def wait_lines(twin, t: float, verbs, timeout: float = 1.0) -> list[tuple[float, str]]:
    return wait_for(lambda: lines_after(twin, t, verbs), timeout) or []


def far_lengths(srv: ServerThread) -> list:
    """Of FAR_TARGETS, the lengths [mm] farthest from where the twin is now (a move that actuates)."""
    import numpy as np

    with srv.twin.twin._lock:
        now = srv.twin.sim.lengths() * 1e3
    return max(FAR_TARGETS, key=lambda L: float(np.abs(np.asarray(L) - now).max()))


def start_move(op: WsClient, srv: ServerThread, lengths_mm=None, heartbeat_s: float | None = 0.1, **kw):
    """Wait for a valid state, start the operator's heartbeats, start a move; returns the target."""
    op.state(lambda s: s["valid"] and s["mode"] in ("idle", "stopped"), timeout=8)
    n = srv.service.robot.n_actuators
    wait_for(lambda: srv.twin.valve_states() == "-" * n, 3)  # an e-stop's venting is over
    if lengths_mm is None:
        lengths_mm = far_lengths(srv)
    target = reachable_tip_mm(srv.service.robot, lengths_mm)
    if heartbeat_s:
        op.heartbeats(heartbeat_s)
    op.send({"type": "move", "position_mm": target, **kw})
    ev = op.recv_until(lambda m: m["type"] in ("event", "error") and m.get("kind") != "geometry", 5)
    assert ev["type"] == "event" and ev["kind"] == "move_started", ev
    return target


def wait_actuating(srv: ServerThread, t0: float, timeout: float = 4.0) -> bool:
    """Until a pulse was sent after ``t0`` (the move really actuates)."""
    return bool(wait_for(lambda: actuation_after(srv.twin, t0), timeout))


def start_actuating_move(op: WsClient, srv: ServerThread, **kw):
    """:func:`start_move`, then wait until the move really sends a pulse; returns the target."""
    t0 = time.monotonic()
    target = start_move(op, srv, **kw)
    assert wait_actuating(srv, t0), "the move sent no pulse"
    return target


def ensure_idle(srv: ServerThread, op: WsClient | None = None) -> None:
    """Leave the module's shared server stopped, e-stop reset, link ready, valves closed."""
    svc = srv.service
    if op is not None:
        op.stop_heartbeats()
    if svc.move is not None or svc.mode_api == "estop":
        c = WsClient(srv.ws_url, srv.token, "operator", name="cleanup")
        try:
            c.send({"type": "lease", "action": "acquire"})
            c.send({"type": "stop"})
            if svc.mode_api == "estop":
                time.sleep(0.05)
                c.send({"type": "reset"})
                wait_for(lambda: svc.mode_api != "estop", 3)
        finally:
            c.close()
    wait_for(
        lambda: (
            svc.link_api_state == "ready"
            and svc.move is None
            and srv.twin.valve_states() == "-" * svc.robot.n_actuators
        ),
        5,
    )


# ------------------------------------------------------------------------------ fixtures
import pytest  # noqa: E402


@pytest.fixture
def fault_server():
    """A fresh in-process ``softtwin serve --sim`` (twin behind a pty) per test: a fault test
    must start from a robot at rest, not from what the previous test left."""
    srv = ServerThread(["--no-record"]).start()
    yield srv
    srv.stop()


@pytest.fixture
def fault_clients(fault_server):
    """make(role="operator", **kw) -> WsClient on the module's server; closed, server left idle."""
    made: list[WsClient] = []

    def make(role: str = "operator", **kw):
        c = WsClient(fault_server.ws_url, kw.pop("token", fault_server.token), role, **kw)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()
    wait_for(lambda: not fault_server.service.clients, 2)
    ensure_idle(fault_server)
