import math

import numpy as np
import pytest

from softtwin.estimation.filters import ACCEPTED, MM2, REJECTED, STEP, GatedKalmanFilter, KalmanFilter
from softtwin.evaluation import compare_filters


def test_the_papers_filter_follows_its_recursion_by_hand():
    f = KalmanFilter()
    f.update(0.050, 0.0)
    x, P = 0.050, 1.0 * MM2
    for z in (0.052, 0.049, 0.051):
        f.update(z, None)
        P += 0.01 * MM2  # predict: P + Q
        K = P / (P + 0.40 * MM2)
        x += K * (z - x)
        P *= 1 - K
        assert f.x == pytest.approx(x, abs=1e-15) and f.P == pytest.approx(P)


def test_the_papers_filter_lags_about_two_seconds_behind_a_step():
    f = KalmanFilter()
    f.update(0.050, 0.0)
    for _ in range(50):
        f.update(0.050, 0.0)
    samples = 0
    while f.x < 0.050 + 0.9 * 0.010:
        f.update(0.060, 0.0)
        samples += 1
    assert 1.5 < samples / 7.0 < 3.0  # at 7 Hz


def test_gated_filter_rejects_an_isolated_outlier():
    f = GatedKalmanFilter()
    rng = np.random.default_rng(0)
    t = 0.0
    for _ in range(30):
        f.update(0.050 + 0.0015 * rng.standard_normal(), t)
        t += 1 / 7
    before = f.x
    gate = 3 * math.sqrt(f.P + f.q / 7 + f.R_of(f.x))  # 3 sigma of the innovation
    assert f.update(f.x + 1.2 * gate, t) == REJECTED
    assert f.x == before
    assert f.update(0.050, t + 1 / 7) == ACCEPTED


def test_gated_filter_follows_a_real_step_within_two_samples():
    f = GatedKalmanFilter()
    t = 0.0
    for _ in range(30):
        f.update(0.050, t)
        t += 1 / 7
    results = []
    for _ in range(3):
        t += 1 / 7
        results.append(f.update(0.070, t))
    assert results[:2] == [REJECTED, STEP]
    assert f.x == pytest.approx(0.070, abs=1e-3)


def test_gated_filter_process_noise_grows_with_the_time_between_samples():
    a, b = GatedKalmanFilter(), GatedKalmanFilter()
    for f in (a, b):
        f.update(0.05, 0.0)
    Pa, Pb = a.P, b.P
    a.predict(0.1)
    b.predict(1.0)
    assert b.P - Pb == pytest.approx(10 * (a.P - Pa))


def test_gated_filter_noise_is_proportional_to_the_reading():
    f = GatedKalmanFilter()
    assert math.sqrt(f.R_of(0.100)) == pytest.approx(0.00295)
    assert math.sqrt(f.R_of(0.005)) == pytest.approx(0.29e-3)  # quantisation floor


def test_gated_filter_beats_the_papers_on_the_real_step_responses(peter_data):
    from softtwin.peterdata import load_step_responses

    logs = load_step_responses(peter_data)
    result = compare_filters(logs, {"paper": KalmanFilter, "gated": GatedKalmanFilter})["overall"]
    print({k: {kk: round(vv, 3) for kk, vv in v.items()} for k, v in result.items()})
    assert result["gated"]["steps"] >= 10
    assert result["gated"]["rms_mm"] < result["paper"]["rms_mm"]
    assert result["gated"]["rms_mm"] < result["raw"]["rms_mm"]
    assert result["gated"]["lag90_s"] < result["paper"]["lag90_s"] / 4
