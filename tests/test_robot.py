import math
from pathlib import Path

import pytest

from softtwin.model.robot import MM, RobotError, load_robot, parse_robot, robot_from_dict

ROBOTS = Path(__file__).resolve().parents[1] / "robots"

GOOD = """
name = "x"
[[modules]]
actuators = 3
radius_mm = 30.0
platform_height_mm = 5.0
length_min_mm = 46.0
length_max_mm = 60.0
"""


def test_every_shipped_robot_loads():
    names = {p.stem: load_robot(p) for p in ROBOTS.glob("*.toml")}
    assert names["peter"].actuator_counts == (3, 3)
    assert names["peter-5"].n_modules == 5
    assert names["square-4"].actuator_counts == (4, 4)
    assert names["peter-9"].n_modules == 9


def test_lengths_are_converted_to_metres_once():
    r = parse_robot(GOOD, "good.toml")
    m = r.modules[0]
    assert m.radius == pytest.approx(30 * MM) and m.length_max == pytest.approx(0.060)
    assert m.imu_frame == "world" and m.tof_offset == 0.0


def test_to_dict_round_trips():
    r = load_robot(ROBOTS / "square-4.toml")
    again = robot_from_dict(r.to_dict(), "again")
    assert again.modules == r.modules and again.tool_offset == pytest.approx(r.tool_offset)


@pytest.mark.parametrize(
    "edit, match",
    [
        (("actuators = 3", "actuators = 2"), r"bad.toml: modules\[0\].actuators: a module needs at least 3"),
        (("actuators = 3", 'actuators = "3"'), r"modules\[0\].actuators: must be an integer"),
        (("actuators = 3", "actuators = 3.0"), r"modules\[0\].actuators: must be an integer"),
        (
            ("length_max_mm = 60.0", "length_max_mm = 40.0"),
            r"length_max_mm: must be greater than length_min_mm \(46.0\)",
        ),
        (("length_max_mm = 60.0", "length_max_mm = 46.0"), r"length_max_mm: must be greater"),
        (("radius_mm = 30.0", 'radius_mm = "big"'), r"radius_mm: must be a number, got str"),
        (("radius_mm = 30.0", "radius_mm = -1.0"), r"radius_mm: must be > 0"),
        (("radius_mm = 30.0", "radius_mm = nan"), r"radius_mm: must be finite"),
        (("radius_mm = 30.0", "radius_mm = 30.0\ncolour = 1"), r"modules\[0\].colour: unknown key"),
        (("radius_mm = 30.0\n", ""), r"modules\[0\].radius_mm: missing"),
        (('name = "x"', 'name = "x"\nspeed = 1'), r"bad.toml: speed: unknown key"),
        (('name = "x"', 'name = ""'), r"name: must be a non-empty string"),
        (("length_min_mm = 46.0", 'length_min_mm = 46.0\nimu_frame = "body"'), r"imu_frame: must be one of"),
        (("[[modules]]", "[actuator]\nstroke = 3\n[[modules]]"), r"actuator.stroke: unknown key"),
        (("[[modules]]", "[sensors]\ntof_sigma_rel = true\n[[modules]]"), r"sensors.tof_sigma_rel: must be a number"),
        (("[[modules]]", "[actuator]\ntau_in_s = -1.0\n[[modules]]"), r"bad.toml: actuator.tau_in_s: must be > 0"),
        (
            ("length_max_mm = 60.0", "length_max_mm = 95.0"),
            r"modules\[0\].length_max_mm: must be below the actuators' burst length \(actuator.burst_length_mm = "
            r"90.0\)",
        ),
        (("[[modules]]", "[[modules]"), r"bad.toml: not valid TOML"),
        (
            ("radius_mm = 30.0", "radius_mm = 1e-300"),
            r"modules\[0\].radius_mm: 1e-300 mm is outside the sane range 1..1000 mm",
        ),
        (
            ("platform_height_mm = 5.0", "platform_height_mm = 1e299"),
            r"platform_height_mm: 1e\+299 mm is outside the sane range",
        ),
    ],
)
def test_bad_descriptions_are_refused_with_file_key_and_reason(edit, match):
    with pytest.raises(RobotError, match=match):
        parse_robot(GOOD.replace(*edit), "bad.toml")


def test_a_robot_needs_modules():
    with pytest.raises(RobotError, match="modules: at least one"):
        parse_robot('name = "x"\n', "empty.toml")


def test_missing_file_is_named(tmp_path):
    with pytest.raises(RobotError, match="nothere.toml: cannot read"):
        load_robot(tmp_path / "nothere.toml")


def test_parameter_tables_fill_in_defaults():
    r = load_robot(ROBOTS / "peter.toml")
    act = r.table("actuator")
    assert 32.0 <= act["stroke_mm"] <= 41.0 and "dead_time_s" in act
    assert 0.024 <= r.table("sensors")["tof_sigma_rel"] <= 0.031  # measured: 2.4-3.1 % per file


def test_an_integer_too_large_for_a_float_is_refused_by_name():
    data = parse_robot(GOOD, "good.toml").to_dict()
    data["modules"][0]["length_max_mm"] = 10**400
    with pytest.raises(RobotError, match=r"modules\[0\].length_max_mm: must be finite, got an integer of 401 digits"):
        robot_from_dict(data, "api")


def test_the_sane_ranges_are_the_schema_s():
    """robot.py and protocol/ws/schema.json state the same bounds (the web client checks drafts
    with the schema, the server with robot.py)."""
    import json

    from softtwin.model.robot import SANE_MM

    schema = json.loads((Path(__file__).resolve().parents[1] / "protocol" / "ws" / "schema.json").read_text())
    props = {**schema["$defs"]["module"]["properties"], **schema["$defs"]["robot_description"]["properties"]}
    for key, (lo, hi) in SANE_MM.items():
        assert (props[key]["minimum"], props[key]["maximum"]) == (lo, hi), key
