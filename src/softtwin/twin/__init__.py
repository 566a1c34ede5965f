"""The digital twin's physics: the pneumatic actuator plant and the sensor models.

``plant``: :class:`~softtwin.twin.plant.ActuatorParams` (TOML ``[actuator]``),
:class:`~softtwin.twin.plant.Plant` (vectorised over actuators, stepped with explicit dt),
:func:`~softtwin.twin.plant.replay` and the feed-forward inverse
:func:`~softtwin.twin.plant.pulse_for_elongation`.

``sensors``: :class:`~softtwin.twin.sensors.SensorParams` (TOML ``[sensors]``), the seeded
:class:`~softtwin.twin.sensors.TofModel` and :class:`~softtwin.twin.sensors.ImuModel`.

The geometry (which TOF distance, which roll/pitch the robot really has) is the kinematics';
these models take the true values as input. Parameters are fitted to the real PETER data
(``softtwin.calibrate``, docs/twin.md).
"""

from .plant import ActuatorParams, BurstEvent, Plant, PlantState, Pulse, Valve, pulse_for_elongation, replay

__all__ = [
    "ActuatorParams",
    "BurstEvent",
    "Plant",
    "PlantState",
    "Pulse",
    "Valve",
    "pulse_for_elongation",
    "replay",
]
