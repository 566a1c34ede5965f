"""Trials of the attacks on the server (issue "safety and security holes"), shared by the fault
tests (a few trials each) and ``benchmarks/bench_attacks.py`` (the full counts).

Each trial runs on a real ``softtwin serve --sim`` (the twin behind a pty) with real WebSocket
clients; what reached the robot is read from the twin's received host frames.
"""

from __future__ import annotations

import random
import socket
import time
from dataclasses import dataclass, field

from faults_helpers import FAR_TARGETS, ServerThread, WsClient, actuation_after, ensure_idle, reachable_tip_mm, wait_for

#: One telemetry period at 50 Hz [s]: the allowance after a disconnect's instant.
TELEMETRY_PERIOD_S = 0.02


@dataclass
class OrphanFigures:
    """Outcome of :func:`orphan_move_trials`."""

    trials: int = 0
    started: int = 0  # trials with a pulse after the leave's instant (a move was sending)
    openings_after: int = 0  # INF/VNT frames at the robot after the disconnect + one period
    ownerless: int = 0  # moves found running without their operator
    worst_last_pulse_ms: float = 0.0  # the latest pulse after the disconnect's instant
    failures: list = field(default_factory=list)


def _leave(op: WsClient, how: str) -> float:
    """The operator leaves: ``close`` (TCP drop), ``handshake`` (WebSocket close) or ``release``."""
    t = time.monotonic()
    if how == "release":
        op.send({"type": "lease", "action": "release"})
    elif how == "close":
        op.ws.socket.shutdown(socket.SHUT_RDWR)
        op.ws.socket.close()
    else:
        op.close()
    return t


def orphan_move_trials(
    srv: ServerThread, n: int, seed: int = 0, hows=("close", "release", "handshake"), watch_s: float = 1.2
) -> OrphanFigures:
    """Move, then leave at a random time 0-50 ms later; every other trial a second operator
    takes the free lease at once and heartbeats naming no move (as the web client does).
    Counts the pulses that reached the robot later than one telemetry period after the leave,
    and the moves seen running (polled every 5 ms) without their operator."""
    rng = random.Random(seed)
    fig = OrphanFigures()
    svc = srv.service
    for k in range(n):
        how = hows[k % len(hows)]
        op = WsClient(srv.ws_url, srv.token, "operator", name=f"trial-{k}")
        heir = None
        try:
            assert op.welcome["role"] == "operator", op.welcome
            op.state(lambda s: s["valid"] and s["mode"] in ("idle", "stopped"), timeout=8)
            target = reachable_tip_mm(svc.robot, FAR_TARGETS[k % len(FAR_TARGETS)])
            op.send({"type": "move", "position_mm": target})
            time.sleep(rng.uniform(0.0, 0.05))
            t_leave = _leave(op, how)
            if k % 2:
                heir = WsClient(srv.ws_url, srv.token, "viewer", name=f"heir-{k}")
                heir.send({"type": "lease", "action": "acquire"})
                heir.heartbeats(0.05, move=None)
            fig.trials += 1
            deadline = time.monotonic() + watch_s
            ownerless = False
            while time.monotonic() < deadline:
                mv = svc.move
                if mv is not None and (mv.session not in svc.clients or svc.lease.holder != mv.session):
                    ownerless = True
                time.sleep(0.005)
            if ownerless:
                fig.ownerless += 1
                fig.failures.append((k, how, "ownerless"))
            pulses = actuation_after(srv.twin, t_leave)
            if pulses:
                fig.started += 1
                fig.worst_last_pulse_ms = max(fig.worst_last_pulse_ms, (pulses[-1][0] - t_leave) * 1e3)
            late = [(t, v) for t, v in pulses if t > t_leave + TELEMETRY_PERIOD_S]
            if late:
                fig.openings_after += len(late)
                fig.failures.append((k, how, "pulse", [(round((t - t_leave) * 1e3, 1), v) for t, v in late]))
        finally:
            op.close()
            if heir is not None:
                heir.close()
        wait_for(lambda: not svc.clients, 2)
        ensure_idle(srv)
    return fig


@dataclass
class ResetFigures:
    """Outcome of :func:`estop_reset_trials`."""

    trials: int = 0
    reached: int = 0
    outcomes: list = field(default_factory=list)  # (trial, kind, message)


def estop_reset_trials(
    srv: ServerThread,
    n: int,
    seed: int = 0,
    reset_max_s: float = 1.0,
    estop_s: tuple = (0.1, 2.0),
    first_mm: tuple = (47.0, 58.0),
) -> ResetFigures:
    """E-stop ``estop_s`` (uniform) after the start of a move to random lengths ``first_mm``,
    reset 0-``reset_max_s`` later, then move to a reachable target: did it get there?"""
    rng = random.Random(seed)
    fig = ResetFigures()
    svc = srv.service
    op = WsClient(srv.ws_url, srv.token, "operator", name="estop-reset")
    op.heartbeats(0.1)
    try:
        for k in range(n):
            op.received.clear()
            op.state(lambda s: s["valid"] and s["mode"] in ("idle", "stopped"), timeout=8)
            first = [rng.uniform(*first_mm) for _ in range(svc.robot.n_actuators)]
            op.send({"type": "move", "position_mm": reachable_tip_mm(svc.robot, first)})
            op.recv_until(lambda m: m["type"] in ("event", "error") and m.get("kind") != "geometry", 8)
            time.sleep(rng.uniform(*estop_s))
            op.send({"type": "estop"})
            op.recv_until(lambda m: m["type"] == "event" and m["kind"] == "estop", 3)
            time.sleep(rng.uniform(0.0, reset_max_s))
            op.send({"type": "reset"})
            op.recv_until(lambda m: m["type"] == "event" and m["kind"] == "reset", 5)
            second = [rng.uniform(47.0, 58.0) for _ in range(svc.robot.n_actuators)]
            op.state(lambda s: s["valid"], timeout=8)
            op.send({"type": "move", "position_mm": reachable_tip_mm(svc.robot, second)})
            end = op.recv_until(
                lambda m: (
                    (m["type"] == "event" and m["kind"] not in ("move_started", "estop", "reset", "geometry"))
                    or m["type"] == "error"
                ),
                30,
            )
            fig.trials += 1
            kind = end.get("kind") or end.get("code")
            fig.outcomes.append((k, kind, end["message"]))
            if kind == "reached":
                fig.reached += 1
    finally:
        op.close()
        ensure_idle(srv)
    return fig
