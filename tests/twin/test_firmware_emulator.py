"""The firmware emulator answers exactly as the firmware does: every shared vector, plus the
watchdog, the limits and the valve scheduler on a virtual clock."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from softtwin.model.actuator import Valve
from softtwin.model.robot import load_robot
from softtwin.serial import protocol as p
from softtwin.twin.clock import VirtualClock
from softtwin.twin.firmware import TOF_STALE_MS, TX_ANSWER_RESERVE, FirmwareEmulator
from softtwin.twin.robot import SimulatedRobot

REPO = Path(__file__).resolve().parents[2]
V = json.loads((REPO / "protocol" / "serial" / "vectors.json").read_text())
HELLO_0 = b"HELLO 0*2C5A\n"


def _bytes(v: dict, key: str = "line") -> bytes:
    return bytes.fromhex(v[key + "_hex"])


def frames_of(data: bytes) -> list:
    asm = p.LineAssembler(max_line=p.MAX_LINE)
    return [p.decode_firmware(p.parse_line(line)) for line in asm.feed(data)]


def answers_of(frames: list) -> list:
    return [f for f in frames if isinstance(f, (p.AckFrame, p.NakFrame, p.VerFrame))]


def expect_of(f) -> str:
    if isinstance(f, p.NakFrame):
        return f"NAK {f.reason}"
    return "ACK" if isinstance(f, p.AckFrame) else "VER"


class Bench:
    """A firmware on a virtual clock, no robot, an infinitely fast line (answers at once)."""

    def __init__(self, robot, sim=None, baud=None, **kw):
        self.clock = VirtualClock()
        if sim is True:
            sim = SimulatedRobot(robot, 0, t0_s=0.0)
        self.sim = sim
        self.fw = FirmwareEmulator(robot, sim, self.clock, baud=baud, **kw)
        self.fw.tick()
        self.boot = frames_of(self.fw.take_output())
        self.seq = 1

    def send(self, line: bytes) -> list:
        """Feed a line, run one loop iteration now; the answers (at a finite baud rate: run
        until the answer is through, at most 50 ms)."""
        self.fw.feed(line)
        if self.fw.baud is None:
            self.fw.tick()
            self.out = frames_of(self.fw.take_output())
            return answers_of(self.out)
        self.out = []
        for _ in range(50):
            self.out += self.run(0.001)
            if answers_of(self.out):
                break
        return answers_of(self.out)

    def hello(self):
        (ver,) = self.send(HELLO_0)
        assert isinstance(ver, p.VerFrame)
        self.seq = 1

    def cmd(self, typed_cls, *fields) -> str:
        (a,) = self.send(typed_cls(self.seq, *fields).encode())
        self.seq += 1
        return expect_of(a)

    def run(self, dt_s: float, hb_period_s: float | None = None) -> list:
        """Run dt_s event by event (optionally with host heartbeats); every frame sent."""
        now = self.clock.now_ns()
        end = now + round(dt_s * 1e9)
        hb = round(hb_period_s * 1e9) if hb_period_s else None
        next_hb = now + hb if hb else end + 1
        out = bytearray()
        while True:
            self.clock.advance_to_ns(min(self.fw.next_event_ns(), end, next_hb))
            if self.clock.now_ns() >= next_hb:
                self.fw.feed(p.HbFrame(self.seq).encode())
                self.seq += 1
                next_hb += hb
            self.fw.tick()
            out += self.fw.take_output()
            if self.clock.now_ns() >= end:
                return frames_of(bytes(out))


@pytest.fixture
def bench(peter):
    b = Bench(peter)
    b.hello()
    return b


def sta(frames) -> list:
    return [f for f in frames if isinstance(f, p.StaFrame)]


# --------------------------------------------------------------------------- shared vectors


def test_vectors_robot_is_the_robot_the_emulator_announces(peter):
    r = V["robot"]
    b = Bench(peter)
    (ver,) = b.send(HELLO_0)
    assert (ver.modules, ",".join(map(str, ver.actuators)), ver.pulse_max_ms, ver.fill_max_ms, ver.watchdog_ms) == (
        r["modules"],
        r["actuators"],
        r["pulse_max_ms"],
        r["fill_max_ms"],
        r["watchdog_ms"],
    )


@pytest.mark.parametrize("v", V["commands"], ids=[v["name"] for v in V["commands"]])
def test_command_vector_is_answered_as_the_firmware_does(bench, v):
    line = _bytes(v)
    bad = bench.fw.rx_bad
    got = bench.send(line)
    if v["expect"] in ("NONE", "DROP"):
        assert got == []
        assert bench.fw.rx_bad == bad + (v["expect"] == "DROP")
    else:
        (a,) = got
        assert expect_of(a) == v["expect"]
        assert a.ref == p.parse_line(line).seq  # an answer's ref is the seq of the line
        assert bench.fw.rx_bad == bad


def _sessions() -> dict:
    out: dict[str, list] = {}
    for v in V["sessions"]:
        out.setdefault(v["session"], []).append(v)
    return {k: sorted(vs, key=lambda v: v["step"]) for k, vs in out.items()}


@pytest.mark.parametrize("name", list(_sessions()))
def test_session_vector_is_answered_and_executed_as_the_firmware_does(peter, name):
    b = Bench(peter)
    for v in _sessions()[name]:
        before = b.fw.executed
        got = b.send(_bytes(v))
        if v["expect"] in ("NONE", "DROP"):
            assert got == [], (v["step"], got)
        else:
            assert [expect_of(a) for a in got] == [v["expect"]], v["step"]
        assert (b.fw.executed == before + 1) == v["executed"], v["step"]


@pytest.mark.parametrize("v", V["framing"], ids=[v["name"] for v in V["framing"]])
def test_framing_vector_is_dropped_or_accepted_as_the_firmware_does(bench, v):
    line = _bytes(v)
    bad = bench.fw.rx_bad
    got = bench.send(line)
    if not v["valid"]:
        assert got == [] and bench.fw.rx_bad == bad + 1
    else:
        assert bench.fw.rx_bad == bad
        if v["verb"] == "HB":
            assert got == []
        else:  # every other valid line gets exactly one answer (VER/ACK/NAK), ref = its seq
            (a,) = got
            assert a.ref == v["seq"]


@pytest.mark.parametrize("v", V["streams"], ids=[v["name"] for v in V["streams"]])
@pytest.mark.parametrize("piecewise", [False, True], ids=["whole", "byte_by_byte"])
def test_stream_vector_is_cut_into_lines_as_the_firmware_does(bench, v, piecewise):
    data = _bytes(v, "stream")
    bad = bench.fw.rx_bad
    answers = []
    for chunk in [data[i : i + 1] for i in range(len(data))] if piecewise else [data]:
        answers += bench.send(chunk)
    verbs = v["verbs"].split(",") if v["verbs"] else []
    assert bench.fw.rx_overflow == 0
    assert bench.fw.rx_bad - bad == v["dropped"]
    assert len(answers) == sum(1 for verb in verbs if verb != "HB")


def test_every_frame_the_emulator_sends_is_a_valid_firmware_frame(peter):
    b = Bench(peter, sim=True, baud=115200)
    b.hello()
    b.cmd(p.InfFrame, 1, 0, 500)
    frames = b.run(2.0, hb_period_s=0.1)
    assert {type(f) for f in frames} >= {p.StaFrame, p.ImuFrame, p.TofFrame}
    for f in frames:  # round trip: what it sent re-encodes to the same line
        assert p.parse_line(f.encode()) == f.frame()


# --------------------------------------------------------------------------- boot and window


def test_boot_is_sent_once_after_reset_with_seq_0_and_the_cause(peter):
    b = Bench(peter)
    (boot,) = b.boot
    assert isinstance(boot, p.BootFrame) and boot.seq == 0 and boot.reset_cause == "POWER"
    b.hello()
    b.fw.boot("WDT")
    b.fw.tick()
    (boot,) = frames_of(b.fw.take_output())
    assert boot.seq == 0 and boot.reset_cause == "WDT"


def test_commands_sent_before_a_reset_are_never_executed_after_it(bench):
    assert bench.cmd(p.InfFrame, 1, 0, 1500) == "ACK"
    bench.fw.boot("EXT")
    assert bench.fw.valve_states() == "------"
    got = bench.send(p.InfFrame(2, 1, 0, 1500).encode())
    assert [expect_of(a) for a in got] == ["NAK STALE"]
    assert bench.fw.valve_states() == "------" and bench.fw.fills_ms() == (0,) * 6


def test_a_duplicate_is_answered_again_and_not_executed_again(bench):
    line = p.InfFrame(1, 1, 0, 100).encode()
    assert [expect_of(a) for a in bench.send(line)] == ["ACK"]
    bench.run(0.2, hb_period_s=None)  # the pulse ran: 100 ms of fill
    assert [expect_of(a) for a in bench.send(line)] == ["ACK"]
    assert bench.fw.valve_states() == "------"  # not started again
    assert bench.fw.fills_ms()[0] == 100


# --------------------------------------------------------------------------- watchdog


def test_watchdog_closes_every_valve_300_ms_after_the_last_valid_host_frame(peter):
    b = Bench(peter, sim=True)
    b.hello()
    assert b.cmd(p.InfFrame, 1, 0, 2000) == "ACK"
    assert b.cmd(p.VntFrame, 2, 1, 2000) == "ACK"
    b.run(0.299)
    assert b.fw.valve_states() == "I---V-" and not b.fw.watchdog_tripped
    frames = b.run(0.0015)
    assert b.fw.valve_states() == "------" and b.fw.watchdog_tripped
    closes = [e for e in b.sim.valve_log if e.state == Valve.CLOSED]
    assert {e.actuator for e in closes} == {0, 4}
    assert all(abs(e.t_s - 0.300) < 1e-9 for e in closes)  # exactly 300 ms after VNT's tick
    frames = b.run(0.05)
    assert all(f.faults & p.Fault.WATCHDOG for f in sta(frames))


def test_any_valid_host_frame_clears_the_watchdog_but_never_resumes_a_pulse(peter):
    b = Bench(peter, sim=True)
    b.hello()
    b.cmd(p.InfFrame, 1, 0, 2000)
    b.run(0.5)
    assert b.fw.watchdog_tripped
    assert b.send(p.HbFrame(b.seq).encode()) == []  # HB: not answered, but it feeds the watchdog
    assert not b.fw.watchdog_tripped and b.fw.valve_states() == "------"
    frames = b.run(0.1, hb_period_s=0.1)
    assert not any(f.faults & p.Fault.WATCHDOG for f in sta(frames))
    assert b.fw.valve_states() == "------"


def test_heartbeats_keep_the_watchdog_from_tripping(bench):
    bench.cmd(p.InfFrame, 1, 0, 1000)
    frames = bench.run(1.5, hb_period_s=0.1)
    assert not bench.fw.watchdog_tripped
    assert not any(f.faults & p.Fault.WATCHDOG for f in sta(frames))
    assert bench.fw.fills_ms()[0] == 1000  # the pulse ran to its end


def test_a_dropped_line_does_not_feed_the_watchdog(bench):
    good = p.HbFrame(5).encode()
    bad = good.replace(b"HB 5", b"HB 6")  # wrong CRC
    for _ in range(5):
        bench.run(0.1)
        bench.send(bad)
    assert bench.fw.watchdog_tripped and bench.fw.rx_bad == 5


# --------------------------------------------------------------------------- limits


def test_fill_limit_refuses_an_inflation_that_would_exceed_fill_max_ms(bench):
    for _ in range(3):
        assert bench.cmd(p.InfFrame, 1, 0, 2000) == "ACK"
        bench.run(2.0, hb_period_s=0.1)
    assert bench.fw.fills_ms()[0] == 6000
    assert bench.cmd(p.InfFrame, 1, 0, 1) == "NAK LIMIT"
    assert bench.fw.faults & p.Fault.FILL_LIMIT
    assert bench.cmd(p.InfFrame, 1, 1, 500) == "ACK"  # other actuators are not limited


def test_venting_shrinks_the_fill_at_one_vent_ratio_th_of_the_rate(bench):
    for _ in range(3):
        bench.cmd(p.InfFrame, 1, 0, 2000)
        bench.run(2.0, hb_period_s=0.1)
    bench.cmd(p.VntFrame, 1, 0, 2000)
    bench.run(2.0, hb_period_s=0.1)
    # 6000 - 2000 / 3.5 = 5428.57 ms, shown rounded up; room for 571 ms, not 572
    assert bench.fw.fills_ms()[0] == 5429
    assert bench.cmd(p.InfFrame, 1, 0, 572) == "NAK LIMIT"
    assert bench.cmd(p.InfFrame, 1, 0, 571) == "ACK"
    assert not bench.fw.faults & p.Fault.FILL_LIMIT


def test_a_pulse_longer_than_pulse_max_ms_is_refused_never_clipped(bench):
    assert bench.cmd(p.InfFrame, 1, 0, 2001) == "NAK RANGE"
    assert bench.fw.valve_states() == "------"


def test_the_limits_are_configurable_and_announced(peter):
    b = Bench(peter, pulse_max_ms=500, fill_max_ms=1000, watchdog_ms=250)
    (ver,) = b.send(HELLO_0)
    assert (ver.pulse_max_ms, ver.fill_max_ms, ver.watchdog_ms) == (500, 1000, 250)
    assert b.cmd(p.InfFrame, 1, 0, 501) == "NAK RANGE"
    b.cmd(p.InfFrame, 1, 0, 500)
    b.run(0.249)
    assert not b.fw.watchdog_tripped
    b.run(0.002)
    assert b.fw.watchdog_tripped


# --------------------------------------------------------------------------- scheduler


def test_a_pulse_ends_on_time_and_its_fill_counts_every_ms(bench):
    bench.cmd(p.InfFrame, 1, 2, 250)
    bench.run(0.2495)
    assert bench.fw.valve_states()[2] == "I"
    bench.run(0.001)
    assert bench.fw.valve_states()[2] == "-" and bench.fw.fills_ms()[2] == 250


def test_latest_command_wins_and_both_valves_of_an_actuator_are_never_open_together(peter):
    b = Bench(peter, sim=True)
    b.hello()
    b.cmd(p.InfFrame, 1, 0, 1000)
    b.run(0.2, hb_period_s=0.1)
    b.cmd(p.VntFrame, 1, 0, 300)  # replaces the inflation: the inflate valve closes
    assert b.fw.valve_states()[0] == "V"
    b.run(0.2, hb_period_s=0.1)
    b.cmd(p.InfFrame, 1, 0, 100)
    b.run(0.5, hb_period_s=0.1)
    states = [(e.t_s, e.state) for e in b.sim.valve_log if e.actuator == 0]
    assert [s for _, s in states] == [Valve.INFLATE, Valve.VENT, Valve.INFLATE, Valve.CLOSED]
    assert [round(t, 6) for t, _ in states] == [0.0, 0.2, 0.4, 0.5]
    # fill: 200 ms in (1400 units) - 200 ms out (400) + 100 ms in (700) = 1700 units = 243 ms
    assert b.fw.fills_ms()[0] == 243


def test_close_holds_the_air_and_estop_vents_everything_for_pulse_max(bench):
    bench.cmd(p.InfFrame, 1, 0, 1000)
    bench.cmd(p.InfFrame, 2, 2, 1000)
    assert bench.cmd(p.CloseFrame) == "ACK"
    assert bench.fw.valve_states() == "------"
    assert bench.cmd(p.EstopFrame) == "ACK"
    assert bench.fw.valve_states() == "VVVVVV" and bench.fw.faults & p.Fault.ESTOP
    bench.run(1.0)  # host silent: the watchdog closes nothing of the emergency stop
    assert bench.fw.watchdog_tripped and bench.fw.valve_states() == "VVVVVV"
    bench.run(1.001)
    assert bench.fw.valve_states() == "------"


def test_estop_latches_until_reset_and_reset_is_refused_while_the_input_is_pressed(bench):
    bench.fw.set_estop_input(True)
    bench.fw.tick()
    assert bench.fw.valve_states() == "VVVVVV"
    assert bench.fw.faults & (p.Fault.ESTOP | p.Fault.ESTOP_INPUT) == 3
    assert bench.cmd(p.InfFrame, 1, 0, 100) == "NAK FAULT"
    assert bench.cmd(p.ResetFrame) == "NAK FAULT"
    bench.fw.set_estop_input(False)
    bench.fw.tick()
    assert bench.fw.faults & p.Fault.ESTOP and not bench.fw.faults & p.Fault.ESTOP_INPUT
    assert bench.cmd(p.ResetFrame) == "ACK"
    assert bench.cmd(p.InfFrame, 1, 0, 100) == "ACK"


# --------------------------------------------------------------------------- telemetry


def test_sta_and_imu_come_at_the_rate_in_firmware_ms_since_boot(peter):
    b = Bench(peter, sim=True, baud=115200)
    b.hello()
    frames = b.run(1.0, hb_period_s=0.1)
    t = [f.t_ms for f in sta(frames)]
    assert t == list(range(20, 1001, 20))  # 50 Hz
    imu = [f for f in frames if isinstance(f, p.ImuFrame)]
    assert 2 * len(t) - 2 <= len(imu) <= 2 * len(t)  # the last ones may still be on the line
    assert {f.module for f in imu} == {1, 2}
    last_sta = None
    for f in frames:  # STA first, then one IMU per module, read at the same ms
        if isinstance(f, p.StaFrame):
            last_sta = f
        elif isinstance(f, p.ImuFrame):
            assert last_sta.t_ms == f.t_ms
    assert b.cmd(p.RateFrame, 10) == "ACK"
    frames = b.run(1.0, hb_period_s=0.1)
    assert np.all(np.diff([f.t_ms for f in sta(frames)]) == 100)


def test_tof_frames_come_at_about_7_hz_per_module_stamped_with_their_sample_time(peter):
    b = Bench(peter, sim=True, baud=115200)
    b.hello()
    sent_at: list = []
    frames = b.run(5.0, hb_period_s=0.1)
    for m in (1, 2):
        tof = [f for f in frames if isinstance(f, p.TofFrame) and f.module == m]
        rate = (len(tof) - 1) / ((tof[-1].t_ms - tof[0].t_ms) / 1000.0)
        assert 6.5 < rate < 7.5
        assert all(f.status == p.TofStatus.OK and 40 <= f.mm <= 60 for f in tof)
    for t_s, line in b.fw.sent:
        f = p.decode_firmware(p.parse_line(line))
        if isinstance(f, p.TofFrame):
            sent_at.append(t_s * 1000.0 - f.t_ms)
    assert 0 <= min(sent_at) and max(sent_at) < 1.0  # sent within the ms of its sample


def test_a_silent_tof_is_reported_as_timeout_and_sets_the_sensor_fault(peter):
    b = Bench(peter, sim=True)
    b.hello()
    b.run(0.5, hb_period_s=0.1)
    assert not b.fw.faults & p.Fault.SENSOR
    b.sim.set_sensor_fault("tof", 2, "silent")
    frames = b.run(1.5, hb_period_s=0.1)
    bad = [f for f in frames if isinstance(f, p.TofFrame) and f.module == 2]
    assert bad and all(f.status == p.TofStatus.TIMEOUT and f.mm == 0 for f in bad)
    assert np.all(np.diff([f.t_ms for f in bad]) == TOF_STALE_MS)
    assert sta(frames)[-1].faults & p.Fault.SENSOR


def test_every_imu_is_read_at_every_telemetry_tick_and_a_silent_one_times_out(peter):
    b = Bench(peter)  # no robot at all: the IMUs never answer
    b.hello()
    frames = b.run(0.1, hb_period_s=0.1)
    imu = [f for f in frames if isinstance(f, p.ImuFrame)]
    assert len(imu) == 2 * len(sta(frames)) and all(f.status == p.ImuStatus.NO_SENSOR for f in imu)
    b = Bench(peter, sim=True)
    b.hello()
    b.run(0.2, hb_period_s=0.1)
    b.sim.set_sensor_fault("imu", 2, "silent")
    frames = b.run(0.3, hb_period_s=0.1)
    late = [f for f in frames if isinstance(f, p.ImuFrame) and f.module == 2][-5:]
    assert all(f.status == p.ImuStatus.TIMEOUT and f.roll_cdeg == 0 for f in late)
    assert sta(frames)[-1].faults & p.Fault.SENSOR
    assert all(f.status == p.ImuStatus.OK for f in frames if isinstance(f, p.ImuFrame) and f.module == 1)


def test_a_tof_reading_its_maximum_is_out_of_range(peter):
    b = Bench(peter, sim=True)
    b.hello()
    b.sim.set_sensor_fault("tof", 1, "max")
    frames = b.run(0.5, hb_period_s=0.1)
    tof = [f for f in frames if isinstance(f, p.TofFrame) and f.module == 1]
    assert tof and all(f.status == p.TofStatus.OUT_OF_RANGE and f.mm == 0 for f in tof)


def test_t_ms_wraps_after_2_to_the_32_ms(peter):
    b = Bench(peter, sim=True, ms_offset=p.T_MS_MOD - 50)
    b.hello()
    frames = b.run(0.2, hb_period_s=0.1)
    t = [f.t_ms for f in sta(frames)]
    assert t[0] == p.T_MS_MOD - 30 and t[-1] < 200 and t[2] == 10


def test_under_congestion_telemetry_is_dropped_whole_and_answers_still_get_through(peter):
    nine = load_robot(REPO / "robots" / "peter-9.toml")
    b = Bench(nine, sim=True, baud=115200)
    b.hello()
    assert b.cmd(p.RateFrame, 100) == "ACK"
    frames = b.run(1.0, hb_period_s=0.1)
    s = sta(frames)
    assert len(s[-1].valves) == 27 and len(s[-1].encode()) <= p.MAX_LINE
    assert b.fw.tx_dropped > 0  # 100 Hz x (STA + 9 IMU) is more than 115200 baud carries
    seqs = [f.seq for f in frames]
    assert len(seqs) < seqs[-1] - seqs[0] + 1  # the host sees the gaps
    for _ in range(5):
        b.fw.feed(p.InfFrame(b.seq, 9, 2, 10).encode())
        b.seq += 1
        got = answers_of(b.run(0.02))
        assert [expect_of(a) for a in got] == ["ACK"]
    assert TX_ANSWER_RESERVE >= len(p.NakFrame(65535, 65535, "UNKNOWN").encode())


def test_the_receive_buffer_is_bounded_and_the_firmware_recovers_after_garbage(bench):
    bench.send(b"\x00" * 100_000)
    bench.send(b"\n")  # the end of the garbage line
    assert bench.fw.rx_overflow > 0 and bench.fw.rx_bad == 1
    assert bench.cmd(p.InfFrame, 1, 0, 10) == "ACK"
