"""Where a move stands: the loop's mode and phase, and what :meth:`start` / :meth:`update` return."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, StrEnum

from softtwin.model import kinematics as kin

__all__ = ["Mode", "Phase", "MODES", "StartResult", "MoveStatus"]


class Mode(StrEnum):
    """How a move stands (:attr:`MoveStatus.mode`). A ``str``: ``Mode.MOVING == "moving"``."""

    IDLE = "idle"  # no move since the loop was made
    MOVING = "moving"
    REACHED = "reached"  # within the tolerance (with ``hold``: still watched and corrected)
    TIMEOUT = "timeout"  # ``timeout_s`` or the iteration cap
    STOPPED = "stopped"  # :meth:`stop`, or a new move replaced it
    FAILED = "failed"  # a sensor fault, the fill limit, a device refusal, not converging


class Phase(Enum):
    """Where the loop is inside one cycle."""

    IDLE = "idle"  # no cycle running
    PULSE = "pulse"  # valves open (or their dead time still running)
    SETTLE = "settle"  # valves closed: waiting ``lag_s``, then averaging a window of residuals


#: Modes of a move (:attr:`MoveStatus.mode`).
MODES = tuple(Mode)


@dataclass(frozen=True)
class StartResult:
    """Outcome of :meth:`ClosedLoop.start`.

    Attributes
    ----------
    ok : bool
        The move has started.
    reason : str
        "" when ok and the target is reachable; otherwise why not (an unreachable target
        names the closest reachable point in mm).
    ik : IKResult or None
        The inverse kinematics of the target (``ik.position`` is the closest reachable point).
    """

    ok: bool
    reason: str
    ik: kin.IKResult | None = None


@dataclass(frozen=True)
class MoveStatus:
    """Where a move stands (:meth:`ClosedLoop.update`).

    Attributes
    ----------
    mode : Mode
        "idle", "moving", "reached", "timeout", "stopped" or "failed" (a ``str``).
    error_m : float [m]
        Observed distance from the platform to the target (the settled-window estimate; NaN
        before the first one).
    pulses : int
        Valve commands sent in this move.
    elapsed_s : float [s]
        Since :meth:`ClosedLoop.start`.
    reason : str
        Why the move ended ("" while moving).
    iterations : int
        Feed-forward/feedback cycles done.
    suspect : tuple (str, int) or None
        The sensor a "failed" move ended on, for the server to mark: ``("imu", m)`` an IMU
        found frozen, ``("module", m)`` module m observed where the commanded pulses cannot
        have put it (its TOF, or its actuators); modules 1-based.
    """

    mode: Mode
    error_m: float
    pulses: int
    elapsed_s: float
    reason: str = ""
    iterations: int = 0
    suspect: tuple | None = None

    @property
    def done(self) -> bool:
        """The move is over (any mode but "moving")."""
        return self.mode != Mode.MOVING
