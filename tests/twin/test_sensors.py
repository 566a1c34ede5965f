"""The seeded TOF and IMU models reproduce the statistics measured on the real PETER."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softtwin.twin.sensors import IMU_LSB_DEG, TOF_OUT_OF_RANGE_MM, ImuModel, SensorParams, TofModel

SEED = 20241003


def rng(seed: int = SEED) -> np.random.Generator:
    return np.random.default_rng(seed)


# --- TOF ---------------------------------------------------------------------------------


def test_an_hour_of_tof_readings_comes_at_7_hz_with_the_measured_two_valued_jitter():
    tof = TofModel()
    t = tof.sample_times(0.0, 3600.0, rng())
    dt = np.diff(t)
    assert t.size / 3600.0 == pytest.approx(7.02, rel=0.002)
    assert dt.mean() == pytest.approx(1 / 7.02, rel=1e-3)
    assert dt.std() == pytest.approx(0.0017, rel=0.05)
    assert 1 / np.median(dt) == pytest.approx(6.99, abs=0.03)  # the README's median rate
    assert np.mean(dt < dt.mean()) == pytest.approx(0.25, abs=0.02)  # one short interval in four
    assert t[0] < 1 / 7.02 and np.all(t < 3600.0)


def test_the_noise_at_rest_is_2_9_percent_of_the_reading_in_whole_millimetres():
    tof = TofModel()
    for true_mm in (49.0, 73.0, 100.0):
        z = tof.measure(np.full(20000, true_mm / 1000), False, rng()) * 1000
        assert np.allclose(z, np.round(z))
        sigma = math.sqrt(max(z.var() - 1 / 12, 0))  # minus the whole-mm quantisation
        assert sigma == pytest.approx(0.029 * true_mm, rel=0.03)
        assert z.mean() == pytest.approx(true_mm, abs=0.05)


def test_outliers_appear_only_while_moving_at_the_configured_share_with_both_signs():
    tof = TofModel(SensorParams(tof_outlier_prob=0.01))
    true = np.full(100000, 0.090)
    sigma_mm = 0.029 * 90
    still = (tof.measure(true, False, rng(1)) - true) * 1000 / sigma_mm
    moving = (tof.measure(true, True, rng(2)) - true) * 1000 / sigma_mm
    gauss = math.erfc(3 / math.sqrt(2))
    assert np.mean(np.abs(still) > 3.2) < gauss  # a Gaussian tail only, none beyond ~4.5
    assert np.abs(still).max() < 5.0
    share = np.mean(np.abs(moving) > 3.2) - np.mean(np.abs(still) > 3.2)
    assert share == pytest.approx(0.01 * 0.9, rel=0.15)  # 3-5 sigma, ~90 % of them beyond 3.2 after rounding
    big = moving[np.abs(moving) > 3.2]
    assert 0.4 < np.mean(big > 0) < 0.6
    assert np.abs(moving).max() < 5.5


def test_the_default_outlier_share_is_the_small_one_the_data_support():
    assert SensorParams().tof_outlier_prob <= 0.005


def test_the_same_seed_gives_the_same_readings_and_another_seed_others():
    tof = TofModel()
    true = np.linspace(0.05, 0.1, 500)
    a = tof.measure(true, True, rng(7)), tof.sample_times(0, 60, rng(7))
    b = tof.measure(true, True, rng(7)), tof.sample_times(0, 60, rng(7))
    c = tof.measure(true, True, rng(8))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c)


def test_beyond_its_range_the_tof_reports_8190_mm():
    z = TofModel().measure(np.array([0.08, 1.5, np.nan]), False, rng())
    assert np.round(z[1:] * 1000).tolist() == [TOF_OUT_OF_RANGE_MM, TOF_OUT_OF_RANGE_MM]
    assert z[0] * 1000 < 100


def test_the_startup_burst_reproduces_the_stale_lines_of_the_real_files():
    tof = TofModel(SensorParams(tof_stale_readings=53))
    t, z = tof.startup_burst(0.37, 0.049, rng())
    assert t.size == z.size == 53
    assert np.ptp(t) < 0.1 and np.all(np.diff(t) >= 0)  # read out of a buffer within ms
    assert z[0] * 1000 < 10  # the cut first line ("9")
    assert np.median(z[1:]) == pytest.approx(0.049, abs=0.002)
    assert TofModel().startup_burst(0.0, 0.05, rng())[0].size == 0  # off by default


def test_the_simulated_noise_matches_the_real_rest_noise():
    from softtwin.peterdata import load_tof_stream, require_peter_data_dir

    d = require_peter_data_dir()
    real = load_tof_stream(d / "tof-stream" / "2024-09-24-data.csv").tof_m[:770] * 1000  # 110 s at rest
    sim = TofModel().measure(np.full(770, real.mean() / 1000), False, rng()) * 1000
    assert sim.std() == pytest.approx(real.std(), rel=0.1)
    assert (
        abs(np.mean(np.abs(sim - sim.mean()) > 2 * sim.std()) - np.mean(np.abs(real - real.mean()) > 2 * real.std()))
        < 0.02
    )


# --- IMU ---------------------------------------------------------------------------------


def test_the_imu_reads_at_100_hz_in_steps_of_one_sixteenth_degree():
    imu = ImuModel()
    t = imu.sample_times(0.0, 10.0, rng())
    assert t.size == 1000 and np.allclose(np.diff(t), 0.01)
    roll, pitch = imu.measure(np.full((1000, 2), 0.1), np.zeros((1000, 2)), rng())
    steps = np.rad2deg(roll) / IMU_LSB_DEG
    assert np.allclose(steps, np.round(steps))
    assert roll.shape == pitch.shape == (1000, 2)


def test_the_imu_noise_and_per_sensor_bias_have_the_configured_size():
    params = SensorParams(imu_sigma_deg=0.2, imu_bias_deg=0.5)
    imu = ImuModel(params)
    bias = imu.draw_bias(2000, rng(3))
    assert bias.shape == (2000, 2)
    assert np.rad2deg(bias).std() == pytest.approx(0.5, rel=0.05)
    b = imu.draw_bias(3, rng(4))
    roll, pitch = imu.measure(np.zeros((5000, 3)), np.zeros((5000, 3)), rng(5), b)
    err_r = np.rad2deg(roll - b[:, 0])
    err_p = np.rad2deg(pitch - b[:, 1])
    assert np.abs(err_r.mean(axis=0)).max() < 0.01  # the bias is constant per sensor
    assert err_p.std() == pytest.approx(math.sqrt(0.2**2 + IMU_LSB_DEG**2 / 12), rel=0.05)


def test_an_imu_without_bias_has_none():
    roll, _ = ImuModel(SensorParams(imu_sigma_deg=0.0)).measure(np.array([0.0123]), np.array([0.0]), rng())
    assert abs(np.rad2deg(roll[0]) - np.rad2deg(0.0123)) <= IMU_LSB_DEG / 2


# --- parameters --------------------------------------------------------------------------


def test_sensor_parameters_round_trip_through_their_toml_table():
    p = SensorParams()
    assert SensorParams.from_table(p.to_table()) == p
    assert {"tof_rate_hz", "tof_sigma_rel", "tof_outlier_prob", "imu_rate_hz", "imu_sigma_deg", "imu_bias_deg"} <= set(
        p.to_table()
    )
    with pytest.raises(ValueError, match="sensors.tof_rate: unknown key"):
        SensorParams.from_table({"tof_rate": 7})
    with pytest.raises(ValueError, match="tof_outlier_prob"):
        SensorParams(tof_outlier_prob=2.0)
    with pytest.raises(ValueError, match="tof_jitter_s"):
        SensorParams(tof_jitter_s=0.1)
