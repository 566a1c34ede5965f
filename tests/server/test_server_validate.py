"""The hand-written validator agrees with protocol/ws/schema.json."""

from __future__ import annotations

import copy
import json

import pytest

from softtwin.server.validate import CLIENT_TYPES, MessageError, parse_json, validate_client_message


def verdict(msg) -> tuple[bool, str]:
    try:
        validate_client_message(msg)
        return True, ""
    except MessageError as e:
        return False, e.code


def test_validator_agrees_with_the_schema_on_every_example(examples, schema_validator):
    assert len(examples) >= 30
    for ex in examples:
        msg = ex["message"]
        assert schema_validator.is_valid(msg) == ex["valid"], ex["name"]
        if ex["direction"] == "client" or not ex["valid"]:
            ok, code = verdict(msg)
            assert ok == ex["valid"], f"{ex['name']}: validator says {ok} ({code})"
        else:  # a server message sent by a client is refused as an unknown type
            assert verdict(msg) == (False, "unknown_type"), ex["name"]


_WRONG = [
    "x",
    "",
    1,
    0,
    -1,
    1.5,
    3.0,
    1e308,
    True,
    False,
    None,
    [],
    [1, 2, 3],
    {},
    {"a": 1},
    "a" * 300,
    ["1", "2", "3"],
    [1, 2],
    [1, 2, 3, 4],
    [0, 0, True],
]


def _mutations(msg: dict):
    """Systematic mutations of a valid client message: every field removed or replaced by
    values of every JSON kind, an unknown field added; nested objects likewise (one level)."""
    yield {k: v for k, v in msg.items() if k != "type"}
    for key in list(msg):
        if key != "type":
            m = copy.deepcopy(msg)
            del m[key]
            yield m
        for w in _WRONG:
            m = copy.deepcopy(msg)
            m[key] = w
            yield m
    m = copy.deepcopy(msg)
    m["extra"] = 1
    yield m
    robot = msg.get("robot")
    if isinstance(robot, dict):
        for key in list(robot):
            for w in _WRONG[:12]:
                m = copy.deepcopy(msg)
                m["robot"][key] = w
                yield m
        for key in list(robot["modules"][0]) + ["colour"]:
            for w in _WRONG[:12]:
                m = copy.deepcopy(msg)
                m["robot"]["modules"][0][key] = w
                yield m
            m = copy.deepcopy(msg)
            m["robot"]["modules"][0].pop(key, None)
            yield m


def test_validator_agrees_with_the_schema_on_mutations_of_every_client_example(examples, schema_validator):
    n = 0
    for ex in examples:
        if ex["direction"] != "client" or not ex["valid"]:
            continue
        for m in _mutations(ex["message"]):
            n += 1
            schema_ok = schema_validator.is_valid(m)
            ok, code = verdict(m)
            # never accept what the schema refuses; refuse more only where robot_from_dict is
            # stricter than the schema (integral floats as actuator counts)
            if not schema_ok:
                assert not ok, f"accepted a schema-invalid message: {json.dumps(m)[:200]}"
            elif not ok:
                assert code == "invalid_geometry", f"refused a schema-valid message: {json.dumps(m)[:200]} ({code})"
    assert n > 500


def test_every_client_type_is_known_to_the_schema(schema):
    defs = schema["$defs"]
    for t in CLIENT_TYPES:
        assert defs[t]["properties"]["type"]["const"] == t


@pytest.mark.parametrize(
    "msg, code, field",
    [
        ({"type": "set_target", "position_mm": [1, "2", 3]}, "invalid_target", "position_mm[1]"),
        ({"type": "set_target", "position_mm": [1, 2]}, "invalid_target", "position_mm"),
        ({"type": "set_target", "platform": 0, "position_mm": [1, 2, 3]}, "invalid_target", "platform"),
        ({"type": "move", "tolerance_mm": -1}, "bad_message", "tolerance_mm"),
        ({"type": "stop", "now": True}, "bad_message", "now"),
        ({"type": "lease", "action": "steal"}, "bad_message", "action"),
        ({"type": "fly"}, "unknown_type", "type"),
        ({"position_mm": [0, 0, 0]}, "bad_message", "type"),
        ({"type": "hello", "role": "operator"}, "bad_message", "token"),
        (
            {
                "type": "set_geometry",
                "robot": {
                    "name": "x",
                    "modules": [
                        {
                            "actuators": 2,
                            "radius_mm": 30,
                            "platform_height_mm": 5,
                            "length_min_mm": 46,
                            "length_max_mm": 60,
                        }
                    ],
                },
            },
            "invalid_geometry",
            "robot.modules[0].actuators",
        ),
    ],
)
def test_refusals_name_the_field(msg, code, field):
    with pytest.raises(MessageError) as e:
        validate_client_message(msg)
    assert e.value.code == code
    assert e.value.message.startswith(field + ":"), e.value.message


def test_nan_and_infinity_are_not_json():
    for text in (
        '{"type":"set_target","position_mm":[NaN,0,0]}',
        '{"type":"heartbeat","t_ms":Infinity}',
        "{not json",
        "",
    ):
        with pytest.raises(MessageError) as e:
            parse_json(text)
        assert e.value.code == "bad_json"
