"""Every shared vector of protocol/serial/vectors.json, run against softtwin.serial.protocol."""

from __future__ import annotations

import subprocess
import sys
from collections import defaultdict

import pytest
from protocol_helpers import VECTORS_PATH, crc16_bitwise, load_vectors

from softtwin.serial import protocol as p

V = load_vectors()


def _ids(section: str, key: str = "name") -> list[str]:
    return [str(v[key]) for v in V[section]]


def _bytes(v: dict, key: str = "line") -> bytes:
    data = bytes.fromhex(v[key + "_hex"])
    if key in v:  # the readable copy must say the same
        assert v[key].encode("ascii") == data
    return data


def test_vectors_file_is_generated_by_make_vectors():
    script = VECTORS_PATH.parent / "make_vectors.py"
    r = subprocess.run([sys.executable, str(script), "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_vectors_file_is_flat_strings_ints_and_booleans():
    assert isinstance(V["schema"], str) and V["version"] == p.PROTOCOL_VERSION
    assert (V["max_line"], V["max_field"]) == (p.MAX_LINE, p.MAX_FIELD)
    assert all(isinstance(x, (str, int)) for x in V["robot"].values())
    for section in ("crc", "framing", "commands", "sessions", "streams", "telemetry"):
        assert V[section], section
        for v in V[section]:
            assert all(isinstance(x, (str, int, bool)) for x in v.values()), (section, v)


def test_vectors_robot_is_peter_defaults():
    r = V["robot"]
    lim = p.RobotLimits()
    assert (r["modules"], r["actuators"], r["pulse_max_ms"], r["fill_max_ms"], r["watchdog_ms"]) == (
        lim.modules,
        "3,3",
        lim.pulse_max_ms,
        lim.fill_max_ms,
        lim.watchdog_ms,
    )
    assert (r["rate_min_hz"], r["rate_max_hz"]) == (p.RATE_MIN_HZ, p.RATE_MAX_HZ)


@pytest.mark.parametrize("v", V["crc"], ids=[v["crc"] for v in V["crc"]])
def test_crc_vector(v):
    data = _bytes(v, "data")
    assert p.crc16(data) == int(v["crc"], 16) == crc16_bitwise(data)


@pytest.mark.parametrize("v", V["framing"], ids=_ids("framing"))
def test_framing_vector(v):
    line = _bytes(v)
    if v["valid"]:
        frame = p.parse_line(line)
        assert frame.verb == v["verb"] and frame.seq == v["seq"]
        assert frame.fields == (tuple(v["fields"].split(" ")) if v["fields"] else ())
        assert len(frame.fields) == v["nfields"]
        assert frame.encode() == line.replace(b"\r\n", b"\n")
    else:
        assert v["reason"] in p.FRAMING_REASONS
        with pytest.raises(p.FrameError, match=f"^{v['reason']}") as err:
            p.parse_line(line)
        assert err.value.reason == v["reason"] and err.value.line == line


@pytest.mark.parametrize("v", V["commands"], ids=_ids("commands"))
def test_command_vector(v):
    gate = p.CommandGate(p.RobotLimits())
    assert gate.handle_line(p.encode("HELLO", 0)).kind == "VER"
    answer = gate.handle_line(_bytes(v))
    assert answer.expect == v["expect"]
    if answer.kind != "DROP":
        assert answer.ref == p.parse_line(_bytes(v)).seq
    assert gate.rx_bad == (1 if v["expect"] == "DROP" else 0)


def _sessions() -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = defaultdict(list)
    for v in V["sessions"]:
        out[v["session"]].append(v)
    return out


@pytest.mark.parametrize("steps", list(_sessions().values()), ids=list(_sessions()))
def test_session_vector(steps):
    gate = p.CommandGate(p.RobotLimits())
    assert [s["step"] for s in steps] == list(range(1, len(steps) + 1))
    for s in steps:
        answer = gate.handle_line(_bytes(s))
        assert (answer.expect, answer.execute is not None) == (s["expect"], s["executed"]), s


@pytest.mark.parametrize("v", V["streams"], ids=_ids("streams"))
def test_stream_vector_whole_and_byte_by_byte(v):
    data = _bytes(v, "stream")
    for chunks in ([data], [data[i : i + 1] for i in range(len(data))]):
        asm = p.LineAssembler()
        verbs, dropped = [], 0
        for chunk in chunks:
            for line in asm.feed(chunk):
                try:
                    verbs.append(p.parse_line(line).verb)
                except p.FrameError:
                    dropped += 1
            assert asm.pending < p.MAX_LINE
        assert (len(verbs), dropped + asm.oversized, ",".join(verbs)) == (v["valid"], v["dropped"], v["verbs"])


@pytest.mark.parametrize("v", V["telemetry"], ids=_ids("telemetry"))
def test_telemetry_vector(v):
    frame = p.parse_line(_bytes(v))
    if v["expect"] == "OK":
        typed = p.decode_firmware(frame)
        assert typed.encode() == _bytes(v)
    else:
        with pytest.raises(p.FrameError, match=f"^{v['expect']}") as err:
            p.decode_firmware(frame)
        assert err.value.reason == v["expect"]


def test_vectors_cover_every_verb_both_ways_and_every_reason():
    valid = {v["verb"] for v in V["framing"] if v["valid"]}
    assert set(p.HOST_VERBS) | set(p.FIRMWARE_VERBS) <= valid
    assert {v["reason"] for v in V["framing"] if not v["valid"]} == set(p.FRAMING_REASONS)
    expects = {v["expect"] for v in V["commands"]} | {v["expect"] for v in V["sessions"]}
    assert {f"NAK {r}" for r in p.NAK_REASONS if r != p.LIMIT} <= expects
    assert {"ACK", "VER", "NONE", "DROP"} <= expects
