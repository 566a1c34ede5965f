"""Smoke test of the real AVR firmware in simavr (ATmega2560, 16 MHz), nothing on I2C.

Builds ``firmware/build-avr/softtwin.elf`` and the simavr harness (``make -C firmware avr
sim``), boots the firmware with USART0 bridged to a pseudo-terminal, and talks to it over
pyserial: handshake, sensor-fault reporting with no sensors attached, the watchdog measured on
the firmware's own clock (STA t_ms) and on the simulator's clock (valve pin trace), and the
emergency-stop input. CRCs are computed here: this test does not depend on softtwin.serial.protocol.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

serial = pytest.importorskip("serial", reason="pyserial is needed to talk to the pty")

ROOT = Path(__file__).resolve().parents[2]
FIRMWARE = ROOT / "firmware"
ELF = FIRMWARE / "build-avr" / "softtwin.elf"
HEX = FIRMWARE / "build-avr" / "softtwin.hex"
SIM = FIRMWARE / "build-sim" / "softtwin_sim"

WATCHDOG_MS = 300
RATE_HZ = 50
PERIOD_MS = 1000 // RATE_HZ
LOOP_ALLOWANCE_MS = 5  # one main-loop period, generously (measured ~0.1 ms, I2C stalls ~3 ms)


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE, bit by bit."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def seal(body: str) -> bytes:
    raw = body.encode("ascii")
    return raw + b"*%04X\n" % crc16(raw)


def unseal(line: bytes) -> list[str]:
    """Checks one received line (without LF) and returns its words; fails on a bad frame."""
    body, star, crc = line.rpartition(b"*")
    assert star and len(crc) == 4, f"firmware sent a frame without a checksum: {line!r}"
    assert int(crc, 16) == crc16(body) and crc == crc.upper(), f"bad CRC from firmware: {line!r}"
    return body.decode("ascii").split(" ")


def _missing_tools() -> str | None:
    if not shutil.which("avr-g++") or not shutil.which("avr-objcopy"):
        return "avr-gcc is not installed (apt-get install gcc-avr avr-libc)"
    if not Path("/usr/share/arduino/hardware/arduino/avr/cores/arduino").is_dir():
        return "the Arduino AVR core is not installed (apt-get install arduino-core-avr)"
    if not Path("/usr/include/simavr/sim_avr.h").exists():
        return "simavr's development files are missing (apt-get install libsimavr-dev libelf-dev)"
    return None


class Link:
    """The host end of the pty: a reader thread splits lines and checks every frame."""

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, 115200, timeout=0.05)
        self.frames: list[list[str]] = []
        self.lock = threading.Lock()
        self.seq = 0
        self._stop = False
        self.errors: list[str] = []
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        buf = b""
        while not self._stop:
            try:
                buf += self.ser.read(4096)
            except Exception as e:  # the simulator went away
                self.errors.append(repr(e))
                return
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                try:
                    words = unseal(line)
                except AssertionError as e:
                    self.errors.append(str(e))
                    continue
                with self.lock:
                    self.frames.append(words)

    def close(self) -> None:
        self._stop = True
        self.thread.join(timeout=2)
        self.ser.close()

    def mark(self) -> int:
        with self.lock:
            return len(self.frames)

    def since(self, mark: int) -> list[list[str]]:
        with self.lock:
            return list(self.frames[mark:])

    def send(self, verb: str, *fields: object, seq: int | None = None) -> int:
        if seq is None:
            self.seq = (self.seq + 1) % 65536
            seq = self.seq
        self.ser.write(seal(" ".join([verb, str(seq), *map(str, fields)])))
        return seq

    def wait(self, mark: int, pred, timeout: float = 5.0) -> list[str]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for f in self.since(mark):
                if pred(f):
                    return f
            time.sleep(0.01)
        raise AssertionError(f"no matching frame within {timeout} s; last frames: {self.since(mark)[-8:]}")

    def answer(self, mark: int, ref: int, timeout: float = 5.0) -> list[str]:
        return self.wait(mark, lambda f: f[0] in ("ACK", "NAK", "VER") and int(f[2]) == ref, timeout)

    def hello(self) -> list[str]:
        m = self.mark()
        self.seq = 0
        return self.answer(m, self.send("HELLO", seq=0))


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    why = _missing_tools()
    if why:
        pytest.skip(f"simavr smoke test skipped: {why}")
    build = subprocess.run(["make", "-C", str(FIRMWARE), "avr", "sim"], capture_output=True, text=True)
    assert build.returncode == 0, f"make -C firmware avr sim failed:\n{build.stdout[-3000:]}\n{build.stderr[-3000:]}"
    assert HEX.exists() and ELF.exists() and SIM.exists()
    trace = tmp_path_factory.mktemp("simavr") / "trace.txt"
    proc = subprocess.Popen(
        [str(SIM), "--timeout", "180", "--trace", str(trace), "--wait-stdin", str(ELF)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline()
        assert first.startswith("PTY "), f"harness did not report its pty: {first!r} {proc.stderr.read()}"
        link = Link(first.split()[1])
        proc.stdin.write("go\n")  # the firmware starts only now, so BOOT is not missed
        proc.stdin.flush()
        link.trace = trace  # type: ignore[attr-defined]
        link.proc = proc  # type: ignore[attr-defined]
        yield link
        link.close()
        assert not link.errors, link.errors
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_firmware_boots_and_answers_hello_with_its_configuration(sim):
    boot = sim.wait(0, lambda f: f[0] == "BOOT")
    assert boot[1] == "0" and boot[2] == "1.0.0"
    assert boot[3] in ("POWER", "EXT", "WDT", "BOD", "OTHER")
    ver = sim.hello()
    assert ver[0] == "VER"
    assert ver[2:] == ["0", "1", "1.0.0", "2", "3,3", "2000", "6000", "300"]


def test_missing_sensors_are_reported_and_the_firmware_keeps_answering(sim):
    sim.hello()
    m = sim.mark()
    time.sleep(2.5)  # past the IMU boot time and at least one re-probe of every sensor
    frames = sim.since(m)
    tof = [f for f in frames if f[0] == "TOF"]
    imu = [f for f in frames if f[0] == "IMU"]
    sta = [f for f in frames if f[0] == "STA"]
    assert {f[3] for f in tof} == {"1", "2"}, "a TOF frame per module"
    assert all(f[5] == "1" and f[4] == "0" for f in tof), f"TOF status NO_SENSOR, mm 0: {tof[:4]}"
    assert {f[3] for f in imu} == {"1", "2"}
    assert all(f[7] == "1" for f in imu), f"IMU status NO_SENSOR: {imu[:4]}"
    assert sta and all(int(f[3], 16) & 0x8 for f in sta), "STA fault bit 8 (SENSOR)"
    # still alive and answering, sensor probes (with I2C timeouts) notwithstanding
    m = sim.mark()
    ref = sim.send("RATE", RATE_HZ)
    assert sim.answer(m, ref)[0] == "ACK"
    # every frame arrived: no gap in the firmware's numbering at 50 Hz
    seqs = [int(f[1]) for f in sim.since(0)]
    gaps = [(a, b) for a, b in zip(seqs, seqs[1:]) if (b - a) % 65536 != 1]
    assert not gaps, f"frames lost between {gaps[:5]}"


def _trace_events(path: Path) -> list[tuple[float, str]]:
    out = []
    for line in path.read_text().splitlines():
        us, _, event = line.partition(" ")
        out.append((float(us), event))
    return out


def test_watchdog_closes_the_valves_within_300ms_plus_one_period_of_the_last_frame(sim):
    m = sim.mark()
    sim.hello()
    time.sleep(0.1)  # a few status frames before the command
    ref = sim.send("INF", 1, 0, 2000)
    assert sim.answer(m, ref)[0] == "ACK"
    frames = sim.since(m)
    i_ack = next(i for i, f in enumerate(frames) if f[0] == "ACK" and int(f[2]) == ref)
    # silence: wait for STA frames to show the valves closed with the watchdog fault
    closed = sim.wait(m + i_ack, lambda f: f[0] == "STA" and f[4] == "------" and int(f[3], 16) & 0x4, 3.0)
    frames = sim.since(m)
    sta = [(i, f) for i, f in enumerate(frames) if f[0] == "STA"]
    before = [f for i, f in sta if i < i_ack]
    after = [f for i, f in sta if i > i_ack]
    assert before and after
    t_b = int(before[-1][2])           # last status before the INF was handled
    t_a = int(after[0][2])             # first status after it
    assert after[0][4][0] == "I", f"inflating right after the ACK: {after[0]}"
    t_open_last = max(int(f[2]) for f in after if f[4][0] == "I")
    t_s = int(closed[2])
    upper = t_s - t_b                  # >= the true latency
    lower = t_open_last - t_a          # <= the true latency
    print(f"\n[ measured ] simavr watchdog (firmware t_ms): valves closed between {lower} and "
          f"{upper} ms after the last frame (STA every {PERIOD_MS} ms)")
    assert lower >= WATCHDOG_MS - 2 * PERIOD_MS, "closed too early"
    assert upper <= WATCHDOG_MS + 2 * PERIOD_MS + LOOP_ALLOWANCE_MS, \
        "the bracket is 300 ms + one loop + one STA period + the STA period before the ACK"
    # the 2000 ms pulse was cut, not completed: fills stopped near 300 ms
    fill = int(closed[5].split(",")[0])
    assert WATCHDOG_MS - 5 <= fill <= WATCHDOG_MS + 5, closed

    # The simulator's own clock: from the valve opening (the step that handled INF, which is
    # when the watchdog was last fed) to every valve closed.
    events = _trace_events(sim.trace)
    opened = [us for us, e in events if e.startswith("valves ") and e != "valves 0000"]
    shut = [us for us, e in events if e == "valves 0000" and opened and us > opened[-1]]
    assert opened and shut, events[-10:]
    latency_ms = (shut[0] - opened[-1]) / 1000
    loops = [e for _, e in events if e.startswith("loop ")]
    print(f"[ measured ] simavr watchdog (simulator clock): {latency_ms:.1f} ms from the valve "
          f"opening to every valve closed; main loop period: {loops[-1][5:] if loops else '?'}")
    assert WATCHDOG_MS - 2 <= latency_ms <= WATCHDOG_MS + LOOP_ALLOWANCE_MS
    # the watchdog fault clears on the next valid frame
    m = sim.mark()
    sim.send("HB")
    sim.wait(m, lambda f: f[0] == "STA" and not int(f[3], 16) & 0x4)


def test_emergency_stop_input_vents_latches_and_needs_reset_after_release(sim):
    sim.hello()
    m = sim.mark()
    sim.proc.send_signal(signal.SIGUSR1)  # press: PE4 (pin 2) low
    sta = sim.wait(m, lambda f: f[0] == "STA" and int(f[3], 16) & 0x3 == 0x3)
    assert sta[4] == "VVVVVV", sta
    m = sim.mark()
    assert sim.answer(m, sim.send("INF", 1, 0, 100))[3] == "FAULT"
    assert sim.answer(m, sim.send("RESET"))[3] == "FAULT", "refused while still pressed"
    sim.proc.send_signal(signal.SIGUSR2)  # release
    m = sim.mark()
    sim.wait(m, lambda f: f[0] == "STA" and not int(f[3], 16) & 0x2)
    assert sim.answer(m, sim.send("RESET"))[0] == "ACK"
    m = sim.mark()
    sim.send("HB")
    sta = sim.wait(m, lambda f: f[0] == "STA")
    assert not int(sta[3], 16) & 0x1, "ESTOP latch cleared"
    boots = [f for f in sim.since(0) if f[0] == "BOOT"]
    assert len(boots) == 1, "the firmware never reset (AVR watchdog, crash) during the session"
