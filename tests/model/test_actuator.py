"""The actuator model (softtwin.model.actuator): exponential fills and vents that compose, creep,
set, dead time, bursts."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from softtwin.model.actuator import (
    ActuatorParams,
    Plant,
    PlantState,
    Valve,
    linear_model_mm,
    pulse_for_elongation,
    replay,
)

I, C, V = int(Valve.INFLATE), int(Valve.CLOSED), int(Valve.VENT)
# the bare pneumatics: no creep, no set, no dead time
BARE = ActuatorParams(creep_fraction=0.0, first_cycle_offset_mm=0.0, dead_time_s=0.0)


def run(plant: Plant, valves, seconds: float, dt: float | None = None) -> np.ndarray:
    """Hold ``valves`` for ``seconds`` in steps of dt (default: 10 ms, 1 s for long holds)."""
    dt = (0.01 if seconds <= 5 else 1.0) if dt is None else dt
    for _ in range(int(round(seconds / dt))):
        plant.step(valves, dt)
    return plant.lengths_m


def test_a_fill_of_T_seconds_from_rest_rises_S_times_one_minus_exp():
    for T in (0.25, 1.0, 2.0):
        p = Plant(BARE, 1)
        L = run(p, [I], T)[0]
        rise = BARE.stroke_mm * (1 - math.exp(-T / BARE.tau_in_s))
        assert (L - BARE.rest_length_m) * 1e3 == pytest.approx(rise, rel=1e-9)


def test_a_vent_is_a_first_order_approach_to_the_rest_length():
    p = Plant(BARE, 1)
    L0 = run(p, [I], 1.0)[0] - BARE.rest_length_m
    L1 = run(p, [V], 1.7)[0] - BARE.rest_length_m
    assert L1 == pytest.approx(L0 * math.exp(-1.7 / BARE.tau_out_s), rel=1e-9)
    assert run(p, [V], 60.0)[0] == pytest.approx(BARE.rest_length_m, abs=1e-9)


def test_two_half_fills_compose_into_one_full_fill():
    one, two = Plant(BARE, 1), Plant(BARE, 1)
    run(one, [I], 1.0)
    run(two, [I], 0.5)
    run(two, [C], 3.0)  # sealed: holds its air
    run(two, [I], 0.5)
    assert two.lengths_m == pytest.approx(one.lengths_m, abs=1e-12)


def test_a_long_fill_approaches_saturation_and_never_passes_it():
    p = Plant(BARE, 1)
    L = run(p, [I], 30.0)[0]
    assert L * 1e3 == pytest.approx(BARE.saturation_length_mm, abs=1e-6)
    assert L * 1e3 <= BARE.saturation_length_mm


def test_stepping_is_exact_for_any_dt():
    params = ActuatorParams()
    coarse, fine = Plant(params, 2), Plant(params, 2)
    schedule = [([I, V], 1.0), ([C, C], 2.0), ([V, I], 3.0), ([C, C], 4.0)]
    for valves, secs in schedule:
        run(coarse, valves, secs, dt=0.5)
        run(fine, valves, secs, dt=0.004)
    assert coarse.lengths_m == pytest.approx(fine.lengths_m, abs=1e-10)


def test_replay_of_a_pulse_list_agrees_with_stepping():
    params = ActuatorParams()
    pulses = [(0.5, I, 1.0), (5.0, V, 3.5), (10.0, I, 0.5), (10.3, V, 1.0)]  # the last cuts a fill short
    t = np.arange(0.0, 14.0, 0.01)
    L, moving = replay(params, pulses, t)
    plant = Plant(params, 1)
    stepped = []
    for ti in t:
        stepped.append(plant.lengths_m[0])
        active = [v for t0, v, d in pulses if t0 <= ti + 1e-9 < t0 + d]
        plant.step([active[-1] if active else C], 0.01)
    assert np.array(stepped) == pytest.approx(L, abs=1e-9)
    assert moving[(t > 0.7) & (t < 1.4)].all() and not moving[(t > 2.0) & (t < 4.9)].any()


def test_valve_changes_take_effect_after_the_dead_time():
    params = replace(BARE, dead_time_s=0.2)
    p = Plant(params, 1)
    run(p, [I], 0.2, dt=0.05)
    assert p.lengths_m[0] == pytest.approx(params.rest_length_m)
    run(p, [C], 0.2, dt=0.05)  # the fill keeps going for the dead time after the close
    delayed = p.lengths_m[0]
    ref = Plant(BARE, 1)
    assert delayed == pytest.approx(run(ref, [I], 0.2)[0], abs=1e-12)


def test_after_a_fill_the_length_creeps_down_by_the_creep_fraction_and_back_after_a_vent():
    params = replace(BARE, creep_fraction=0.17, tau_creep_s=3.0, tau_out_s=0.5)
    p = Plant(params, 1)
    run(p, [I], 1.0, dt=0.001)
    peak = p.lengths_m[0] - params.rest_length_m
    held = run(p, [C], 30.0)[0] - params.rest_length_m
    assert held == pytest.approx((1 - 0.17) * p.state.x_m[0], rel=1e-4)  # settled: (1 - k) of the air
    assert 0.10 < 1 - held / peak < 0.17  # from the peak: the creep during the fill is already gone
    run(p, [V], 3.0)
    low = p.lengths_m[0]
    assert low < params.rest_length_m  # vented below rest while the creep recovers ...
    assert run(p, [C], 60.0)[0] > low  # ... then it comes back up


def test_the_first_cycle_leaves_a_set_that_fades_slowly():
    params = replace(BARE, first_cycle_offset_mm=9.0, tau_first_cycle_s=120.0)
    p = Plant(params, 1)
    first_peak = run(p, [I], 1.0)[0]
    vented = run(p, [V], 10.0)[0]
    set_mm = 9.0 * (first_peak - params.rest_length_m) / params.stroke_m
    assert (vented - params.rest_length_m) * 1e3 == pytest.approx(set_mm, rel=0.1)
    second_peak = run(p, [I], 1.0)[0]
    assert second_peak > first_peak  # the next fill starts from the set, as in the data
    vents = [vented]
    for _ in range(3):  # the same cycle again: the set converges, it does not keep growing
        vents.append(run(p, [V], 10.0)[0])
        run(p, [I], 1.0)
    assert np.diff(vents)[-1] < 0.05e-3 < np.diff(vents)[0] < 1e-3
    long_after = run(p, [V], 600.0)[0]
    assert (long_after - params.rest_length_m) * 1e3 < 0.1


def test_crossing_the_burst_length_is_recorded_not_clipped():
    params = replace(BARE, burst_length_mm=70.0)  # below saturation (81 mm)
    p = Plant(params, 2)
    run(p, [I, C], 3.0, dt=0.05)
    assert len(p.events) == 1
    ev = p.events[0]
    assert ev.actuator == 0 and 1.0 < ev.t_s < 2.5 and ev.length_m > 0.070
    assert p.burst.tolist() == [True, False]
    # a burst actuator cannot hold air: it leaks down and a fill does nothing
    run(p, [I, C], 30.0)
    assert p.lengths_m[0] == pytest.approx(params.rest_length_m, abs=1e-4)
    assert len(p.events) == 1


def test_the_plant_is_vectorised_over_actuators_with_their_own_parameters():
    fast = replace(BARE, tau_in_s=0.3)
    p = Plant([BARE, fast, BARE], t0_s=5.0)
    L = run(p, [I, I, V], 0.5)
    alone = run(Plant(BARE, 1), [I], 0.5)[0]
    assert L[0] == pytest.approx(alone) and L[1] > L[0] and L[2] == pytest.approx(BARE.rest_length_m)
    assert p.t_s == pytest.approx(5.5)
    assert p.moving().tolist() == [True, True, False]


def test_bad_valve_commands_are_refused():
    p = Plant(BARE, 3)
    with pytest.raises(ValueError, match="3 valve states"):
        p.step([1, 0], 0.01)
    with pytest.raises(ValueError, match="-1"):
        p.step([2, 0, 0], 0.01)
    with pytest.raises(ValueError, match="dt"):
        p.step([0, 0, 0], -1.0)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([V, C, I]), st.floats(0.001, 3.0)), min_size=1, max_size=30))
def test_any_valve_sequence_keeps_the_length_between_rest_minus_creep_and_saturation(seq):
    params = ActuatorParams()
    p = Plant(params, 1)
    lo = params.rest_length_m - params.creep_fraction * params.stroke_m - 1e-12
    hi = params.saturation_length_mm * 1e-3 + 1e-12
    for v, dt in seq:
        L = p.step([v], dt)[0]
        assert lo <= L <= hi
        assert 0 <= p.state.x_m[0] <= params.stroke_m + 1e-12


def test_parameters_round_trip_through_their_toml_table():
    p = ActuatorParams()
    assert ActuatorParams.from_table(p.to_table()) == p
    assert ActuatorParams.from_table({"stroke_mm": 40}).stroke_mm == 40.0
    assert list(p.to_table()) == [
        "rest_length_mm",
        "stroke_mm",
        "tau_in_s",
        "tau_out_s",
        "creep_fraction",
        "tau_creep_s",
        "first_cycle_offset_mm",
        "tau_first_cycle_s",
        "dead_time_s",
        "burst_length_mm",
    ]
    with pytest.raises(ValueError, match="actuator.stroke: unknown key"):
        ActuatorParams.from_table({"stroke": 40})
    with pytest.raises(ValueError, match="tau_in_s"):
        ActuatorParams(tau_in_s=0.0)
    with pytest.raises(ValueError, match="burst_length_mm"):
        ActuatorParams(burst_length_mm=40.0)


# --- feed-forward inverse ----------------------------------------------------------------


@pytest.mark.parametrize("start,target", [(45.0, 60.0), (50.0, 55.0), (70.0, 58.0), (60.0, 59.0)])
def test_the_inverse_pulse_reaches_its_target(start, target):
    params = BARE
    x0 = (start - params.rest_length_mm) * 1e-3
    valve, duration = pulse_for_elongation(start, target, params, settled=False)
    assert valve == (Valve.INFLATE if target > start else Valve.VENT)
    p = Plant(params, 1, state=PlantState(np.array([x0]), np.zeros(1), np.zeros(1), np.zeros(1, bool)))
    p.step([valve], duration)
    assert p.lengths_m[0] * 1e3 == pytest.approx(target, abs=1e-6)


def test_the_inverse_compensates_creep_for_the_settled_length():
    params = replace(BARE, creep_fraction=0.2, tau_creep_s=2.0)
    pulse = pulse_for_elongation(45.0, 60.0, params)
    p = Plant(params, 1)
    p.step([pulse.valve], pulse.duration_s)
    settled = run(p, [C], 40.0)[0] * 1e3
    assert settled == pytest.approx(60.0, abs=0.3)
    assert pulse.reachable and pulse.expected_length_mm == pytest.approx(60.0)


def test_the_inverse_is_honest_about_targets_beyond_saturation_or_below_rest():
    beyond = pulse_for_elongation(50.0, 200.0, BARE, settled=False)
    assert beyond.valve == Valve.INFLATE and beyond.duration_s == 2.0 and not beyond.reachable  # the firmware's longest
    assert beyond.expected_length_mm < BARE.saturation_length_mm
    long = pulse_for_elongation(45.0, 80.5, BARE, max_pulse_s=1.0, settled=False)  # reachable, too long
    assert long.duration_s == 1.0 and not long.reachable
    below = pulse_for_elongation(60.0, 30.0, BARE, settled=False)
    assert below.valve == Valve.VENT and not below.reachable
    assert pulse_for_elongation(60.0, 60.05, BARE) == pulse_for_elongation(60.0, 60.0, BARE)
    valve, duration = pulse_for_elongation(60.0, 60.05, BARE)
    assert valve == Valve.CLOSED and duration == 0.0


def test_the_upstream_linear_model_is_47_mm_plus_31_mm_per_2000_ms():
    assert linear_model_mm(np.array([0.0, 2.0, 1.0])) == pytest.approx([47.0, 78.0, 62.5])


# --- real data ---------------------------------------------------------------------------


def test_the_default_plant_replays_the_real_step_responses_within_3_5_mm_and_beats_the_linear_model():
    from softtwin.calibrate import prepare_peter_log
    from softtwin.peterdata import load_step_responses

    params = ActuatorParams()
    errs, lin = [], []
    for log in (prepare_peter_log(x) for x in load_step_responses()):
        if not log.responsive:
            continue
        m = log.fit
        z = log.tof_m[m] * 1e3
        pred = replay(replace(params, rest_length_mm=1.0, burst_length_mm=1e6), log.pulses, log.t_s)[0][m] * 1e3 - 1.0
        e = z - pred
        e -= e.mean()  # each bench's own rest level (one offset per file)
        rest = z[log.rest[m]].mean()
        e_lin = z - linear_model_mm(log.cumulative_inflation_s[m], rest)
        assert np.sqrt(np.mean(e**2)) < 3.75, log.name  # 12-40-28 is the noisiest file (3.6 mm)
        assert np.sqrt(np.mean(e**2)) < 0.5 * np.sqrt(np.mean(e_lin**2)), log.name
        errs.append(e)
        lin.append(e_lin)
    assert len(errs) == 3
    overall = np.sqrt(np.mean(np.concatenate(errs) ** 2))
    assert overall <= 3.5
    assert np.sqrt(np.mean(np.concatenate(lin) ** 2)) > 9.0  # the README's ~10 mm
