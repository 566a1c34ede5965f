"""MCAP recordings, replay, and TLS."""

from __future__ import annotations

import json
import math
import ssl
import time

import numpy as np
import pytest

from softtwin.recording import Recorder, read_recording
from softtwin.viz.foxglove import quaternion as quaternion_from_matrix
from softtwin.viz.foxglove import scene_update


def test_a_recording_round_trips_through_the_mcap_reader_with_its_schemas(tmp_path):
    path = tmp_path / "r.mcap"
    rec = Recorder(path, metadata={"robot": "PETER"})
    rec.write("/events", {"kind": "note", "message": "hello", "data": {"x": math.nan}})
    rec.write(
        "/tip_pose",
        {
            "timestamp": {"sec": 1, "nsec": 2},
            "frame_id": "world",
            "pose": {
                "position": {"x": 0.0, "y": 0.0, "z": 0.1},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            },
        },
    )
    rec.write("/estimate", {"t_s": 0.5, "valid": True, "tip_m": np.array([0.0, 0.0, 0.1])})
    with pytest.raises(ValueError):
        rec.write("/nope", {})
    rec.close()
    msgs = list(read_recording(path))
    assert [t for t, _, _ in msgs] == ["/events", "/tip_pose", "/estimate"]
    assert msgs[0][2]["data"] == {"x": None}  # NaN is not JSON: null
    assert msgs[2][2]["tip_m"] == [0.0, 0.0, 0.1]
    assert msgs[0][1] <= msgs[1][1] <= msgs[2][1] and msgs[0][1] > 1e18  # ns, wall-anchored
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = list(reader.iter_metadata())
    schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    assert (
        schemas["foxglove.PoseInFrame"]["properties"]["pose"]["properties"]["orientation"]["title"]
        == "foxglove.Quaternion"
    )
    assert meta[0].name == "softtwin" and meta[0].metadata["robot"] == "PETER"


def test_an_unfinished_recording_is_read_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "r.mcap"
    rec = Recorder(path, flush_period_s=0.05)
    for i in range(20):
        rec.write("/events", {"kind": "n", "message": str(i)})
    partial = tmp_path / "partial.mcap"
    deadline = time.monotonic() + 10
    while True:  # flushed, not finished (the writer process takes a moment to start)
        time.sleep(0.05)
        partial.write_bytes(path.read_bytes() if path.exists() else b"")
        msgs = list(read_recording(partial))
        if len(msgs) == 20 or time.monotonic() > deadline:
            break
    rec.close()
    assert [m["message"] for _, _, m in msgs] == [str(i) for i in range(20)]


def test_a_recording_survives_the_server_being_killed(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    path = tmp_path / "k.mcap"
    code = (
        "import sys, time; from softtwin.recording import Recorder\n"
        f"rec = Recorder({str(path)!r}, flush_period_s=60)\n"
        "for i in range(50): rec.write('/events', {'kind': 'n', 'message': str(i)})\n"
        "time.sleep(0.3); print('written', flush=True); time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "written"
    os.kill(proc.pid, signal.SIGKILL)  # no close(): the writer process sees end-of-file
    proc.wait(5)
    deadline = time.monotonic() + 10
    from mcap.reader import make_reader

    while time.monotonic() < deadline:
        try:
            with open(path, "rb") as f:
                summary = make_reader(f).get_summary()
            if summary is not None:
                break
        except Exception:
            pass
        time.sleep(0.05)
    assert summary is not None and summary.statistics.message_count == 50  # finished, indexed


def test_a_full_recorder_drops_and_counts_instead_of_blocking(tmp_path):
    rec = Recorder(tmp_path / "d.mcap", queue_size=10, batch_period_s=10)
    accepted = [rec.write("/events", {"kind": "n", "message": str(i)}) for i in range(15)]
    assert accepted == [True] * 10 + [False] * 5 and rec.dropped == 5
    rec.close()
    assert [m["message"] for _, _, m in read_recording(tmp_path / "d.mcap")] == [str(i) for i in range(10)]


def test_quaternions_of_rotation_matrices():
    from softtwin.model.kinematics import rot_x, rot_z

    assert quaternion_from_matrix(np.eye(3)) == pytest.approx({"x": 0, "y": 0, "z": 0, "w": 1})
    q = quaternion_from_matrix(rot_z(math.pi / 2))
    assert [q["x"], q["y"], q["z"], q["w"]] == pytest.approx([0, 0, math.sqrt(0.5), math.sqrt(0.5)])
    q = quaternion_from_matrix(rot_x(math.pi))
    assert abs(q["x"]) == pytest.approx(1.0)


def test_the_scene_draws_every_platform_and_actuator(peter):
    from softtwin.model.kinematics import Geometry, fk_lengths

    geo = Geometry.of(peter)
    pose = fk_lengths(geo, np.full(6, 0.05))
    scene = scene_update(geo, pose, 10**18, target_m=[0, 0, 0.1])
    e = scene["entities"][0]
    assert len(e["cylinders"]) == 4 and len(e["lines"][0]["points"]) == 12 and len(e["spheres"]) == 1


def test_replay_of_a_recording_without_observer_input_uses_the_sensor_frames(tmp_path, peter, capsys):
    from softtwin.model.kinematics import Geometry, fk_lengths, sensor_readings
    from softtwin.replay import main

    geo = Geometry.of(peter)
    path = tmp_path / "s.mcap"
    rec = Recorder(path)
    rec.write("/robot", {"revision": 0, "robot": peter.to_dict()})
    for k in range(60):
        t = k * 0.02
        L = np.full(6, 0.048) + 0.004 * np.sin(t + np.arange(6))
        pose = fk_lengths(geo, L)
        tof, roll, pitch = sensor_readings(geo, pose)
        for m in range(2):
            rec.write(
                "/sensors/imu",
                {
                    "module": m + 1,
                    "roll_rad": float(roll[m]),
                    "pitch_rad": float(pitch[m]),
                    "calib": 3,
                    "status": 0,
                    "t_s": t,
                },
            )
            if k % 7 == 0:
                rec.write("/sensors/tof", {"module": m + 1, "distance_m": float(tof[m]), "status": 0, "t_s": t})
        rec.write("/truth", {"t_s": t, "tip_m": pose.p_tip.tolist()})
    rec.close()
    assert main([str(path), "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["input"] == "sensors" and st["valid_rows"] > 100
    assert st["error_table_mm"]["3D"]["max"] < 3.0
    assert main([str(tmp_path / "missing.mcap")]) == 2


def test_a_self_signed_certificate_serves_https_and_wss(make_server, clients, tmp_path, monkeypatch):
    from softtwin.server.tls import fingerprint, local_addresses, self_signed

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    cert, key = self_signed()
    assert self_signed() == (cert, key)  # cached
    assert len(fingerprint(cert.read_bytes())) == 95 and "127.0.0.1" in local_addresses()
    srv = make_server("--tls-self-signed")
    assert srv.handle.url.startswith("https://") and srv.ws_url.startswith("wss://")
    ctx = ssl.create_default_context(cafile=str(cert))
    from websockets.sync.client import connect

    with connect(srv.ws_url, ssl=ctx, open_timeout=5, server_hostname="localhost") as ws:
        ws.send(json.dumps({"type": "hello", "token": srv.token, "role": "viewer"}))
        assert json.loads(ws.recv(timeout=5))["type"] == "welcome"


def test_the_live_foxglove_view_gets_every_estimate(make_server):
    pytest.importorskip("foxglove")
    srv = make_server("--foxglove", "0")
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline and not srv.service.valid:
        time.sleep(0.02)
    time.sleep(0.3)
    assert srv.service.valid and srv.handle.live.published > 3
