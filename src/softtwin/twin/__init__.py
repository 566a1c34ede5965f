"""The digital twin: the simulated robot, its sensors, its firmware, its clock and device.

``robot``: :class:`~softtwin.twin.robot.SimulatedRobot`, the robot the firmware emulator drives:
the actuator model of :mod:`softtwin.model.actuator` (the same one the controller and the
calibration use) as its plant, the ground-truth geometry and the seeded sensors.

``sensors``: :class:`~softtwin.twin.sensors.SensorParams` (TOML ``[sensors]``), the seeded
:class:`~softtwin.twin.sensors.TofModel` and :class:`~softtwin.twin.sensors.ImuModel`.

``firmware``, ``device``, ``clock``, ``pty``: the firmware emulator, the in-process device, the
virtual clock and the pseudo-terminal that make the twin look like the real robot to a host.

The geometry (which TOF distance, which roll/pitch the robot really has) is the kinematics';
these models take the true values as input. Parameters are fitted to the real PETER data
(``softtwin.calibrate``, docs/twin.md).
"""
