"""Estimation: what the robot's sensors say and whether to believe them.

``health``: :class:`~softtwin.estimation.health.SensorHealth`, the sensor validity rules every
front end applies (status, freshness, frozen sensors), with their thresholds defined once.
"""
