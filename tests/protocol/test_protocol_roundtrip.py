"""Property tests: encode -> parse_line -> decode gives back what was encoded."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from softtwin.serial import protocol as p

seqs = st.integers(0, 65535)
u32 = st.integers(0, (1 << 32) - 1)
cdeg = st.integers(-18000, 18000)
token = st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7E, exclude_characters="*"), min_size=1, max_size=20)

host_frames = st.one_of(
    st.builds(p.HelloFrame, seqs),
    st.builds(p.HbFrame, seqs),
    st.builds(p.CloseFrame, seqs),
    st.builds(p.EstopFrame, seqs),
    st.builds(p.ResetFrame, seqs),
    st.builds(p.InfFrame, seqs, st.integers(1, 2), st.integers(0, 2), st.integers(1, 2000)),
    st.builds(p.VntFrame, seqs, st.integers(1, 2), st.integers(0, 2), st.integers(1, 2000)),
    st.builds(p.RateFrame, seqs, st.integers(1, 100)),
)
firmware_frames = st.one_of(
    st.builds(p.BootFrame, seqs, token, st.sampled_from(p.RESET_CAUSES)),
    st.builds(
        lambda s, r, acts, pm, fm, wd: p.VerFrame(s, r, 1, "1.0.0", len(acts), acts, pm, fm, wd),
        seqs,
        seqs,
        st.lists(st.integers(3, 9), min_size=1, max_size=4).map(tuple),
        st.integers(1, 65535),
        st.integers(1, 65535),
        st.integers(1, 10000),
    ),
    st.builds(p.AckFrame, seqs, seqs),
    st.builds(p.NakFrame, seqs, seqs, st.sampled_from(p.NAK_REASONS)),
    st.builds(p.TofFrame, seqs, u32, st.integers(1, 255), st.integers(0, 65535), st.integers(0, 4)),
    st.builds(p.ImuFrame, seqs, u32, st.integers(1, 255), cdeg, cdeg, st.integers(0, 3), st.integers(0, 2)),
    st.integers(3, 9).flatmap(
        lambda n: st.builds(
            p.StaFrame,
            seqs,
            u32,
            st.integers(0, 0xFFFF),
            st.text(alphabet="-IV", min_size=n, max_size=n),
            st.lists(st.integers(0, 6000), min_size=n, max_size=n).map(tuple),
            u32,
        )
    ),
)


@settings(max_examples=300, deadline=None)
@given(host_frames)
def test_host_frames_round_trip_through_the_wire(frame):
    line = frame.encode()
    assert len(line) <= p.MAX_LINE
    assert p.decode_command(p.parse_line(line), p.RobotLimits()) == frame
    assert p.decode_frame(p.parse_line(line)) == frame


@settings(max_examples=300, deadline=None)
@given(firmware_frames)
def test_firmware_frames_round_trip_through_the_wire(frame):
    line = frame.encode()
    assert p.decode_firmware(p.parse_line(line)) == frame
    assert p.parse_line(line[:-1] + b"\r\n") == frame.frame()


@settings(max_examples=300, deadline=None)
@given(st.from_regex(r"\A[A-Z]{2,5}\Z"), seqs, st.lists(st.one_of(token, st.integers(-(10**9), 10**9)), max_size=6))
def test_generic_encode_round_trips_or_refuses_long_lines(verb, seq, fields):
    try:
        line = p.encode(verb, seq, *fields)
    except ValueError as e:
        assert "more than 255" in str(e)
        return
    frame = p.parse_line(line)
    assert (frame.verb, frame.seq, frame.fields) == (verb, seq, tuple(map(str, fields)))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300), st.integers(1, 50))
def test_assembler_gives_the_same_lines_whatever_the_chunking(data, chunk):
    whole = p.LineAssembler()
    pieces = p.LineAssembler()
    a = whole.feed(data)
    b = [line for i in range(0, len(data), chunk) for line in pieces.feed(data[i : i + chunk])]
    assert a == b and whole.oversized == pieces.oversized and whole.pending == pieces.pending
