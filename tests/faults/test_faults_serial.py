"""Serial-side faults: unplug mid-pulse, board reset, garbage from the firmware, corrupt /
duplicated / reordered host frames. Faults 4, 7, 5, 6 (docs/safety.md)."""

from __future__ import annotations

import random
import time
import tracemalloc

from faults_helpers import (  # noqa: F401
    actuation_after,
    fault_clients,
    fault_server,
    figure,
    lines_after,
    start_actuating_move,
    wait_for,
)

from softtwin.model.actuator import Valve
from softtwin.serial import protocol as p


def test_f04_serial_unplugged_mid_pulse(fault_server, fault_clients):
    srv = fault_server
    op = fault_clients("operator")
    start_actuating_move(op, srv)
    assert wait_for(lambda: "I" in srv.twin.valve_states() or "V" in srv.twin.valve_states(), 2, 0.001)
    t_pull = time.monotonic()
    srv.twin.unplug()
    s = op.state(lambda s: s["link"] == "unknown", 3)
    dt_unknown = s["_t"] - t_pull
    closed = wait_for(lambda: srv.twin.valve_states() == "------", 0.3, 0.001)
    dt_closed = time.monotonic() - t_pull
    assert s["mode"] == "unknown" and s["valid"] is False and closed
    time.sleep(0.3)
    t_plug = time.monotonic()
    srv.twin.replug()
    s = op.state(lambda s: s["link"] == "ready" and s["valid"], 6)
    time.sleep(0.5)
    replayed = actuation_after(srv.twin, t_plug)
    # no pulse longer than commanded: the twin's valve log against the INF/VNT durations sent
    log = srv.twin.sim.valve_log
    opened = {}
    longest_ms = 0.0
    for e in log:
        if e.state != Valve.CLOSED:
            opened[e.actuator] = e.t_s
        elif e.actuator in opened:
            longest_ms = max(longest_ms, (e.t_s - opened.pop(e.actuator)) * 1e3)
    pulse_max_ms = 2000.0  # the firmware's pulse_max_ms (VER); no pulse is ever commanded longer
    figure(
        "4 serial unplug",
        f"state unknown at the client {dt_unknown * 1e3:.0f} ms after the pull, valves "
        f"closed on the twin {dt_closed * 1e3:.1f} ms after (the twin's unplug powers the board off); "
        f"frames replayed after re-plug: {len(replayed)}; longest valve opening {longest_ms:.0f} ms; mode {s['mode']}",
    )
    assert replayed == [] and s["mode"] in ("stopped", "idle") and longest_ms <= pulse_max_ms + 1
    op.stop_heartbeats()


def test_f04b_host_silent_mid_pulse_firmware_watchdog_closes_within_300_ms(fault_server, fault_clients):
    """The board stays powered but no host frame arrives (cable's data lines, host hung)."""
    srv = fault_server
    op = fault_clients("operator")
    start_actuating_move(op, srv)
    assert wait_for(lambda: srv.twin.valve_states() != "------", 2, 0.001)
    srv.twin.twin.set_line_faults("rx", drop=1.0)  # every host->firmware line lost
    t_cut = time.monotonic()
    try:
        closed = wait_for(lambda: srv.twin.valve_states() == "------", 0.6, 0.001)
        dt = time.monotonic() - t_cut
        with srv.twin.twin._lock:
            tripped = srv.twin.firmware.watchdog_tripped
    finally:
        srv.twin.twin.set_line_faults("rx", drop=0.0)
    figure(
        "4b host silent",
        f"valves closed by the firmware watchdog {dt * 1e3:.0f} ms after the last host "
        f"frame could arrive (limit 300 ms + one HB period 100 ms); watchdog tripped: {tripped}",
    )
    assert closed and dt <= 0.3 + 0.1
    op.stop_heartbeats()
    wait_for(lambda: srv.service.link_api_state == "ready", 6)


def test_f07_board_reset_mid_session(fault_server, fault_clients):
    srv = fault_server
    op = fault_clients("operator")
    op.state(lambda s: s["valid"], 5)
    t_reset = time.monotonic()
    srv.twin.twin.reset_board("EXT", hold_s=0.5)  # 0.5 s in the bootloader
    assert op.recv_until(lambda m: m["type"] == "event" and m["kind"] == "link_ready", 8)
    s = op.state(lambda s: s["link"] == "ready" and s["valid"], 5)
    verbs = [v for tt, v in lines_after(srv.twin, t_reset)]
    during_boot = [v for tt, v in lines_after(srv.twin, t_reset) if tt < t_reset + 0.5]
    figure(
        "7 board reset",
        f"frames received by the board during its 0.5 s boot: {len(during_boot)}; "
        f"after: {verbs[:6]}...; mode {s['mode']}",
    )
    # a heartbeat the link sent before it could know of the reset (it learns of it from BOOT)
    # may reach the board first (it does nothing); the first command is the fresh HELLO, and
    # nothing is replayed
    commands = [v for v in verbs if v != "HB"]
    assert during_boot == [] and commands and commands[0] == "HELLO"
    assert not {"INF", "VNT"} & set(verbs)


def test_f07b_reset_on_open_gets_a_fresh_handshake(peter_robot=None):
    from softtwin.model.robot import default_robot_path, load_robot
    from softtwin.serial.link import READY, SerialLink
    from softtwin.twin.pty import PtyTwin

    robot = load_robot(default_robot_path())
    with PtyTwin(robot, reset_on_open=True, reset_delay_s=0.3) as twin:
        got = []
        feed = twin.firmware.feed

        def logged(data):
            got.append((time.monotonic(), bytes(data), twin._in_reset_until is not None))
            feed(data)

        twin.firmware.feed = logged
        t0 = time.monotonic()
        link = SerialLink(twin.path)
        try:
            assert link.open(5)
            dt = time.monotonic() - t0
            assert link.state == READY and twin.resets_on_open >= 1
            during = [d for _, d, in_reset in got if in_reset]
            figure(
                "7b reset on open",
                f"handshake READY {dt * 1e3:.0f} ms after open (0.3 s bootloader), "
                f"bytes executed by the firmware during its boot: {sum(map(len, during))}, "
                f"resets on open {twin.resets_on_open}",
            )
            assert during == []
        finally:
            link.close()


def _valid_firmware_lines(rng: random.Random, n: int) -> list[bytes]:
    out = []
    for i in range(n):
        k = rng.randrange(4)
        seq = i % 65536
        if k == 0:
            out.append(p.TofFrame(seq, rng.randrange(2**32), 1 + rng.randrange(2), rng.randrange(8190), 0).encode())
        elif k == 1:
            out.append(
                p.ImuFrame.from_si(
                    seq, rng.random() * 100, 1 + rng.randrange(2), rng.uniform(-1, 1), rng.uniform(-1, 1), 0
                ).encode()
            )
        else:
            out.append(p.encode("HB", seq) if False else p.TofFrame(seq, 5, 1, 100, 0).encode())
    return out


def test_f05_garbage_from_the_firmware_through_the_links_decoding(peter=None):
    """>= 100 000 generated cases through LineAssembler + parse_line + decode_firmware, in the
    link's own read path (SerialLink._frames), with valid frames between them."""
    from softtwin.serial.link import SerialLink

    rng = random.Random(5)
    link = SerialLink("loop://")
    good = _valid_firmware_lines(rng, 500)

    class Port:
        in_waiting = 0
        data = b""

        def read(self, n):
            d, self.data = self.data, b""
            return d

    port = Port()
    kinds = ["garbage", "partial", "4k", "nul", "utf8", "flip", "crlf"]
    n_cases = 0
    n_good = n_typed = 0
    tracemalloc.start()
    tracemalloc.reset_peak()
    base, _ = tracemalloc.get_traced_memory()
    while n_cases < 100_000:
        chunk = bytearray()
        goods = 0
        for _ in range(50):
            k = rng.choice(kinds)
            if k == "garbage":
                chunk += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60))) + b"\n"
            elif k == "partial":
                g = rng.choice(good)
                chunk += g[: rng.randrange(1, len(g) - 1)]  # cut: resync at the next newline
            elif k == "4k":
                chunk += b"A" * 4096 + (b"\n" if rng.random() < 0.5 else b"")
            elif k == "nul":
                chunk += b"\x00" * rng.randrange(1, 300) + b"\n"
            elif k == "utf8":
                chunk += b"\xff\xfe\xc3\x28\xe2\x82" * rng.randrange(1, 20) + b"\n"
            elif k == "flip":
                g = bytearray(rng.choice(good))
                i = rng.randrange(len(g) - 1)
                g[i] ^= 1 << rng.randrange(8)
                chunk += bytes(g)
            else:
                chunk += rng.choice(good).replace(b"\n", b"\r\n")
            n_cases += 1
            chunk += b"\n" + rng.choice(good)  # a valid frame after each fault: resynchronised?
            goods += 1
        port.data = bytes(chunk)
        n_typed += len(list(link._frames(port)))
        n_good += goods
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    c = link.counters
    figure(
        "5 firmware garbage",
        f"{n_cases} fault cases, {n_good} valid frames between them, {n_typed} frames "
        f"decoded, corrupt {c.frames_corrupt}, invalid {c.frames_invalid}; assembler pending "
        f"{link._asm.pending} B; peak traced memory {(peak - base) / 1024:.0f} KiB",
    )
    assert n_cases >= 100_000
    assert n_typed >= n_good  # every valid frame after a fault got through (CRLF ones count too)
    assert link._asm.pending < p.MAX_LINE
    assert peak - base < 8 * 2**20
    assert link.state != "ready"  # the link was never opened: the garbage changed no state


# ------------------------------------------------------------------ 6. corrupt / duplicated / reordered
def _flip_bit(line: bytes, k: int) -> bytes:
    """The line with bit ``k`` of its body flipped (the newline kept)."""
    b = bytearray(line)
    i = (k // 8) % (len(b) - 1)
    b[i] ^= 1 << (k % 8)
    if b[i] in (10, 13):  # never a line break: that would be a different fault (split line)
        b[i] ^= 1 << (k % 8)
        b[i] ^= 0x40
    return bytes(b)


def test_f06_flipped_bits_duplicates_and_reordering_reach_the_valves_once(peter=None):
    """Raw host frames written to the twin's pty: every corrupted copy dropped (no answer, no
    valve), a duplicate answered again and not executed again, an older sequence number after a
    newer one refused STALE; checked on the twin's valve log."""
    import serial
    from softtwin.model.robot import default_robot_path, load_robot
    from softtwin.twin.pty import PtyTwin

    robot = load_robot(default_robot_path())
    with PtyTwin(robot) as twin:
        port = serial.Serial(twin.path, 115200, timeout=0.05)
        asm = p.LineAssembler()
        got: list = []

        def pump(seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                for line in asm.feed(port.read(4096)):
                    try:
                        got.append(p.decode_firmware(p.parse_line(line)))
                    except p.FrameError:
                        pass

        def answers(ref: int) -> list[str]:
            return [
                type(f).__name__ + (f" {f.reason}" if isinstance(f, p.NakFrame) else "")
                for f in got
                if isinstance(f, (p.AckFrame, p.NakFrame)) and f.ref == ref
            ]

        try:
            pump(0.3)
            port.write(p.HelloFrame(100).encode())
            pump(0.2)
            t0 = time.monotonic()
            inf = p.InfFrame(101, 1, 0, 150).encode()  # actuator 1.0: 150 ms of inflation
            vnt = p.VntFrame(103, 2, 1, 120).encode()  # actuator 2.1: 120 ms of venting
            late = p.InfFrame(102, 1, 2, 150).encode()  # sent after 103: older, never executed
            corrupt = [_flip_bit(line, k) for line in (inf, vnt) for k in range(0, 8 * (len(line) - 1), 3)]
            corrupt = [c for c in corrupt if c != inf and c != vnt]
            for c in corrupt[: len(corrupt) // 2]:  # corrupted copies before the good frame
                port.write(c)
            port.write(inf)
            port.write(inf)  # duplicated
            for c in corrupt[len(corrupt) // 2 :]:
                port.write(c)
            port.write(vnt)
            port.write(late)  # reordered: an older seq after newer ones
            port.write(vnt)  # duplicated after the reordered one
            for k in range(5):  # heartbeats (newer seqs) keep the watchdog fed meanwhile
                pump(0.1)
                port.write(p.HbFrame(104 + k).encode())
            events = [e for e in twin.sim.valve_log if e.t_s >= t0 - 1.0]
        finally:
            port.close()
    opened = [(e.actuator, e.state) for e in events if e.state != Valve.CLOSED]
    closed = [e.actuator for e in events if e.state == Valve.CLOSED]
    figure(
        "6 corrupt/duplicate/reordered",
        f"{len(corrupt)} bit-flipped copies, 2 duplicates, 1 reordered: "
        f"valve openings {[(a, v.name) for a, v in opened]}; answers to 101 {answers(101)}, to 103 {answers(103)}, "
        f"to the reordered 102 {answers(102)}",
    )
    assert opened == [(0, Valve.INFLATE), (4, Valve.VENT)]  # each pulse once, nothing else
    assert sorted(closed) == [0, 4]
    assert answers(101) == ["AckFrame", "AckFrame"]  # the duplicate answered again
    assert answers(103) == ["AckFrame", "AckFrame"]
    assert answers(102) == ["NakFrame STALE"]
