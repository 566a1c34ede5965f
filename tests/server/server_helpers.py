"""Helpers of the server tests: an in-process server, a WebSocket client."""

from __future__ import annotations

import asyncio
import json
import threading
import time

from websockets.sync.client import connect

from softtwin.serve import build_parser, serve_async


class ServerThread:
    """``softtwin serve --sim --port 0`` in a thread of this process (its own event loop)."""

    def __init__(self, argv: list[str], overrides: dict | None = None) -> None:
        self.args = build_parser().parse_args(["serve", "--sim", "--port", "0", *argv])
        self.overrides = overrides or {}
        self.handle = None
        self.rc = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="test-server")

    def _run(self) -> None:
        def ready(h):
            self.handle = h
            self._ready.set()

        try:
            self.rc = asyncio.run(serve_async(self.args, ready, self.overrides))
        finally:
            self._ready.set()

    def start(self, wait_ready_link: bool = True) -> ServerThread:
        self._thread.start()
        assert self._ready.wait(10), "server did not start"
        assert self.handle is not None, "server failed to start"
        if wait_ready_link:
            deadline = time.monotonic() + 5
            while self.service.link_api_state != "ready" and time.monotonic() < deadline:
                time.sleep(0.01)
        return self

    def stop(self) -> None:
        if self.handle is not None and self._thread.is_alive():
            self.handle.stop()
        self._thread.join(10)

    @property
    def service(self):
        return self.handle.service

    @property
    def twin(self):
        return self.handle.twin

    @property
    def ws_url(self) -> str:
        return self.handle.ws_url

    @property
    def token(self) -> str:
        return self.handle.token

    def call(self, fn, *args):
        """Run ``fn(*args)`` on the server's event loop and return its result."""
        done = threading.Event()
        out = {}

        def run():
            try:
                out["r"] = fn(*args)
            except BaseException as e:  # noqa: BLE001
                out["e"] = e
            done.set()

        self.service.loop.call_soon_threadsafe(run)
        assert done.wait(5)
        if "e" in out:
            raise out["e"]
        return out.get("r")


class WsClient:
    """A WebSocket client of the API (sync): send dicts, receive until a predicate holds."""

    def __init__(
        self,
        url: str,
        token: str | None = None,
        role: str = "operator",
        origin: str | None = None,
        hello: bool = True,
        name: str = "test",
    ) -> None:
        self.ws = connect(
            url, origin=origin, open_timeout=5, close_timeout=1, max_size=2**22, compression=None
        ).__enter__()
        self.received: list[dict] = []
        self.welcome = None
        self._hb_stop = threading.Event()
        self._hb_thread = None
        if hello:
            self.send({"type": "hello", "token": token, "role": role, "client": name})
            self.welcome = self.recv_until(lambda m: m["type"] in ("welcome", "error"), 5)

    def send(self, msg) -> float:
        """Send a dict (or raw text); return time.monotonic() just before."""
        t = time.monotonic()
        self.ws.send(msg if isinstance(msg, (str, bytes)) else json.dumps(msg))
        return t

    def recv(self, timeout: float = 2.0) -> dict:
        m = json.loads(self.ws.recv(timeout=timeout))
        m["_t"] = time.monotonic()
        self.received.append(m)
        return m

    def seen(self, pred, timeout: float = 5.0) -> dict:
        """The first message received so far, or from now on, for which ``pred`` holds."""
        for m in self.received:
            if pred(m):
                return m
        return self.recv_until(pred, timeout)

    def recv_until(self, pred, timeout: float = 5.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no matching message")
            m = self.recv(left)
            if pred(m):
                return m

    def state(self, pred=lambda s: True, timeout: float = 5.0) -> dict:
        return self.recv_until(lambda m: m["type"] == "state" and pred(m), timeout)

    def heartbeats(self, period_s: float = 0.1, **fields) -> WsClient:
        """Send heartbeats from a thread until :meth:`stop_heartbeats`; ``fields`` (and
        :attr:`hb_fields`, read at each beat) go into every heartbeat."""
        self._hb_stop.clear()
        self.hb_fields = dict(fields)

        def run():
            while not self._hb_stop.wait(period_s):
                try:
                    self.send({"type": "heartbeat", "t_ms": time.time() * 1e3, **self.hb_fields})
                except Exception:
                    return

        self._hb_thread = threading.Thread(target=run, daemon=True)
        self._hb_thread.start()
        return self

    def stop_heartbeats(self) -> None:
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(1)

    def close(self) -> None:
        self.stop_heartbeats()
        try:
            self.ws.close()
        except Exception:
            pass


def reachable_tip_mm(robot, lengths_mm) -> list:
    """The tip position [mm] of given actuator lengths (a target surely reachable)."""
    import numpy as np

    from softtwin.model.kinematics import Geometry, fk_lengths

    geo = Geometry.of(robot)
    return (fk_lengths(geo, np.asarray(lengths_mm, float) * 1e-3).p_tip * 1e3).tolist()
