"""The server's settings (:class:`ServerConfig`): times in s, rates in Hz, sizes in bytes."""

from __future__ import annotations

from dataclasses import dataclass

from softtwin.estimation.observers import DEFAULT_OBSERVER, OBSERVERS

__all__ = ["ServerConfig"]


@dataclass
class ServerConfig:
    """Settings of a :class:`RobotService` (times in s, rates in Hz, sizes in bytes).

    Attributes
    ----------
    token : str
        Clients must send it in ``hello`` (compared in constant time).
    state_rate_hz : float
        State messages per second (20..100, default 30).
    heartbeat_timeout_s : float
        Operator silence that stops a move (0.5).
    lease_timeout_s : float
        Holder silence after which another client may take the lease (5).
    max_message_bytes : int
        Larger client messages close the connection (1009).
    max_messages_per_s : float
        Per client; beyond it ``rate_limited``; a flood closes the connection (1008).
    send_queue_max : int
        Non-state messages waiting for one client; beyond it the client is dropped.
    send_timeout_s : float
        A client whose socket takes nothing for this long is dropped.
    socket_sndbuf_bytes : int
        Kernel send buffer of each client socket (bounded, so that a client that stops reading
        is noticed within seconds rather than after megabytes; 0: the system's autotuning).
    hello_timeout_s : float
        Time to send ``hello`` after connecting.
    tolerance_mm : float
        Default move tolerance [mm].
    move_timeout_s : float
    stall_s : float
        Event-loop stall that closes the valves (0.3).
    observer : str
    tare_s : float
        IMU calibration pose [s]: the robot rests vented and straight for the first ``tare_s``
        of telemetry, whose mean IMU reading is taken as straight (the IMUs' mounting offsets
        removed); the state is not valid, and moves are refused, until then. 0: no tare.
    workspace_samples : int
        Reachable positions per platform in the ``robot`` message (0: none).
    allowed_origins : tuple of str
        Extra browser origins allowed besides the server's own (development servers).
    allowed_hosts : tuple of str
        Extra names a request's ``Host`` header may give (besides the address connected to,
        ``localhost`` on loopback and this machine's host names).
    """

    token: str
    state_rate_hz: float = 30.0
    heartbeat_timeout_s: float = 0.5
    lease_timeout_s: float = 5.0
    max_message_bytes: int = 65536
    max_messages_per_s: float = 100.0
    send_queue_max: int = 256
    send_timeout_s: float = 2.0
    socket_sndbuf_bytes: int = 256 * 1024
    hello_timeout_s: float = 10.0
    tolerance_mm: float = 3.0
    move_timeout_s: float = 60.0
    stall_s: float = 0.3
    observer: str = DEFAULT_OBSERVER
    tare_s: float = 0.0
    workspace_samples: int = 64
    allowed_origins: tuple = ()
    allowed_hosts: tuple = ()

    def __post_init__(self) -> None:
        if not 20.0 <= self.state_rate_hz <= 100.0:
            raise ValueError(f"state_rate_hz {self.state_rate_hz} must be within 20..100 Hz")
        if self.observer not in OBSERVERS:
            raise ValueError(f"observer {self.observer!r} is not one of {', '.join(OBSERVERS)}")
        if not self.token:
            raise ValueError("token must not be empty")
        if not 0.0 <= self.tare_s <= 60.0:
            raise ValueError(f"tare_s {self.tare_s} must be within 0..60 s")
