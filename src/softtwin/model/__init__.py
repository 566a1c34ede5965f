"""The model of the robot: what the twin, the controller and the calibration all use.

One place for each fact about the robot, imported by every user and importing none of them
(nothing here imports :mod:`softtwin.twin`, :mod:`softtwin.control`, the server or a front end):

``actuator``
    The pneumatic actuator model: :class:`~softtwin.model.actuator.Valve`, its parameters
    :class:`~softtwin.model.actuator.ActuatorParams` (the robot's TOML table ``[actuator]``),
    the plant equations :class:`~softtwin.model.actuator.Plant` (stepped with an explicit dt,
    exact between valve changes) and :func:`~softtwin.model.actuator.replay` (a pulse schedule
    in closed form, vectorised over parameter sets), the feed-forward inverse
    :func:`~softtwin.model.actuator.pulse_for_elongation` and the upstream linear model
    :func:`~softtwin.model.actuator.linear_model_mm`. The twin simulates it, the controller
    predicts with it, ``softtwin calibrate`` fits it.
``rotations``
    Rotation matrices <-> unit quaternions (x, y, z, w), w >= 0:
    :func:`~softtwin.model.rotations.quaternion_from_matrix` (Shepperd's method) and
    :func:`~softtwin.model.rotations.matrix_from_quaternion`, vectorised.

SI inside (m, s, rad); quantities in other units say so in their names (``_mm``, ``_ms``).
"""
