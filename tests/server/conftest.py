"""Fixtures of the server tests: a real server on port 0 with the twin behind a pty, real
WebSocket clients (the ``websockets`` package, sync API)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from server_helpers import ServerThread, WsClient

REPO = Path(__file__).resolve().parents[2]
WS_DIR = REPO / "protocol" / "ws"


@pytest.fixture(scope="session")
def schema():
    return json.loads((WS_DIR / "schema.json").read_text())


@pytest.fixture(scope="session")
def examples():
    return json.loads((WS_DIR / "examples.json").read_text())["examples"]


@pytest.fixture(scope="session")
def schema_validator(schema):
    import jsonschema

    return jsonschema.Draft202012Validator(schema)


@pytest.fixture
def make_server(tmp_path):
    """Start in-process servers; every one is stopped at the end of the test."""
    servers = []

    def make(*argv, record: bool = False, **overrides):
        rec = ["--record", str(tmp_path / "rec")] if record else ["--no-record"]
        s = ServerThread([*rec, *argv], overrides).start()
        servers.append(s)
        return s

    yield make
    for s in servers:
        s.stop()


@pytest.fixture
def server(make_server):
    return make_server()


@pytest.fixture
def clients():
    """Make clients; every one is closed at the end of the test."""
    made = []

    def make(srv, role="operator", **kw):
        c = WsClient(srv.ws_url, kw.pop("token", srv.token), role, **kw)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()
