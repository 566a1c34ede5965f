"""SensorHealth: the sensor rules every front end applies, defined once."""

from __future__ import annotations

from softtwin.estimation.health import IMU_FRESH_S, TOF_FRESH_S, SensorHealth


def _all_fresh(h: SensorHealth, t: float, tof_m: float = 0.05) -> None:
    for i in range(h.n):
        h.on_tof(i, True, tof_m, t)
        h.on_imu(i, True, 0.01, -0.02, t)


def test_a_robot_whose_every_sensor_reported_ok_just_now_is_valid():
    h = SensorHealth(2)
    assert not h.all_ok(0.0)  # nothing heard yet
    _all_fresh(h, 10.0)
    assert h.all_ok(10.0) and h.describe(10.0) == ""


def test_a_sensor_goes_stale_after_its_own_freshness_bound():
    h = SensorHealth(2)
    _all_fresh(h, 10.0)
    assert h.all_ok(10.0 + IMU_FRESH_S - 1e-3)
    assert h.bad_modules(10.0 + IMU_FRESH_S + 1e-3) == [1, 2]  # the IMUs first
    for i in range(2):
        h.on_imu(i, True, 0.0, 0.0, 10.0 + TOF_FRESH_S)
    assert h.bad_modules(10.0 + TOF_FRESH_S + 1e-3) == [1, 2]  # then the TOFs


def test_a_non_ok_status_makes_its_module_invalid_and_names_it():
    h = SensorHealth(3)
    _all_fresh(h, 1.0)
    h.on_tof(1, False, None, 1.01)
    assert h.bad_modules(1.02) == [2]
    assert h.tof_m[1] is None
    assert "module(s) 2" in h.describe(1.02)


def test_a_frozen_imu_is_invalid_until_its_reading_changes():
    h = SensorHealth(2)
    _all_fresh(h, 1.0)
    assert h.mark_frozen(("imu", 2))
    h.on_imu(1, True, 0.01, -0.02, 1.1)  # the same reading again
    assert h.bad_modules(1.1) == [2] and "frozen: IMU 2" in h.describe(1.1)
    h.on_imu(1, True, 0.011, -0.02, 1.2)
    assert h.all_ok(1.2)


def test_a_module_found_inconsistent_marks_its_tof_only_once_it_repeated_itself():
    h = SensorHealth(1)
    _all_fresh(h, 1.0, 0.050)
    assert not h.mark_frozen(("module", 1))  # one reading: a still robot may give it
    h.on_tof(0, True, 0.050, 1.1)
    h.on_tof(0, True, 0.050, 1.2)
    assert h.mark_frozen(("module", 1)) and h.frozen() == [0]
    h.on_tof(0, True, 0.051, 1.3)
    assert h.frozen() == [] and h.all_ok(1.3)


def test_a_suspect_outside_the_robot_marks_nothing():
    h = SensorHealth(2)
    _all_fresh(h, 1.0)
    assert not h.mark_frozen(None) and not h.mark_frozen(("imu", 3)) and not h.mark_frozen(("imu", 0))
