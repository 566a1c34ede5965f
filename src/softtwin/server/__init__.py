"""The softtwin server (the paper's PETER-DK): WebSocket API, sessions, safety, state streaming.

- :mod:`softtwin.server.core`: :class:`RobotService`, the robot, its safety rules and clients;
- :mod:`softtwin.server.app`: :class:`WebApp`, HTTP(S) static files and ``/ws``;
- :mod:`softtwin.server.session`: clients, the lease, rate limits, bounded send queues;
- :mod:`softtwin.server.safety`: the guarded device and the event-loop watchdog;
- :mod:`softtwin.server.validate`: hand-written validation of client messages;
- :mod:`softtwin.server.sim`: the digital twin behind a pseudo-terminal (``--sim``);
- :mod:`softtwin.server.tls`: self-signed certificates.

``softtwin serve`` (:mod:`softtwin.serve`) puts them together; docs/server.md describes them.
"""

from softtwin.server.config import ServerConfig
from softtwin.server.core import RobotService
from softtwin.server.validate import MessageError, validate_client_message

__all__ = ["RobotService", "ServerConfig", "MessageError", "validate_client_message"]
