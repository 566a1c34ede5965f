"""HTTP(S) + WebSocket front of the server (the ``websockets`` package, asyncio).

- ``GET /ws`` with an upgrade: the WebSocket API of ``protocol/ws``. A browser ``Origin`` other
  than the server's own (scheme, host and port as the browser addressed it) is refused with
  HTTP 403 before the socket opens; no ``Origin`` (scripts) is allowed. The first message must
  be ``hello`` with the token (compared with ``hmac.compare_digest``), else ``error
  unauthorized`` and close 4001. Messages over ``max_message_bytes`` close with 1009 (the
  ``websockets`` size limit), floods with 1008.
- Any other ``GET``: the web client's static files from ``softtwin/web_dist`` (built by vite),
  or a placeholder page when it is not built. Paths never leave that folder.
- Every request's ``Host`` must name this server (DNS rebinding): the address the client
  connected to, ``localhost`` on a loopback address, this machine's host names, or a name given
  with ``--allow-host``; and the server's port. Else HTTP 421. A malformed request (two
  ``Origin`` headers, a port out of range, a path the file system refuses) gets HTTP 400.
- Failed hellos are throttled per peer address (:class:`AuthThrottle`).

No per-message compression (it costs latency and CPU, and states are small).
"""

from __future__ import annotations

import asyncio
import email.utils
import http
import ipaddress
import logging
import math
import mimetypes
import socket
import time
from pathlib import Path
from urllib.parse import unquote, urlsplit

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Response

from softtwin.server.core import RobotService
from softtwin.server.validate import MessageError, parse_json, validate_client_message

__all__ = ["WebApp", "web_root", "PLACEHOLDER_HTML", "CLOSE_UNAUTHORIZED"]

log = logging.getLogger("softtwin.server")

CLOSE_UNAUTHORIZED = 4001
CLOSE_POLICY = 1008

PLACEHOLDER_HTML = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>softtwin</title></head>
<body style="font-family: sans-serif; max-width: 40em; margin: 3em auto">
<h1>softtwin server</h1>
<p><strong>web client not built: run make web</strong> (it builds <code>web/</code> into
<code>src/softtwin/web_dist/</code>), then reload this page.</p>
<p>The WebSocket API is at <code>/ws</code> (see <code>protocol/ws/README.md</code>).</p>
</body></html>
"""

mimetypes.add_type("text/javascript", ".js")
mimetypes.add_type("text/javascript", ".mjs")
mimetypes.add_type("application/wasm", ".wasm")
mimetypes.add_type("model/gltf-binary", ".glb")
mimetypes.add_type("application/json", ".map")


def web_root() -> Path:
    """``src/softtwin/web_dist`` (the vite build of ``web/``)."""
    return Path(__file__).resolve().parents[1] / "web_dist"


def _response(status: int, body: bytes, content_type: str, extra: list | None = None) -> Response:
    st = http.HTTPStatus(status)
    headers = Headers(
        [
            ("Date", email.utils.formatdate(usegmt=True)),
            ("Connection", "close"),
            ("Content-Length", str(len(body))),
            ("Content-Type", content_type),
            ("X-Content-Type-Options", "nosniff"),
            ("Referrer-Policy", "no-referrer"),
        ]
        + (extra or [])
    )
    return Response(st.value, st.phrase, headers, body)


def _default_port(scheme: str) -> int:
    return 443 if scheme in ("https", "wss") else 80


def _norm_netloc(netloc: str, scheme: str) -> str:
    """host:port in lower case with the default port filled in."""
    u = urlsplit(f"//{netloc}")
    host = (u.hostname or "").lower()
    port = u.port or _default_port(scheme)
    if ":" in host:
        host = f"[{host}]"
    return f"{host}:{port}"


class AuthThrottle:
    """Slow down repeated failed hellos from one peer address.

    Each failure adds 1 to the peer's score, which decays with ``tau_s``; from ``free`` failures
    on, a hello from that peer waits ``base_s * 2 ** (score - free)`` (at most ``max_s``) before
    its token is looked at, one hello of that peer at a time. 750 guesses take hours instead of
    a second; a user who mistypes a few times is not slowed.

    Parameters
    ----------
    free : float
        failures allowed without delay.
    base_s, max_s, tau_s : float [s]
        first delay, longest delay, decay time constant of the score.
    """

    def __init__(self, free: float = 5.0, base_s: float = 0.05, max_s: float = 2.0, tau_s: float = 60.0) -> None:
        self.free, self.base_s, self.max_s, self.tau_s = free, base_s, max_s, tau_s
        self._score: dict[str, tuple[float, float]] = {}
        self._locks: dict[str, asyncio.Lock] = {}

    def score(self, peer: str, now: float | None = None) -> float:
        """The peer's failure score now (decayed).

        Parameters
        ----------
        peer : str
            the peer's IP address.
        now : float [s], optional
            ``time.monotonic()`` (default: now).
        """
        now = time.monotonic() if now is None else now
        v, t = self._score.get(peer, (0.0, now))
        return v * math.exp(-(now - t) / self.tau_s)

    def delay_s(self, peer: str) -> float:
        """How long a hello from ``peer`` waits now [s].

        Parameters
        ----------
        peer : str
            the peer's IP address.
        """
        k = self.score(peer)
        if k < self.free:
            return 0.0
        return min(self.max_s, self.base_s * 2.0 ** (k - self.free))

    def lock(self, peer: str) -> asyncio.Lock:
        """One hello of a penalised peer at a time: the peer's lock.

        Parameters
        ----------
        peer : str
            the peer's IP address.
        """
        if len(self._locks) > 4096:
            self._locks = {p: lk for p, lk in self._locks.items() if lk.locked()}
        return self._locks.setdefault(peer, asyncio.Lock())

    def failed(self, peer: str) -> None:
        """A hello from ``peer`` had a wrong token: its score goes up by 1.

        Parameters
        ----------
        peer : str
            the peer's IP address.
        """
        now = time.monotonic()
        if len(self._score) > 4096:  # forget the peers that have calmed down
            self._score = {p: (self.score(p, now), now) for p in self._score if self.score(p, now) >= 1.0}
        self._score[peer] = (self.score(peer, now) + 1.0, now)

    def succeeded(self, peer: str) -> None:
        """A hello from ``peer`` had the right token: its score is forgotten.

        Parameters
        ----------
        peer : str
            the peer's IP address.
        """
        self._score.pop(peer, None)


class BadRequest(ValueError):
    """A request this server will not parse (HTTP 400)."""


def _one_header(headers, name: str) -> str | None:
    """The value of a header sent at most once (BadRequest when sent twice)."""
    values = headers.get_all(name)
    if len(values) > 1:
        raise BadRequest(f"{name} header sent {len(values)} times")
    return values[0] if values else None


def _split_host(netloc: str, scheme: str) -> tuple[str, int]:
    """(host in lower case, port) of a Host header or an origin's netloc (BadRequest if malformed)."""
    try:
        u = urlsplit(f"//{netloc}")
        port = u.port or _default_port(scheme)
    except ValueError as exc:
        raise BadRequest(f"malformed host {netloc[:80]!r}: {exc}") from None
    host = (u.hostname or "").lower()
    if not host:
        raise BadRequest(f"malformed host {netloc[:80]!r}")
    return host, port


class WebApp:
    """The server's network side: static files and ``/ws``.

    Parameters
    ----------
    service : RobotService
    host : str
    port : int
        0 picks a free port (see :attr:`port` after :meth:`start`).
    ssl_context : ssl.SSLContext, optional
        HTTPS/WSS when given.
    root : Path, optional
        Static files (default :func:`web_root`).
    """

    def __init__(
        self,
        service: RobotService,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        ssl_context=None,
        root: Path | None = None,
    ) -> None:
        self.service = service
        self.host = host
        self.port = port
        self.ssl_context = ssl_context
        self.root = (root or web_root()).resolve()
        self.scheme = "https" if ssl_context is not None else "http"
        self.server: Server | None = None
        self.refused_origin = 0
        self.refused_auth = 0
        self.refused_host = 0
        self.throttle = AuthThrottle()
        self._files: dict[Path, tuple] = {}

    @property
    def url(self) -> str:
        host = self.host if self.host not in ("0.0.0.0", "::", "") else "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"{self.scheme}://{host}:{self.port}/"

    async def start(self) -> None:
        """Listen (returns once the socket is bound; :attr:`port` is the real port)."""
        cfg = self.service.config
        self.server = await serve(
            self._handler,
            self.host,
            self.port,
            process_request=self._process_request,
            ssl=self.ssl_context,
            max_size=cfg.max_message_bytes,
            max_queue=32,
            write_limit=64 * 1024,
            compression=None,
            ping_interval=20.0,
            ping_timeout=20.0,
            close_timeout=2.0,
            server_header=None,
        )
        sock = next(iter(self.server.sockets))
        self.port = sock.getsockname()[1]

    async def stop_accepting(self) -> None:
        """Stop accepting connections (the open ones go on)."""
        if self.server is not None:
            self.server.close(close_connections=False)

    async def stop(self) -> None:
        """Close every connection (1001) and the listening socket."""
        if self.server is not None:
            self.server.close(close_connections=True)
            try:
                await asyncio.wait_for(self.server.wait_closed(), 3.0)
            except TimeoutError:
                log.warning("some connections did not close in time")

    # --- HTTP ------------------------------------------------------------------------------
    def _origin_ok(self, origin: str, host_header: str | None) -> bool:
        if origin in self.service.config.allowed_origins:
            return True
        u = urlsplit(origin)
        if u.scheme not in ("http", "https") or not u.netloc or host_header is None:
            return False
        if u.scheme != self.scheme:
            return False
        return _norm_netloc(u.netloc, u.scheme) == _norm_netloc(host_header, self.scheme)

    def host_names(self, local_ip: str | None) -> set[str]:
        """The names a ``Host`` header may give for a connection to ``local_ip``.

        Parameters
        ----------
        local_ip : str or None
            the address the connection came in on (None: unknown).
        """
        names = {h.lower() for h in self.service.config.allowed_hosts}
        for origin in self.service.config.allowed_origins:  # a dev server proxying to us
            host = urlsplit(origin).hostname
            if host:
                names.add(host.lower())
        if self.host not in ("", "0.0.0.0", "::"):
            names.add(self.host.lower())
        if local_ip:
            names.add(local_ip.lower())
            try:
                loopback = ipaddress.ip_address(local_ip).is_loopback
            except ValueError:
                loopback = False
            if loopback:
                names.update(("localhost", "127.0.0.1", "::1"))
            else:
                names.update(n.lower() for n in (socket.gethostname(), socket.getfqdn()) if n)
        return names

    def _host_ok(self, connection: ServerConnection, host_header: str | None) -> bool:
        if host_header is None:
            return False
        host, port = _split_host(host_header, self.scheme)
        try:
            local_ip = connection.local_address[0]
        except Exception:
            local_ip = None
        allowed_ports = {self.port} | {
            urlsplit(o).port or _default_port(urlsplit(o).scheme)
            for o in self.service.config.allowed_origins
            if urlsplit(o).scheme
        }
        return port in allowed_ports and host in self.host_names(local_ip)

    def _process_request(self, connection: ServerConnection, request) -> Response | None:
        try:
            return self._route(connection, request)
        except BadRequest as exc:
            log.warning("bad request from %s: %s", _peer(connection), exc)
            return _response(400, f"bad request: {exc}\n".encode(), "text/plain; charset=utf-8")
        except Exception:  # never a 500 with a traceback for a client's bytes
            log.exception("request %r", request.path[:200])
            return _response(400, b"bad request\n", "text/plain; charset=utf-8")

    def _route(self, connection: ServerConnection, request) -> Response | None:
        host = _one_header(request.headers, "Host")
        if not self._host_ok(connection, host):
            self.refused_host += 1
            log.warning(
                "refused a request for host %r from %s (not a name of this server; --allow-host NAME adds one)",
                host,
                _peer(connection),
            )
            return _response(421, b"this server does not serve that host\n", "text/plain; charset=utf-8")
        path = request.path.split("?", 1)[0]
        if path == "/ws":
            origin = _one_header(request.headers, "Origin")
            if origin is not None:
                u = urlsplit(origin)
                if u.netloc:
                    _split_host(u.netloc, u.scheme or self.scheme)  # a malformed port: 400
            if origin is not None and not self._origin_ok(origin, host):
                self.refused_origin += 1
                log.warning("refused a WebSocket from origin %r (this server is %s://%r)", origin, self.scheme, host)
                return _response(403, b"foreign origin refused\n", "text/plain; charset=utf-8")
            return None
        return self._static(path)

    def _static(self, path: str) -> Response:
        try:
            return self._static_file(path)
        except (OSError, ValueError) as exc:  # a name too long, a path the file system refuses
            raise BadRequest(f"path {path[:80]!r}...: {type(exc).__name__}") from None

    def _static_file(self, path: str) -> Response:
        rel = unquote(path).lstrip("/")
        if len(rel) > 4096 or any(len(part.encode("utf-8", "replace")) > 255 for part in rel.split("/")):
            raise BadRequest("path too long (a name over 255 bytes, or over 4096 in all)")
        if rel in ("", "index.html") and not (self.root / "index.html").is_file():
            return _response(
                200, PLACEHOLDER_HTML.encode(), "text/html; charset=utf-8", [("Cache-Control", "no-cache")]
            )
        if "\x00" in rel:
            return _response(400, b"bad path\n", "text/plain; charset=utf-8")
        target = (self.root / (rel or "index.html")).resolve()
        if self.root not in target.parents and target != self.root:
            return _response(404, b"not found\n", "text/plain; charset=utf-8")
        if target.is_dir():
            target = target / "index.html"
        if not target.is_file():
            if "." not in Path(rel).name and (self.root / "index.html").is_file():
                target = self.root / "index.html"  # client-side routes
            else:
                return _response(404, b"not found\n", "text/plain; charset=utf-8")
        ctype = mimetypes.guess_type(target.name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype in ("application/json",):
            ctype += "; charset=utf-8"
        cache = "no-cache" if target.name == "index.html" else "public, max-age=3600"
        try:
            body = self._read(target)
        except OSError:
            return _response(404, b"not found\n", "text/plain; charset=utf-8")
        return _response(200, body, ctype, [("Cache-Control", cache)])

    def _read(self, path: Path) -> bytes:
        """File contents, kept in memory while the file's mtime and size stay the same."""
        st = path.stat()
        key = (st.st_mtime_ns, st.st_size)
        hit = self._files.get(path)
        if hit is not None and hit[0] == key:
            return hit[1]
        body = path.read_bytes()
        if len(self._files) > 256:
            self._files.clear()
        self._files[path] = (key, body)
        return body

    # --- WebSocket -------------------------------------------------------------------------
    async def _refuse(self, ws: ServerConnection, message: str) -> None:
        self.refused_auth += 1
        log.warning("refused a client from %s: %s", _peer(ws), message)
        try:
            await ws.send(f'{{"type":"error","code":"unauthorized","message":{_js(message)},"ref":"hello"}}')
            await ws.close(CLOSE_UNAUTHORIZED, "unauthorized")
        except ConnectionClosed:
            pass

    async def _handler(self, ws: ServerConnection) -> None:
        svc = self.service
        n = svc.config.socket_sndbuf_bytes
        sock = ws.transport.get_extra_info("socket")
        if n and sock is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, n)
            except OSError:
                pass
        try:
            first = await asyncio.wait_for(ws.recv(), svc.config.hello_timeout_s)
        except TimeoutError:
            await self._refuse(ws, f"no hello within {svc.config.hello_timeout_s:g} s")
            return
        except ConnectionClosed:
            return
        try:
            if isinstance(first, bytes):
                raise MessageError("unauthorized", "the first message must be hello (JSON text)")
            msg = parse_json(first)
            mtype = validate_client_message(msg)
            if mtype != "hello":
                raise MessageError("unauthorized", f"the first message must be hello, got {mtype}")
        except MessageError as e:
            await self._refuse(ws, e.message if e.code == "unauthorized" else f"hello: {e.message}")
            return
        peer = _peer_ip(ws)
        if self.throttle.delay_s(peer) > 0:
            async with self.throttle.lock(peer):  # one guess at a time, each after its delay
                await asyncio.sleep(self.throttle.delay_s(peer))
                ok = svc.check_token(msg.get("token"))
        else:
            ok = svc.check_token(msg.get("token"))
        if not ok:
            self.throttle.failed(peer)
            await self._refuse(ws, "wrong token")
            return
        self.throttle.succeeded(peer)
        client = svc.add_client(ws, msg)
        try:
            async for text in ws:
                if svc.handle_text(client, text) == "flood":
                    log.warning("client %s flooding: closing (1008)", client.session)
                    await ws.close(CLOSE_POLICY, "message flood")
                    break
        except ConnectionClosed as e:
            if e.rcvd is None and e.sent is not None and e.sent.code == 1009:
                log.warning(
                    "client %s sent a message over %d bytes: closed (1009)",
                    client.session,
                    svc.config.max_message_bytes,
                )
        finally:
            svc.remove_client(client)
            if client.task is not None:
                client.task.cancel()


def _peer_ip(ws) -> str:
    try:
        return str(ws.remote_address[0])
    except Exception:
        return "?"


def _peer(ws) -> str:
    try:
        return "%s:%s" % ws.remote_address[:2]
    except Exception:
        return "?"


def _js(s: str) -> str:
    import json

    return json.dumps(s)
