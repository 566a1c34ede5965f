"""Unit tests of softtwin.serial.protocol beyond the shared vectors: API, units, errors, buffers."""

from __future__ import annotations

import math
import pickle

import pytest

from softtwin.serial import protocol as p


def test_crc_check_value_is_29b1():
    assert p.crc16(b"123456789") == 0x29B1


def test_encode_builds_the_full_line_with_crc_and_lf():
    assert p.encode("INF", 1, 1, 0, 500) == b"INF 1 1 0 500*EB81\n"
    assert p.encode("HELLO", 0) == p.seal("HELLO 0")


@pytest.mark.parametrize(
    "args, match",
    [
        (("inf", 1), "verb 'inf'"),
        (("INFLATE", 1), "verb 'INFLATE'"),
        (("HB", -1), "seq -1 of HB"),
        (("HB", 65536), "seq 65536"),
        (("INF", 1, "a b"), r"field 0 of INF \('a b'\)"),
        (("INF", 1, 1, "x*"), "field 1 of INF"),
        (("INF", 1, ""), "field 0 of INF"),
        (("INF", 1, True), "bool"),
        (("XY", 1, "a" * 160, "b" * 100), "more than 255"),
        (("XY", 1, "a" * 161), "field 0 of XY"),
    ],
)
def test_encode_refuses_what_the_grammar_forbids(args, match):
    with pytest.raises(ValueError, match=match):
        p.encode(*args)


def test_frame_error_names_reason_detail_and_line():
    with pytest.raises(
        p.FrameError,
        match=r"^BAD_CHECKSUM: checksum 0000, body gives .* "
        r"in line b'HB 1\*0000\\n'",
    ) as err:
        p.parse_line(b"HB 1*0000\n")
    assert err.value.reason == p.BAD_CHECKSUM
    again = pickle.loads(pickle.dumps(err.value))
    assert (again.reason, again.line) == (err.value.reason, err.value.line)


def test_frame_error_says_where_the_bad_byte_is():
    with pytest.raises(p.FrameError, match="byte 0x00 at offset 2"):
        p.parse_line(b"IN\x00F 1*0000\n")


def test_grammar_error_says_what_is_wrong():
    with pytest.raises(p.FrameError, match="empty field 1"):
        p.parse_line(p.seal("INF 2 1  0"))
    with pytest.raises(p.FrameError, match="seq '01'"):
        p.parse_line(p.seal("HB 01"))


def test_parse_line_accepts_a_line_without_terminator_as_if_it_had_lf():
    assert p.parse_line(b"HB 1" + p.seal("HB 1")[4:-1]).verb == "HB"
    with pytest.raises(p.FrameError, match="TOO_LONG"):
        p.parse_line(p.seal("XY 1 " + "a" * 160 + " " + "b" * 84)[:-1])
    assert p.parse_line(p.seal("XY 1 " + "a" * 160 + " " + "b" * 83)[:-1]).verb == "XY"


def test_parse_line_rejects_text():
    with pytest.raises(TypeError, match="expects bytes"):
        p.parse_line("HB 1*0000\n")


def test_typed_host_frames_carry_wire_units_and_si():
    inf = p.InfFrame.from_si(7, 2, 1, 0.5)
    assert inf == p.InfFrame(7, 2, 1, 500) and inf.duration_s == 0.5
    assert inf.encode() == p.encode("INF", 7, 2, 1, 500)
    assert p.VntFrame.from_si(1, 1, 0, 1.7504).ms == 1750
    assert p.RateFrame(1, 50).period_s == pytest.approx(0.02)
    with pytest.raises(ValueError, match="not a finite number"):
        p.InfFrame.from_si(1, 1, 0, math.nan)


def test_tof_frame_gives_distance_in_metres_only_when_ok():
    tof = p.decode_firmware(p.parse_line(p.encode("TOF", 20, 5230, 1, 49, 0)))
    assert isinstance(tof, p.TofFrame)
    assert (tof.t_ms, tof.module, tof.mm, tof.status) == (5230, 1, 49, p.TofStatus.OK)
    assert tof.distance_m == pytest.approx(0.049) and tof.t_s == pytest.approx(5.23) and tof.ok
    bad = p.TofFrame(21, 5300, 1, 0, p.TofStatus.OUT_OF_RANGE)
    assert bad.distance_m is None and not bad.ok


def test_imu_frame_gives_radians_and_round_trips_from_si():
    imu = p.ImuFrame(1, 100, 2, -1250, 300, 3, 0)
    assert imu.roll_rad == pytest.approx(math.radians(-12.5))
    assert imu.pitch_rad == pytest.approx(math.radians(3.0))
    back = p.ImuFrame.from_si(1, 0.1, 2, imu.roll_rad, imu.pitch_rad)
    assert back == imu


def test_ver_frame_exposes_limits_in_seconds():
    ver = p.decode_firmware(p.parse_line(p.seal("VER 17 0 1 1.0.0 2 3,3 2000 6000 300")))
    assert ver.limits == p.RobotLimits()
    assert (ver.pulse_max_s, ver.fill_max_s, ver.watchdog_s) == (2.0, 6.0, 0.3)


def test_sta_frame_decodes_faults_valves_and_fills():
    sta = p.decode_firmware(p.parse_line(p.seal("STA 3 10 15 IV---- 1200,0,0,0,0,7 2")))
    assert sta.faults == 0x15
    assert sta.fault_flags == p.Fault.ESTOP | p.Fault.WATCHDOG | p.Fault.FILL_LIMIT
    assert sta.valves[0] == p.VALVE_INFLATING and sta.valves[1] == p.VALVE_VENTING
    assert sta.fills_s[0] == 1.2 and sta.rx_bad == 2
    assert sta.encode() == p.seal("STA 3 10 15 IV---- 1200,0,0,0,0,7 2")


def test_decode_command_refuses_with_reason_and_detail():
    r = p.decode_command(p.parse_line(p.encode("INF", 4, 3, 0, 500)), p.RobotLimits())
    assert r == p.Refusal(p.RANGE, 4, "INF: module 3 outside 1..2")
    r = p.decode_command(p.parse_line(p.encode("INF", 4, 1, 3, 500)))
    assert r.reason == p.RANGE and "actuator 3 outside 0..2 of module 1" in r.detail
    three = p.RobotLimits(3, (3, 4, 3), 1500, 5000, 250)
    assert isinstance(p.decode_command(p.parse_line(p.encode("INF", 4, 2, 3, 1500)), three), p.InfFrame)
    assert p.decode_command(p.parse_line(p.encode("VNT", 4, 2, 3, 1501)), three).reason == p.RANGE


def test_decode_frame_types_both_directions():
    assert isinstance(p.decode_frame(p.parse_line(p.encode("HB", 1))), p.HbFrame)
    assert isinstance(p.decode_frame(p.parse_line(p.encode("ACK", 1, 2))), p.AckFrame)
    with pytest.raises(p.FrameError, match="^UNKNOWN"):
        p.decode_frame(p.parse_line(p.encode("FOO", 1)))
    with pytest.raises(p.FrameError, match="^UNKNOWN"):
        p.TofFrame.from_frame(p.parse_line(p.encode("IMU", 1, 1, 1, 0, 0, 3, 0)))


def test_robot_limits_refuse_inconsistent_counts():
    with pytest.raises(ValueError, match="3 actuator counts for 2 modules"):
        p.RobotLimits(2, (3, 3, 3))
    with pytest.raises(ValueError, match=">= 3"):
        p.RobotLimits(1, (2,))
    assert p.RobotLimits().index(2, 1) == 4 and p.RobotLimits().total_actuators == 6


def test_line_assembler_resynchronises_at_lf_and_counts_oversized_lines():
    asm = p.LineAssembler()
    hb = p.encode("HB", 1)
    assert asm.feed(b"x" * 50) == [] and asm.pending == 50
    assert asm.feed(b"y" * (p.MAX_LINE - 50)) == [] and asm.discarding and asm.pending == 0
    assert asm.oversized == 1
    assert asm.feed(b"z" * 10_000) == [] and asm.pending == 0 and asm.oversized == 1
    assert asm.feed(b"\n" + hb + hb[:3]) == [hb] and asm.pending == 3
    assert asm.feed(hb[3:]) == [hb] and asm.lines == 2
    asm.feed(b"abc")
    asm.reset()
    assert asm.pending == 0 and asm.feed(hb) == [hb]


def test_line_assembler_keeps_a_line_of_exactly_max_line_bytes():
    line = p.seal("ABCDE 65535 " + "b" * 160 + " " + "c" * 76)
    assert len(line) == p.MAX_LINE
    for cut in (0, 1, 60, 254):
        asm = p.LineAssembler()
        assert asm.feed(line[:cut]) + asm.feed(line[cut:]) == [line]
    asm = p.LineAssembler()
    assert asm.feed(b"a" + line) == [] and asm.oversized == 1


def test_seq_window_classifies_new_duplicate_and_stale():
    w = p.SeqWindow()
    assert w.classify(5) == p.STALE  # no HELLO yet
    w.reset(65535)
    assert [w.classify(s) for s in (65535, 0, 32766, 32767, 40000)] == [p.DUPLICATE, p.NEW, p.NEW, p.STALE, p.STALE]
    w.accept(0)
    assert w.classify(32767) == p.NEW and w.classify(32768) == p.STALE
    assert p.seq_next(65535) == 0 and p.seq_delta(1, 65535) == 2


def test_seq_gap_counter_counts_lost_frames_across_wrap():
    c = p.SeqGapCounter()
    gaps = [c.observe(s) for s in (65533, 65534, 1, 2, 2, 1, 5)]
    assert gaps == [0, 0, 2, 0, 0, 0, 3] and c.lost == 5
    c.reset()
    assert c.observe(100) == 0


def test_command_gate_refuses_inflation_past_the_fill_limit():
    fills = {(1, 0): 5600}
    gate = p.CommandGate(p.RobotLimits(), fill_ms=lambda m, a: fills.get((m, a), 0))
    gate.handle_line(p.encode("HELLO", 0))
    assert gate.handle_line(p.encode("INF", 1, 1, 0, 401)).expect == "NAK LIMIT"
    assert gate.handle_line(p.encode("INF", 2, 1, 0, 400)).expect == "ACK"
    assert gate.handle_line(p.encode("VNT", 3, 1, 0, 2000)).expect == "ACK"


def test_command_gate_keeps_estop_while_the_input_is_pressed():
    pressed = [True]
    gate = p.CommandGate(estop_input=lambda: pressed[0])
    gate.handle_line(p.encode("HELLO", 0))
    gate.latch_estop()
    assert gate.handle_line(p.encode("RESET", 1)).expect == "NAK FAULT"
    assert gate.handle_line(p.encode("INF", 2, 1, 0, 100)).expect == "NAK FAULT"
    pressed[0] = False
    assert gate.handle_line(p.encode("RESET", 3)).expect == "ACK"
    assert gate.handle_line(p.encode("INF", 4, 1, 0, 100)).expect == "ACK"
