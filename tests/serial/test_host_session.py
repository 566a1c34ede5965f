"""HostSession, the sans-I/O host side of the serial protocol, over tables of byte streams.

Every test drives the session on an explicit clock: each step says when (seconds) bytes
arrived from the firmware (``rx``) or time passed (``tick``); what the session answers is
events and the bytes it queued for the firmware.
"""

from __future__ import annotations

import math

import pytest

from softtwin.serial import (
    CLOSED,
    CONNECTING,
    LOST,
    READY,
    REASON_CLOSED,
    REASON_LINK_LOST,
    REASON_NOT_READY,
    REASON_TIMEOUT,
    BootSeen,
    Closed,
    CommandDone,
    Connecting,
    HostSession,
    ImuSample,
    Lost,
    Ready,
    StatusSample,
    TofSample,
)
from softtwin.serial import protocol as p


# ----------------------------------------------------------------------------- firmware frames
def boot(seq: int = 0, cause: str = "POWER") -> bytes:
    return p.BootFrame(seq, "1.0.0", cause).encode()


def ver(ref: int, seq: int = 1, proto: int = 1, watchdog_ms: int = 300) -> bytes:
    return p.VerFrame(seq, ref, proto, "1.0.0", 2, (3, 3), 2000, 6000, watchdog_ms).encode()


def ack(ref: int, seq: int = 5) -> bytes:
    return p.AckFrame(seq, ref).encode()


def nak(ref: int, reason: str, seq: int = 5) -> bytes:
    return p.NakFrame(seq, ref, reason).encode()


def tof(seq: int, t_ms: int = 1000, module: int = 1, mm: int = 42, status: int = 0) -> bytes:
    return p.TofFrame(seq, t_ms, module, mm, status).encode()


def sta(seq: int, t_ms: int = 1000) -> bytes:
    return p.StaFrame(seq, t_ms, 0, "I-----", (500, 0, 0, 0, 0, 0), 0).encode()


GARBAGE = b"\x00\xff line noise\n" + b"A" * 300 + b"\n" + b"TOF 1 2 1 40 0*0000\n"


# ----------------------------------------------------------------------------- driving
def run(s: HostSession, steps) -> tuple[list, list[bytes]]:
    """Play ``steps`` [("rx", t_s, bytes) | ("tick", t_s)]; (events, lines sent)."""
    events, sent = [], []
    for kind, t, *data in steps:
        events += s.receive_bytes(data[0], t) if kind == "rx" else s.tick(t)
        sent += p.LineAssembler().feed(s.data_to_send())
    return events, sent


def verbs(lines: list[bytes]) -> list[str]:
    return [p.parse_line(line).verb for line in lines]


def kinds(events: list) -> list[str]:
    return [type(e).__name__ for e in events]


def ready_session(**kw) -> HostSession:
    """A session that saw BOOT at 0.05 s and VER at 0.1 s (its HELLO was seq 0)."""
    s = HostSession("test", **kw)
    s.connect(0.0)
    run(s, [("rx", 0.05, boot()), ("rx", 0.1, ver(0))])
    assert s.state == READY
    return s


# ----------------------------------------------------------------------------- handshake
HANDSHAKES = {
    "a BOOT then the VER of its HELLO make the session ready": dict(
        steps=[("rx", 0.1, boot()), ("rx", 0.2, ver(0))],
        state=READY,
        events=["BootSeen", "Ready"],
        sent=["HELLO"],
        reset_cause="POWER",
    ),
    "without a BOOT the HELLO waits for the boot time-out": dict(
        steps=[("tick", 1.999), ("tick", 2.0), ("rx", 2.1, ver(0))],
        state=READY,
        events=["Ready"],
        sent=["HELLO"],
        reset_cause=None,
    ),
    "nothing is sent before the BOOT or the boot time-out": dict(
        steps=[("tick", 0.5), ("rx", 0.6, tof(3)), ("tick", 1.9)], state=CONNECTING, events=["TofSample"], sent=[]
    ),
    "a VER cut into single bytes is reassembled": dict(
        steps=[("rx", 0.1, boot())] + [("rx", 0.2, bytes([b])) for b in ver(0)],
        state=READY,
        events=["BootSeen", "Ready"],
        sent=["HELLO"],
    ),
    "garbage before, between and after the frames is dropped and counted": dict(
        steps=[("rx", 0.1, GARBAGE + boot() + GARBAGE), ("rx", 0.2, GARBAGE + ver(0) + GARBAGE)],
        state=READY,
        events=["BootSeen", "Ready"],
        sent=["HELLO"],
        corrupt=12,
    ),
    "firmware of another protocol version is refused for good": dict(
        steps=[("rx", 0.1, boot()), ("rx", 0.2, ver(0, proto=2))],
        state=LOST,
        events=["BootSeen", "Lost"],
        sent=["HELLO"],
        fatal=True,
        error="speaks protocol 2, this host speaks 1",
    ),
    "a watchdog shorter than two heartbeats is refused for good": dict(
        steps=[("rx", 0.1, boot()), ("rx", 0.2, ver(0, watchdog_ms=199))],
        state=LOST,
        events=["BootSeen", "Lost"],
        sent=["HELLO"],
        fatal=True,
        error="watchdog 199 ms is shorter than two heartbeat periods (0.1 s)",
    ),
    "a watchdog of two heartbeats is enough": dict(
        steps=[("rx", 0.1, boot()), ("rx", 0.2, ver(0, watchdog_ms=200))],
        state=READY,
        events=["BootSeen", "Ready"],
        sent=["HELLO"],
    ),
    "a VER answering another HELLO is ignored": dict(
        steps=[("rx", 0.1, boot()), ("rx", 0.2, ver(7))], state=CONNECTING, events=["BootSeen"], sent=["HELLO"]
    ),
    "no VER: three HELLOs half a second apart, then lost": dict(
        steps=[("rx", 0.0, boot()), ("tick", 0.499), ("tick", 0.5), ("tick", 1.0), ("tick", 1.5)],
        state=LOST,
        events=["BootSeen", "Lost"],
        sent=["HELLO"] * 3,
        error="no VER answer to 3 HELLO",
    ),
    "a BOOT during the handshake starts it again": dict(
        steps=[("rx", 0.1, boot()), ("rx", 0.2, boot(0, "EXT")), ("rx", 0.3, ver(0)), ("rx", 0.4, ver(1))],
        state=READY,
        events=["BootSeen", "BootSeen", "Ready"],
        sent=["HELLO", "HELLO"],
        reset_cause="EXT",
    ),
    "ACKs and NAKs during the handshake are late replies": dict(
        steps=[("rx", 0.1, boot() + ack(0) + nak(3, p.STALE))],
        state=CONNECTING,
        events=["BootSeen"],
        sent=["HELLO"],
        late=2,
    ),
}


@pytest.mark.parametrize("case", HANDSHAKES.values(), ids=HANDSHAKES.keys())
def test_the_handshake_over_a_table_of_byte_streams(case):
    s = HostSession("test")
    assert s.connect(0.0) == []  # it was connecting already: no state change
    events, sent = run(s, case["steps"])
    assert (s.state, kinds(events), verbs(sent)) == (case["state"], case["events"], case["sent"])
    seqs = [p.parse_line(line).seq for line in sent]
    assert seqs == list(range(len(seqs))), "host frames are numbered 0, 1, 2, ..."
    assert s.fatal == case.get("fatal", False)
    assert case.get("error", "") in s.last_error
    if s.state == READY:
        info = s.info
        assert info.reset_cause == case.get("reset_cause", info.reset_cause)
        assert (info.modules, info.actuators, info.pulse_max_s, info.limits.modules) == (2, (3, 3), 2.0, 2)
    assert s.counters.frames_corrupt == case.get("corrupt", 0)
    assert s.counters.late_replies == case.get("late", 0)


def test_an_incompatible_firmware_is_never_connected_again():
    s = HostSession("test")
    s.connect(0.0)
    run(s, [("rx", 0.1, boot()), ("rx", 0.2, ver(0, proto=9))])
    assert s.connect(1.0) == [] and s.state == LOST
    assert run(s, [("tick", 5.0), ("rx", 5.1, boot()), ("tick", 10.0)])[1] == []


# ----------------------------------------------------------------------------- a ready session
def inf_sent_at_0_3(s: HostSession):
    data, cmd = s.command("INF", (1, 0, 0.5), 0.3)
    assert data == p.InfFrame(1, 1, 0, 500).encode() and cmd.seq == 1 and not cmd.done
    return cmd


SESSIONS = {
    "an ACK answers the command": dict(
        steps=[("rx", 0.31, ack(1))], result=(True, "", True), events=["CommandDone"], latency=0.01
    ),
    "a NAK refuses it with the firmware's reason": dict(
        steps=[("rx", 0.32, nak(1, p.FAULT))],
        result=(False, p.FAULT, True),
        events=["CommandDone"],
        latency=0.02,
        detail="INF 1 refused: FAULT",
    ),
    "an ACK for an unknown sequence number answers nothing": dict(
        steps=[("rx", 0.31, ack(99)), ("rx", 0.32, ack(0))], result=None, events=[], late=2
    ),
    "no answer: it times out after command_timeout_s": dict(
        steps=[("tick", 0.799), ("tick", 0.8)],
        result=(False, REASON_TIMEOUT, False),
        events=["CommandDone"],
        latency=0.5,
        sent=["HB"],
        detail="no answer to INF 1 in 0.5 s",
    ),
    "an ACK after the time-out is only counted": dict(
        steps=[("tick", 0.8), ("rx", 0.9, ack(1))],
        result=(False, REASON_TIMEOUT, False),
        events=["CommandDone"],
        late=1,
        sent=["HB"],
    ),
    "garbage around the ACK changes nothing": dict(
        steps=[("rx", 0.31, GARBAGE + ack(1) + GARBAGE)], result=(True, "", True), events=["CommandDone"], corrupt=6
    ),
    "a BOOT mid-session fails it, loses the link and handshakes again without resending": dict(
        steps=[("rx", 0.35, boot(0, "WDT")), ("rx", 0.4, ver(2)), ("tick", 0.5)],
        result=(False, REASON_LINK_LOST, False),
        detail="board reset (WDT)",
        events=["BootSeen", "CommandDone", "Lost", "Connecting", "Ready"],
        sent=["HELLO", "HB"],
        lost=1,
        reconnects=1,
    ),
    "silence: lost after silence_timeout_s without a valid frame, the command with it": dict(
        steps=[("rx", 0.35, GARBAGE), ("tick", 1.1), ("tick", 1.11)],
        result=(False, REASON_LINK_LOST, False),
        events=["CommandDone", "CommandDone", "Lost"],
        detail="silence: no valid frame for 1.01 s",
        lost=2,
        command_timeout_s=2.0,
        sent=["HB"],
        corrupt=3,
        also_pending=True,
    ),
}


@pytest.mark.parametrize("case", SESSIONS.values(), ids=SESSIONS.keys())
def test_a_ready_session_over_a_table_of_byte_streams(case):
    s = ready_session(command_timeout_s=case.get("command_timeout_s", 0.5))
    cmd = inf_sent_at_0_3(s)
    extra = s.command("CLOSE", (), 0.3)[1] if case.get("also_pending") else None
    events, sent = run(s, case["steps"])
    assert kinds(events) == case["events"]
    assert verbs(sent) == case.get("sent", []), "a command sent before a loss was sent again"
    if case["result"] is None:
        assert not cmd.done and s.pending == (cmd,)
    else:
        r = cmd.result
        assert (r.ok, r.reason, r.confirmed, r.seq) == (*case["result"], 1)
        assert case.get("detail", "") in r.detail and s.pending == ()
        assert r.latency_s == pytest.approx(case.get("latency", r.latency_s))
        assert next(e.result for e in events if isinstance(e, CommandDone)) is r
    if extra is not None:
        assert extra.result.reason == REASON_LINK_LOST
    c = s.counters
    assert (c.late_replies, c.lost_commands, c.reconnects, c.frames_corrupt) == (
        case.get("late", 0),
        case.get("lost", 0),
        case.get("reconnects", 0),
        case.get("corrupt", 0),
    )


MALFORMED = {
    "a flipped bit": (lambda line: line[:4] + bytes([line[4] ^ 0x01]) + line[5:], "corrupt"),
    "no checksum": (lambda line: line.split(b"*")[0] + b"\n", "corrupt"),
    "a lower-case checksum": (lambda line: line.lower(), "corrupt"),
    "a NUL byte": (lambda line: b"\x00" + line, "corrupt"),
    "not ASCII": (lambda line: b"\xc3\xa9" + line, "corrupt"),
    "longer than MAX_LINE": (lambda line: b"X" * p.MAX_LINE + line, "corrupt"),
    "CR LF line end": (lambda line: line[:-1] + b"\r\n", "ok"),
    "an unknown verb": (lambda line: p.seal("XYZ 5 1"), "invalid"),
    "a host verb echoed back": (lambda line: p.HelloFrame(5).encode(), "invalid"),
    "an ACK without its ref": (lambda line: p.seal("ACK 5"), "invalid"),
    "a NAK with an unknown reason": (lambda line: p.seal("NAK 5 1 NOPE"), "invalid"),
    "a BOOT with an unknown reset cause": (lambda line: p.seal("BOOT 5 1.0 SOLAR"), "invalid"),
    "a TOF with a negative distance": (lambda line: p.seal("TOF 5 1000 1 -4 0"), "invalid"),
}


@pytest.mark.parametrize("mangle, kind", MALFORMED.values(), ids=MALFORMED.keys())
def test_a_malformed_answer_is_counted_and_answers_nothing(mangle, kind):
    s = ready_session()
    cmd = inf_sent_at_0_3(s)
    before = s.counters.copy()
    events = s.receive_bytes(mangle(ack(1)), 0.31)
    c = s.counters
    if kind == "ok":  # tolerated framing: the answer counts
        assert cmd.result.ok and kinds(events) == ["CommandDone"]
        return
    assert events == [] and not cmd.done and s.state == READY
    assert (c.frames_corrupt - before.frames_corrupt, c.frames_invalid - before.frames_invalid) == (
        (1, 0) if kind == "corrupt" else (0, 1)
    )
    assert s.receive_bytes(ack(1), 0.32) and cmd.result.ok, "the next valid frame is read"


# ----------------------------------------------------------------------------- local refusals
REFUSED = {
    "module 3 of two": (("INF", (3, 0, 0.5)), p.RANGE, "module 3 outside 1..2"),
    "actuator 3 of three": (("INF", (1, 3, 0.5)), p.RANGE, "actuator 3 outside 0..2"),
    "a pulse longer than pulse_max": (("VNT", (2, 2, 2.5)), p.RANGE, "pulse 2500 ms outside"),
    "a pulse of 0 ms": (("INF", (1, 0, 0.0)), p.RANGE, "pulse 0 ms outside"),
    "a pulse rounding to 0 ms": (("INF", (1, 0, 0.0004)), p.RANGE, "pulse 0 ms"),
    "a rate of 0 Hz": (("RATE", (0,)), p.RANGE, "rate 0 Hz outside 1..100"),
    "a rate of 101 Hz": (("RATE", (101,)), p.RANGE, "rate 101 Hz"),
}


@pytest.mark.parametrize("command, reason, detail", REFUSED.values(), ids=REFUSED.keys())
def test_commands_outside_the_firmwares_limits_are_refused_locally(command, reason, detail):
    s = ready_session()
    data, cmd = s.command(*command, now_s=0.3)
    r = cmd.result
    assert (data, r.ok, r.reason, r.seq, r.confirmed) == (b"", False, reason, None, False)
    assert detail in r.detail and s.pending == () and s.data_to_send() == b""


@pytest.mark.parametrize(
    "command, error, match",
    [
        (("INF", ("1", 0, 0.5)), TypeError, "module '1' must be an int"),
        (("VNT", (1, True, 0.5)), TypeError, "actuator True"),
        (("INF", (1, 0, math.nan)), ValueError, "duration_s nan"),
        (("INF", (1, 0)), TypeError, "must be \\(module, actuator, duration_s\\)"),
        (("RATE", (2.5,)), TypeError, "hz 2.5 must be an int"),
        (("CLOSE", (1,)), TypeError, "takes no args"),
        (("HELLO", ()), ValueError, "verb 'HELLO' is not one of"),
    ],
    ids=[
        "module str",
        "actuator bool",
        "duration nan",
        "two args",
        "rate float",
        "close args",
        "hello is the session's",
    ],
)
def test_malformed_commands_raise_before_anything_is_sent(command, error, match):
    s = ready_session()
    with pytest.raises(error, match=match):
        s.command(*command, now_s=0.3)
    assert s.pending == () and s.data_to_send() == b""


def test_commands_before_the_handshake_and_after_close_are_not_sent():
    s = HostSession("test")
    assert s.command("INF", (1, 0, 0.1), 0.0)[1].result.reason == REASON_NOT_READY
    assert "no handshake yet" in s.command("INF", (1, 0, 0.1), 0.0)[1].result.detail
    assert s.command("ESTOP", (), 0.0)[1].result.detail == "link is connecting"
    assert kinds(s.close(0.0)) == ["Closed"] and s.state == CLOSED
    assert s.command("CLOSE", (), 0.0)[1].result.reason == REASON_CLOSED
    assert s.close(1.0) == [] and s.tick(9.0) == [] and s.connect(9.0) == []


# ----------------------------------------------------------------------------- timers
def test_heartbeats_every_period_and_no_burst_after_a_stall():
    s = ready_session()
    assert s.next_deadline_s() == pytest.approx(0.2)
    _, sent = run(s, [("tick", 0.19), ("tick", 0.2), ("tick", 0.25), ("tick", 0.3)])
    assert verbs(sent) == ["HB", "HB"] and s.counters.heartbeats == 2
    _, sent = run(s, [("rx", 2.0, tof(3)), ("tick", 2.0)])  # 1.7 s late: one HB, not 17
    assert verbs(sent) == ["HB"] and s.next_deadline_s() == pytest.approx(2.1)


def test_a_slower_telemetry_rate_allows_a_longer_silence():
    s = ready_session()
    _, cmd = s.command("RATE", (1,), 0.2)
    s.receive_bytes(ack(cmd.seq), 0.21)
    assert cmd.result.ok and s.rate_hz == 1
    assert kinds(s.tick(3.2)) == [] and s.state == READY  # 2.99 s: under 3 periods of 1 Hz
    assert kinds(s.tick(3.3)) == ["Lost"] and "silence" in s.last_error


def test_a_pending_command_sets_the_next_deadline():
    s = ready_session()
    s.receive_bytes(tof(3), 0.15)
    _, cmd = s.command("CLOSE", (), 0.15, timeout_s=0.02)
    assert s.next_deadline_s() == pytest.approx(0.17)
    assert kinds(s.tick(0.17)) == ["CommandDone"] and cmd.result.reason == REASON_TIMEOUT


# ----------------------------------------------------------------------------- losses
def test_a_loss_reported_by_the_driver_fails_pending_commands_and_nothing_is_resent():
    s = ready_session()
    cmd = inf_sent_at_0_3(s)
    events = s.lose("read failed: unplugged", 0.4)
    assert kinds(events) == ["CommandDone", "Lost"] and cmd.result.reason == REASON_LINK_LOST
    assert s.lose("cannot open", 0.5) == [] and s.last_error == "cannot open"
    assert isinstance(s.connect(1.0)[0], Connecting) and s.state == CONNECTING
    events, sent = run(s, [("rx", 1.1, boot()), ("rx", 1.2, ver(2)), ("rx", 1.21, ack(1))])
    assert kinds(events) == ["BootSeen", "Ready"] and verbs(sent) == ["HELLO"]
    assert events[1].reconnected and s.counters.reconnects == 1 and s.counters.late_replies == 1


def test_close_fails_pending_commands_with_closed():
    s = ready_session()
    cmd = inf_sent_at_0_3(s)
    events = s.close(0.4)
    assert [type(e) for e in events] == [CommandDone, Closed]
    assert (cmd.result.reason, cmd.result.latency_s) == (REASON_CLOSED, pytest.approx(0.1))


# ----------------------------------------------------------------------------- telemetry
def test_telemetry_in_si_on_the_unwrapped_firmware_clock():
    s = ready_session()
    top = p.T_MS_MOD
    imu = p.ImuFrame.from_si(3, (top - 10) / 1e3, 2, 0.1, -0.2).encode()
    stream = tof(2, top - 20, mm=42) + imu + sta(4, 10) + tof(8, 5, module=2, status=p.TofStatus.TIMEOUT)
    events = s.receive_bytes(stream, 0.15)
    assert [type(e) for e in events] == [TofSample, ImuSample, StatusSample, TofSample]
    t, imu, st, t2 = events
    assert (t.module, t.distance_m, t.ok, t.host_t_s, t.seq) == (1, 0.042, True, 0.15, 2)
    assert (imu.module, imu.roll_rad, imu.pitch_rad) == (2, pytest.approx(0.1, abs=1e-4), pytest.approx(-0.2, abs=1e-4))
    assert (st.valves, st.fills_s, s.last_status) == ("I-----", (0.5,) + (0.0,) * 5, st)
    assert t2.distance_m is None and not t2.ok
    assert [e.t_s for e in events] == pytest.approx(
        [(top - 20) / 1e3, (top - 10) / 1e3, (top + 10) / 1e3, (top + 5) / 1e3]
    )
    assert s.counters.frames_dropped == 3  # seq 4 -> 8


def test_events_are_plain_data_with_their_state():
    assert (Ready.state, Lost.state, Connecting.state, Closed.state) == (READY, LOST, CONNECTING, CLOSED)
    assert BootSeen("EXT", "1.0", 0.5) == BootSeen("EXT", "1.0", 0.5)
