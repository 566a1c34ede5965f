"""GuardedDevice (softtwin.server.safety): the arm switch and the order of CLOSE / ESTOP against a
pulse already on its way, with a link whose pulse is held in flight by the test."""

from __future__ import annotations

import threading

from softtwin.serial.link import CommandResult
from softtwin.server.safety import GuardedDevice


class _SlowPulseLink:
    """Records the commands in the order they would reach the wire; a pulse waits for
    ``release`` before it is written (a pulse that passed the arm check, still on its way)."""

    def __init__(self):
        self.calls: list[str] = []
        self.in_flight = threading.Event()
        self.release = threading.Event()

    def _pulse(self, verb):
        self.in_flight.set()
        assert self.release.wait(5)
        self.calls.append(verb)
        return CommandResult(True)

    def inflate(self, module, actuator, duration_s):
        return self._pulse("INF")

    def vent(self, module, actuator, duration_s):
        return self._pulse("VNT")

    def close_all(self):
        self.calls.append("CLOSE")
        return CommandResult(True)

    def estop(self):
        self.calls.append("ESTOP")
        return CommandResult(True)


def _pulse_in_flight(guard, link):
    guard.arm()
    t = threading.Thread(target=guard.inflate, args=(1, 0, 0.1))
    t.start()
    assert link.in_flight.wait(5)
    return t


def test_an_estop_racing_a_pulse_on_its_way_is_sent_again_after_it():
    link = _SlowPulseLink()
    guard = GuardedDevice(link)
    t = _pulse_in_flight(guard, link)
    done = threading.Event()

    def estop():
        guard.estop()
        done.set()

    threading.Thread(target=estop).start()
    assert not done.wait(0.05)  # the second ESTOP waits for the pulse to be out
    assert link.calls == ["ESTOP"]  # the first went at once
    link.release.set()
    t.join(5)
    assert done.wait(5)
    assert link.calls == ["ESTOP", "INF", "ESTOP"]  # ESTOP is the last word
    assert guard.inflate(1, 0, 0.1).ok is False and link.calls[-1] == "ESTOP"  # disarmed


def test_a_halt_racing_a_pulse_on_its_way_closes_again_after_it_and_an_estop_alone_sends_no_close():
    link = _SlowPulseLink()
    guard = GuardedDevice(link)
    t = _pulse_in_flight(guard, link)
    done = threading.Event()
    threading.Thread(target=lambda: (guard.halt("test"), done.set())).start()
    assert not done.wait(0.05)
    link.release.set()
    t.join(5)
    assert done.wait(5)
    assert link.calls == ["CLOSE", "INF", "CLOSE"]
    guard.estop()
    guard.halt("after the e-stop")  # a CLOSE now would end the e-stop's venting
    assert link.calls == ["CLOSE", "INF", "CLOSE", "ESTOP"]


def test_a_reset_after_an_estop_ends_its_venting_and_a_plain_reset_sends_nothing_more():
    link = _SlowPulseLink()
    link.reset_faults = lambda: (link.calls.append("RESET"), CommandResult(True))[1]
    guard = GuardedDevice(link)
    guard.reset_faults()
    assert link.calls == ["RESET"]
    guard.estop()
    guard.reset_faults()
    assert link.calls == ["RESET", "ESTOP", "RESET", "CLOSE"]
    assert not guard.estopped and not guard.armed
