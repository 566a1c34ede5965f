"""LegacyLink against a fake original PETER board behind a pseudo-terminal."""

from __future__ import annotations

import math
import time

import pytest
from fake_firmware import FakeLegacyBoard, Pty

from softtwin.serial import link as L
from softtwin.serial import protocol as p
from softtwin.serial.legacy import LegacyLink
from softtwin.serial.protocol import VENT_RATIO

FAST = dict(boot_s=0.15, poll_hz=25, silence_timeout_s=0.4, reconnect_delay_s=0.05)


def wait_for(cond, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.fixture
def board():
    pty = Pty.open()
    fake = FakeLegacyBoard(pty).start()
    yield fake
    fake.stop()
    pty.close()


@pytest.fixture
def legacy(board):
    got: list = []
    link = LegacyLink(board.pty.path, on_telemetry=got.append, **FAST)
    link.got = got  # type: ignore[attr-defined]
    yield link
    link.close()


def test_legacy_link_sends_nothing_during_the_arduino_boot(board, legacy):
    t0 = time.monotonic()
    assert legacy.open()
    assert wait_for(lambda: board.received)
    assert board.received[0][0] - t0 >= 0.14 and board.received[0][1].strip() == b"M"
    assert legacy.info.proto == 0 and legacy.info.watchdog_s == 0.0


def test_legacy_link_delivers_imu_euler_angles_in_radians(board, legacy):
    assert legacy.open()
    assert wait_for(lambda: {s.module for s in legacy.got} == {1, 2})
    s2 = next(s for s in legacy.got if s.module == 2)
    assert isinstance(s2, L.ImuSample)
    assert s2.roll_rad == pytest.approx(math.radians(3.0))
    assert s2.pitch_rad == pytest.approx(math.radians(-4.5))
    assert s2.t_s == s2.host_t_s and s2.calib == -1 and s2.ok
    assert not any(isinstance(s, L.TofSample) for s in legacy.got)


def test_legacy_link_accepts_one_answer_line_per_module(board):
    board.per_line = True
    link = LegacyLink(board.pty.path, **FAST)
    try:
        assert link.open()
        assert wait_for(lambda: len(link.telemetry) >= 4)
        got = link.telemetry.drain()
        assert {s.module for s in got} == {1, 2} and link.counters.frames_corrupt == 0
    finally:
        link.close()


def test_legacy_commands_use_valves_0_to_5_and_are_unconfirmed(board, legacy):
    assert legacy.open()
    r = legacy.inflate(2, 1, 0.2)
    assert (r.ok, r.confirmed, r.reason) == (True, False, L.REASON_UNCONFIRMED)
    assert "no acknowledgement" in r.detail
    assert legacy.vent(2, 1, 0.7).ok
    assert legacy.inflate(1, 0, 0.05).ok

    def commands():  # the legacy polls ("M") come in between
        return [ln.strip() for ln in board.lines() if ln.strip() != b"M"]

    assert wait_for(lambda: len(commands()) >= 3)
    assert commands() == [b"f,4,200", b"e,4,700", b"f,0,50"]


def test_legacy_vent_shorter_than_3_5_times_the_fill_is_refused(board, legacy):
    assert legacy.open()
    assert legacy.inflate(1, 2, 0.2).ok
    short = legacy.vent(1, 2, 0.5)
    assert (short.ok, short.reason) == (False, p.RANGE)
    assert "vent at least 700 ms" in short.detail
    assert legacy.vent(1, 1, 0.1).ok  # another actuator: never filled
    assert legacy.vent(1, 2, 0.2 * VENT_RATIO).ok
    assert legacy.vent(1, 2, 0.1).ok  # matched: free again
    assert legacy.inflate(1, 2, 1.0).ok
    capped = legacy.vent(1, 2, 2.0)  # 3.5 s would exceed pulse_max: capped
    assert capped.ok
    time.sleep(0.05)
    assert b"e,2,500" not in [ln.strip() for ln in board.lines()]


def test_legacy_pulses_are_bounded_and_the_fill_limit_is_kept_on_the_host(board, legacy):
    assert legacy.open()
    for bad in (legacy.inflate(1, 0, 0.0), legacy.inflate(1, 0, 2.5), legacy.inflate(3, 0, 1), legacy.inflate(1, 3, 1)):
        assert (bad.ok, bad.reason) == (False, p.RANGE)
    assert all(legacy.inflate(1, 0, 2.0).ok for _ in range(3))
    over = legacy.inflate(1, 0, 0.001)
    assert (over.ok, over.reason) == (False, p.LIMIT)
    assert legacy.fills_s[0] == pytest.approx(6.0)
    assert legacy.vent(1, 0, 2.0).ok and legacy.fills_s[0] == pytest.approx(6.0 - 2.0 / 3.5)
    time.sleep(0.05)
    cmds = [ln.strip() for ln in board.lines() if ln.strip() != b"M"]
    assert all(0 < int(c.split(b",")[2]) <= 2000 for c in cmds)


def test_legacy_estop_vents_everything_for_the_longest_pulse_and_latches(board, legacy):
    assert legacy.open()
    assert legacy.inflate(1, 0, 0.3).ok
    r = legacy.estop()
    assert r.ok and not r.confirmed
    assert wait_for(lambda: sum(ln.startswith(b"e,") for ln in board.lines()) == 6)
    vents = sorted(ln.strip() for ln in board.lines() if ln.startswith(b"e,"))
    assert vents == [b"e,%d,2000" % v for v in range(6)]
    assert legacy.inflate(1, 0, 0.1).reason == p.FAULT
    assert legacy.close_all().reason == L.REASON_UNSUPPORTED
    assert legacy.reset_faults().ok and legacy.inflate(1, 0, 0.1).ok


def test_legacy_link_survives_garbage_and_reconnects_after_silence(board, legacy):
    states: list = []
    legacy._on_state = states.append
    assert legacy.open()
    board.write(b"\x00\xff garbage,1,2\r\n" + b"9" * 1000 + b"\r\n1.0,nan,2\r\n")
    assert wait_for(lambda: legacy.counters.frames_corrupt >= 3)
    assert legacy.state == L.READY
    board.silent = True
    assert legacy.wait_state(L.LOST, 1.5)
    assert legacy.inflate(1, 0, 0.1).reason == L.REASON_NOT_READY
    board.silent = False
    assert legacy.wait_state(L.READY, 2.0)
    assert L.LOST in states and legacy.inflate(1, 0, 0.1).ok
