"""protocol/kinematics/vectors.json: the forward-kinematics vectors the web client is checked against."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "protocol" / "kinematics" / "make_vectors.py"
V = json.loads((REPO / "protocol" / "kinematics" / "vectors.json").read_text())


def test_the_file_is_what_make_vectors_writes_today():
    r = subprocess.run([sys.executable, str(SCRIPT), "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_it_covers_every_shipped_robot_a_4_actuator_module_and_mixed_actuator_counts():
    sources = {r["source"] for r in V["robots"]}
    assert {f"robots/{p.name}" for p in (REPO / "robots").glob("*.toml")} <= sources
    counts = [{m["actuators"] for m in r["robot"]["modules"]} for r in V["robots"]]
    assert any(4 in c for c in counts)
    assert any(len(c) > 1 for c in counts)
    assert all(len(r["cases"]) >= 6 for r in V["robots"])


def test_every_case_chains_its_platforms_as_docs_design_says():
    # B_1 = 0, B_{i+1} = U_i + d_i n_i, tip = U_N + tool n_N, unit normals = the rotations' z columns
    for r in V["robots"]:
        mods, tool = r["robot"]["modules"], r["robot"]["tool_offset_mm"]
        for c in r["cases"]:
            assert len(c["lengths_mm"]) == sum(m["actuators"] for m in mods)
            assert all(m["length_min_mm"] <= l <= m["length_max_mm"] for m, l in _per_actuator(mods, c["lengths_mm"]))
            lower, ups = np.array(c["lower_mm"]), c["platforms"]
            assert np.allclose(lower[0], 0.0)
            for i, p in enumerate(ups):
                n, R = np.array(p["normal"]), np.array(p["rotation"])
                assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
                assert np.allclose(R[:, 2], n, atol=1e-12)
                if i + 1 < len(ups):
                    assert np.allclose(
                        lower[i + 1], np.array(p["position_mm"]) + mods[i]["platform_height_mm"] * n, atol=1e-8
                    )
            end = ups[-1]
            assert np.allclose(c["tip_mm"], np.array(end["position_mm"]) + tool * np.array(end["normal"]), atol=1e-8)


def test_the_nearly_straight_case_takes_the_small_angle_branch():
    for r in V["robots"]:
        case = next(c for c in r["cases"] if c["name"].startswith("nearly straight"))
        z = case["platforms"][0]["normal"][2]
        assert 0 < 1 - z < 0.5e-8  # a bend below 1e-4 rad: 1 - cos < 5e-9


def _per_actuator(mods, lengths):
    k = 0
    for m in mods:
        for _ in range(m["actuators"]):
            yield m, lengths[k]
            k += 1
