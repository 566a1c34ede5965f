"""Seeded fuzz run: random and mutated lines through LineAssembler, parse_line and the decoders.

Properties: nothing but FrameError is ever raised; a line that parses really carries a matching
CRC (checked with an independent CRC) and re-encodes to itself, so a corrupted command is never
acted on unless the corruption happens to produce another fully valid frame; the assembler's
buffer stays bounded.
"""

from __future__ import annotations

import random

from protocol_helpers import crc16_bitwise

from softtwin.serial import protocol as p

SEED = 20_240_611
N_CASES = 100_000
LIMITS = p.RobotLimits()


def _valid_lines(rng: random.Random, n: int) -> list[bytes]:
    out = []
    for _ in range(n):
        seq = rng.randrange(65536)
        m, a, ms = rng.randint(0, 3), rng.randint(-1, 3), rng.randint(-10, 2100)
        t = rng.randrange(1 << 32)
        out.append(
            rng.choice(
                [
                    lambda: p.InfFrame(seq, m, a, ms).encode(),
                    lambda: p.InfFrame(seq, 1, rng.randint(0, 2), rng.randint(1, 2000)).encode(),
                    lambda: p.VntFrame(seq, m, a, ms).encode(),
                    lambda: p.HelloFrame(seq).encode(),
                    lambda: p.HbFrame(seq).encode(),
                    lambda: p.CloseFrame(seq).encode(),
                    lambda: p.EstopFrame(seq).encode(),
                    lambda: p.ResetFrame(seq).encode(),
                    lambda: p.RateFrame(seq, rng.randint(0, 120)).encode(),
                    lambda: p.BootFrame(seq, "1.0.0", rng.choice(p.RESET_CAUSES)).encode(),
                    lambda: p.VerFrame(seq, seq, 1, "1.0.0", 2, (3, 3), 2000, 6000, 300).encode(),
                    lambda: p.AckFrame(seq, rng.randrange(65536)).encode(),
                    lambda: p.NakFrame(seq, 3, rng.choice(p.NAK_REASONS)).encode(),
                    lambda: p.TofFrame(seq, t, rng.randint(1, 2), rng.randint(0, 8190), rng.randint(0, 4)).encode(),
                    lambda: p.ImuFrame(
                        seq, t, 1, rng.randint(-18000, 18000), rng.randint(-18000, 18000), 3, 0
                    ).encode(),
                    lambda: p.StaFrame(
                        seq,
                        t,
                        rng.randrange(32),
                        "IV-I-V",
                        tuple(rng.randint(0, 6000) for _ in range(6)),
                        rng.randrange(1 << 32),
                    ).encode(),
                ]
            )()
        )
    return out


def _mutate(rng: random.Random, line: bytes) -> bytes:
    b = bytearray(line)
    kind = rng.randrange(10)
    if kind == 0:  # 1..3 bit flips
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif kind == 1:  # truncation
        del b[rng.randrange(len(b)) :]
        if rng.random() < 0.5:
            b += b"\n"
    elif kind == 2:  # NUL / 0xFF insertion
        for _ in range(rng.randint(1, 3)):
            b.insert(rng.randrange(len(b) + 1), rng.choice((0x00, 0xFF)))
    elif kind == 3:  # random bytes
        b = bytearray(rng.randbytes(rng.randint(0, 200)))
    elif kind == 4:  # long line
        n = rng.randint(p.MAX_LINE + 1, 1000)
        b = bytearray((bytes(b[:-1]) * (n // max(1, len(b) - 1) + 1))[:n] + b"\n")
    elif kind == 5:  # byte deleted
        del b[rng.randrange(len(b))]
    elif kind == 6:  # printable byte replaced
        b[rng.randrange(len(b))] = rng.randint(0x20, 0x7E)
    elif kind == 7:  # chunk duplicated
        i = rng.randrange(len(b))
        j = min(len(b), i + rng.randint(1, 10))
        b[i:i] = b[i:j]
    elif kind == 8:  # CRLF, or a stray CR / LF
        b.insert(rng.randrange(len(b) + 1), rng.choice((0x0D, 0x0A)))
    # kind 9: unchanged (a valid line among the corrupted ones)
    return bytes(b)


def _check_parsed(line: bytes, frame: p.Frame) -> None:
    content = line[:-1] if line.endswith(b"\n") else line
    if content.endswith(b"\r"):
        content = content[:-1]
    assert len(content) + 1 + (line.endswith(b"\r\n")) <= p.MAX_LINE
    star = content.rindex(b"*")
    assert crc16_bitwise(content[:star]) == int(content[star + 1 :], 16)
    assert frame.encode() == content + b"\n"


def _decode(frame: p.Frame) -> None:
    if frame.verb in p.FIRMWARE_VERBS:
        try:
            p.decode_firmware(frame)
        except p.FrameError as e:
            assert e.reason in (p.SYNTAX, p.RANGE)
    else:
        cmd = p.decode_command(frame, LIMITS)
        if isinstance(cmd, p.Refusal):
            assert cmd.reason in (p.UNKNOWN, p.SYNTAX, p.RANGE)
        elif isinstance(cmd, (p.InfFrame, p.VntFrame)):
            assert LIMITS.check_pulse(cmd.module, cmd.actuator, cmd.ms) is None


def test_fuzzed_lines_never_raise_but_frame_error_and_never_yield_corrupted_commands():
    rng = random.Random(SEED)
    base = _valid_lines(rng, 2000)
    valid_set = set(base)
    asm = p.LineAssembler()
    stats = {"parsed": 0, "dropped": 0, "changed_but_valid": 0, "stream_lines": 0}
    pending: list[bytes] = []
    for _ in range(N_CASES):
        original = rng.choice(base)
        line = _mutate(rng, original)
        pending.append(line)
        try:
            frame = p.parse_line(line)
        except p.FrameError as e:
            assert e.reason in p.FRAMING_REASONS
            stats["dropped"] += 1
        else:
            stats["parsed"] += 1
            _check_parsed(line, frame)
            _decode(frame)
            if frame.encode() not in valid_set and line != original:
                stats["changed_but_valid"] += 1
        if len(pending) >= rng.randint(1, 50):  # the same bytes as a stream, cut anywhere
            data = b"".join(pending)
            pending.clear()
            pos = 0
            while pos < len(data):
                step = rng.randint(1, 300)
                for out in asm.feed(data[pos : pos + step]):
                    assert len(out) <= p.MAX_LINE and out.endswith(b"\n")
                    stats["stream_lines"] += 1
                    try:
                        frame = p.parse_line(out)
                    except p.FrameError:
                        continue
                    _check_parsed(out, frame)
                    _decode(frame)
                assert asm.pending < p.MAX_LINE
                pos += step
    # every mutation kind got exercised and corruption was overwhelmingly caught
    assert stats["parsed"] + stats["dropped"] == N_CASES
    assert stats["dropped"] > 0.8 * N_CASES
    assert stats["parsed"] > 0.08 * N_CASES  # the unchanged and CRLF ones
    assert stats["changed_but_valid"] < 0.001 * N_CASES, stats
    assert asm.oversized > 1000 and stats["stream_lines"] > 0.7 * N_CASES, stats


def test_random_byte_streams_keep_the_assembler_bounded():
    rng = random.Random(SEED + 1)
    asm = p.LineAssembler()
    alphabet = b"\n\r\x00\xff *AB019 HBINF"
    for _ in range(2000):
        data = bytes(rng.choice(alphabet) for _ in range(rng.randint(0, 400)))
        for out in asm.feed(data):
            assert len(out) <= p.MAX_LINE
            try:
                _check_parsed(out, p.parse_line(out))
            except p.FrameError:
                pass
        assert asm.pending < p.MAX_LINE
