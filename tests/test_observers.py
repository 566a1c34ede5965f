from pathlib import Path

import numpy as np
import pytest

from softtwin.estimation.observers import OBSERVERS, make_observer
from softtwin.evaluation import lengths_trajectory
from softtwin.model import kinematics as kin
from softtwin.model.robot import load_robot

ROBOTS = Path(__file__).resolve().parents[1] / "robots"


def noisy_log(robot, seed=0, duration=10.0):
    """A quick 100 Hz log: TOF every ~14th row with noise, IMU every row with noise."""
    geo = kin.Geometry.of(robot)
    rng = np.random.default_rng(seed)
    t = np.arange(0, duration, 0.01)
    truth = kin.fk_lengths(geo, lengths_trajectory(geo, t, seed), 0.3)
    tof, roll, pitch = kin.sensor_readings(geo, truth)
    tof = np.round(tof * (1 + 0.0295 * rng.standard_normal(tof.shape)), 3)
    tof[np.arange(len(t)) % 14 != 0] = np.nan
    roll = roll + np.deg2rad(0.1) * rng.standard_normal(roll.shape)
    pitch = pitch + np.deg2rad(0.1) * rng.standard_normal(pitch.shape)
    return t, tof, roll, pitch, truth


@pytest.mark.parametrize("name, tare_s", [("cc", 0.0), ("rigid", 0.0), ("cc", 1.0), ("rigid", 1.0)])
def test_batch_and_online_observation_agree(peter, name, tare_s):
    t, tof, roll, pitch, _ = noisy_log(peter)
    batch, heights = make_observer(name, peter, tare_s).observe(t, tof, roll, pitch)
    online = make_observer(name, peter, tare_s)
    for k in range(len(t)):
        est = online.update(t[k], tof[k], roll[k], pitch[k])
        assert np.allclose(est.pose.p_tip, batch.p_tip[k], atol=1e-12, equal_nan=True)
        assert np.allclose(est.height, heights[k], atol=1e-15, equal_nan=True)


def test_pose_is_unknown_until_every_sensor_has_reported(peter):
    obs = make_observer("cc", peter)
    est = obs.update(0.0, tof=[0.05, np.nan], roll=[0.0, 0.0], pitch=[0.0, 0.0])
    assert not est.valid and np.all(np.isnan(est.pose.p_tip))
    est = obs.update(0.01, tof=[np.nan, 0.05])
    assert est.valid and np.all(np.isfinite(est.pose.p_tip))


def test_imu_angles_are_held_through_empty_cells(peter):
    obs = make_observer("cc", peter)
    obs.update(0.0, tof=[0.05, 0.05], roll=[0.1, 0.0], pitch=[0.0, 0.0])
    est = obs.update(0.01, tof=[np.nan, np.nan], roll=[np.nan, np.nan], pitch=[np.nan, np.nan])
    assert est.roll[0] == 0.1


def test_rigid_observer_reproduces_the_papers_equations_on_settled_noise_free_input(peter):
    geo = kin.Geometry.of(peter)
    h, roll, pitch = np.array([0.052, 0.048]), np.array([0.08, -0.05]), np.array([-0.04, 0.1])
    expect = kin.rigid_from_sensors(geo, h, roll, pitch)
    T = 200  # held long enough (about 30 s of TOF at 7 Hz) for the filter to settle
    t = np.arange(T) / 7.0
    obs = make_observer("rigid", peter)
    pose, _ = obs.observe(t, np.tile(h, (T, 1)), np.tile(roll, (T, 1)), np.tile(pitch, (T, 1)))
    assert np.max(np.abs(pose.p_tip[-1] - expect.p_tip)) < 1e-5  # 0.01 mm
    assert np.max(np.abs(pose.p_upper[-1] - expect.p_upper)) < 1e-5


def test_default_observer_is_exact_on_noise_free_constant_curvature_input(peter):
    geo = kin.Geometry.of(peter)
    lo, hi = geo.flat_limits()
    L = lo + np.array([0.1, 0.9, 0.5, 0.8, 0.2, 0.3]) * (hi - lo)
    truth = kin.fk_lengths(geo, L)
    tof, roll, pitch = kin.sensor_readings(geo, truth)
    pose, _ = make_observer("cc", peter).observe(
        np.arange(5) / 7, np.tile(tof, (5, 1)), np.tile(roll, (5, 1)), np.tile(pitch, (5, 1))
    )
    assert np.allclose(pose.p_tip[-1], truth.p_tip, atol=1e-9)


def test_unknown_observer_names_the_choices(peter):
    with pytest.raises(ValueError, match="unknown observer 'kalman'; choose one of cc, rigid"):
        make_observer("kalman", peter)


def test_tare_removes_a_constant_imu_bias(peter):
    geo = kin.Geometry.of(peter)
    t = np.arange(0, 4, 0.01)
    L = np.tile(geo.flat_limits()[0], (len(t), 1))
    L[t > 2, 0] += 0.008  # rest straight, then bend module 1
    truth = kin.fk_lengths(geo, L)
    tof, roll, pitch = kin.sensor_readings(geo, truth)
    bias = np.deg2rad([0.8, -0.6])
    for tare_s, limit in ((0.0, None), (1.0, 2e-5)):
        pose, _ = make_observer("cc", peter, tare_s).observe(t, tof, roll + bias[0], pitch + bias[1])
        err = np.linalg.norm(pose.p_tip[-1] - truth.p_tip[-1])
        if limit is None:
            assert err > 1e-3  # 0.8 deg at 110 mm: more than a millimetre off
        else:
            assert err < limit


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_default_observer_meets_its_accuracy_targets_on_a_richer_noisier_robot(peter, seed):
    """Variable curvature (+-30 %), TOF 7 Hz with 2.9 % noise and outliers, IMU noise and bias."""
    from softtwin.evaluation import observer_accuracy

    cc, n = observer_accuracy(peter, "cc", seed=seed)
    rigid, _ = observer_accuracy(peter, "rigid", seed=seed)
    assert n == 580
    print(f"seed {seed}: cc Global MAE {cc['Global']['mae']:.2f} mm, rigid {rigid['Global']['mae']:.2f} mm")
    assert cc["Global"]["mae"] <= 1.7
    assert cc["Global"]["mae"] <= 0.65 * rigid["Global"]["mae"]
    assert cc["X"]["mae"] <= 0.8 and cc["Y"]["mae"] <= 0.8
    assert cc["Global"]["max"] <= 5.0
    assert 2.0 < rigid["Global"]["mae"] < 6.0  # the paper's observer shows the paper's few mm


@pytest.mark.parametrize("name, tare_s", [("cc", 0.0), ("rigid", 0.0), ("cc", 1.0)])
def test_priming_the_chain_module_by_module_changes_no_estimate(name, tare_s):
    """The server primes the chain as IMU 1..M come in; the estimate at the cycle's end must be
    bit for bit the one computed from scratch, and only the last module is left to compute."""
    robot = load_robot(ROBOTS / "peter-9.toml")
    M = robot.n_modules
    t, tof, roll, pitch, _ = noisy_log(robot, seed=3, duration=3.0)
    plain, primed = make_observer(name, robot, tare_s), make_observer(name, robot, tare_s)
    left = []
    for k in range(len(t)):
        if np.isfinite(tof[k]).any():  # TOF readings are fed as they come
            for obs in (plain, primed):
                obs.update(t[k], tof[k], None, None, estimate=False)
        r, p = np.full(M, np.nan), np.full(M, np.nan)
        for i in range(M - 1):  # IMU 1..M-1 of the cycle are in: prime them
            r[i], p[i] = roll[k, i], pitch[k, i]
            primed.prime(r, p, i + 1)
        r[M - 1], p[M - 1] = roll[k, M - 1], pitch[k, M - 1]
        a = plain.update(t[k], None, r, p)
        before = list(primed._chain.keys)
        b = primed.update(t[k], None, r, p)
        left.append(sum(1 for x, y in zip(before, primed._chain.keys) if x != y))
        assert np.array_equal(a.pose.p_upper, b.pose.p_upper, equal_nan=True)
        assert np.array_equal(a.pose.p_tip, b.pose.p_tip, equal_nan=True)
        assert np.array_equal(a.pose.lengths, b.pose.lengths, equal_nan=True)
    settled = left[int(1.5 / 0.01) :]  # after the tare window
    assert np.median(settled) == 1  # the cycle's last frame: one module's work


def test_the_incremental_chain_recomputes_from_the_lowest_changed_module(peter):
    robot = load_robot(ROBOTS / "peter-9.toml")
    geo = kin.Geometry.of(robot)
    rng = np.random.default_rng(5)
    chain = kin.Chain1(geo, kin.cc_local_1)
    rows = [
        (0.05 + 0.003 * rng.standard_normal(), 0.1 * rng.standard_normal(), 0.1 * rng.standard_normal())
        for _ in range(geo.n_modules)
    ]
    assert chain.run(rows) == geo.n_modules and chain.run(rows) == 0
    for k in (6, 0, 8, 3):
        rows[k] = (rows[k][0] + 1e-4, rows[k][1], rows[k][2])
        assert chain.run(rows) == geo.n_modules - k
        h, r, p = (np.array(c) for c in zip(*rows))
        whole = kin.cc_from_sensors(geo, h, r, p)  # the vectorised model agrees
        assert np.allclose(chain.pose(rows).p_tip, whole.p_tip, atol=1e-12)


def test_an_observer_adopts_the_tare_of_the_one_it_replaces(peter):
    """An edited description gets a new observer: it keeps the IMU calibration taken at rest
    instead of calibrating again on a robot that is bent by now."""
    geo = kin.Geometry.of(peter)
    t = np.arange(0, 4, 0.01)
    L = np.tile(geo.flat_limits()[0], (len(t), 1))
    L[t > 2, 0] += 0.008
    truth = kin.fk_lengths(geo, L)
    tof, roll, pitch = kin.sensor_readings(geo, truth)
    roll, pitch = roll + np.deg2rad(0.8), pitch - np.deg2rad(0.6)
    old = make_observer("cc", peter, 1.0)
    assert old.taring
    half = len(t) // 2 + 50  # past the bend
    for k in range(half):
        old.update(t[k], tof[k], roll[k], pitch[k])
    assert not old.taring
    adopted, fresh = make_observer("cc", peter, 1.0), make_observer("cc", peter, 1.0)
    adopted.adopt_tare(old)
    assert not adopted.taring
    for k in range(half, len(t)):
        a = adopted.update(t[k], tof[k], roll[k], pitch[k])
        f = fresh.update(t[k], tof[k], roll[k], pitch[k])
    assert np.linalg.norm(a.pose.p_tip - truth.p_tip[-1]) < 2e-5
    assert np.linalg.norm(f.pose.p_tip - truth.p_tip[-1]) > 1e-3  # calibrated on the bent robot
    nine = load_robot(Path(__file__).resolve().parents[1] / "robots" / "peter-9.toml")
    with pytest.raises(ValueError, match="adopt_tare: 2 modules, this observer has 9"):
        make_observer("cc", nine, 1.0).adopt_tare(old)
