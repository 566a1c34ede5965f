"""softtwin: teleoperation, observation and a digital twin for modular pneumatic soft robots.

Units are SI inside the package (m, rad, s); file formats and user interfaces carry explicit
unit suffixes (``_mm``, ``_deg``, ``_s``) and convert once, at the boundary.
"""

__version__ = "0.1.0"
