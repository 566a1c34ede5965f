"""Clients of the server: sessions, the operator lease, rate limits, bounded send queues.

Every connected, authenticated client is a :class:`Client` with

- a session id (shown to the others as the lease holder),
- a :class:`TokenBucket` (``max_messages_per_s`` with a burst of the same size) and a flood
  score: refused messages beyond ``2 x max_messages_per_s`` within about a second close the
  connection (code 1008),
- a bounded outgoing queue served by its own sender task (:meth:`Client.run_sender`): ``state``
  messages replace a state still waiting (a slow client gets fewer, fresher states, never a
  backlog), other messages queue up to ``send_queue_max``; a client whose queue overflows or
  whose socket has not taken a message for ``send_timeout_s`` is dropped, so that one client
  that never reads cannot hold memory or delay the others.

The lease (:class:`Lease`) is a holder session id and its last sign of life; every message from
the holder counts as one. All times are ``time.monotonic()`` seconds.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

try:
    from websockets.protocol import State as _State

    _OPEN: object = _State.OPEN
except ImportError:  # pragma: no cover
    _OPEN = object()

__all__ = ["TokenBucket", "FloodMeter", "Client", "Lease", "new_session_id", "text_frame"]


def text_frame(payload: bytes) -> bytes:
    """One unfragmented, unmasked WebSocket text frame (RFC 6455 5.2: what a server sends).

    Parameters
    ----------
    payload : bytes
        the text, UTF-8.
    """
    n = len(payload)
    if n < 126:
        head = bytes((0x81, n))
    elif n < 65536:
        head = bytes((0x81, 126)) + n.to_bytes(2, "big")
    else:
        head = bytes((0x81, 127)) + n.to_bytes(8, "big")
    return head + payload


log = logging.getLogger("softtwin.server")


def new_session_id() -> str:
    """A short random session id (8 hex digits)."""
    return secrets.token_hex(4)


class TokenBucket:
    """Token bucket: ``rate_per_s`` tokens a second, at most ``burst`` saved.

    Parameters
    ----------
    rate_per_s : float [1/s]
        tokens added a second.
    burst : float, optional
        tokens saved at most (default ``rate_per_s``).
    """

    def __init__(self, rate_per_s: float, burst: float | None = None) -> None:
        self.rate = float(rate_per_s)
        self.burst = float(burst if burst is not None else rate_per_s)
        self.tokens = self.burst
        self.t = time.monotonic()

    def take(self, now: float) -> bool:
        """Take one token; False when none is left.

        Parameters
        ----------
        now : float [s]
            ``time.monotonic()``.
        """
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class FloodMeter:
    """Refused messages with exponential decay: a flood score.

    Parameters
    ----------
    tau_s : float [s]
        decay time constant.
    """

    def __init__(self, tau_s: float = 1.0) -> None:
        self.tau = tau_s
        self.score = 0.0
        self.t = time.monotonic()

    def add(self, now: float) -> float:
        """Count one refusal; return the score.

        Parameters
        ----------
        now : float [s]
            ``time.monotonic()``.
        """
        import math

        self.score = self.score * math.exp(-(now - self.t) / self.tau) + 1.0
        self.t = now
        return self.score


@dataclass
class _Item:
    text: str
    is_state: bool
    probe_t: float | None  # monotonic time of the sensor frame that triggered a state
    queued_t: float


class Client:
    """One authenticated WebSocket client.

    Parameters
    ----------
    ws : websockets connection
        Anything with ``async send(str)``, ``async close(code, reason)`` and ``transport``.
    session : str
    name : str
        Shown to the other clients (``hello.client``).
    rate_per_s : float
    send_queue_max : int
    send_timeout_s : float [s]
    on_sent : callable (probe_t, sent_t) -> None, optional
        Called after each state message with a probe time went out (latency measurement).
    """

    def __init__(
        self,
        ws: Any,
        session: str,
        name: str,
        *,
        rate_per_s: float = 100.0,
        send_queue_max: int = 64,
        send_timeout_s: float = 2.0,
        on_sent: Callable[[float, float], None] | None = None,
    ) -> None:
        self.ws = ws
        self.session = session
        self.name = name
        self.connected_t = time.monotonic()
        self.last_rx = self.connected_t
        self.bucket = TokenBucket(rate_per_s)
        self.flood = FloodMeter(1.0)
        self.last_rate_error = -1e9
        self.send_queue_max = int(send_queue_max)
        self.send_timeout_s = float(send_timeout_s)
        self._q: collections.deque[_Item] = collections.deque()
        self._wake = asyncio.Event()
        self._closed = False
        self.dropped_reason: str | None = None
        self.sending_since: float | None = None
        self.sent = 0
        self.states_replaced = 0
        self.on_sent = on_sent
        self.task: asyncio.Task | None = None
        # refusals recorded (RobotService._refused): 2 a second after a burst of 20; the rest
        # are counted in the next one recorded
        self.refusals_recorded = TokenBucket(2.0, 20)
        self.refusals_unrecorded = 0

    def __repr__(self) -> str:
        return f"Client({self.session}, {self.name!r})"

    @property
    def closed(self) -> bool:
        return self._closed

    # --- sending ---------------------------------------------------------------------------
    def enqueue(
        self, text: str, *, is_state: bool = False, probe_t: float | None = None, frame: bytes | None = None
    ) -> bool:
        """Send one message now if the socket takes it, else queue it.

        A state replaces the newest queued item if that is a state too (latest wins).

        Parameters
        ----------
        text : str
            the message, JSON text.
        is_state : bool
            it is a ``state`` message.
        probe_t : float [s], optional
            arrival of the frame that triggered the state (latency measurement).
        frame : bytes, optional
            ``text`` as a WebSocket frame (:func:`text_frame`), built once for every client of
            a broadcast.

        Returns
        -------
        bool
            False when the client was dropped (queue overflow).
        """
        if self._closed:
            return False
        q = self._q
        if not q and self.sending_since is None and self._write_now(text, frame):
            self.sent += 1
            if probe_t is not None and self.on_sent is not None:
                self.on_sent(probe_t, time.monotonic())
            return True
        now = time.monotonic()
        if is_state and q and q[-1].is_state:
            q[-1] = _Item(text, True, probe_t, q[-1].queued_t)
            self.states_replaced += 1
            return True
        if len(q) >= self.send_queue_max:
            self.drop(f"send queue full ({self.send_queue_max} messages): the client does not read")
            return False
        q.append(_Item(text, is_state, probe_t, now))
        self._wake.set()
        return True

    def _write_now(self, text: str, frame: bytes | None) -> bool:
        """Write a text frame straight to the transport when nothing waits and the socket is
        not backed up (what ``await ws.send(text)`` does, without its await); False otherwise.

        Uses the ``websockets`` asyncio connection's ``protocol``/``transport``/``paused``:
        a prebuilt ``frame`` is written as it is (servers do not mask, and no extension is
        negotiated: ``compression=None``), else the protocol frames ``text``. Any other
        connection object takes the queue.
        """
        ws = self.ws
        proto = getattr(ws, "protocol", None)
        if (
            proto is None
            or getattr(ws, "paused", True)
            or getattr(ws, "send_in_progress", True) is not None
            or proto.state is not _OPEN
        ):
            return False
        try:
            if frame is not None and not proto.extensions:
                ws.transport.write(frame)
            else:
                proto.send_text(text.encode())
                ws.send_data()
        except Exception:  # closed under our feet: the handler cleans up
            self._closed = True
        return True

    def stalled(self, now: float) -> bool:
        """The socket has not taken a message for ``send_timeout_s`` (or the oldest waits that long).

        Parameters
        ----------
        now : float [s]
            ``time.monotonic()``.
        """
        if self.sending_since is not None and now - self.sending_since > self.send_timeout_s:
            return True
        return bool(self._q) and now - self._q[0].queued_t > self.send_timeout_s + 1.0

    def drop(self, reason: str) -> None:
        """Disconnect a client that cannot keep up (abort the transport: no close handshake).

        Parameters
        ----------
        reason : str
            why, for the log and ``dropped_reason``.
        """
        if self._closed:
            return
        self._closed = True
        self.dropped_reason = reason
        self._q.clear()
        self._wake.set()
        log.warning("client %s (%s) dropped: %s", self.session, self.name, reason)
        transport = getattr(self.ws, "transport", None)
        if transport is not None:
            transport.abort()

    async def run_sender(self) -> None:
        """Send queued messages in order until the client is closed."""
        ws = self.ws
        q = self._q
        try:
            while not self._closed:
                if not q:
                    self._wake.clear()
                    await self._wake.wait()
                    continue
                item = q.popleft()
                self.sending_since = time.monotonic()
                await ws.send(item.text)
                self.sending_since = None
                self.sent += 1
                if item.probe_t is not None and self.on_sent is not None:
                    self.on_sent(item.probe_t, time.monotonic())
        except asyncio.CancelledError:
            raise
        except Exception:  # connection closed: the handler cleans up
            self._closed = True

    def close_sender(self) -> None:
        self._closed = True
        self._wake.set()


@dataclass
class Lease:
    """The operator lease.

    Attributes
    ----------
    holder : str or None
        the holder's session id (None: free).
    since : float [s]
        since when, ``time.monotonic()``.
    timeout_s : float [s]
        the holder's silence after which another client may take it over.
    """

    holder: str | None = None
    since: float = 0.0
    timeout_s: float = 5.0
