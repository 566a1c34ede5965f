"""``softtwin serve --sim --port 0`` as a subprocess: URL, HTTP, authentication, Origin,
a move, SIGTERM, the MCAP recording and ``softtwin replay`` on it."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest
from server_helpers import WsClient, reachable_tip_mm
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

SERVER_VERBS = {"INF", "VNT", "CLOSE", "ESTOP", "RESET"}


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    rec = tmp_path_factory.mktemp("rec")
    proc = subprocess.Popen(
        [sys.executable, "-m", "softtwin.serve", "--sim", "--port", "0", "--record", str(rec)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    m = re.match(r"softtwin serve: listening on (http://127\.0\.0\.1:(\d+)/\?token=(\S+))$", line.strip())
    assert m, (line, proc.stderr.read() if proc.poll() is not None else "")
    info = {"proc": proc, "url": m.group(1), "port": int(m.group(2)), "token": m.group(3), "rec": rec}
    info["ws"] = f"ws://127.0.0.1:{info['port']}/ws"
    yield info
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def _refused(url: str, first: str, origin=None) -> tuple[dict, int]:
    with connect(url, origin=origin, open_timeout=5) as ws:
        ws.send(first)
        err = json.loads(ws.recv(timeout=3))
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=3)
        return err, ws.close_code


def test_the_printed_url_has_the_real_port_and_a_fresh_token(served):
    assert served["port"] > 0 and len(served["token"]) >= 20


def test_the_web_client_or_its_placeholder_is_served_over_http(served):
    with urllib.request.urlopen(f"http://127.0.0.1:{served['port']}/", timeout=5) as r:
        body = r.read().decode()
        assert r.status == 200 and r.headers["Content-Type"].startswith("text/html")
    web = Path(__file__).resolve().parents[2] / "src" / "softtwin" / "web_dist" / "index.html"
    if not web.is_file():
        assert "web client not built: run make web" in body
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"http://127.0.0.1:{served['port']}/../../etc/passwd.txt", timeout=5)
    assert e.value.code == 404


@pytest.mark.parametrize(
    "first, why",
    [
        ({"type": "hello", "role": "operator"}, "no token"),
        ({"type": "hello", "token": "wrong", "role": "operator"}, "wrong token"),
        ({"type": "estop"}, "not a hello"),
        ({"type": "move", "position_mm": [0, 0, 100]}, "not a hello"),
        ("{not json", "not JSON"),
    ],
)
def test_a_client_without_the_right_hello_is_refused_with_4001(served, first, why):
    err, code = _refused(served["ws"], first if isinstance(first, str) else json.dumps(first))
    assert err["type"] == "error" and err["code"] == "unauthorized", (why, err)
    assert code == 4001, why


def test_a_foreign_origin_is_refused_before_the_socket_opens(served):
    with pytest.raises(InvalidStatus) as e:
        connect(served["ws"], origin="http://evil.example", open_timeout=5)
    assert e.value.response.status_code == 403
    with pytest.raises(InvalidStatus):
        connect(served["ws"], origin=f"https://127.0.0.1:{served['port']}", open_timeout=5)  # other scheme


def test_the_same_origin_and_scripts_without_origin_are_accepted(served):
    for origin in (f"http://127.0.0.1:{served['port']}", None):
        c = WsClient(served["ws"], served["token"], "viewer", origin=origin)
        assert c.welcome["type"] == "welcome"
        c.close()


def test_a_move_then_sigterm_stops_cleanly_and_the_session_is_recorded(served, peter):
    op = WsClient(served["ws"], served["token"], "operator")
    op.state(lambda s: s["valid"], 5)
    op.heartbeats(0.1)
    op.send({"type": "move", "position_mm": reachable_tip_mm(peter, [50, 52, 49, 51, 50, 50])})
    ev = op.recv_until(lambda m: m["type"] == "event" and m["kind"] not in ("move_started",), 20)
    assert ev["kind"] == "reached", ev
    op.close()
    proc = served["proc"]
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err[-2000:]
    assert "stopped, valves closed" in out
    assert "valves closed (shutdown)" in err

    from softtwin.recording import TOPICS, read_recording

    files = sorted(Path(served["rec"]).glob("*.mcap"))
    assert len(files) == 1
    msgs = list(read_recording(files[0]))
    topics = {t for t, _, _ in msgs}
    assert {
        "/robot",
        "/sensors/tof",
        "/sensors/imu",
        "/sensors/status",
        "/observer/input",
        "/estimate",
        "/truth",
        "/commands",
        "/events",
        "/tf",
        "/tip_pose",
        "/scene",
    } <= topics
    # the refused clients reached nothing: the robot got the move's pulses, then the shutdown's CLOSE
    sent = [m["type"] for t, _, m in msgs if t == "/commands" and m["source"] == "server"]
    assert set(sent) <= {"INF", "VNT", "CLOSE"} and sent[-1] == "CLOSE" and "INF" in sent
    client_types = [m["type"] for t, _, m in msgs if t == "/commands" and m["source"] == "client"]
    assert "estop" not in client_types and client_types.count("hello") == 3  # 2 viewers + operator
    tf = next(m for t, _, m in msgs if t == "/tf")
    assert set(tf) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    from mcap.reader import make_reader

    with open(files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    names = {s.name: s.encoding for s in summary.schemas.values()}
    assert names["foxglove.FrameTransform"] == "jsonschema" and "foxglove.SceneUpdate" in names
    assert {c.topic: c.message_encoding for c in summary.channels.values()}["/tip_pose"] == "json"
    assert set(names) == {TOPICS[t] for t in topics}

    r = subprocess.run(
        [sys.executable, "-m", "softtwin.replay", str(files[0]), "--json"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout)
    assert st["observer"] == "cc" and st["valid_rows"] > 50
    assert st["vs_recorded_mm"]["max"] < 1e-6  # the same observer gives the same estimate
    assert st["error_table_mm"]["3D"]["mae"] < 5.0
    r = subprocess.run(
        [sys.executable, "-m", "softtwin.replay", str(files[0]), "--observer", "rigid"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0 and "Global" in r.stdout and "MAE" in r.stdout, r.stderr
