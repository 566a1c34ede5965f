"""The simulated robot: plant, ground truth richer than the observers' models, seeded sensors,
safety logs and sensor faults; and the in-process VirtualDevice that drives it."""

from __future__ import annotations

import numpy as np
import pytest

from softtwin.model import kinematics as kin
from softtwin.model.actuator import Valve
from softtwin.model.robot import robot_from_dict
from softtwin.serial import protocol as p
from softtwin.serial.link import ImuSample, LinkError, StatusSample, TofSample
from softtwin.twin.clock import Clock, RealClock, VirtualClock
from softtwin.twin.device import VirtualDevice
from softtwin.twin.robot import ImuReading, SimulatedRobot, TofReading

N = 6


def valves(*inflate, vent=()):
    inf = np.zeros(N, bool)
    inf[list(inflate)] = True
    v = np.zeros(N, bool)
    v[list(vent)] = True
    return inf, v


def bent(sim: SimulatedRobot, t_s: float = 1.0) -> SimulatedRobot:
    """Inflate actuator 0 of each module for 0.25 s: both modules bend away from +X."""
    sim.set_valves(*valves(0, 3))
    sim.step(0.25)
    sim.set_valves(*valves())
    sim.step(t_s)
    return sim


# --------------------------------------------------------------------------- clocks


def test_virtual_clock_is_exact_and_moves_only_when_told():
    c = VirtualClock()
    for _ in range(3):
        c.advance(0.1)
    assert c.now_ns() == 300_000_000 and c.now() == 0.3
    c.advance_to(0.2)  # never backwards
    assert c.now() == 0.3
    with pytest.raises(ValueError):
        c.advance(-1.0)


def test_virtual_clock_sleep_runs_its_driver_and_real_clock_really_sleeps():
    c = VirtualClock()
    seen = []
    c.driver = lambda t_end: (seen.append(t_end), c.advance_to(t_end))
    c.sleep(0.25)
    assert seen == [0.25] and c.now() == 0.25
    r = RealClock()
    t0 = r.now()
    r.sleep(0.002)
    assert r.now() - t0 >= 0.002 and not r.virtual and c.virtual
    assert isinstance(r, Clock) and isinstance(c, Clock)  # one interface


# --------------------------------------------------------------------------- plant and truth


def test_actuators_start_at_rest_and_a_fill_lengthens_only_its_actuator(peter):
    sim = SimulatedRobot(peter)
    rest = sim.lengths()
    assert np.allclose(rest, 0.045)
    bent(sim)
    L = sim.lengths()
    assert L[0] > rest[0] + 5e-3 and L[3] > rest[3] + 5e-3
    assert np.allclose(L[[1, 2, 4, 5]], rest[[1, 2, 4, 5]])


def test_truth_is_variable_curvature_not_the_constant_curvature_of_the_observer(peter):
    sim = bent(SimulatedRobot(peter))
    truth = sim.truth()
    geo = kin.Geometry.of(peter)
    cc = kin.fk_lengths(geo, sim.lengths(), 0.0)
    vc = kin.fk_lengths(geo, sim.lengths(), 0.3)
    assert np.allclose(truth.p_tip, vc.p_tip, atol=1e-12)
    assert np.linalg.norm(truth.p_tip - cc.p_tip) > 0.5e-3  # the CC model is off by > 0.5 mm
    assert np.allclose(truth.lengths, sim.lengths())


def test_skew_can_differ_per_module(peter):
    a = bent(SimulatedRobot(peter, skew=[0.3, -0.3])).truth()
    b = bent(SimulatedRobot(peter, skew=[0.3, 0.3])).truth()
    assert np.allclose(a.p_upper[0], b.p_upper[0]) and not np.allclose(a.p_upper[1], b.p_upper[1])


def test_a_payload_sags_a_bent_robot_towards_minus_z_and_leaves_a_straight_one(peter):
    straight = [SimulatedRobot(peter, payload_g=g).truth().p_tip for g in (0.0, 200.0)]
    assert np.allclose(straight[0], straight[1])
    tips = [bent(SimulatedRobot(peter, payload_g=g)).truth().p_tip for g in (0.0, 100.0, 200.0)]
    drop = [tips[0][2] - t[2] for t in tips[1:]]
    assert 0 < drop[0] < drop[1]  # lower, and more with more payload
    out = [np.hypot(*t[:2]) for t in tips]
    assert out[0] < out[1] < out[2]  # and further out: the bend grows
    assert drop[1] == pytest.approx(2 * drop[0], rel=0.1)  # about proportional


def test_the_valve_log_records_every_change_and_both_valves_are_never_open(peter):
    sim = SimulatedRobot(peter)
    sim.set_valves(*valves(0), t_s=0.1)
    sim.set_valves(*valves(vent=[0]), t_s=0.3)
    sim.set_valves(*valves(), t_s=0.5)
    assert [(round(e.t_s, 9), e.actuator, e.state) for e in sim.valve_log] == [
        (0.1, 0, Valve.INFLATE),
        (0.3, 0, Valve.VENT),
        (0.5, 0, Valve.CLOSED),
    ]
    with pytest.raises(ValueError, match="both valves"):
        sim.set_valves(*valves(1, vent=[1]))


def test_over_length_and_burst_are_logged(peter):
    d = peter.to_dict()
    d["actuator"] = dict(d.get("actuator", {}), burst_length_mm=70.0)
    sim = SimulatedRobot(robot_from_dict(d))
    sim.set_valves(*valves(2))
    for t in np.arange(0.1, 4.0, 0.1):
        sim.step(t)
    sim.sync()
    kinds = [(e.kind, e.actuator) for e in sim.limit_log]
    assert kinds[:2] == [("over_max", 2), ("burst", 2)]
    over, burst = sim.limit_log[:2]
    assert over.length_m > 0.060 and burst.length_m > 0.070 and over.t_s < burst.t_s


# --------------------------------------------------------------------------- sensors


def run_sensors(sim: SimulatedRobot, t_end: float, dt: float = 0.01) -> list:
    out = []
    for t in np.arange(dt, t_end + 1e-9, dt):
        out += sim.readings_due(t)
    return out


def test_each_tof_samples_at_about_7_hz_with_its_own_times_and_the_imu_at_100_hz(peter):
    sim = bent(SimulatedRobot(peter, imu_every_sample=True), 0.0)
    r = run_sensors(sim, 5.0)
    tof = {m: [x.t_s for x in r if isinstance(x, TofReading) and x.module == m] for m in (1, 2)}
    for m, ts in tof.items():
        assert 6.8 < (len(ts) - 1) / (ts[-1] - ts[0]) < 7.2
    assert not set(tof[1]) & set(tof[2])  # independent sensors, independent instants
    imu = [x.t_s for x in r if isinstance(x, ImuReading) and x.module == 1]
    assert np.allclose(np.diff(imu), 0.01)
    assert [x.t_s for x in r] == sorted(x.t_s for x in r)


def test_readings_are_the_true_pose_plus_the_noise_of_the_sensor_models(peter):
    sim = bent(SimulatedRobot(peter, seed=3))
    r = run_sensors(sim, 15.0, 0.05)
    tof = [x for x in r if isinstance(x, TofReading)]
    rel = np.array([(x.distance_m - x.true_m) / x.true_m for x in tof])
    assert 0.02 < rel.std() < 0.04  # 2.95 % of the reading (robots/peter.toml)
    assert all(x.distance_m * 1000 == round(x.distance_m * 1000) for x in tof)  # whole mm
    pose = sim.truth()
    tof_true, roll_true, pitch_true = kin.sensor_readings(sim.geo, pose)
    assert tof[-1].true_m == pytest.approx(tof_true[tof[-1].module - 1], abs=2e-4)
    imu = [x for x in r if isinstance(x, ImuReading) and x.module == 2]
    err = np.array([x.roll_rad - x.true_roll_rad for x in imu])
    assert np.std(err) < np.radians(0.2)  # small white noise around a constant bias
    assert imu[-1].true_roll_rad == pytest.approx(roll_true[1], abs=1e-3)


def test_the_same_seed_gives_the_same_readings_and_another_seed_others(peter):
    def readings(seed):
        return [
            (type(x).__name__, x.t_s, getattr(x, "distance_m", None), getattr(x, "roll_rad", None))
            for x in run_sensors(bent(SimulatedRobot(peter, seed=seed)), 2.0, 0.02)
        ]

    assert readings(7) == readings(7)
    assert readings(7) != readings(8)


@pytest.mark.parametrize(
    "fault, check",
    [
        ("zero", lambda xs: all(x.distance_m == 0.0 and x.status == 0 for x in xs)),
        ("max", lambda xs: all(x.distance_m == 8.19 for x in xs)),
        ("no_sensor", lambda xs: all(x.distance_m is None and x.status == p.TofStatus.NO_SENSOR for x in xs)),
        ("silent", lambda xs: xs == []),
        ("freeze", lambda xs: len({x.distance_m for x in xs}) == 1 and len({x.t_s for x in xs}) == len(xs)),
    ],
)
def test_tof_fault_switches(peter, fault, check):
    sim = bent(SimulatedRobot(peter))
    run_sensors(sim, 1.5)
    sim.set_sensor_fault("tof", 1, fault)
    r = run_sensors(sim, 3.0)
    faulty = [x for x in r if isinstance(x, TofReading) and x.module == 1]
    healthy = [x for x in r if isinstance(x, TofReading) and x.module == 2]
    assert check(faulty) and len(healthy) >= 7 and len({x.distance_m for x in healthy}) > 1


def test_the_outlier_fault_gives_ten_times_the_outliers(peter):
    def outliers(fault):
        sim = SimulatedRobot(peter, seed=1)
        sim.set_sensor_fault("tof", 1, fault)
        xs = [x for x in run_sensors(sim, 30.0, 0.15) if isinstance(x, TofReading) and x.module == 1]
        sigma = sim.models.params.tof_sigma_rel
        n_out = sum(abs(x.distance_m - x.true_m) > 2.9 * sigma * x.true_m for x in xs)
        return n_out, len(xs), sim.models.params.tof_outlier_prob

    calm, n, prob = outliers(None)  # at rest: no outliers (they come only while moving)
    wild, _, _ = outliers("outliers")
    assert calm <= 1 and wild >= max(4, 0.3 * 10 * prob * n)


def test_imu_fault_switches(peter):
    sim = bent(SimulatedRobot(peter), 0.2)
    run_sensors(sim, 0.5)
    sim.freeze("imu", 2)
    sim.set_sensor_fault("imu", 1, "no_sensor")
    sim.set_valves(*valves(1, 4))
    r = run_sensors(sim, 1.5)
    m1 = [x for x in r if isinstance(x, ImuReading) and x.module == 1]
    m2 = [x for x in r if isinstance(x, ImuReading) and x.module == 2]
    assert m1 and all(x.status == p.ImuStatus.NO_SENSOR for x in m1)
    assert len({(x.roll_rad, x.pitch_rad) for x in m2}) == 1
    assert len({x.true_pitch_rad for x in m2}) > 1  # it is frozen, the robot is not
    with pytest.raises(ValueError):
        sim.set_sensor_fault("imu", 1, "zero")


# --------------------------------------------------------------------------- VirtualDevice


def test_virtual_device_handshakes_and_delivers_telemetry_in_si(peter):
    got = []
    dev = VirtualDevice(peter, seed=0, on_telemetry=got.append)
    assert dev.open() and dev.state == "ready"
    assert dev.info.actuators == (3, 3) and dev.info.reset_cause == "POWER"
    dev.advance(1.0)
    kinds = {type(s) for s in got}
    assert kinds == {TofSample, ImuSample, StatusSample}
    tof = [s for s in got if isinstance(s, TofSample)]
    assert all(0.04 < s.distance_m < 0.06 for s in tof)
    assert all(s.host_t_s >= s.t_s for s in got)  # sample time, then arrival
    assert dev.counters.heartbeats >= 9 and dev.counters.frames_dropped == 0


def test_virtual_device_commands_take_virtual_time_and_obey_the_firmware(peter):
    dev = VirtualDevice(peter, seed=0)
    dev.open()
    r = dev.inflate(1, 0, 0.5)
    assert r.ok and r.confirmed and 0 < r.latency_s < 0.01
    assert dev.inflate(1, 0, 2.5).reason == p.RANGE  # refused locally, never sent
    dev.advance(1.0)
    assert dev.sim.lengths()[0] > 0.05 and dev.last_status.fills_s[0] == 0.5
    assert dev.estop().ok and dev.inflate(1, 1, 0.1).reason == p.FAULT
    assert dev.reset_faults().ok and dev.inflate(1, 1, 0.1).ok
    dev.clock.sleep(0.5)  # the device drives the clock's sleep
    assert dev.last_status.t_s == pytest.approx(dev.clock.now(), abs=0.03)


def test_virtual_device_goes_silent_to_the_watchdog_only_when_heartbeats_stop(peter):
    dev = VirtualDevice(peter, seed=0)
    dev.open()
    dev.inflate(1, 0, 2.0)
    dev.advance(1.0)
    assert not dev.last_status.faults & p.Fault.WATCHDOG
    dev.set_line_faults("tx", drop=1.0)  # no heartbeat reaches the board (a hung host, a cut wire)
    dev.advance(0.4)
    assert dev.last_status.faults & p.Fault.WATCHDOG and dev.last_status.valves == "------"


def test_virtual_device_recovers_from_a_board_reset(peter):
    states = []
    dev = VirtualDevice(peter, seed=0, on_state=states.append)
    dev.open()
    dev.reset_board("WDT")
    dev.advance(0.1)
    assert states[-3:] == ["lost", "connecting", "ready"]
    assert dev.counters.reconnects == 1 and dev.info.reset_cause == "WDT"
    assert dev.inflate(2, 2, 0.1).ok


def test_virtual_device_refuses_a_watchdog_shorter_than_two_heartbeats_as_the_link_does(peter):
    dev = VirtualDevice(peter, seed=0, firmware_args={"watchdog_ms": 150})
    with pytest.raises(LinkError, match="watchdog 150 ms is shorter than two heartbeat periods"):
        dev.open()
    assert dev.state == "lost" and dev.session.fatal and dev.info is None


def test_virtual_device_is_lost_to_silence_and_connects_again(peter):
    states = []
    dev = VirtualDevice(peter, seed=0, on_state=states.append)
    dev.open()
    dev.set_line_faults("rx", drop=1.0)  # the firmware's frames stop arriving
    dev.advance(1.2)
    assert states[-2:] == ["lost", "connecting"] and "silence" in dev.last_error
    dev.set_line_faults("rx", drop=0.0)
    assert dev.wait_state("ready", 3.0) and dev.counters.reconnects == 1
    assert dev.inflate(1, 0, 0.1).ok


def test_virtual_device_line_faults_are_counted_and_survived(peter):
    dev = VirtualDevice(peter, seed=0)
    dev.open()
    dev.set_line_faults("rx", corrupt=0.2)
    dev.advance(2.0)
    c = dev.counters
    assert c.frames_corrupt > 10 and c.frames_ok > 100
    dev.set_line_faults("rx", corrupt=0.0)
    dev.set_line_faults("tx", drop=1.0)
    assert dev.close_all(timeout_s=0.1).reason == "timeout"
    dev.set_line_faults("tx", drop=0.0, delay_s=0.05)
    r = dev.close_all()
    assert r.ok and r.latency_s >= 0.05


def test_virtual_device_runs_much_faster_than_real_time(peter):
    import time

    dev = VirtualDevice(peter, seed=0)
    dev.open()
    t0 = time.perf_counter()
    dev.advance(4.0)
    assert time.perf_counter() - t0 < 4.0 / 2
