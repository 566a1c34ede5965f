"""``softtwin serve``: the teleoperation server (the paper's PETER-DK) for headsets and browsers.

::

    softtwin serve --sim                                  # the digital twin, on 127.0.0.1:8080
    softtwin serve --serial /dev/ttyACM0 --host 0.0.0.0 --tls-self-signed
    softtwin serve --serial /dev/ttyUSB0 --legacy         # the original PETER firmware

It prints the URL to open, with the access token (like Jupyter)::

    softtwin serve: listening on http://127.0.0.1:8080/?token=...

serves the web client (``src/softtwin/web_dist``) and the WebSocket API at ``/ws``
(``protocol/ws``), records the session to MCAP (``./recordings`` or ``--record DIR``), and on
Ctrl-C / SIGTERM stops cleanly: the move is stopped, ``CLOSE`` is sent, exit status 0.
See docs/server.md.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import secrets
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from softtwin.serial.legacy import LegacyLink

__all__ = ["register", "run", "main", "build_parser"]

log = logging.getLogger("softtwin.server")


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``serve`` subcommand to ``softtwin``'s subparsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers`` returned.
    """
    from softtwin.estimation.observers import DEFAULT_OBSERVER, OBSERVERS

    p = subparsers.add_parser(
        "serve",
        help="serve the web client and the WebSocket API; drive the robot or its twin",
        description="Teleoperation server: reads the robot's sensors over serial (or runs the "
        "digital twin behind a pseudo-terminal), observes the pose, runs the closed loop, "
        "enforces the safety limits, streams to headsets over WebSocket (/ws), records to MCAP.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--sim",
        action="store_true",
        help="run the digital twin behind a pseudo-terminal (the default without --serial)",
    )
    src.add_argument("--serial", metavar="PORT", help="serial port of the robot (/dev/ttyACM0, a pyserial URL)")
    p.add_argument("--baud", type=int, default=115200, help="baud rate (default 115200)")
    p.add_argument("--legacy", action="store_true", help="the original PETER firmware (no checksums, no ACKs)")
    p.add_argument("--robot", metavar="FILE", help="robot description TOML (default robots/peter.toml)")
    p.add_argument(
        "--limits",
        metavar="FILE",
        help="robot description TOML whose modules' length_min_mm..length_max_mm are the hard "
        "limits no client edit can widen (default: the --robot description)",
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; 0.0.0.0 for the LAN: then use TLS for WebXR)",
    )
    p.add_argument("--port", type=int, default=8080, help="TCP port (default 8080; 0 = any free port)")
    p.add_argument("--token", help="access token (default: a new random one, printed in the URL)")
    p.add_argument("--tls-cert", metavar="FILE", help="TLS certificate (PEM): serve HTTPS/WSS")
    p.add_argument("--tls-key", metavar="FILE", help="TLS private key (PEM)")
    p.add_argument(
        "--tls-self-signed",
        action="store_true",
        help="make (once, cached) a self-signed certificate for localhost and this machine's addresses",
    )
    p.add_argument(
        "--observer",
        default=DEFAULT_OBSERVER,
        choices=list(OBSERVERS),
        help=f"observer (default {DEFAULT_OBSERVER}; rigid = the paper's)",
    )
    p.add_argument(
        "--tare-s",
        type=float,
        default=None,
        metavar="S",
        help="IMU calibration pose: the robot rests vented and straight for the first S "
        "seconds of telemetry (the IMUs' mounting offsets are removed; moves wait for it). "
        "Default 1.5 with the twin (it starts so), 0 (off) with --serial",
    )
    rec = p.add_mutually_exclusive_group()
    rec.add_argument(
        "--record",
        metavar="DIR",
        default="recordings",
        help="folder of the session recordings (MCAP; default ./recordings)",
    )
    rec.add_argument("--no-record", action="store_true", help="do not record the session")
    p.add_argument(
        "--record-max-mb",
        type=float,
        default=4096.0,
        metavar="MB",
        help="a recording stops (log line, state flag) at this size (default 4096 MB), or "
        "when its disk has less than 512 MB free",
    )
    p.add_argument(
        "--state-rate", type=float, default=30.0, metavar="HZ", help="state messages per second, 20..100 (default 30)"
    )
    p.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="also accept WebSockets from this browser origin (e.g. a vite dev server "
        "http://localhost:5173); repeatable",
    )
    p.add_argument(
        "--allow-host",
        action="append",
        default=[],
        metavar="NAME",
        help="also accept requests whose Host header names this host (a DNS name of this "
        "machine; its addresses, localhost and its hostname are accepted anyway); repeatable",
    )
    p.add_argument(
        "--foxglove",
        type=int,
        metavar="PORT",
        help="also serve a live Foxglove view (Foxglove WebSocket protocol) on this port "
        "(needs foxglove-sdk; layout: docs/foxglove-layout.json)",
    )
    p.add_argument("--sim-seed", type=int, default=0, help="seed of the twin's sensors (default 0)")
    p.add_argument(
        "--sim-baud",
        type=int,
        default=None,
        help="line speed of the twin's emulated UART (default: enough for the robot)",
    )
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.set_defaults(func=run)
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="softtwin")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    register(sub)
    return parser


class OneLineFormatter(logging.Formatter):
    """One log record, one line: control characters in the message (a client-chosen name with a
    newline would forge a line) are escaped; a traceback keeps its lines, indented."""

    def formatMessage(self, record: logging.LogRecord) -> str:
        """The record's message line, control characters escaped.

        Parameters
        ----------
        record : logging.LogRecord
            The record formatted.
        """
        return super().formatMessage(record).translate(_ESCAPES)


_ESCAPES = {c: f"\\x{c:02x}" for c in range(32)} | {0x7F: "\\x7f"}


def _setup_logging(level: str) -> None:
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(OneLineFormatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
        logging.basicConfig(level=getattr(logging, level), handlers=[handler])
    else:
        root.setLevel(getattr(logging, level))
    logging.getLogger("websockets").setLevel(logging.WARNING)


def _ssl_context(args):
    from softtwin.server.tls import fingerprint, self_signed, server_context

    if args.tls_self_signed:
        cert, key = self_signed()
    elif args.tls_cert or args.tls_key:
        if not (args.tls_cert and args.tls_key):
            raise ValueError("--tls-cert and --tls-key go together")
        cert, key = Path(args.tls_cert), Path(args.tls_key)
    else:
        return None
    ctx = server_context(cert, key)
    try:
        log.info("TLS certificate %s (SHA-256 %s)", cert, fingerprint(Path(cert).read_bytes()))
    except Exception:
        pass
    return ctx


def _start_foxglove(args, service):
    """The live Foxglove view (:mod:`softtwin.foxglove_live`), fed with every estimate."""
    from softtwin.foxglove_live import FoxgloveLive

    live = FoxgloveLive(service.robot, host=args.host)
    try:
        port = live.start(args.foxglove)
    except ImportError as exc:
        raise ValueError(f"--foxglove needs foxglove-sdk (pip install foxglove-sdk): {exc}") from None

    def publish(svc, est) -> None:
        tgt = svc.target
        live.publish(
            est,
            svc.robot,
            tof_m=list(svc.sensors.tof_m),
            target=(tgt.platform, tgt.position) if tgt is not None else None,
            mode=svc.mode_api,
            valves=svc.valves,
        )

    service.estimate_listeners.append(publish)
    log.info("live Foxglove view on ws://%s:%d", args.host, port)
    return live


async def serve_async(args, ready=None, config_overrides: dict | None = None) -> int:
    """Run the server until SIGINT/SIGTERM (or ``ready``'s stop event).

    Parameters
    ----------
    args : argparse.Namespace
        As parsed by :func:`register`'s parser.
    ready : callable (ServerHandle) -> None, optional
        Called once listening (in-process use: tests, benchmarks).
    config_overrides : dict, optional
        Further :class:`softtwin.server.config.ServerConfig` fields (time-outs, limits).
    """
    from softtwin.model.robot import default_robot_path, load_robot
    from softtwin.serial.link import SerialLink
    from softtwin.server.app import WebApp
    from softtwin.server.config import ServerConfig
    from softtwin.server.core import RobotService

    # hand the GIL over more often than every 5 ms: the serial reader, the safety thread and
    # the event loop wait less behind the control thread's numerics
    sys.setswitchinterval(0.001)
    if args.legacy and args.serial is None:
        raise ValueError("--legacy needs --serial PORT (the twin speaks protocol v1)")
    robot = load_robot(args.robot or default_robot_path())
    envelope = load_robot(args.limits) if args.limits else robot
    token = args.token or secrets.token_urlsafe(24)
    from softtwin.move import TARE_S as SIM_TARE_S

    tare_s = args.tare_s if args.tare_s is not None else (SIM_TARE_S if args.serial is None else 0.0)
    config = ServerConfig(
        token=token,
        state_rate_hz=args.state_rate,
        observer=args.observer,
        tare_s=tare_s,
        allowed_origins=tuple(args.allow_origin),
        allowed_hosts=tuple(args.allow_host),
        **(config_overrides or {}),
    )
    ssl_ctx = _ssl_context(args)
    twin = None
    link_kw: dict[str, Any]
    if args.serial is None:
        from softtwin.server.sim import SimTwin, default_sim_baud

        baud = args.sim_baud if args.sim_baud is not None else default_sim_baud(robot)
        twin = SimTwin(robot, seed=args.sim_seed, baud=baud or None).start()
        port_url, link_kw = twin.port, {"boot_timeout_s": 0.3}
        log.info("digital twin of %s behind %s (%d baud)", robot.name, twin.port, baud or 0)
    else:
        port_url, link_kw = args.serial, {}
    recorder = None
    if not args.no_record:
        from softtwin.recording import Recorder, recording_path

        path = recording_path(args.record)
        recorder = Recorder(
            path,
            metadata={"robot": robot.name, "source": "sim" if twin else port_url, "observer": args.observer},
            max_bytes=int(args.record_max_mb * 1e6),
        )
        log.info("recording to %s", path)
    service = RobotService(
        robot, None, config, recorder=recorder, truth=twin.truth if twin is not None else None, envelope=envelope
    )
    link: LegacyLink | SerialLink
    if args.legacy:
        from softtwin.serial.legacy import LegacyLink

        link = LegacyLink(
            port_url,
            args.baud,
            modules=robot.n_modules,
            actuators_per_module=robot.modules[0].actuators,
            on_telemetry=service.on_telemetry,
            on_state=service.on_link_state,
        )
    else:
        link = SerialLink(
            port_url, args.baud, on_telemetry=service.on_telemetry, on_state=service.on_link_state, **link_kw
        )
    service.attach_link(link)
    app = WebApp(service, args.host, args.port, ssl_context=ssl_ctx)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread
            pass
    live = _start_foxglove(args, service) if getattr(args, "foxglove", None) is not None else None
    await service.start()
    await app.start()
    # everything allocated so far lives as long as the server: keep it out of the collector's
    # scans (shorter, rarer pauses of the event loop)
    import gc

    gc.collect()
    gc.freeze()
    url = f"{app.url}?token={token}"
    print(f"softtwin serve: listening on {url}", flush=True)
    if args.host in ("0.0.0.0", "::"):
        from softtwin.server.tls import local_addresses

        for ip in local_addresses():
            if not ip.startswith("127.") and ip != "::1":
                host = f"[{ip}]" if ":" in ip else ip
                print(f"softtwin serve: on the LAN: {app.scheme}://{host}:{app.port}/?token={token}", flush=True)
    handle = ServerHandle(service, app, twin, recorder, url, token, stop)
    handle.live = live
    if ready is not None:
        ready(handle)
    try:
        await stop.wait()
    finally:
        log.info("stopping")
        await app.stop_accepting()
        await service.shutdown()
        await app.stop()
        if live is not None:
            live.stop()
        if twin is not None:
            twin.stop()
    print("softtwin serve: stopped, valves closed", flush=True)
    return 0


class ServerHandle:
    """What an in-process caller gets once the server listens.

    Parameters
    ----------
    service : softtwin.server.core.RobotService
        The robot service (link, observer, closed loop, safety).
    app : softtwin.server.app.WebApp
        The HTTP / WebSocket application.
    twin : softtwin.server.sim.SimTwin or None
        The digital twin behind a pseudo-terminal (None on a real robot).
    recorder : softtwin.recording.Recorder or None
        The MCAP recorder (None with ``--no-record``).
    url : str
        The client's URL (with its token).
    token : str
        The API token.
    stop_event : asyncio.Event
        Set it to stop the server.
    """

    def __init__(self, service, app, twin, recorder, url, token, stop_event) -> None:
        self.service = service
        self.app = app
        self.twin = twin
        self.recorder = recorder
        self.url = url
        self.token = token
        self.live = None  # the live Foxglove view (--foxglove)
        self._stop = stop_event

    @property
    def ws_url(self) -> str:
        scheme = "wss" if self.app.scheme == "https" else "ws"
        return f"{scheme}://127.0.0.1:{self.app.port}/ws"

    def stop(self) -> None:
        """Ask the server to stop (thread-safe)."""
        self.service.loop.call_soon_threadsafe(self._stop.set)


def run(args) -> int:
    """Entry point of ``softtwin serve``; exit status.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed by the parser of :func:`register`.
    """
    _setup_logging(getattr(args, "log_level", "INFO"))
    try:
        return asyncio.run(serve_async(args))
    except KeyboardInterrupt:
        return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m softtwin.serve [options]`` (the same options as ``softtwin serve``); exit status.

    Parameters
    ----------
    argv : list of str, optional
        The options (default ``sys.argv[1:]``).
    """
    parser = build_parser()
    args = parser.parse_args(["serve", *(argv if argv is not None else sys.argv[1:])])
    try:
        return args.func(args)
    except (ValueError, OSError) as exc:
        print(f"softtwin serve: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
