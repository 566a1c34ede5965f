#!/usr/bin/env python3
"""Write ``vectors.json``, the shared test vectors of serial protocol v1.

Standalone on purpose (standard library only, its own bitwise CRC): the expectations below are
written by hand from ``README.md``, never computed by the implementations under test. Only the
CRCs of the lines are computed here. Run ``python3 protocol/serial/make_vectors.py`` after an
edit and commit both files; ``tests/protocol/test_vectors.py`` fails when they disagree.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
MAX_LINE = 255  # bytes of a line, CR and LF included (README.md)
MAX_FIELD = 160  # characters of a field

SCHEMA = (
    "Shared vectors of softtwin serial protocol v1 (README.md). Top level: 'schema' (this text), "
    "'version' (protocol version, int), 'max_line' (longest line in bytes, CR and LF "
    "included), 'max_field' (longest field in characters), 'robot' (one flat object: the robot configuration the "
    "'commands' and 'sessions' sections assume), then sections, each a list of flat objects "
    "whose values are strings, ints or booleans only. "
    "Bytes: every vector carries 'line_hex' (or 'stream_hex' / 'data_hex'): the exact bytes, as "
    "upper-case hex, two digits per byte. Vectors whose bytes are printable ASCII plus CR/LF "
    "also carry 'line' ('stream', 'data') with the same bytes as a JSON string, for reading; "
    "use the hex field. "
    "Sections: "
    "'crc': {data, data_hex, crc}: CRC-16/CCITT-FALSE of the bytes, 4 upper-case hex digits. "
    "'framing': {name, line, line_hex, valid, reason, verb, seq, fields, nfields}: one complete "
    "line as a line reader hands it to the frame parser (terminator included). valid=true: "
    "'verb', 'seq' (int) and 'fields' (the fields joined by single spaces, '' for none; "
    "'nfields' their count) are what the parser yields and reason=''. valid=false: the line is "
    "dropped and 'reason' is the first failing check: TOO_LONG, NON_PRINTABLE, NO_CHECKSUM, "
    "BAD_CHECKSUM_FORMAT, BAD_CHECKSUM, GRAMMAR. "
    "'commands': {name, line, line_hex, expect}: one host line sent to a firmware that has just "
    "booted and received 'HELLO 0' (so last=0, no fault, every fill 0): 'expect' is its answer: "
    "'ACK', 'NAK <REASON>', 'VER' (answered by VER), 'NONE' (valid, not answered: HB) or "
    "'DROP' (framing error: not answered, rx_bad + 1). An answer's ref is always the seq of the "
    "line. Each vector starts from that same state. "
    "'sessions': {session, step, line, line_hex, expect, executed}: lines sent in 'step' order "
    "to a firmware that has just booted (no HELLO yet), one firmware per 'session'; 'expect' as "
    "in 'commands'; 'executed' is true when the command is carried out (false for duplicates, "
    "refusals, drops, HB). "
    "'streams': {name, stream, stream_hex, valid, dropped, verbs}: bytes fed to a line reader "
    "in one piece: 'valid' frames parse, 'dropped' lines are dropped (framing errors and "
    "oversized lines, which all end in LF here), 'verbs' = the verbs of the valid frames in "
    "order, comma separated. A trailing part without LF is neither (still pending). "
    "'telemetry': {name, line, line_hex, expect}: a framing-valid firmware->host line and the "
    "host's decoding: 'OK', or the error 'UNKNOWN' (not a firmware verb), 'SYNTAX' (field count "
    "or form), 'RANGE' (a value outside its fixed range)."
)

ROBOT = {
    "modules": 2,
    "actuators": "3,3",
    "pulse_max_ms": 2000,
    "fill_max_ms": 6000,
    "watchdog_ms": 300,
    "rate_min_hz": 1,
    "rate_max_hz": 100,
    "note": "PETER: 2 modules x 3 actuators; modules 1..2, actuators 0..2, pulses 1..2000 ms",
}


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE, bit by bit (independent of softtwin.serial.protocol)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def seal(body: str | bytes, end: bytes = b"\n") -> bytes:
    raw = body.encode("latin-1") if isinstance(body, str) else body
    return raw + b"*%04X" % crc16(raw) + end


def readable(data: bytes) -> str | None:
    if all(0x20 <= b <= 0x7E or b in (0x0A, 0x0D) for b in data):
        return data.decode("ascii")
    return None


def with_bytes(entry: dict, data: bytes, key: str = "line") -> dict:
    text = readable(data)
    out = {k: v for k, v in entry.items() if k in ("name", "session", "step")}
    if text is not None:
        out[key] = text
    out[key + "_hex"] = data.hex().upper()
    out.update({k: v for k, v in entry.items() if k not in out})
    return out


def sized(total: int, end: bytes = b"\n") -> str:
    """A framing-valid body whose sealed line is exactly ``total`` bytes with ``end``."""
    rest = total - len("ABCDE 65535 ") - MAX_FIELD - 1 - len("*XXXX") - len(end)
    assert rest >= 1, total
    return "ABCDE 65535 " + "b" * MAX_FIELD + " " + "c" * rest


def flip_checksum(line: bytes) -> bytes:
    """Flip one bit of a checksum digit such that it stays an upper-case hex digit."""
    star = line.rindex(b"*")
    for i in range(star + 1, star + 5):
        for bit in range(4):
            c = line[i] ^ (1 << bit)
            if chr(c) in "0123456789ABCDEF":
                return flip(line, i, bit)
    raise AssertionError(line)


def flip(line: bytes, index: int, bit: int) -> bytes:
    b = bytearray(line)
    b[index] ^= 1 << bit
    return bytes(b)


# --------------------------------------------------------------------------- framing


def framing() -> list[dict]:
    v: list[dict] = []

    def ok(name: str, body: str, end: bytes = b"\n") -> None:
        parts = body.split(" ")
        v.append(
            with_bytes(
                {
                    "name": name,
                    "valid": True,
                    "reason": "",
                    "verb": parts[0],
                    "seq": int(parts[1]),
                    "fields": " ".join(parts[2:]),
                    "nfields": len(parts) - 2,
                },
                seal(body, end),
            )
        )

    def bad(name: str, line: bytes, reason: str) -> None:
        v.append(
            with_bytes(
                {"name": name, "valid": False, "reason": reason, "verb": "", "seq": 0, "fields": "", "nfields": 0}, line
            )
        )

    # valid frames of every verb, both directions
    ok("host_hello", "HELLO 0")
    ok("host_hb", "HB 1")
    ok("host_inf", "INF 2 1 0 500")
    ok("host_vnt", "VNT 3 2 2 1750")
    ok("host_close", "CLOSE 4")
    ok("host_estop", "ESTOP 5")
    ok("host_reset", "RESET 6")
    ok("host_rate", "RATE 7 50")
    ok("fw_boot", "BOOT 0 1.0.0 POWER")
    ok("fw_ver", "VER 17 0 1 1.0.0 2 3,3 2000 6000 300")
    ok("fw_ack", "ACK 19 1")
    ok("fw_nak", "NAK 20 7 RANGE")
    ok("fw_tof", "TOF 21 5230 1 49 0")
    ok("fw_imu_negative", "IMU 22 5231 2 -1250 300 3 0")
    ok("fw_sta_idle", "STA 18 5123 0 ------ 0,0,0,0,0,0 0")
    ok("fw_sta_full_fills", "STA 23 4294967295 1F IV-I-V 6000,6000,6000,6000,6000,6000 4294967295")
    ok("seq_max", "HB 65535")
    ok("unknown_verb_is_framing_valid", "FOO 3 x y")
    ok("negative_field_is_framing_valid", "INF 9 1 0 -5")
    ok("leading_zero_field_is_framing_valid", "INF 10 1 0 0500")
    ok("crlf_tolerated", "INF 11 1 0 500", b"\r\n")
    ok("field_160_chars", "XY 1 " + "a" * MAX_FIELD)
    ok("exactly_255_bytes", sized(MAX_LINE))
    ok("exactly_255_bytes_with_crlf", sized(MAX_LINE, b"\r\n"), b"\r\n")
    assert len(v[-2]["line"]) == MAX_LINE and len(v[-1]["line"]) == MAX_LINE
    ok("longer_than_120_bytes", "ABCDE 65535 " + "d" * 103)
    assert len(v[-1]["line"]) == 121

    inf = seal("INF 2 1 0 500")
    # oversized
    bad("256_bytes", seal(sized(MAX_LINE + 1)), "TOO_LONG")
    bad("256_bytes_with_crlf", seal(sized(MAX_LINE + 1, b"\r\n"), b"\r\n"), "TOO_LONG")
    bad("300_bytes_garbage", b"\x00\xff" * 100 + b"x" * 99 + b"\n", "TOO_LONG")
    # corrupted: one flipped bit
    bad("flipped_bit_in_value", flip(inf, 12, 0), "BAD_CHECKSUM")  # 500 -> 501
    bad("flipped_bit_in_module", flip(inf, 6, 1), "BAD_CHECKSUM")  # 1 -> 3
    bad("flipped_bit_in_checksum", flip_checksum(inf), "BAD_CHECKSUM")
    bad("flipped_high_bit", flip(inf, 4, 7), "NON_PRINTABLE")
    bad("flipped_bit_makes_star_a_plus", flip(inf, 13, 0), "NO_CHECKSUM")
    bad("flipped_bit_in_space", flip(inf, 3, 3), "BAD_CHECKSUM")
    bad("wrong_checksum", b"HB 1*0000\n", "BAD_CHECKSUM")
    bad("checksum_of_other_frame", b"HB 2" + seal("HB 1")[4:], "BAD_CHECKSUM")
    # checksum format
    lower = seal("INF 2 1 0 500").decode()
    bad("lower_case_checksum", lower.replace(lower[-5:-1], lower[-5:-1].lower()).encode(), "BAD_CHECKSUM_FORMAT")
    assert any(c.isalpha() for c in lower[-5:-1]), lower
    bad("checksum_3_digits", inf[:-2] + b"\n", "BAD_CHECKSUM_FORMAT")
    bad("checksum_5_digits", inf[:-1] + b"0\n", "BAD_CHECKSUM_FORMAT")
    bad("star_without_checksum", b"INF 2 1 0 500*\n", "BAD_CHECKSUM_FORMAT")
    bad("checksum_with_space", inf[:-1] + b" \n", "BAD_CHECKSUM_FORMAT")
    # truncated
    bad("cut_before_star", b"INF 2 1 0 500\n", "NO_CHECKSUM")
    bad("cut_in_body", b"INF 2 1 0 5\n", "NO_CHECKSUM")
    bad("empty_line", b"\n", "NO_CHECKSUM")
    bad("empty_crlf_line", b"\r\n", "NO_CHECKSUM")
    # non-printable bytes
    bad("nul_byte", seal("INF 2 1 0 500").replace(b"INF", b"IN\x00F"), "NON_PRINTABLE")
    bad("nul_only", b"\x00\n", "NON_PRINTABLE")
    bad("ff_byte", b"\xff" + inf, "NON_PRINTABLE")
    bad("invalid_utf8", seal(b"INF 2 1 0 500 \xc3\x28"), "NON_PRINTABLE")
    bad("valid_utf8_non_ascii", seal("TOF 1 2 3 4 caf\u00e9".encode()), "NON_PRINTABLE")
    bad("tab", seal("INF 2\t1 0 500"), "NON_PRINTABLE")
    bad("cr_inside", seal("INF 2 1\r0 500"), "NON_PRINTABLE")
    bad("two_crs", seal("INF 2 1 0 500", b"\r\r\n"), "NON_PRINTABLE")
    # grammar (correct CRC over a bad body)
    bad("double_space", seal("INF 2 1  0 500"), "GRAMMAR")
    bad("trailing_space", seal("INF 2 1 0 500 "), "GRAMMAR")
    bad("leading_space", seal(" INF 2 1 0 500"), "GRAMMAR")
    bad("lower_case_verb", seal("inf 2 1 0 500"), "GRAMMAR")
    bad("verb_one_letter", seal("I 2"), "GRAMMAR")
    bad("verb_six_letters", seal("INFLAT 2"), "GRAMMAR")
    bad("verb_with_digit", seal("IN2 2"), "GRAMMAR")
    bad("no_seq", seal("HB"), "GRAMMAR")
    bad("seq_leading_zero", seal("HB 01"), "GRAMMAR")
    bad("seq_65536", seal("HB 65536"), "GRAMMAR")
    bad("seq_six_digits", seal("HB 100000"), "GRAMMAR")
    bad("seq_negative", seal("HB -1"), "GRAMMAR")
    bad("seq_not_a_number", seal("HB x"), "GRAMMAR")
    bad("star_inside_body", seal("INF 2 1*0 500"), "GRAMMAR")
    bad("field_161_chars", seal("XY 1 " + "a" * (MAX_FIELD + 1)), "GRAMMAR")
    bad("empty_body", seal(""), "GRAMMAR")
    return v


# --------------------------------------------------------------------------- commands


def commands() -> list[dict]:
    v: list[dict] = []

    def c(name: str, body: str, expect: str) -> None:
        v.append(with_bytes({"name": name, "expect": expect}, seal(body)))

    def raw(name: str, line: bytes, expect: str) -> None:
        v.append(with_bytes({"name": name, "expect": expect}, line))

    c("inf_ok", "INF 1 1 0 500", "ACK")
    c("inf_last_module_last_actuator", "INF 1 2 2 500", "ACK")
    c("inf_1_ms", "INF 1 1 0 1", "ACK")
    c("inf_pulse_max", "INF 1 1 0 2000", "ACK")
    c("vnt_ok", "VNT 1 2 1 1000", "ACK")
    c("vnt_pulse_max", "VNT 1 1 2 2000", "ACK")
    c("close", "CLOSE 1", "ACK")
    c("estop", "ESTOP 1", "ACK")
    c("reset_without_fault", "RESET 1", "ACK")
    c("rate_min", "RATE 1 1", "ACK")
    c("rate_max", "RATE 1 100", "ACK")
    c("rate_default", "RATE 1 50", "ACK")
    c("seq_window_edge_32767", "INF 32767 1 0 500", "ACK")
    c("hello_any_seq", "HELLO 40000", "VER")
    c("hello_same_seq", "HELLO 0", "VER")
    c("hb", "HB 1", "NONE")
    c("hb_with_fields_is_not_answered", "HB 1 5", "NONE")
    c("hb_stale_seq_is_not_answered", "HB 0", "NONE")
    # RANGE
    c("inf_ms_0", "INF 1 1 0 0", "NAK RANGE")
    c("inf_ms_2001", "INF 1 1 0 2001", "NAK RANGE")
    c("inf_ms_negative", "INF 1 1 0 -5", "NAK RANGE")
    c("inf_ms_huge", "INF 1 1 0 99999999999999999999999", "NAK RANGE")
    c("inf_module_0", "INF 1 0 0 500", "NAK RANGE")
    c("inf_module_3_of_2", "INF 1 3 0 500", "NAK RANGE")
    c("inf_module_negative", "INF 1 -1 0 500", "NAK RANGE")
    c("inf_module_huge", "INF 1 4294967297 0 500", "NAK RANGE")
    c("inf_actuator_3_of_3", "INF 1 1 3 500", "NAK RANGE")
    c("inf_actuator_negative", "INF 1 2 -1 500", "NAK RANGE")
    c("vnt_ms_2001", "VNT 1 1 0 2001", "NAK RANGE")
    c("vnt_ms_0", "VNT 1 1 0 0", "NAK RANGE")
    c("vnt_module_3_of_2", "VNT 1 3 1 100", "NAK RANGE")
    c("rate_0", "RATE 1 0", "NAK RANGE")
    c("rate_101", "RATE 1 101", "NAK RANGE")
    c("rate_negative", "RATE 1 -50", "NAK RANGE")
    # SYNTAX
    c("inf_two_fields", "INF 1 1 0", "NAK SYNTAX")
    c("inf_four_fields", "INF 1 1 0 500 7", "NAK SYNTAX")
    c("inf_no_fields", "INF 1", "NAK SYNTAX")
    c("inf_leading_zero", "INF 1 1 0 0500", "NAK SYNTAX")
    c("inf_leading_zero_module", "INF 1 01 0 500", "NAK SYNTAX")
    c("inf_plus_sign", "INF 1 1 0 +500", "NAK SYNTAX")
    c("inf_minus_zero", "INF 1 1 -0 500", "NAK SYNTAX")
    c("inf_decimal_point", "INF 1 1 0 1.5", "NAK SYNTAX")
    c("inf_hex_value", "INF 1 1 0 0x1F4", "NAK SYNTAX")
    c("inf_trailing_letter", "INF 1 1 0 500ms", "NAK SYNTAX")
    c("inf_lone_minus", "INF 1 1 0 -", "NAK SYNTAX")
    c("vnt_two_fields", "VNT 1 1 0", "NAK SYNTAX")
    c("close_with_field", "CLOSE 1 0", "NAK SYNTAX")
    c("estop_with_field", "ESTOP 1 now", "NAK SYNTAX")
    c("reset_with_field", "RESET 1 1", "NAK SYNTAX")
    c("rate_no_field", "RATE 1", "NAK SYNTAX")
    c("rate_two_fields", "RATE 1 50 60", "NAK SYNTAX")
    c("rate_leading_zero", "RATE 1 050", "NAK SYNTAX")
    c("hello_with_field", "HELLO 3 1", "NAK SYNTAX")
    # UNKNOWN
    c("unknown_verb", "FOO 1", "NAK UNKNOWN")
    c("unknown_verb_with_fields", "PURGE 1 1 0 500", "NAK UNKNOWN")
    c("firmware_verb_sent_to_firmware", "ACK 1 0", "NAK UNKNOWN")
    c("tof_sent_to_firmware", "TOF 1 5230 1 49 0", "NAK UNKNOWN")
    # STALE (last = 0 after HELLO 0)
    c("seq_of_hello", "INF 0 1 0 500", "NAK STALE")
    c("seq_window_edge_32768", "INF 32768 1 0 500", "NAK STALE")
    c("seq_40000", "INF 40000 1 0 500", "NAK STALE")
    c("seq_65535_is_behind", "CLOSE 65535", "NAK STALE")
    c("stale_before_unknown", "FOO 65535", "NAK STALE")
    c("stale_before_syntax", "INF 40000 1", "NAK STALE")
    # DROP: framing errors are never answered
    inf = seal("INF 1 1 0 500")
    raw("drop_bad_checksum", flip(inf, 12, 0), "DROP")
    raw("drop_flipped_checksum", flip_checksum(inf), "DROP")
    low = inf.decode()
    raw("drop_lower_case_checksum", (low[:-5] + low[-5:-1].lower() + "\n").encode(), "DROP")
    raw("drop_no_checksum", b"INF 1 1 0 500\n", "DROP")
    raw("drop_nul", inf.replace(b" 500", b" 5\x0000"), "DROP")
    raw("drop_invalid_utf8", seal(b"INF 1 1 0 \xff"), "DROP")
    raw("drop_oversized", seal("INF 1 1 0 500 " + "x" * MAX_FIELD + " " + "y" * 80), "DROP")
    raw("drop_double_space", seal("INF 1 1 0  500"), "DROP")
    raw("drop_seq_leading_zero", seal("INF 01 1 0 500"), "DROP")
    raw("drop_empty_line", b"\n", "DROP")
    raw("crlf_ok", seal("INF 1 1 0 500", b"\r\n"), "ACK")
    return v


# --------------------------------------------------------------------------- sessions


def sessions() -> list[dict]:
    v: list[dict] = []
    steps: dict[str, int] = {}

    def s(session: str, body: str | bytes, expect: str, executed: bool, sealed: bool = True) -> None:
        steps[session] = steps.get(session, 0) + 1
        line = seal(body) if sealed else body
        v.append(with_bytes({"session": session, "step": steps[session], "expect": expect, "executed": executed}, line))

    s("no_hello_yet", "INF 1 1 0 500", "NAK STALE", False)
    s("no_hello_yet", "CLOSE 2", "NAK STALE", False)
    s("no_hello_yet", "HB 3", "NONE", False)
    s("no_hello_yet", "HELLO 5", "VER", True)
    s("no_hello_yet", "INF 6 1 0 500", "ACK", True)

    s("duplicates", "HELLO 0", "VER", True)
    s("duplicates", "INF 1 1 0 500", "ACK", True)
    s("duplicates", "INF 1 1 0 500", "ACK", False)
    s("duplicates", "INF 1 1 0 1500", "ACK", False)
    s("duplicates", "VNT 2 1 0 3000", "NAK RANGE", False)
    s("duplicates", "VNT 2 1 0 3000", "NAK RANGE", False)
    s("duplicates", "INF 1 1 0 500", "NAK STALE", False)
    s("duplicates", "INF 3 1 0 100", "ACK", True)

    s("estop_latch", "HELLO 100", "VER", True)
    s("estop_latch", "ESTOP 101", "ACK", True)
    s("estop_latch", "INF 102 1 0 500", "NAK FAULT", False)
    s("estop_latch", "VNT 103 1 0 500", "NAK FAULT", False)
    s("estop_latch", "RATE 104 10", "ACK", True)
    s("estop_latch", "CLOSE 105", "ACK", True)
    s("estop_latch", "INF 106 1 9 500", "NAK RANGE", False)
    s("estop_latch", "HB 107", "NONE", False)
    s("estop_latch", "RESET 108", "ACK", True)
    s("estop_latch", "INF 109 1 0 500", "ACK", True)

    s("wrap_around", "HELLO 65535", "VER", True)
    s("wrap_around", "INF 0 1 0 500", "ACK", True)
    s("wrap_around", "INF 65535 1 0 500", "NAK STALE", False)
    s("wrap_around", "INF 1 1 0 500", "ACK", True)

    s("hello_restarts_window", "HELLO 0", "VER", True)
    s("hello_restarts_window", "INF 10 1 0 500", "ACK", True)
    s("hello_restarts_window", "INF 5 1 0 500", "NAK STALE", False)
    s("hello_restarts_window", "HELLO 5", "VER", True)
    s("hello_restarts_window", "INF 6 1 0 500", "ACK", True)

    s("dropped_line_does_not_consume_seq", "HELLO 0", "VER", True)
    s("dropped_line_does_not_consume_seq", flip(seal("INF 1 1 0 500"), 12, 0), "DROP", False, sealed=False)
    s("dropped_line_does_not_consume_seq", "INF 1 1 0 500", "ACK", True)
    s("dropped_line_does_not_consume_seq", "INF 1 1 0 500", "ACK", False)

    s("refusal_consumes_seq", "HELLO 0", "VER", True)
    s("refusal_consumes_seq", "FOO 1", "NAK UNKNOWN", False)
    s("refusal_consumes_seq", "INF 1 1 0 500", "NAK UNKNOWN", False)
    s("refusal_consumes_seq", "INF 2 1 0 500", "ACK", True)
    return v


# --------------------------------------------------------------------------- streams


def streams() -> list[dict]:
    v: list[dict] = []
    hb1, hb2, inf3 = seal("HB 1"), seal("HB 2"), seal("INF 3 1 0 500")

    def st(name: str, data: bytes, valid: int, dropped: int, verbs: str) -> None:
        v.append(with_bytes({"name": name, "valid": valid, "dropped": dropped, "verbs": verbs}, data, "stream"))

    st("two_frames", hb1 + inf3, 2, 0, "HB,INF")
    st("garbage_between_frames", hb1 + b"garbage\n" + b"%%%\n" + inf3, 2, 2, "HB,INF")
    st("partial_line_pending_at_end", hb1 + b"INF 3 1 0", 1, 0, "HB")
    st("truncated_frame_merges_with_next", b"INF 3 1 0 5" + hb2 + inf3, 1, 1, "INF")
    st("nul_and_ff_between_frames", hb1 + b"\x00\x00\xff\xfe\n" + inf3, 2, 1, "HB,INF")
    st("invalid_utf8_between_frames", hb1 + b"\xc3\x28\xa0\xa1 x\n" + hb2, 2, 1, "HB,HB")
    st("line_4096_bytes_between_frames", hb1 + b"A" * 4095 + b"\n" + hb2, 2, 1, "HB,HB")
    st("line_4096_nul_bytes_between_frames", hb1 + b"\x00" * 4095 + b"\n" + hb2, 2, 1, "HB,HB")
    st("oversized_valid_looking_frame", hb1 + seal("XY 1 " + "a" * MAX_FIELD + " " + "b" * 100) + hb2, 2, 1, "HB,HB")
    st("exactly_255_bytes_kept", seal(sized(MAX_LINE)) + hb1, 2, 0, "ABCDE,HB")
    st("256_bytes_dropped", seal(sized(MAX_LINE + 1)) + hb1, 1, 1, "HB")
    st("crlf_frames", seal("HB 1", b"\r\n") + seal("INF 3 1 0 500", b"\r\n"), 2, 0, "HB,INF")
    st("empty_lines", b"\n\n" + hb1 + b"\r\n", 1, 3, "HB")
    st("corrupted_frame_between_frames", hb1 + flip(inf3, 12, 0) + hb2, 2, 1, "HB,HB")
    return v


# --------------------------------------------------------------------------- telemetry


def telemetry() -> list[dict]:
    v: list[dict] = []

    def t(name: str, body: str, expect: str) -> None:
        v.append(with_bytes({"name": name, "expect": expect}, seal(body)))

    t("boot", "BOOT 0 1.0.0 POWER", "OK")
    t("boot_every_cause", "BOOT 0 1.0.0 WDT", "OK")
    t("boot_unknown_cause", "BOOT 0 1.0.0 COSMIC", "RANGE")
    t("boot_missing_cause", "BOOT 0 1.0.0", "SYNTAX")
    t("ver", "VER 17 0 1 1.0.0 2 3,3 2000 6000 300", "OK")
    t("ver_three_modules", "VER 1 9 1 2.1.0-rc1 3 3,4,3 1500 5000 250", "OK")
    t("ver_count_mismatch", "VER 17 0 1 1.0.0 2 3,3,3 2000 6000 300", "SYNTAX")
    t("ver_actuators_not_a_list", "VER 17 0 1 1.0.0 2 3;3 2000 6000 300", "SYNTAX")
    t("ver_missing_field", "VER 17 0 1 1.0.0 2 3,3 2000 6000", "SYNTAX")
    t("ack", "ACK 19 1", "OK")
    t("ack_ref_65536", "ACK 19 65536", "RANGE")
    t("nak", "NAK 20 7 LIMIT", "OK")
    t("nak_unknown_reason", "NAK 20 7 BUSY", "RANGE")
    t("tof", "TOF 21 5230 1 49 0", "OK")
    t("tof_out_of_range_status", "TOF 21 5230 1 0 3", "OK")
    t("tof_status_5", "TOF 21 5230 1 49 5", "RANGE")
    t("tof_module_0", "TOF 21 5230 0 49 0", "RANGE")
    t("tof_negative_mm", "TOF 21 5230 1 -49 0", "RANGE")
    t("tof_t_ms_max", "TOF 21 4294967295 1 49 0", "OK")
    t("tof_t_ms_overflow", "TOF 21 4294967296 1 49 0", "RANGE")
    t("tof_leading_zero", "TOF 21 5230 1 049 0", "SYNTAX")
    t("tof_extra_field", "TOF 21 5230 1 49 0 0", "SYNTAX")
    t("imu", "IMU 22 5231 2 -1250 300 3 0", "OK")
    t("imu_extremes", "IMU 22 5231 1 18000 -18000 0 2", "OK")
    t("imu_roll_18001", "IMU 22 5231 2 18001 300 3 0", "RANGE")
    t("imu_calib_4", "IMU 22 5231 2 0 0 4 0", "RANGE")
    t("imu_status_3", "IMU 22 5231 2 0 0 3 3", "RANGE")
    t("sta", "STA 18 5123 0 ------ 0,0,0,0,0,0 0", "OK")
    t("sta_faults", "STA 18 5123 1D IV---- 120,0,0,0,0,0 3", "OK")
    t("sta_lower_case_faults", "STA 18 5123 1d ------ 0,0,0,0,0,0 0", "SYNTAX")
    t("sta_faults_5_digits", "STA 18 5123 10000 ------ 0,0,0,0,0,0 0", "SYNTAX")
    t("sta_bad_valve_char", "STA 18 5123 0 --X--- 0,0,0,0,0,0 0", "SYNTAX")
    t("sta_fills_count_mismatch", "STA 18 5123 0 ------ 0,0,0,0,0 0", "SYNTAX")
    t("sta_negative_fill", "STA 18 5123 0 ------ 0,0,-1,0,0,0 0", "RANGE")
    t("host_frame_is_not_telemetry", "INF 1 1 0 500", "UNKNOWN")
    t("unknown_verb", "FOO 1", "UNKNOWN")
    return v


def build() -> dict:
    return {
        "schema": SCHEMA,
        "version": 1,
        "max_line": MAX_LINE,
        "max_field": MAX_FIELD,
        "robot": ROBOT,
        "crc": [
            {"data": "123456789", "data_hex": b"123456789".hex().upper(), "crc": "29B1"},
            {"data": "", "data_hex": "", "crc": "%04X" % crc16(b"")},
            {"data": "HELLO 0", "data_hex": b"HELLO 0".hex().upper(), "crc": "%04X" % crc16(b"HELLO 0")},
            {"data_hex": "00FF80", "crc": "%04X" % crc16(b"\x00\xff\x80")},
        ],
        "framing": framing(),
        "commands": commands(),
        "sessions": sessions(),
        "streams": streams(),
        "telemetry": telemetry(),
    }


def main(argv: list[str]) -> int:
    assert crc16(b"123456789") == 0x29B1
    out = HERE / "vectors.json"
    text = json.dumps(build(), indent=1) + "\n"
    if "--check" in argv:
        if out.read_text() != text:
            print(f"{out} is out of date: run {Path(__file__).name}", file=sys.stderr)
            return 1
        return 0
    out.write_text(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
