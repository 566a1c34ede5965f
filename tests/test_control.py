"""The closed loop (softtwin.control) on the digital twin's virtual clock, and its parts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softtwin.control import (
    ActuatorModel,
    ClosedLoop,
    FillBudget,
    MoveStatus,
    PIDLoop,
    observation_covariance,
    solve_target,
)
from softtwin.model import kinematics as kin
from softtwin.model.actuator import ActuatorParams, Plant, Valve
from softtwin.move import SimSession

MM = 1e-3


def reachable_targets(robot, seed, n, platform=None):
    """Targets (3,) [m] that the robot can reach: FK of uniform random lengths inside the limits."""
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    rng = np.random.default_rng(seed)
    k = geo.n_modules if platform is None else platform - 1
    return [kin.fk_lengths(geo, rng.uniform(lo, hi)).platform(k) for _ in range(n)]


def run_until_valves_open(session, max_s=2.0):
    """Advance until the firmware has a valve open (a pulse in flight)."""
    end = session.now + max_s
    while session.now < end:
        session.device.advance(0.01)
        session.loop.update(session.now, session.feed.estimate(session.now))
        if any(c != "-" for c in session.device.firmware.valve_states()):
            return True
    return False


@pytest.fixture(scope="module")
def robot():
    from softtwin.model.robot import default_robot_path, load_robot

    return load_robot(default_robot_path())


# --------------------------------------------------------------------------- on the twin


def test_seeded_reachable_targets_are_reached_within_3_mm_of_the_true_position(robot):
    s = SimSession(robot, seed=3)
    for target in reachable_targets(robot, 11, 3):
        r = s.move(target)
        assert r.reached, r.status
        assert r.true_error_m <= 3 * MM
        assert r.observed_error_m <= 3 * MM
        assert r.time_s < 10.0
    # an intermediate platform too: module 1's upper platform (its actuators alone move)
    (target,) = reachable_targets(robot, 12, 1, platform=1)
    n_events = len(s.sim.valve_log)
    r = s.move(target, platform=1)
    assert r.reached and r.true_error_m <= 3 * MM
    assert all(e.actuator < 3 for e in s.sim.valve_log[n_events:])  # module 2 was not commanded


def test_the_model_loop_needs_fewer_pulses_and_less_time_than_the_pid(robot):
    target = reachable_targets(robot, 21, 1)[0]
    model = SimSession(robot, seed=4).move(target)
    pid = SimSession(robot, seed=4, controller="pid").move(target)
    assert model.reached
    assert model.pulses <= pid.pulses
    assert model.time_s <= pid.time_s or not pid.reached


def test_an_unreachable_target_is_refused_with_the_closest_reachable_point(robot):
    s = SimSession(robot, seed=0, preroll_s=1.0)
    n_valve_events = len(s.sim.valve_log)
    res = s.loop.start(np.array([0.0, 0.0, 0.300]), None, s.now, s.feed.estimate(s.now))
    assert not res.ok
    assert res.reason.startswith("unreachable: the closest reachable point is (")
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    assert np.all(res.ik.lengths >= lo - 1e-12) and np.all(res.ik.lengths <= hi + 1e-12)
    assert res.ik.position[2] < 0.300 and res.ik.residual > 0.1
    assert np.allclose(kin.fk_lengths(geo, res.ik.lengths).p_tip, res.ik.position, atol=1e-9)
    assert len(s.sim.valve_log) == n_valve_events  # nothing moved
    assert s.loop.status().mode == "idle"


def test_a_target_within_tolerance_of_the_workspace_is_accepted(robot):
    s = SimSession(robot, seed=0, preroll_s=1.0)
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    top = kin.fk_lengths(geo, hi).p_tip  # every actuator at its maximum: the highest point
    res = s.loop.start(top + np.array([0.0, 0.0, 0.5 * MM]), None, s.now, s.feed.estimate(s.now))
    assert res.ok
    s.loop.stop()


def test_no_length_leaves_the_limits_on_a_random_sequence_of_moves(robot):
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    s = SimSession(robot, seed=7)
    sent = []
    device = s.device
    real_inflate, real_vent = device.inflate, device.vent
    device.inflate = lambda m, a, d: sent.append(("INF", m, a, d)) or real_inflate(m, a, d)
    device.vent = lambda m, a, d: sent.append(("VNT", m, a, d)) or real_vent(m, a, d)
    corner = np.array([lo[0], hi[1], lo[2], hi[3], hi[4], lo[5]])  # a target at the limits
    targets = reachable_targets(robot, 9, 1) + [kin.fk_lengths(geo, corner).p_tip] + reachable_targets(robot, 10, 1)
    for target in targets:
        inside = s.sim.lengths() >= lo
        r = s.move(target)
        assert r.status is not None
        assert r.max_length_m <= hi.max()
        if inside.all():
            assert r.min_length_m >= lo.min()
    assert [e for e in s.sim.limit_log if e.kind in ("over_max", "burst")] == []
    assert sent and all(0 < d <= 2.0 for *_, d in sent)
    assert s.device.counters.naks == 0


def test_stop_closes_every_valve(robot):
    s = SimSession(robot, seed=1, preroll_s=1.0)
    (target,) = reachable_targets(robot, 31, 1)
    assert s.loop.start(target, None, s.now, s.feed.estimate(s.now)).ok
    assert run_until_valves_open(s)
    status = s.loop.stop()
    assert status.mode == "stopped"
    s.device.advance(0.1)
    assert s.device.firmware.valve_states() == "-" * robot.n_actuators
    assert np.all(s.sim.valves == 0)
    assert s.loop.update(s.now, s.feed.estimate(s.now)).mode == "stopped"  # and stays stopped


def test_an_invalid_sensor_stops_inflation(robot):
    s = SimSession(robot, seed=2, preroll_s=1.0)
    (target,) = reachable_targets(robot, 41, 1)
    assert s.loop.start(target, None, s.now, s.feed.estimate(s.now)).ok
    assert run_until_valves_open(s)
    s.sim.set_sensor_fault("tof", 1, "no_sensor")
    t_fault = s.now
    status = s.run_for(1.0)
    assert status.mode == "failed" and status.reason.startswith("sensor invalid")
    assert s.device.firmware.valve_states() == "-" * robot.n_actuators
    late = [e for e in s.sim.valve_log if e.t_s > t_fault + 0.2 and e.state == Valve.INFLATE]
    assert late == []
    # a new move is refused while the sensor is invalid
    assert not s.loop.start(target, None, s.now, s.feed.estimate(s.now)).ok


def test_a_tof_reading_zero_never_inflates_beyond_the_model(robot):
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    s = SimSession(robot, seed=5, preroll_s=1.0)
    (target,) = reachable_targets(robot, 51, 1)
    assert s.loop.start(target, None, s.now, s.feed.estimate(s.now)).ok
    s.sim.set_sensor_fault("tof", 2, "zero")  # module 2's TOF now reads 0 mm: "far too short"
    status = s.run_for(4.0)
    assert status.mode == "failed" and status.reason.startswith("sensor")
    assert s.device.firmware.valve_states() == "-" * robot.n_actuators
    assert np.all(s.sim.lengths() <= hi)
    assert [e for e in s.sim.limit_log if e.kind == "over_max"] == []


def test_a_low_reading_cannot_buy_more_inflation_than_the_model_allows(robot):
    """A plausible but biased low observation (b < 0) does not raise the safety bound."""
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    s = SimSession(robot, seed=6, preroll_s=1.0)
    s.loop.bias = s.loop.bias - 3 * MM  # as if every actuator read 3 mm short
    top = kin.fk_lengths(geo, hi - 0.3 * MM).p_tip
    r = s.move(top)
    assert r.max_length_m <= hi.max()
    assert [e for e in s.sim.limit_log if e.kind == "over_max"] == []


def test_a_time_out_is_reported_and_closes_the_valves(robot):
    s = SimSession(robot, seed=1, preroll_s=1.0, loop_args={"timeout_s": 0.3})
    (target,) = reachable_targets(robot, 61, 1)
    r = s.move(target)
    assert not r.reached
    assert r.status.mode == "timeout" and "0.3 s" in r.status.reason
    assert 0.3 <= r.time_s < 0.5
    assert s.device.firmware.valve_states() == "-" * robot.n_actuators


def test_the_iteration_cap_is_reported_as_a_time_out(robot):
    s = SimSession(robot, seed=1, preroll_s=1.0, loop_args={"max_iterations": 1, "tolerance_m": 0.3 * MM})
    (target,) = reachable_targets(robot, 62, 1)
    r = s.move(target)
    assert r.status.mode == "timeout" and r.status.reason.startswith("iteration cap (1)")
    assert r.status.iterations == 1


def test_the_fill_budget_stops_the_move_before_the_firmware_refuses(robot):
    s = SimSession(robot, seed=1, preroll_s=1.0, device_args={"firmware_args": {"fill_max_ms": 400}})
    assert s.loop.budget.fill_max_s == pytest.approx(0.4)
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    r = s.move(kin.fk_lengths(geo, hi - 1 * MM).p_tip)  # needs more than 0.4 s of inflation
    assert not r.reached
    assert r.status.mode == "failed" and r.status.reason.startswith("fill limit")
    assert s.device.counters.naks == 0  # never ran into the firmware's limit
    assert max(s.device.firmware.fills_ms()) <= 400 - 100 + 1


# --------------------------------------------------------------------------- parts


def test_the_actuator_model_follows_the_plant_for_the_pulses_it_commands():
    p = ActuatorParams()
    model = ActuatorModel([p, p])
    model.reset(0.0, [p.rest_length_m, p.rest_length_m])
    plant = Plant([p, p])
    # (time, commands to the model, valves of the plant from then on)
    events = [
        (0.10, [(0, Valve.INFLATE, 0.40), (1, Valve.INFLATE, 0.80)], [1, 1]),
        (0.50, [], [0, 1]),
        (0.90, [], [0, 0]),
        (1.00, [(1, Valve.VENT, 0.50)], [0, -1]),
        (1.50, [], [0, 0]),
        (4.00, [], [0, 0]),
    ]
    v = [0, 0]
    for t, commands, v_next in events:
        plant.step(v, t - plant.t_s)
        model.advance_to(t)
        np.testing.assert_allclose(model.lengths(), plant.lengths_m, atol=1e-9)
        for j, valve, duration in commands:
            model.command(j, valve, t, duration)
        v = v_next
    assert model.busy_until() == pytest.approx(1.50 + p.dead_time_s)
    assert model.lengths()[0] > p.rest_length_m + 5 * MM  # it holds its air


def test_durations_for_gives_the_wanted_change_at_the_aim_time():
    p = ActuatorParams()
    model = ActuatorModel([p] * 3)
    model.reset(0.0, [0.050, 0.055, 0.060])
    valve = np.array([Valve.INFLATE, Valve.VENT, Valve.INFLATE])
    effect = np.array([4 * MM, -3 * MM, 0.5 * MM])
    T, sim = model.durations_for(valve, effect, 1.0, 2.0)
    assert np.all(T > 0) and np.all(T < 2.0)
    np.testing.assert_allclose(sim["aim"] - sim["free_aim"], effect, atol=0.02 * MM)


def test_the_fill_budget_mirrors_the_firmware_counter():
    b = FillBudget(2, fill_max_s=6.0)
    b.add(0, Valve.INFLATE, 1.0)
    b.add(0, Valve.VENT, 1.75)  # -1/3.5 ms per ms of venting
    b.add(1, Valve.VENT, 1.0)  # never below 0
    np.testing.assert_allclose(b.fill_s, [0.5, 0.0])
    np.testing.assert_allclose(b.room_s(), [5.5, 6.0])
    b.sync([0.2, 0.7])  # the firmware's own figures win when higher
    np.testing.assert_allclose(b.fill_s, [0.5, 0.7])


def test_solve_target_finds_the_nearest_solution_first(robot):
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    here = (lo + hi) / 2
    target = kin.fk_lengths(geo, here + 0.5 * MM).p_tip
    ik = solve_target(geo, target, None, here)
    assert ik.success and np.max(np.abs(ik.lengths - here)) < 2 * MM


class _Recorder:
    """A device that records commands and accepts them all."""

    def __init__(self):
        self.calls = []

    def _ok(self, *call):
        from softtwin.serial.link import CommandResult

        self.calls.append(call)
        return CommandResult(True)

    def inflate(self, m, a, d):
        return self._ok("INF", m, a, d)

    def vent(self, m, a, d):
        return self._ok("VNT", m, a, d)

    def close_all(self):
        return self._ok("CLOSE")


def _still_estimate(robot, lengths, t=0.0, valid=True):
    from softtwin.estimation.observers import Estimate

    geo = kin.Geometry.of(robot)
    pose = kin.fk_lengths(geo, np.asarray(lengths, float))
    M = geo.n_modules
    return Estimate(t, pose, np.zeros(M), np.zeros(M), np.zeros(M), valid)


def test_start_refuses_an_invalid_estimate_and_a_bad_platform(robot):
    dev = _Recorder()
    loop = ClosedLoop(robot, dev)
    mid = np.full(robot.n_actuators, 0.053)
    target = kin.fk_lengths(kin.Geometry.of(robot), mid).p_tip
    assert loop.start(target, None, 0.0, _still_estimate(robot, mid, valid=False)).reason.startswith("sensor invalid")
    assert loop.start(target, 3, 0.0, _still_estimate(robot, mid)).reason.startswith("platform 3 outside 1..2")
    assert loop.start([0.0, float("nan"), 0.1], None, 0.0, _still_estimate(robot, mid)).ok is False
    short = mid.copy()
    short[2] = 0.0
    assert loop.start(target, None, 0.0, _still_estimate(robot, short)).reason.startswith("sensor implausible")
    assert dev.calls == []


def test_an_invalid_estimate_during_a_move_closes_the_valves_and_fails(robot):
    dev = _Recorder()
    loop = ClosedLoop(robot, dev)
    start = np.full(robot.n_actuators, 0.050)
    goal = start + np.array([4, 2, 0, 1, 3, 2]) * MM
    target = kin.fk_lengths(kin.Geometry.of(robot), goal).p_tip
    assert loop.start(target, None, 0.0, _still_estimate(robot, start)).ok
    t = 0.0
    while not any(c[0] == "INF" for c in dev.calls):
        t += 0.02
        loop.update(t, _still_estimate(robot, start, t))
    st = loop.update(t + 0.02, _still_estimate(robot, start, t + 0.02, valid=False))
    assert isinstance(st, MoveStatus) and st.mode == "failed" and st.done
    assert dev.calls[-1] == ("CLOSE",)
    n = len(dev.calls)
    loop.update(t + 0.1, _still_estimate(robot, start, t + 0.1))
    assert len(dev.calls) == n  # nothing more after the failure


def test_the_pid_baseline_has_the_same_interface(robot):
    dev = _Recorder()
    loop = PIDLoop(robot, dev)
    start = np.full(robot.n_actuators, 0.050)
    target = kin.fk_lengths(kin.Geometry.of(robot), start + 3 * MM).p_tip
    assert loop.start(target, None, 0.0, _still_estimate(robot, start)).ok
    t = 0.0
    for _ in range(100):
        t += 0.02
        st = loop.update(t, _still_estimate(robot, start, t))
    assert st.mode == "moving" and st.pulses > 0
    assert all(c[0] == "INF" for c in dev.calls)
    assert loop.stop().mode == "stopped" and dev.calls[-1] == ("CLOSE",)


def test_an_opening_longer_than_the_firmware_pulse_is_chained(robot):
    dev = _Recorder()
    # the estimate stands still on purpose (only the chaining is under test): a real IMU that
    # did not move under this vent would be frozen, so that check is off here
    loop = ClosedLoop(robot, dev, pulse_max_s=2.0, frozen_bend_m=math.inf)
    geo = kin.Geometry.of(robot)
    start = np.full(robot.n_actuators, 0.058)
    goal = np.array([0.050, 0.058, 0.058, 0.058, 0.058, 0.058])  # a long vent of actuator 1.0
    target = kin.fk_lengths(geo, goal).platform(0)
    assert loop.start(target, 1, 0.0, _still_estimate(robot, start)).ok
    t, sent_at = 0.0, []
    while t < 8.0 and len(sent_at) < 2:
        t += 0.01
        loop.update(t, _still_estimate(robot, start, t))
        n = len([c for c in dev.calls if c[:3] == ("VNT", 1, 0)])
        if n > len(sent_at):
            sent_at.append(t)
    vents = [c for c in dev.calls if c[:3] == ("VNT", 1, 0)]
    assert len(vents) == 2 and vents[0][3] == pytest.approx(2.0)
    assert sent_at[1] - sent_at[0] == pytest.approx(2.0 - ClosedLoop.CHAIN_LEAD_S, abs=0.011)  # before the first ends
    assert loop.status().mode == "moving"


def _first_fill(loop, robot, target, start, seen=None, until_s=1.5):
    """Start a move of platform 1 from ``start`` (the model's lengths) and update with ``seen``
    (the sensors', default ``start``) until the first command: (time [s], duration of the fill
    of actuator 1.0 [s])."""
    seen = start if seen is None else seen
    dev = loop.device
    assert loop.start(target, 1, 0.0, _still_estimate(robot, start)).ok
    t = 0.0
    while t < until_s and not dev.calls:  # a window first, then the fill
        t += 0.01
        loop.update(t, _still_estimate(robot, seen, t))
    (inf,) = [c for c in dev.calls if c[:3] == ("INF", 1, 0)]
    return t, inf[3]


def _actuator_0_to_length_max(robot):
    """Module 1's platform where its actuator 0 is at length_max and the others at 52 mm, from
    52 mm everywhere: (start (N,) [m], target (3,) [m], length_max of every actuator (N,) [m])."""
    geo = kin.Geometry.of(robot)
    hi = geo.flat_limits()[1]
    start = np.full(robot.n_actuators, 0.052)
    goal = start.copy()
    goal[0] = hi[0]
    return start, kin.fk_lengths(geo, goal).platform(0), hi


def test_a_fill_toward_length_max_is_shorter_the_more_sigmas_the_limit_keeps(robot):
    """Module 1's actuator 0 asked for length_max: the first fill is capped by the estimate's
    uncertainty (``limit_sigmas`` standard deviations of it): the more sigmas, the shorter the
    fill, and the further below the limit it settles on the loop's model."""
    start, target, hi = _actuator_0_to_length_max(robot)
    fills, peaks = {}, {}
    for k in (0.0, 2.0, 3.0):
        loop = ClosedLoop(robot, _Recorder(), limit_sigmas=k)
        t, fills[k] = _first_fill(loop, robot, target, start, until_s=1.0)
        loop.model.advance_to(t + 5.0)  # the fill settled, creep included: its highest length
        peaks[k] = float(loop.model.lengths()[0] + loop.bias[0])
    assert fills[0.0] > fills[2.0] > fills[3.0] > 0
    assert hi[0] >= peaks[0.0] > peaks[2.0] > peaks[3.0]


def test_hold_keeps_a_reached_move_within_the_tolerance(robot):
    s = SimSession(robot, seed=8, preroll_s=1.0, loop_args={"hold": True})
    (target,) = reachable_targets(robot, 71, 1)
    r = s.move(target)
    assert r.reached
    status = s.run_for(5.0)
    assert status.mode in ("reached", "moving")
    assert s.true_error(target, None) <= 3 * MM


def test_an_imu_that_does_not_move_while_the_pulses_bend_its_module_stops_the_move(robot):
    """The same still estimate with the frozen-IMU check on: the move fails, valves closed."""
    dev = _Recorder()
    loop = ClosedLoop(robot, dev, pulse_max_s=2.0)
    geo = kin.Geometry.of(robot)
    start = np.full(robot.n_actuators, 0.058)
    goal = np.array([0.050, 0.058, 0.058, 0.058, 0.058, 0.058])
    assert loop.start(kin.fk_lengths(geo, goal).platform(0), 1, 0.0, _still_estimate(robot, start)).ok
    t = 0.0
    while t < 3.0 and loop.status().mode == "moving":
        t += 0.01
        loop.update(t, _still_estimate(robot, start, t))
    st = loop.status()
    assert st.mode == "failed" and st.reason.startswith("sensor frozen: IMU 1") and st.suspect == ("imu", 1)
    assert dev.calls[-1][0] == "CLOSE"


def test_the_ik_keeps_room_inside_the_limits_where_redundancy_allows(robot):
    """A tip target whose nearest solution has an actuator at length_max: the loop's IK finds
    one with room inside the limits (the safety bound would hold a pulse at the limit back);
    without the room it keeps the nearest one, at the limit."""
    geo = kin.Geometry.of(robot)
    target = kin.fk_lengths(geo, np.array([59.8, 50, 50, 53, 53, 53]) * MM).p_tip
    solutions = {}
    for room in (1.5 * MM, 0.0):
        s = SimSession(robot, seed=2, loop_args={"limit_room_m": room})
        assert s.loop.start(target, None, s.now, s.feed.estimate(s.now)).ok
        ik = s.loop._solve(target, None, s.loop.estimated_lengths)
        solutions[room] = ik
        assert ik.residual <= 0.3 * (s.loop.tolerance_m - s.loop.margin_m)
    lo, hi = s.loop.lo_cmd, s.loop.hi_cmd
    roomy = solutions[1.5 * MM].lengths
    assert np.all(roomy >= lo + 1.5 * MM - 1e-9) and np.all(roomy <= hi - 1.5 * MM + 1e-9)
    assert np.any(solutions[0.0].lengths > hi - 0.5 * MM)  # the nearest solution: at the limit


def test_a_target_only_reachable_at_a_limit_is_still_solved_there(robot):
    """Module 1's platform has no redundancy: its one solution at the limit is kept."""
    geo = kin.Geometry.of(robot)
    target = kin.fk_lengths(geo, np.array([59.5, 50, 50, 50, 50, 50]) * MM).platform(0)
    s = SimSession(robot, seed=2)
    assert s.loop.start(target, 1, s.now, s.feed.estimate(s.now)).ok
    ik = s.loop._solve(target, 1, s.loop.estimated_lengths)
    assert ik.residual <= 0.1 * (s.loop.tolerance_m - s.loop.margin_m)
    assert ik.lengths[0] > s.loop.hi_cmd[0] - 1.5 * MM


def test_four_actuator_modules_get_no_room_along_the_mode_no_sensor_sees():
    """On a square of 4 actuators, l0 + l2 - l1 - l3 changes neither height nor bend: room found
    along it was commanded, never observed, and inflated again every cycle (an actuator 3.9 mm
    past length_max on this sequence while the room applied to every module)."""
    from pathlib import Path

    from softtwin.model.robot import load_robot

    robot = load_robot(Path(__file__).resolve().parents[1] / "robots" / "square-4.toml")
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    rng = np.random.default_rng(1001)  # the closed-loop benchmark's seed 1
    s = SimSession(robot, seed=1)
    peak = -np.inf
    for _ in range(4):
        r = s.move(kin.fk_lengths(geo, rng.uniform(lo, hi)).p_tip, settle_after_s=3.0)
        peak = max(peak, r.max_length_m - float(hi.max()))
    assert peak < 0.1 * MM, f"{peak * 1e3:.2f} mm past length_max"
    assert not [e for e in s.sim.limit_log if e.kind == "over_max"]


def test_a_learned_gain_below_one_buys_no_longer_fill_next_to_the_limit(robot):
    """A gain learned from a few noisy windows can be 25 % low; the safety bound takes it as 1,
    so a fill toward length_max is no longer than with the model's own gain (the aim may use it)."""
    start, target, _ = _actuator_0_to_length_max(robot)
    fills = {}
    for gain in (1.0, 0.8):
        loop = ClosedLoop(robot, _Recorder())
        loop.gain[0, 0], loop.gain_known[0, 0] = gain, True
        _, fills[gain] = _first_fill(loop, robot, target, start, until_s=1.0)
        assert loop._capped[0]  # held by the bound, not by the aim
    assert fills[0.8] <= fills[1.0] + 1e-3


def test_a_measured_weaker_actuator_is_not_held_back_by_the_model_running_ahead(robot):
    """The sensors show module 1's actuators 3.5 mm shorter than the model (weaker actuators than
    the table). Taken literally, the commands-alone bound stops the fill where the model reaches
    length_max; scaled by the measured fill gain (0.85) the model may go past it, by what the
    gain says the actuator lags, while the estimate stays inside."""
    geo = kin.Geometry.of(robot)
    hi = geo.flat_limits()[1][0]
    start = np.full(robot.n_actuators, 0.052)
    start[:3] = 0.058  # module 1 on the model
    seen = start.copy()
    seen[:3] -= 3.5 * MM  # on the sensors: 54.5 mm
    goal = seen.copy()
    goal[:3] += 3 * MM  # 57.5 mm: 2.5 mm inside the limit, 1.5 mm past it on the model
    target = kin.fk_lengths(geo, goal).platform(0)
    peaks = {}
    for gain in (None, 0.85):
        loop = ClosedLoop(robot, _Recorder(), obs_sigma_m=0.3 * MM)  # a sure estimate: the model's bound decides
        if gain is not None:
            loop.gain[0, 0], loop.gain_known[0, 0] = gain, True
        t, fill = _first_fill(loop, robot, target, start, seen)
        loop.model.advance_to(t + fill + 0.1)  # the end of the fill: its highest length
        peaks[gain] = (float(loop.model.lengths()[0]), float(loop.model.lengths()[0] + loop.bias[0]))
    assert peaks[None][0] <= hi + 1e-6  # the model alone at the limit
    model_peak, estimate_peak = peaks[0.85]
    assert model_peak > hi + 0.5 * MM and estimate_peak <= hi


# --------------------------------------------------------------------------- the mismatch filter


def _square4():
    from pathlib import Path

    from softtwin.model.robot import load_robot

    return load_robot(Path(__file__).resolve().parents[1] / "robots" / "square-4.toml")


def test_the_observation_covariance_shares_the_tof_error_and_sees_the_bend_sharply(robot):
    """A module's observed lengths share its TOF's error (fully correlated), how they differ
    is the bend the IMUs measure (diff_sigma); on a square of 4 the mode no sensor sees gets
    sigma as if observed. Modules are independent."""
    sigma, diff = 1.0 * MM, 0.1 * MM
    for rob in (robot, _square4()):
        geo = kin.Geometry.of(rob)
        R = observation_covariance(geo, sigma, diff)
        assert R.shape == (geo.n_actuators,) * 2 and np.allclose(R, R.T)
        for m in range(geo.n_modules):
            a, b = geo.offsets[m], geo.offsets[m + 1]
            n = b - a
            block = R[a:b, a:b]
            one = np.ones(n) / math.sqrt(n)
            assert one @ block @ one == pytest.approx(n * sigma**2)  # the common mode: sigma on each
            bend = np.asarray(geo.cos_a[m]) / np.linalg.norm(geo.cos_a[m])
            assert bend @ block @ bend == pytest.approx(diff**2)
            assert np.all(np.linalg.eigvalsh(block) > 0)
            other = R[a:b].copy()
            other[:, a:b] = 0.0
            assert not other.any()  # nothing shared with other modules
        if geo.counts[0] == 4:
            unseen = np.array([1.0, -1.0, 1.0, -1.0]) / 2  # l0 + l2 - l1 - l3
            assert unseen @ R[:4, :4] @ unseen == pytest.approx(sigma**2)


def _loop_with_prior(robot, P, b=None):
    loop = ClosedLoop(robot, _Recorder(), drift_sigma_m=0.0)
    loop.bias = np.zeros(robot.n_actuators) if b is None else np.asarray(b, float).copy()
    loop.bias_cov = np.asarray(P, float).copy()
    loop._bias_unknown[:] = False
    loop.bias_t = 0.0
    return loop


def _prior_after_pulses(robot, loop_R):
    """A window's anchor (1.5 x the observation's covariance) plus 5 mm pulses of unknown gain
    (sigma_g 0.2) on module 1's actuators: independent errors."""
    P = 1.5**2 * loop_R
    P[np.diag_indices(3)] += (0.2 * 5 * MM) ** 2
    return P


def test_the_mismatch_filter_online_equals_the_batch_solution(robot):
    """Two windows fused one after the other (Kalman, Joseph form) = the information-form
    batch solution of the same prior and windows."""
    R = observation_covariance(kin.Geometry.of(robot), 1.0 * MM, 0.1 * MM)
    P0 = _prior_after_pulses(robot, R)
    b0 = np.array([0.3, -0.2, 0.1, 0.0, 0.2, -0.1]) * MM
    r1 = np.array([1.2, -0.4, 0.5, 0.3, 0.1, 0.2]) * MM
    r2 = np.array([0.9, -0.6, 0.6, 0.5, 0.0, 0.1]) * MM
    loop = _loop_with_prior(robot, P0, b0)
    assert loop._fuse(r1, 0.4, 1.0) and loop._fuse(r2, 0.8, 2.0)
    R1, R2 = R, R * 0.5  # a window twice as long: half the noise
    info = np.linalg.inv(P0) + np.linalg.inv(R1) + np.linalg.inv(R2)
    P = np.linalg.inv(info)
    b = P @ (np.linalg.solve(P0, b0) + np.linalg.solve(R1, r1) + np.linalg.solve(R2, r2))
    assert np.allclose(loop.bias, b, atol=1e-9)
    assert np.allclose(loop.bias_cov, P, rtol=1e-6, atol=1e-15)
    assert np.allclose(loop.bias_var, np.diag(P))


def test_one_window_corrects_a_modules_bend_almost_fully_and_its_height_in_part(robot):
    """After pulses of unknown gain, a window says module 1 is bent 1 mm more than the model
    and 0.6 mm taller. The bend (the IMUs) is taken almost whole; the height (one TOF window)
    only in part. A filter per actuator took both in the same part, leaving the bend, which
    the module above multiplies at the tip, half wrong."""
    R = observation_covariance(kin.Geometry.of(robot), 1.0 * MM, 0.1 * MM)
    loop = _loop_with_prior(robot, _prior_after_pulses(robot, R))
    bend = np.array([1.0, -0.5, -0.5]) * MM
    r = np.zeros(robot.n_actuators)
    r[:3] = bend + 0.6 * MM
    assert loop._fuse(r, 0.4, 1.0)
    b = loop.bias[:3]
    assert np.allclose(b - b.mean(), bend, atol=0.02 * MM)
    assert 0.1 * MM < b.mean() < 0.5 * MM
    assert np.allclose(loop.bias[3:], 0.0, atol=1e-12)  # module 2 saw nothing new


@pytest.mark.parametrize("state", ["after pulses", "after a window"])
def test_the_position_sigma_is_the_spread_of_the_positions_the_covariance_implies(robot, state):
    """sigma = sqrt(trace(J^T P J)) against the RMS distance of the tip over 20 000 mismatches
    drawn from P (the old formula took a module's actuators as fully correlated: wrong for the
    independent errors of pulses)."""
    geo = kin.Geometry.of(robot)
    R = observation_covariance(geo, 1.0 * MM, 0.1 * MM)
    loop = _loop_with_prior(robot, _prior_after_pulses(robot, R))
    if state == "after a window":
        loop._fuse(np.zeros(robot.n_actuators), 0.4, 1.0)
    lengths = np.array([55.0, 50.0, 52.0, 51.0, 53.0, 50.0]) * MM
    rng = np.random.default_rng(7)
    draws = rng.multivariate_normal(np.zeros(robot.n_actuators), loop.bias_cov, size=20000)
    p0 = kin.fk_lengths(geo, lengths).p_tip
    tips = kin.fk_lengths(geo, lengths[None, :] + draws).p_tip
    rms = math.sqrt(float(np.mean(np.sum((tips - p0) ** 2, axis=1))))
    assert loop._position_sigma(lengths) == pytest.approx(rms, rel=0.03)


def test_a_target_next_to_the_limits_is_reached_by_pinning_the_actuators_the_bound_holds(robot):
    """The tip at the edge of the workspace (benchmark seed 73's hardest move): the safety bound
    holds three actuators about 1.5 mm below length_max and the error stays at 1.7 mm. Pinned
    there, the others make up for them and the move ends within the acceptance; without the
    pins it ends "held back"."""
    target = np.array([-18.06, 10.69, 115.05]) * MM
    ends = {}
    for pin in (True, False):
        s = SimSession(robot, seed=1, loop_args={"pin_held": pin})
        r = s.move(target)
        ends[pin] = (r, s.loop._pinned)
        assert r.reached and r.max_length_m <= s.loop.hi.max()
    (pinned, was_pinned), (held, _) = ends[True], ends[False]
    accept = 1.5 * MM
    assert was_pinned and pinned.observed_error_m <= accept and pinned.status.reason == ""
    assert held.observed_error_m > accept and "held back" in held.status.reason
    assert pinned.true_error_m < held.true_error_m


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"tolerance_m": 0.0}, "tolerance_m must be > 0"),
        ({"timeout_s": -1.0}, "timeout_s must be > 0"),
        ({"margin_m": 3 * MM}, r"margin_m must be in \[0, tolerance_m\)"),
        ({"obs_sigma_m": 0.0}, "obs_sigma_m and obs_diff_sigma_m must be > 0"),
        ({"obs_diff_sigma_m": -0.1 * MM}, "obs_sigma_m and obs_diff_sigma_m must be > 0"),
        ({"limit_sigmas": -1.0}, "limit_sigmas must be >= 0"),
    ],
)
def test_the_loop_refuses_parameters_that_make_no_sense(robot, kwargs, match):
    with pytest.raises(ValueError, match=match):
        ClosedLoop(robot, _Recorder(), **kwargs)


def _fill_window(loop, j, d, nu, t):
    """Fuse a window after a fill of model change ``d`` [m] on actuator ``j`` whose innovation is
    ``nu`` [m] (the others' zero)."""
    loop._pending_change[j], loop._pending_valve[j] = d, Valve.INFLATE
    r = loop.bias.copy()
    r[j] += nu
    assert loop._fuse(r, 0.4, t)


def test_the_learned_gain_converges_to_a_stronger_actuators_and_grows_sure(robot):
    """Fills of 8 mm on an actuator 10 % stronger than the model (noise-free windows): the gain
    goes to 1.1, and its variance shrinks to the floor the process noise keeps."""
    loop = _loop_with_prior(robot, 1.5**2 * observation_covariance(kin.Geometry.of(robot), 1.0 * MM, 0.1 * MM))
    var = [loop.gain_var[0, 0]]
    for k in range(12):
        d = 8 * MM
        _fill_window(loop, 0, d, (1.1 - loop.gain[0, 0]) * d, 1.0 + k)
        var.append(loop.gain_var[0, 0])
    assert loop.gain[0, 0] == pytest.approx(1.1, abs=0.01) and loop.gain_known[0, 0]
    assert all(b < a for a, b in zip(var[:4], var[1:5]))
    assert var[-1] < 0.25 * var[0] and var[-1] >= ClosedLoop.GAIN_Q


def test_one_noisy_window_moves_a_well_known_gain_less_than_a_new_one(robot):
    """The same 0.8 mm innovation after an 8 mm fill (a TOF window's noise) moves a gain learned
    from six windows much less than a gain never measured: the secant update moved both alike,
    which left a nominal actuator's gain at 1.16 (benchmark seed 73)."""
    R = observation_covariance(kin.Geometry.of(robot), 1.0 * MM, 0.1 * MM)
    fresh = _loop_with_prior(robot, 1.5**2 * R)
    _fill_window(fresh, 0, 8 * MM, 0.8 * MM, 1.0)
    learned = _loop_with_prior(robot, 1.5**2 * R)
    for k in range(6):
        _fill_window(learned, 0, 8 * MM, 0.0, 1.0 + k)
    g0 = learned.gain[0, 0]
    _fill_window(learned, 0, 8 * MM, 0.8 * MM, 7.0)
    assert fresh.gain[0, 0] - 1.0 > 2.0 * (learned.gain[0, 0] - g0) > 0
