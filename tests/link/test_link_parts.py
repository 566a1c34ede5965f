"""Building blocks of softtwin.serial.link: clock unwrapping, bounded queue, callbacks, arguments."""

from __future__ import annotations

import time

import pytest
from fake_firmware import FakeFirmware, Pty

from softtwin.serial import link as L
from softtwin.serial import protocol as p

FAST = dict(
    boot_timeout_s=0.2, handshake_timeout_s=0.2, command_timeout_s=0.3, silence_timeout_s=0.4, reconnect_delay_s=0.05
)


def test_time_unwrapper_unwraps_the_u32_clock_and_tolerates_reordering():
    u = L.TimeUnwrapper()
    top = p.T_MS_MOD
    assert u.unwrap_s(top - 10) == pytest.approx((top - 10) / 1000)
    assert u.unwrap_s(5) == pytest.approx((top + 5) / 1000)
    assert u.unwrap_s(top - 20) == pytest.approx((top - 20) / 1000)  # late, not a wrap
    assert u.unwrap_s(30) == pytest.approx((top + 30) / 1000)
    u.reset()
    assert u.unwrap_s(7) == pytest.approx(0.007)


def test_telemetry_queue_drops_the_oldest_and_counts():
    q = L.TelemetryQueue(3)
    assert [q.put(i) for i in range(5)] == [True, True, True, False, False]
    assert q.dropped == 2 and q.drain() == [2, 3, 4] and q.get() is None
    t0 = time.monotonic()
    assert q.get(timeout_s=0.05) is None and time.monotonic() - t0 >= 0.04
    with pytest.raises(ValueError, match="maxlen 0"):
        L.TelemetryQueue(0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"boot_timeout_s": -1}, "boot_timeout_s = -1"),
        ({"heartbeat_period_s": float("nan")}, "heartbeat_period_s"),
        ({"handshake_attempts": 0}, "handshake_attempts 0"),
    ],
)
def test_serial_link_refuses_bad_arguments_with_their_name(kwargs, match):
    with pytest.raises(ValueError, match=match):
        L.SerialLink("loop://", **kwargs)
    with pytest.raises(ValueError, match="port_url ''"):
        L.SerialLink("")


def test_commands_before_the_handshake_are_not_sent():
    link = L.SerialLink("loop://")
    assert link.state == L.CONNECTING and link.info is None
    assert link.inflate(1, 0, 0.1).reason == L.REASON_NOT_READY
    assert link.estop().reason == L.REASON_NOT_READY
    with pytest.raises(TypeError, match="module '1'"):
        link.inflate("1", 0, 0.1)
    link.close()
    assert link.state == L.CLOSED


def test_a_failing_callback_and_a_full_queue_do_not_stop_the_link():
    pty = Pty.open()
    fake = FakeFirmware(pty, rate_hz=100).start()

    def bad_callback(sample):
        raise RuntimeError("user bug")

    link = L.SerialLink(pty.path, on_telemetry=bad_callback, queue_size=4, **FAST)
    try:
        assert link.open()
        time.sleep(0.2)
        c = link.counters
        assert c.callback_errors >= 5 and c.telemetry_dropped >= 5
        assert len(link.telemetry) == 4 and link.state == L.READY
        assert link.inflate(1, 0, 0.1).ok
    finally:
        link.close()
        fake.stop()
        pty.close()


def test_context_manager_raises_when_no_firmware_answers():
    link = L.SerialLink("loop://", boot_timeout_s=0.02, handshake_timeout_s=0.05, handshake_attempts=1, reconnect=False)
    with pytest.raises(L.LinkError, match="no VER answer"):
        with link:
            pass
    assert link.state == L.CLOSED


def test_a_port_factory_replaces_serial_for_url():
    import serial

    pty = Pty.open()
    fake = FakeFirmware(pty).start()
    opened: list = []

    def factory():
        port = serial.serial_for_url(pty.path, baudrate=115200, timeout=0.02)
        opened.append(port)
        return port

    link = L.SerialLink("peter-over-factory", port_factory=factory, **FAST)
    try:
        assert link.open() and len(opened) == 1
        assert link.info.port == "peter-over-factory" and link.close_all().ok
    finally:
        link.close()
        fake.stop()
        pty.close()
    assert not opened[0].is_open
