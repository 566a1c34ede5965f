"""Robot descriptions: the TOML of docs/design.md loaded into typed, validated objects.

A description is a list of modules from the base up. Every value is validated when it is read,
and an invalid description is refused with a :class:`RobotError` that names the source (file),
the key and what is wrong, e.g. ``robots/x.toml: modules[2].length_max_mm: must be greater than
length_min_mm (38.0), got 30.0``.

Inside the package every length is in metres; the TOML keys carry ``_mm`` and are converted once,
here. :meth:`Robot.to_dict` gives the TOML-shaped dictionary back (``_mm`` keys), which is also
what the WebSocket API sends and accepts for geometry edits.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

MM = 1e-3  # metres per millimetre

IMU_FRAMES = ("world", "parent")

#: Ground-truth options of the digital twin (``[twin]`` table), with their defaults.
TWIN_DEFAULTS: dict[str, float] = {
    "curvature_skew": 0.3,  # curvature varies linearly by +-30 % along each module
    "payload_g": 0.0,  # mass at the tip
    "sag_deg_per_g": 0.02,  # extra bend of the whole robot per gram of payload
    "seed": 0.0,
}


def parameter_tables() -> dict[str, dict[str, float]]:
    """Optional tables of numeric model parameters, robot-wide, with their defaults.

    ``actuator`` and ``sensors`` are the fields of :class:`softtwin.model.actuator.ActuatorParams`
    and :class:`softtwin.twin.sensors.SensorParams` (defaults fitted to the real PETER data, see
    docs/twin.md): one source of truth for names, defaults and validity.
    """
    from softtwin.model.actuator import ActuatorParams
    from softtwin.twin.sensors import SensorParams

    return {"actuator": ActuatorParams().to_table(), "sensors": SensorParams().to_table(), "twin": dict(TWIN_DEFAULTS)}


def _check_table(name: str, values: dict[str, float]) -> None:
    """Run the model's own validation of a parameter table (ValueError names the key)."""
    from softtwin.model.actuator import ActuatorParams
    from softtwin.twin.sensors import SensorParams

    if name == "actuator":
        ActuatorParams.from_table(values)
    elif name == "sensors":
        SensorParams.from_table(values)


MODULE_DEFAULTS: dict[str, Any] = {"tof_offset_mm": 0.0, "imu_frame": "world"}
MODULE_REQUIRED = ("actuators", "radius_mm", "platform_height_mm", "length_min_mm", "length_max_mm")
TOP_KEYS = {"name", "tool_offset_mm", "modules", "actuator", "sensors", "twin"}


class RobotError(ValueError):
    """An invalid robot description; the message names the source, the key and the reason."""


@dataclass(frozen=True)
class Module:
    """One module: n actuators evenly spaced between a lower and an upper platform.

    Attributes
    ----------
    actuators : int
        Number of actuators n (>= 3); actuator j sits at angle 2 pi j / n, actuator 0 on +X.
    radius : float [m]
        Radius of the polygon whose vertices are the actuators.
    platform_height : float [m]
        d: distance from this module's upper platform centre to the next lower platform centre.
    length_min, length_max : float [m]
        Actuator length limits; nothing is ever commanded outside them.
    tof_offset : float [m]
        Added to the true distance by the TOF (reading = distance + offset).
    imu_frame : str
        "world" (gravity-referenced IMU) or "parent" (roll/pitch relative to the lower platform).
    """

    actuators: int
    radius: float
    platform_height: float
    length_min: float
    length_max: float
    tof_offset: float = 0.0
    imu_frame: str = "world"

    @property
    def angles(self) -> tuple[float, ...]:
        """Actuator angles alpha_j = 2 pi j / n [rad]."""
        return tuple(2.0 * math.pi * j / self.actuators for j in range(self.actuators))

    def to_dict(self) -> dict[str, Any]:
        """The module as its TOML table (``_mm`` keys)."""
        return {
            "actuators": self.actuators,
            "radius_mm": self.radius / MM,
            "platform_height_mm": self.platform_height / MM,
            "length_min_mm": self.length_min / MM,
            "length_max_mm": self.length_max / MM,
            "tof_offset_mm": self.tof_offset / MM,
            "imu_frame": self.imu_frame,
        }


@dataclass(frozen=True)
class Robot:
    """A validated robot description (SI units).

    Attributes
    ----------
    name : str
        The robot's name.
    modules : tuple of Module
        From the base up.
    tool_offset : float [m]
        From the last upper platform centre to the tool tip, along its normal.
    params : mapping of str to mapping of str to float
        Parameter tables given (``actuator``, ``sensors``, ``twin``); see :meth:`table`.
    source : str
        Where it came from (a file path), named in errors.
    """

    name: str
    modules: tuple[Module, ...]
    tool_offset: float = 0.0
    params: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    source: str = "<robot>"

    @property
    def n_modules(self) -> int:
        return len(self.modules)

    @property
    def actuator_counts(self) -> tuple[int, ...]:
        return tuple(m.actuators for m in self.modules)

    @property
    def n_actuators(self) -> int:
        return sum(self.actuator_counts)

    def table(self, name: str) -> dict[str, float]:
        """A parameter table with defaults filled in.

        Parameters
        ----------
        name : str
            ``"actuator"``, ``"sensors"`` or ``"twin"``.
        """
        out = parameter_tables()[name]
        out.update(self.params.get(name, {}))
        return out

    def rest_height(self) -> float:
        """Height of the tip with every actuator at mid-range [m] (a typical working pose)."""
        mids = [(m.length_min + m.length_max) / 2 for m in self.modules]
        return sum(mids) + sum(m.platform_height for m in self.modules[:-1]) + self.tool_offset

    def to_dict(self) -> dict[str, Any]:
        """The description as TOML-shaped data (``_mm`` keys); ``robot_from_dict`` inverts it."""
        out: dict[str, Any] = {
            "name": self.name,
            "tool_offset_mm": self.tool_offset / MM,
            "modules": [m.to_dict() for m in self.modules],
        }
        for name, values in self.params.items():
            if values:
                out[name] = dict(values)
        return out

    def with_modules(self, modules: list[Module] | tuple[Module, ...]) -> Robot:
        """A copy with other modules (validated again).

        Parameters
        ----------
        modules : sequence of Module
            The new modules, from the base up.
        """
        data = self.to_dict()
        data["modules"] = [m.to_dict() for m in modules]
        return robot_from_dict(data, self.source)


#: Sane ranges [mm] of a module's geometric values: a description outside them is a typo or an
#: attack, never a soft robot (and 1e-300 or 1e299 would give NaN poses downstream).
SANE_MM: dict[str, tuple[float, float]] = {
    "radius_mm": (1.0, 1000.0),
    "platform_height_mm": (0.0, 1000.0),
    "length_min_mm": (1.0, 2000.0),
    "length_max_mm": (1.0, 2000.0),
    "tof_offset_mm": (-1000.0, 1000.0),
    "tool_offset_mm": (-2000.0, 2000.0),
}


def _sane(v: float, where: str, sane: tuple[float, float]) -> None:
    if not sane[0] <= v <= sane[1]:
        raise RobotError(f"{where}: {v:g} mm is outside the sane range {sane[0]:g}..{sane[1]:g} mm")


def _number(value: Any, where: str, sane: tuple[float, float] | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RobotError(f"{where}: must be a number, got {type(value).__name__} {str(value)[:40]}")
    try:
        v = float(value)
    except OverflowError:
        raise RobotError(f"{where}: must be finite, got an integer of {len(str(value))} digits") from None
    if not math.isfinite(v):
        raise RobotError(f"{where}: must be finite, got {value!r}")
    if sane is not None:
        _sane(v, where, sane)
    return v


def _module_from_dict(table: Any, source: str, index: int) -> Module:
    where = f"{source}: modules[{index}]"
    if not isinstance(table, Mapping):
        raise RobotError(f"{where}: must be a table, got {type(table).__name__}")
    unknown = sorted(set(table) - set(MODULE_REQUIRED) - set(MODULE_DEFAULTS))
    if unknown:
        raise RobotError(
            f"{where}.{unknown[0]}: unknown key (known: {', '.join(MODULE_REQUIRED + tuple(MODULE_DEFAULTS))})"
        )
    for key in MODULE_REQUIRED:
        if key not in table:
            raise RobotError(f"{where}.{key}: missing")
    n = table["actuators"]
    if isinstance(n, bool) or not isinstance(n, int):
        raise RobotError(f"{where}.actuators: must be an integer, got {type(n).__name__} {n!r}")
    if n < 3:
        raise RobotError(f"{where}.actuators: a module needs at least 3 actuators, got {n}")
    if n > 32:
        raise RobotError(f"{where}.actuators: at most 32 actuators per module, got {n}")
    radius = _number(table["radius_mm"], f"{where}.radius_mm")
    height = _number(table["platform_height_mm"], f"{where}.platform_height_mm")
    lmin = _number(table["length_min_mm"], f"{where}.length_min_mm")
    lmax = _number(table["length_max_mm"], f"{where}.length_max_mm")
    offset = _number(table.get("tof_offset_mm", 0.0), f"{where}.tof_offset_mm")
    if radius <= 0:
        raise RobotError(f"{where}.radius_mm: must be > 0, got {radius}")
    if height < 0:
        raise RobotError(f"{where}.platform_height_mm: must be >= 0, got {height}")
    if lmin <= 0:
        raise RobotError(f"{where}.length_min_mm: must be > 0, got {lmin}")
    if lmax <= lmin:
        raise RobotError(f"{where}.length_max_mm: must be greater than length_min_mm ({lmin}), got {lmax}")
    for key, v in (
        ("radius_mm", radius),
        ("platform_height_mm", height),
        ("length_min_mm", lmin),
        ("length_max_mm", lmax),
        ("tof_offset_mm", offset),
    ):
        _sane(v, f"{where}.{key}", SANE_MM[key])
    frame = table.get("imu_frame", "world")
    if frame not in IMU_FRAMES:
        raise RobotError(f"{where}.imu_frame: must be one of {IMU_FRAMES}, got {frame!r}")
    return Module(n, radius * MM, height * MM, lmin * MM, lmax * MM, offset * MM, frame)


def robot_from_dict(data: Mapping[str, Any], source: str = "<robot>") -> Robot:
    """Validate TOML-shaped data into a :class:`Robot`.

    Parameters
    ----------
    data : mapping
        As read from the TOML (``_mm`` keys).
    source : str
        Named in every error message (a file path, or ``"set_geometry"`` for an API edit).

    Raises
    ------
    RobotError
        Naming the source, the key and the reason.
    """
    if not isinstance(data, Mapping):
        raise RobotError(f"{source}: a robot description must be a table")
    unknown = sorted(set(data) - TOP_KEYS)
    if unknown:
        raise RobotError(f"{source}: {unknown[0]}: unknown key (known: {', '.join(sorted(TOP_KEYS))})")
    name = data.get("name")
    if not isinstance(name, str) or not name.strip():
        raise RobotError(f"{source}: name: must be a non-empty string, got {name!r}")
    tool = _number(data.get("tool_offset_mm", 0.0), f"{source}: tool_offset_mm", SANE_MM["tool_offset_mm"])
    modules = data.get("modules")
    if not isinstance(modules, list) or not modules:
        raise RobotError(f"{source}: modules: at least one [[modules]] table is required")
    if len(modules) > 200:
        raise RobotError(f"{source}: modules: at most 200 modules, got {len(modules)}")
    parsed = tuple(_module_from_dict(t, source, i) for i, t in enumerate(modules))
    params: dict[str, dict[str, float]] = {}
    for table_name, defaults in parameter_tables().items():
        table = data.get(table_name)
        if table is None:
            continue
        if not isinstance(table, Mapping):
            raise RobotError(f"{source}: {table_name}: must be a table")
        bad = sorted(set(table) - set(defaults))
        if bad:
            raise RobotError(f"{source}: {table_name}.{bad[0]}: unknown key (known: {', '.join(defaults)})")
        params[table_name] = {k: _number(v, f"{source}: {table_name}.{k}") for k, v in table.items()}
        try:
            _check_table(table_name, params[table_name])
        except ValueError as exc:
            raise RobotError(f"{source}: {exc}") from None
    burst = params.get("actuator", {}).get("burst_length_mm", parameter_tables()["actuator"]["burst_length_mm"])
    for i, m in enumerate(parsed):
        if m.length_max / MM >= burst:
            raise RobotError(
                f"{source}: modules[{i}].length_max_mm: must be below the actuators' burst length "
                f"(actuator.burst_length_mm = {burst}), got {m.length_max / MM}"
            )
    return Robot(name.strip(), parsed, tool * MM, params, source)


def firmware_mismatch(robot: Robot, info: Any) -> str | None:
    """Why ``robot`` is not the robot whose firmware sent ``info`` (its ``VER``: ``modules``,
    ``actuators`` per module); None when they match or ``info`` is None.

    Parameters
    ----------
    robot : Robot
        The description in use.
    info : object with ``modules``, ``actuators``, or None
        The firmware's parsed ``VER`` reply.
    """
    if info is None:
        return None
    want, have = tuple(robot.actuator_counts), tuple(info.actuators)
    if want == have:
        return None
    return (
        f"the robot description has {len(want)} modules with {','.join(map(str, want))} actuators, "
        f"the firmware reports {info.modules} with {','.join(map(str, have))}"
    )


def check_within_envelope(robot: Robot, envelope: Robot, source: str) -> None:
    """RobotError unless every module of ``robot`` keeps within ``envelope``'s length limits
    (same modules and actuator counts; ``length_min_mm`` not below, ``length_max_mm`` not above).

    Parameters
    ----------
    robot : Robot
        The description checked (e.g. an API geometry edit).
    envelope : Robot
        The hard limits (the description the server started with).
    source : str
        Named in the error.
    """
    if robot.actuator_counts != envelope.actuator_counts:
        raise RobotError(
            f"{source}: modules: the robot's hard limits (from {envelope.source}) are for "
            f"{envelope.n_modules} modules with {','.join(map(str, envelope.actuator_counts))} "
            f"actuators; the description has {robot.n_modules} with "
            f"{','.join(map(str, robot.actuator_counts))}"
        )
    for i, (m, e) in enumerate(zip(robot.modules, envelope.modules)):
        for key, v, lim, past in (
            ("length_max_mm", m.length_max, e.length_max, m.length_max > e.length_max + 1e-9),
            ("length_min_mm", m.length_min, e.length_min, m.length_min < e.length_min - 1e-9),
        ):
            if past:
                raise RobotError(
                    f"{source}: modules[{i}].{key}: {v / MM:g} mm is past this robot's hard "
                    f"limit of {lim / MM:g} mm (from {envelope.source}; change it there and "
                    "restart the server)"
                )


def load_robot(path: str | Path) -> Robot:
    """Load and validate a robot description from a TOML file.

    Parameters
    ----------
    path : str or Path
        The TOML file.

    Raises
    ------
    RobotError
        If the file is missing, is not TOML, or is not a valid description.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise RobotError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return parse_robot(text, str(path))


def parse_robot(text: str, source: str = "<robot>") -> Robot:
    """Parse TOML text into a :class:`Robot` (see :func:`load_robot`).

    Parameters
    ----------
    text : str
        The TOML.
    source : str
        Named in every error message.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RobotError(f"{source}: not valid TOML: {exc}") from None
    return robot_from_dict(data, source)


def robots_dir() -> Path:
    """The ``robots/`` folder of the repository (descriptions shipped with softtwin)."""
    return Path(__file__).resolve().parents[3] / "robots"


def default_robot_path() -> Path:
    return robots_dir() / "peter.toml"


__all__ = [
    "MM",
    "Module",
    "TWIN_DEFAULTS",
    "parameter_tables",
    "Robot",
    "RobotError",
    "default_robot_path",
    "load_robot",
    "parse_robot",
    "robot_from_dict",
    "robots_dir",
]
