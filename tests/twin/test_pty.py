"""The twin behind a pseudo-terminal, in real time, seen through pyserial and SerialLink."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import serial
from softtwin.serial import protocol as p
from softtwin.serial.link import LOST, READY, SerialLink
from softtwin.twin.pty import PtyTwin

REPO = Path(__file__).resolve().parents[2]


class Host:
    """A bare pyserial host: send frames, collect what the twin sends."""

    def __init__(self, path: str) -> None:
        self.port = serial.Serial(path, 115200, timeout=0.02)
        self.asm = p.LineAssembler(max_line=p.MAX_LINE)
        self.seq = 0

    def send(self, cls, *fields) -> int:
        seq = self.seq
        self.port.write(cls(seq, *fields).encode())
        self.seq += 1
        return seq

    def read(self, duration_s: float, until=None) -> list:
        end = time.monotonic() + duration_s
        out = []
        while time.monotonic() < end:
            for line in self.asm.feed(self.port.read(4096)):
                f = p.decode_firmware(p.parse_line(line))
                out.append(f)
                if until is not None and until(f):
                    return out
        return out

    def hello(self) -> p.VerFrame:
        ref = self.send(p.HelloFrame)
        frames = self.read(1.0, until=lambda f: isinstance(f, p.VerFrame) and f.ref == ref)
        assert isinstance(frames[-1], p.VerFrame), frames
        return frames[-1]

    def close(self) -> None:
        self.port.close()


@pytest.fixture
def twin(peter, tmp_path):
    with PtyTwin(peter, seed=0, link_path=tmp_path / "peter") as t:
        yield t


def per_s(frames, cls, t0_ms, t1_ms, **match) -> float:
    n = sum(
        1
        for f in frames
        if isinstance(f, cls) and t0_ms <= f.t_ms < t1_ms and all(getattr(f, k) == v for k, v in match.items())
    )
    return n / ((t1_ms - t0_ms) / 1000.0)


def test_a_pyserial_host_handshakes_and_gets_telemetry_at_its_rates(twin):
    host = Host(str(twin.link_path))
    try:
        ver = host.hello()
        assert (ver.modules, ver.actuators, ver.watchdog_ms) == (2, (3, 3), 300)
        frames = []
        end = time.monotonic() + 1.6
        while time.monotonic() < end:  # heartbeats keep the watchdog quiet meanwhile
            host.send(p.HbFrame)
            frames += host.read(0.1)
        sta = [f.t_ms for f in frames if isinstance(f, p.StaFrame)]
        t0, t1 = sta[1], sta[-1]
        # RATE 50 (default); a loaded machine delays ticks, and a tick late by more than a
        # period skips it (as the board does after a stall): a little under 50 then
        assert 40 <= per_s(frames, p.StaFrame, t0, t1) <= 51
        for m in (1, 2):
            assert 40 <= per_s(frames, p.ImuFrame, t0, t1, module=m) <= 51
            assert 5.0 <= per_s(frames, p.TofFrame, t0, t1, module=m) <= 9.0  # about 7 Hz
        host.send(p.RateFrame, 20)
        frames = []
        end = time.monotonic() + 1.1
        while time.monotonic() < end:
            host.send(p.HbFrame)
            frames += host.read(0.1)
        sta = [f.t_ms for f in frames if isinstance(f, p.StaFrame)][2:]  # after the RATE
        assert 17 <= (len(sta) - 1) / ((sta[-1] - sta[0]) / 1000.0) <= 21  # RATE 20 Hz
    finally:
        host.close()


def test_the_watchdog_closes_the_valves_after_300_ms_of_host_silence(twin):
    host = Host(twin.path)
    try:
        host.hello()
        sent = time.monotonic()  # the twin's clock (RealClock); the INF cannot arrive before this
        host.send(p.InfFrame, 1, 0, 2000)
        frames = host.read(0.7)
        sta = [f for f in frames if isinstance(f, p.StaFrame)]
        first_open = next(f for f in sta if f.valves[0] == "I")
        first_closed = next(f for f in sta if f.t_ms > first_open.t_ms and f.valves[0] == "-")
        assert 280 <= first_closed.t_ms - first_open.t_ms <= 400  # (a loaded machine: late ticks)
        assert first_closed.faults & p.Fault.WATCHDOG
        opened, closed = [e.t_s for e in twin.sim.valve_log if e.actuator == 0][:2]
        # Not early: 300 ms after the INF (the host's last frame), less the 1 ms of the
        # firmware's millisecond clock, which truncates the tick that received it. Measured
        # from the send, not from the logged opening: the watchdog counts from the tick's clock
        # reading, the log reads the clock again after the frame is parsed, and a loaded 2-core
        # machine can take the CPU or the GIL from the twin's thread in between (a fresh
        # machine logged 298.998 ms from the opening). The send precedes that tick, so this
        # bound needs no scheduling slack (a slow delivery only makes it more lenient, and
        # the STA check above catches a grossly early watchdog); 1 us is float rounding.
        assert closed - sent >= 0.300 - 0.001 - 1e-6
        # Not late: at most 100 ms past 300 ms after the opening (a loaded machine: late ticks)
        assert closed - opened <= 0.4
    finally:
        host.close()


def test_serial_link_recovers_from_a_board_reset_and_an_unplug(twin):
    link = SerialLink(str(twin.link_path), boot_timeout_s=0.3, reconnect_delay_s=0.1)
    try:
        assert link.open()
        assert link.inflate(1, 0, 0.2).ok
        twin.reset_board("EXT")
        assert link.wait_state(LOST, 1.0) or link.counters.reconnects == 1
        assert link.wait_state(READY, 2.0)
        assert link.counters.reconnects == 1 and link.info.reset_cause == "EXT"
        old = twin.path
        twin.unplug()
        assert not Path(old).exists() or os.path.realpath(twin.link_path) == old
        assert link.wait_state(LOST, 2.0)
        new = twin.replug()
        assert os.path.realpath(twin.link_path) == new and Path(new).exists()
        assert link.wait_state(READY, 3.0), link.last_error
        assert link.counters.reconnects == 2 and link.info.reset_cause in ("POWER", None)
        assert link.vent(1, 0, 0.2).ok
    finally:
        link.close()


def test_reset_on_open_makes_the_board_boot_when_a_host_opens_the_port(peter):
    with PtyTwin(peter, seed=0, reset_on_open=True, reset_delay_s=0.1) as twin:
        time.sleep(0.05)
        host = Host(twin.path)
        try:
            frames = host.read(1.0, until=lambda f: isinstance(f, p.BootFrame))
            boot = frames[-1]
            assert isinstance(boot, p.BootFrame) and boot.reset_cause == "EXT"
            assert twin.resets_on_open == 1
            host.hello()
        finally:
            host.close()


def test_frame_faults_on_the_pty_are_counted_by_the_link_which_stays_up(twin):
    link = SerialLink(twin.path, boot_timeout_s=0.2)
    try:
        assert link.open()
        twin.set_line_faults("tx", corrupt=0.2, drop=0.1)
        time.sleep(0.8)
        c = link.counters
        assert link.state == READY and c.frames_corrupt > 3 and c.frames_dropped > 3
        twin.set_line_faults("both", corrupt=0.0, drop=0.0)
        assert link.close_all().ok
    finally:
        link.close()


def test_softtwin_sim_prints_its_device_and_stops_cleanly_on_sigterm(tmp_path):
    link = tmp_path / "robot"
    env = dict(os.environ, PYTHONPATH=str(REPO / "src"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "softtwin.sim", "--link", str(link)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/") and os.path.realpath(link) == path
        host = Host(str(link))
        try:
            assert host.hello().modules == 2
        finally:
            host.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(5.0) == 0
        assert "valves closed" in proc.stderr.read()
        assert not link.is_symlink()
    finally:
        if proc.poll() is None:
            proc.kill()
