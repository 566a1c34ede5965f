"""SerialLink against a misbehaving fake firmware behind a pseudo-terminal."""

from __future__ import annotations

import math
import threading
import time

import pytest
from fake_firmware import FakeFirmware, Pty, point_symlink

from softtwin.serial import link as L
from softtwin.serial import protocol as p

FAST = dict(
    boot_timeout_s=0.3,
    handshake_timeout_s=0.2,
    handshake_attempts=3,
    command_timeout_s=0.3,
    silence_timeout_s=0.4,
    reconnect_delay_s=0.05,
)


def wait_for(cond, timeout_s: float = 2.0, step_s: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return cond()


@pytest.fixture
def pty():
    pair = Pty.open()
    yield pair
    pair.close()


@pytest.fixture
def make(pty):
    """make(**fake_kwargs, link=dict(...)) -> (fake, link); both cleaned up."""
    made = []

    def _make(link_kwargs: dict | None = None, **fake_kwargs):
        fake = FakeFirmware(pty, **fake_kwargs).start()
        states: list[str] = []
        kw = {**FAST, **(link_kwargs or {})}
        kw.setdefault("on_state", states.append)
        link = L.SerialLink(pty.path, **kw)
        link.states = states  # type: ignore[attr-defined]
        made.append((fake, link))
        return fake, link

    yield _make
    for fake, link in made:
        link.close()
        fake.stop()


def test_link_handshakes_after_boot_and_exposes_robot_info(make):
    fake, link = make(boot_delay_s=0.1)
    assert link.open()
    info = link.info
    assert (info.proto, info.modules, info.actuators) == (1, 2, (3, 3))
    assert (info.pulse_max_s, info.fill_max_s, info.watchdog_s) == (2.0, 6.0, 0.3)
    assert info.reset_cause == "POWER" and info.limits == p.RobotLimits()
    first_rx = fake.received[0]
    assert first_rx[1].startswith(b"HELLO ")
    assert first_rx[0] >= fake.boot_sent[0], "the link sent something during the boot"
    assert link.states[:2] == [L.CONNECTING, L.READY] or link.states[0] == L.READY


def test_link_sends_nothing_until_the_boot_timeout_when_no_boot_comes(make):
    fake, link = make(boot_delay_s=None, link_kwargs={"boot_timeout_s": 0.3})
    t0 = time.monotonic()
    assert link.open()
    assert fake.received[0][0] - t0 >= 0.28
    assert link.info.reset_cause is None


def test_link_refuses_firmware_of_another_protocol_version(make):
    fake, link = make(proto=2)
    with pytest.raises(L.LinkError, match="speaks protocol 2, this host speaks 1"):
        link.open()
    assert link.state == L.LOST


def test_link_delivers_telemetry_in_si_units_across_the_clock_wrap(make):
    got: list = []
    fake, link = make(t0_ms=p.T_MS_MOD - 150, rate_hz=50, link_kwargs={"on_telemetry": got.append})
    assert link.open()
    wrap_s = p.T_MS_MOD / 1000.0
    assert wait_for(
        lambda: (
            sum(isinstance(s, L.TofSample) for s in got) >= 4
            and any(isinstance(s, L.StatusSample) and s.t_s > wrap_s + 0.1 for s in got)
        ),
        3.0,
    )
    tof = [s for s in got if isinstance(s, L.TofSample)]
    imu = [s for s in got if isinstance(s, L.ImuSample)]
    sta = [s for s in got if isinstance(s, L.StatusSample)]
    assert {s.module for s in tof} == {1, 2} and {s.module for s in imu} == {1, 2}
    assert tof[-1].distance_m == pytest.approx((40 + tof[-1].module) / 1000.0) and tof[-1].ok
    m2 = next(s for s in imu if s.module == 2)
    assert m2.roll_rad == pytest.approx(math.radians(3.0))
    assert m2.pitch_rad == pytest.approx(math.radians(-1.5)) and m2.calib == 3
    assert sta[-1].valves == "------" and sta[-1].fills_s == (0.0,) * 6
    assert sta[-1].faults == p.Fault(0) and link.last_status is not None
    times = [s.t_s for s in sta]
    assert times == sorted(times), "the firmware clock was not unwrapped"
    assert times[0] < wrap_s < times[-1], "no samples on both sides of the u32 wrap"
    now = time.monotonic()
    assert all(now - 5.0 < s.host_t_s <= now for s in got)
    assert len(link.telemetry) == min(len(got), 1024)
    c = link.counters
    assert c.frames_ok >= len(got) and c.frames_corrupt == 0 and c.frames_dropped == 0


def test_link_commands_are_acknowledged_or_refused_with_reasons(make):
    fake, link = make()
    assert link.open()
    r = link.inflate(1, 0, 0.5)
    assert r.ok and r.confirmed and r.reason == "" and 0 <= r.latency_s < 0.3
    assert fake.lines("INF")[-1].startswith(b"INF %d 1 0 500*" % r.seq)
    assert link.vent(2, 2, 1.75).ok and fake.lines("VNT")[-1].split(b" ")[4][:4] == b"1750"
    assert link.close_all().ok
    assert link.set_rate(25).ok
    assert link.estop().ok
    refused = link.inflate(1, 1, 0.2)
    assert (refused.ok, refused.reason, refused.confirmed) == (False, "FAULT", True)
    assert link.reset_faults().ok and link.inflate(1, 1, 0.2).ok
    sent = len(fake.received)
    for bad in (
        link.inflate(3, 0, 0.5),
        link.inflate(1, 3, 0.5),
        link.vent(1, 0, 2.5),
        link.inflate(1, 0, 0.0),
        link.set_rate(0),
        link.set_rate(101),
    ):
        assert (bad.ok, bad.reason, bad.seq) == (False, "RANGE", None)
    assert "module 3 outside 1..2" in link.inflate(3, 0, 0.5).detail
    time.sleep(0.05)
    assert not [ln for _, ln in fake.received[sent:] if not ln.startswith(b"HB ")]
    with pytest.raises(ValueError, match="duration_s nan"):
        link.inflate(1, 0, float("nan"))
    c = link.counters
    assert (c.acks, c.naks, c.timeouts) == (7, 1, 0)


def test_link_survives_garbage_between_frames(make):
    fake, link = make(rate_hz=50)
    assert link.open()
    junk = [
        b"garbage\n",
        b"\x00\x00\x00\n",
        b"\xff\xfe\xc3\x28 not utf-8\n",
        b"A" * 4096 + b"\n",
        b"\x00" * 4096 + b"\n",
        b"STA 1 2 3",
        b"*1234\n",
        p.seal("TOF 9 1 1 1 1")[:-3] + b"\n",
        p.seal("XYZ 1 2"),
        b"\r\n",
        b"TOF 1 2 1 40 0*0000\n",
    ]
    for j in junk:
        fake.write(j)
        time.sleep(0.005)
    assert link.inflate(1, 2, 0.1).ok
    t = time.monotonic()
    assert wait_for(lambda: any(isinstance(s, L.TofSample) and s.host_t_s > t for s in link.telemetry.drain()), 2.0)
    c = link.counters
    assert link.state == L.READY and c.reconnects == 0
    assert c.frames_corrupt >= 9 and c.frames_invalid >= 1


def test_link_counts_frames_lost_from_sequence_gaps(make):
    fake, link = make()
    assert link.open()
    fake.seq_skip = 5
    assert wait_for(lambda: link.counters.frames_dropped == 5, 1.0)
    assert link.state == L.READY


def test_commands_time_out_when_the_firmware_is_silent_then_the_link_is_lost(make):
    fake, link = make()
    assert link.open()
    fake.silent = True
    r = link.inflate(1, 0, 0.5, timeout_s=0.15)
    assert (r.ok, r.reason) == (False, L.REASON_TIMEOUT)
    assert 0.14 <= r.latency_s < 0.5 and "no answer to INF" in r.detail
    assert link.counters.timeouts == 1
    assert link.wait_state(L.LOST, 1.5)
    assert link.close_all().reason in (L.REASON_NOT_READY,)
    fake.silent = False
    assert link.wait_state(L.READY, 3.0)
    assert link.counters.reconnects == 1 and link.inflate(1, 0, 0.1).ok


def test_board_reset_during_a_command_fails_it_and_nothing_is_replayed(make):
    def on_command(frame: p.Frame):
        if frame.verb == "INF" and len(fake.lines("INF")) == 1:
            return "REBOOT"
        return None

    fake, link = make(on_command=on_command)
    assert link.open()
    r = link.inflate(1, 0, 0.5, timeout_s=1.0)
    assert (r.ok, r.reason) == (False, L.REASON_LINK_LOST) and r.latency_s < 0.5
    assert "board reset (EXT)" in r.detail
    assert link.wait_state(L.READY, 2.0)
    assert len(fake.lines("HELLO")) == 2 and link.info.reset_cause == "EXT"
    assert link.inflate(1, 1, 0.25).ok
    time.sleep(0.3)
    assert len(fake.lines("INF")) == 2, "a command was replayed"
    assert fake.lines("INF")[0].split(b" ")[2:4] == [b"1", b"0"]
    c = link.counters
    assert (c.reconnects, c.lost_commands) == (1, 1)
    assert L.LOST in link.states


def test_unplugged_port_is_lost_then_reconnected_through_a_repointed_symlink(tmp_path):
    first, second = Pty.open(), Pty.open()
    port = tmp_path / "peter"
    point_symlink(port, first.path)
    states: list[str] = []
    fake1 = FakeFirmware(first).start()
    link = L.SerialLink(str(port), on_state=states.append, **FAST)
    try:
        assert link.open()
        assert link.inflate(1, 0, 0.1).ok
        fake1.unplug()
        assert link.wait_state(L.LOST, 1.0)
        assert link.inflate(1, 0, 0.1).reason == L.REASON_NOT_READY
        time.sleep(0.2)  # it retries while the port is gone
        point_symlink(port, second.path)
        fake2 = FakeFirmware(second).start()
        try:
            assert link.wait_state(L.READY, 3.0)
            assert link.counters.reconnects == 1
            assert link.inflate(1, 0, 0.1).ok
            assert len(fake2.lines("INF")) == 1 and len(fake1.lines("INF")) == 1
        finally:
            link.close()
            fake2.stop()
        assert states.count(L.READY) == 2 and L.LOST in states
    finally:
        link.close()
        first.close()
        second.close()


def test_heartbeat_is_sent_every_100_ms_well_inside_the_watchdog(make):
    fake, link = make()
    assert link.open()
    time.sleep(1.05)
    hb = [t for t, line in fake.received if line.startswith(b"HB ")]
    assert 8 <= len(hb) <= 12
    gaps = [b - a for a, b in zip(hb, hb[1:])]
    assert max(gaps) < 0.25 and 0.08 < sum(gaps) / len(gaps) < 0.12
    assert link.counters.heartbeats >= len(hb)
    seqs = [p.parse_line(line).seq for _, line in fake.received]
    assert seqs == sorted(seqs), "frames left the host out of sequence order"


def test_close_sends_close_and_joins_the_threads(make):
    fake, link = make()
    assert link.open()
    before = {t.name for t in threading.enumerate()}
    assert any(n.startswith("link-io") for n in before)
    link.close()
    assert fake.lines("CLOSE"), "CLOSE was not sent"
    assert link.state == L.CLOSED
    assert not [
        t
        for t in threading.enumerate()
        if t.name.startswith(("link-io", "link-hb")) and t.is_alive() and pty_path_in(t.name, link.port_url)
    ]
    assert link.inflate(1, 0, 0.1).reason == L.REASON_CLOSED
    link.close()  # idempotent
    with pytest.raises(L.LinkError, match="closed"):
        link.open()


def pty_path_in(name: str, path: str) -> bool:
    return name.endswith(path)


def test_concurrent_commands_all_get_their_own_answer(make):
    fake, link = make()
    assert link.open()
    results: list = []
    threads = [
        threading.Thread(target=lambda i=i: results.append(link.inflate(1 + i % 2, i % 3, 0.01 * (i + 1))))
        for i in range(12)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(r.ok for r in results) and len({r.seq for r in results}) == 12
    assert not any(b"STALE" in line for line in fake.lines())


def test_loop_url_opens_but_an_echo_is_no_firmware():
    link = L.SerialLink("loop://", **{**FAST, "boot_timeout_s": 0.05, "handshake_attempts": 1, "reconnect": False})
    try:
        assert not link.open(wait_s=0.5)
        assert link.counters.frames_invalid >= 1  # its own HELLO came back
    finally:
        link.close()
