"""SensorChecks: the frozen-IMU rule looks at what each IMU should read."""

from __future__ import annotations

import numpy as np

from softtwin.control.checks import SensorChecks
from softtwin.model import kinematics as kin
from softtwin.model.robot import default_robot_path, load_robot


class _Model:
    """The part of the loop's actuator model the checks read: lengths now [m]."""

    initialised = True

    def __init__(self, lengths_mm):
        self.L = np.asarray(lengths_mm, float) * 1e-3
        self.rest = np.full(self.L.size, 0.045)

    def lengths(self):
        return self.L


class _Estimate:
    def __init__(self, roll, pitch):
        self.roll, self.pitch = np.asarray(roll, float), np.asarray(pitch, float)


def _checks(model):
    geo = kin.Geometry.of(load_robot(default_robot_path()))
    lo, hi = geo.flat_limits()
    return SensorChecks(geo, model, lo, hi, implausible_m=5e-3, jump_max_m=4e-3, frozen_bend_m=1e-3)


def test_an_imu_that_keeps_its_reading_while_its_module_tilts_is_frozen():
    model = _Model([50, 50, 50, 50, 50, 50])
    c = _checks(model)
    assert c.frozen_imu(_Estimate([0, 0], [0, 0]), moving=True) is None  # the reference
    model.L = np.array([54, 48, 48, 50, 50, 50]) * 1e-3  # module 1 tilts by about 7 degrees
    fault = c.frozen_imu(_Estimate([0, 0.01], [0, 0.01]), moving=True)  # IMU 2 moved, IMU 1 did not
    assert fault is not None and fault.suspect == ("imu", 1)


def test_bends_that_cancel_in_the_world_do_not_make_a_world_frame_imu_frozen():
    """Module 1 tilts one way, module 2 back the other: platform 2 is level again, so IMU 2
    (world frame) should read what it read; module 1's bend alone would have flagged it."""
    model = _Model([50, 50, 50, 50, 50, 50])
    c = _checks(model)
    assert c.frozen_imu(_Estimate([0, 0], [0, 0]), moving=True) is None
    model.L = np.array([54, 48, 48, 46, 52, 52]) * 1e-3
    roll_hat, pitch_hat = c.predicted_imu()
    assert abs(roll_hat[1]) < 1e-3 and abs(pitch_hat[1]) < 1e-3  # level again (within 0.06 degrees)
    assert c.frozen_imu(_Estimate([0.1, 0.0], [0.1, 0.0]), moving=True) is None  # IMU 1 moved, IMU 2 did not
