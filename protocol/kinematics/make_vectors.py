#!/usr/bin/env python3
"""Write ``vectors.json``: forward-kinematics test vectors computed by ``softtwin.model.kinematics``.

The server's constant-curvature kinematics (``fk_lengths``) is the reference; the web client's
copy (``web/src/kinematics.ts``, which draws the ghost, the draft preview and the workspace)
must reproduce these numbers (``web/tests/unit/kinematicsVectors.test.ts``), as the serial
protocol's implementations reproduce ``protocol/serial/vectors.json``.

Robots: every description in ``robots/*.toml`` and one built here with modules of 3, 4 and 6
actuators (different radii, heights, limits and a tool offset), so that modules with different
actuator counts are chained. For each, actuator lengths chosen without any library maths (rest,
both limits, bends towards single actuators, a nearly straight pose that takes the small-angle
branch of sin(x)/x, and two spread ones), rounded to 0.001 mm; the outputs are rounded to 1e-9 mm
(directions to 1e-12).

Run ``.venv/bin/python protocol/kinematics/make_vectors.py`` after a change of the kinematics or
of ``robots/`` and commit both files; ``tests/test_kinematics_vectors.py`` fails when the file
is out of date (``--check``: the same inputs, and outputs within CHECK_TOLERANCE_MM, so that the
last digit of a libm on another machine does not count).
"""

from __future__ import annotations

import json
import math
import sys
import tomllib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
try:
    from softtwin.model import kinematics as kin
    from softtwin.model.robot import MM, robot_from_dict
except ImportError:  # a checkout without the package installed
    sys.path.insert(0, str(REPO / "src"))
    from softtwin.model import kinematics as kin
    from softtwin.model.robot import MM, robot_from_dict

VERSION = 1
#: what a client must reproduce [mm] (double precision gives about 1e-12 mm)
TOLERANCE_MM = 1e-6
#: how far a regenerated file may differ from the committed one and still be up to date [mm]
CHECK_TOLERANCE_MM = 1e-8
MODULE_KEYS = (
    "actuators",
    "radius_mm",
    "platform_height_mm",
    "length_min_mm",
    "length_max_mm",
    "tof_offset_mm",
    "imu_frame",
)

SCHEMA = (
    "Forward-kinematics test vectors of the constant-curvature model (docs/design.md), computed by "
    "softtwin.model.kinematics.fk_lengths. Frame: the robot's world frame, Z up, +X towards actuator 0 of "
    "module 1; lengths and positions in mm, directions as unit vectors, rotations row-major "
    "(R[r][c], columns = the platform frame's axes in the world). Top level: 'schema' (this text), "
    "'version', 'tolerance_mm' (how close an implementation must come), 'robots': a list of "
    "{name, source, robot, cases}. 'robot' is the description as the WebSocket API's robot message "
    "carries it (name, tool_offset_mm, modules with _mm keys). Each case: {name, lengths_mm (every "
    "actuator, all modules in order), lower_mm (the lower platform centre B_i of each module; B_1 "
    "is the origin), platforms (each module's upper platform U_i: position_mm, normal = its z "
    "axis, rotation), tip_mm (U_N moved tool_offset_mm along its normal)}."
)

#: modules of 3, 4 and 6 actuators in one robot
MIXED = {
    "name": "mixed-3-4-6",
    "tool_offset_mm": 12.5,
    "modules": [
        {"actuators": 3, "radius_mm": 30.0, "platform_height_mm": 5.0, "length_min_mm": 46.0, "length_max_mm": 60.0},
        {"actuators": 4, "radius_mm": 35.0, "platform_height_mm": 6.0, "length_min_mm": 46.0, "length_max_mm": 62.0},
        {"actuators": 6, "radius_mm": 25.0, "platform_height_mm": 4.0, "length_min_mm": 40.0, "length_max_mm": 58.0},
    ],
}


def description(data: dict) -> dict:
    """The keys of a robot description that the robot message carries (parameter tables left out)."""
    out = {"name": data["name"], "tool_offset_mm": float(data.get("tool_offset_mm", 0.0)), "modules": []}
    for m in data["modules"]:
        out["modules"].append({k: m[k] for k in MODULE_KEYS if k in m})
    return out


def robots() -> list[tuple[str, dict]]:
    out = []
    for path in sorted((REPO / "robots").glob("*.toml")):
        out.append((f"robots/{path.name}", description(tomllib.loads(path.read_text(encoding="utf-8")))))
    out.append(("protocol/kinematics/make_vectors.py (MIXED)", description(MIXED)))
    return out


def _frac(x: float) -> float:
    return x - math.floor(x)


def length_cases(desc: dict) -> list[tuple[str, list[float]]]:
    """Named length vectors [mm] within the limits; plain arithmetic only, rounded to 0.001 mm."""
    mods = desc["modules"]

    def each(f) -> list[float]:
        return [
            round(f(i, j, m["length_min_mm"], m["length_max_mm"]), 3)
            for i, m in enumerate(mods)
            for j in range(m["actuators"])
        ]

    mid = lambda lo, hi: 0.5 * (lo + hi)  # noqa: E731
    return [
        ("rest (every actuator at mid-range)", each(lambda i, j, lo, hi: mid(lo, hi))),
        ("every actuator at length_min_mm", each(lambda i, j, lo, hi: lo)),
        ("every actuator at length_max_mm", each(lambda i, j, lo, hi: hi)),
        (
            "actuator 0 of every module at length_max_mm, the others at length_min_mm",
            each(lambda i, j, lo, hi: hi if j == 0 else lo),
        ),
        (
            "module i: actuator (i mod n) long, the opposite side short",
            each(lambda i, j, lo, hi: hi if j == i % mods[i]["actuators"] else lo + 0.25 * (hi - lo)),
        ),
        (
            "nearly straight: rest, actuator 0 of module 1 0.001 mm longer (bend below 1e-4 rad)",
            each(lambda i, j, lo, hi: mid(lo, hi) + (0.001 if i == j == 0 else 0.0)),
        ),
        ("spread A", each(lambda i, j, lo, hi: lo + (hi - lo) * _frac(0.6180339887 * (i + 1) + 0.4142135623 * j))),
        ("spread B", each(lambda i, j, lo, hi: lo + (hi - lo) * _frac(0.7548776662 * (3 * i + j + 1)))),
    ]


def _mm(v) -> list[float]:
    return [round(float(x) / MM, 9) + 0.0 for x in v]


def _dir(v) -> list[float]:
    return [round(float(x), 12) + 0.0 for x in v]


def robot_vectors(source: str, desc: dict) -> dict:
    robot = robot_from_dict(desc, source)
    geo = kin.Geometry.of(robot)
    cases = length_cases(desc)
    lengths = np.array([l for _, l in cases]) * MM
    pose = kin.fk_lengths(geo, lengths)
    out = []
    for c, (name, l_mm) in enumerate(cases):
        out.append(
            {
                "name": name,
                "lengths_mm": l_mm,
                "lower_mm": [_mm(pose.p_lower[c, i]) for i in range(geo.n_modules)],
                "platforms": [
                    {
                        "position_mm": _mm(pose.p_upper[c, i]),
                        "normal": _dir(pose.R_upper[c, i][:, 2]),
                        "rotation": [_dir(row) for row in pose.R_upper[c, i]],
                    }
                    for i in range(geo.n_modules)
                ],
                "tip_mm": _mm(pose.p_tip[c]),
            }
        )
    return {"name": desc["name"], "source": source, "robot": desc, "cases": out}


def build() -> dict:
    return {
        "schema": SCHEMA,
        "version": VERSION,
        "tolerance_mm": TOLERANCE_MM,
        "robots": [robot_vectors(src, d) for src, d in robots()],
    }


def dumps(data: dict) -> str:
    """Readable JSON: one line per case."""
    head = {k: v for k, v in data.items() if k != "robots"}
    lines = ["{"] + [f" {json.dumps(k)}: {json.dumps(v)}," for k, v in head.items()] + [' "robots": [']
    for r, rob in enumerate(data["robots"]):
        lines.append("  {")
        lines += [f"   {json.dumps(k)}: {json.dumps(rob[k])}," for k in ("name", "source", "robot")]
        lines.append('   "cases": [')
        lines += [f"    {json.dumps(c)}{',' if k + 1 < len(rob['cases']) else ''}" for k, c in enumerate(rob["cases"])]
        lines.append("   ]")
        lines.append("  }" + ("," if r + 1 < len(data["robots"]) else ""))
    lines += [" ]", "}"]
    return "\n".join(lines) + "\n"


def difference(a, b, tol: float, at: str = "") -> str | None:
    """Where two vector files differ beyond tol (None: they agree)."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return f"{at}: keys {sorted(a)} != {sorted(b)}"
        return next((d for k in a if (d := difference(a[k], b[k], tol, f"{at}.{k}"))), None)
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{at}: {len(a)} items != {len(b)}"
        return next((d for k, (x, y) in enumerate(zip(a, b)) if (d := difference(x, y, tol, f"{at}[{k}]"))), None)
    if isinstance(a, float) and isinstance(b, float) and not at.endswith("tolerance_mm"):
        return None if abs(a - b) <= tol else f"{at}: {a!r} != {b!r}"
    return None if a == b and type(a) is type(b) else f"{at}: {a!r} != {b!r}"


def main(argv: list[str]) -> int:
    out = HERE / "vectors.json"
    data = build()
    if "--check" in argv:
        try:
            old = json.loads(out.read_text())
        except (OSError, ValueError) as exc:
            print(f"{out}: cannot read: {exc}", file=sys.stderr)
            return 1
        diff = difference(old, json.loads(dumps(data)), CHECK_TOLERANCE_MM)
        if diff:
            print(f"{out} is out of date ({diff}): run {Path(__file__).name}", file=sys.stderr)
            return 1
        return 0
    out.write_text(dumps(data))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
