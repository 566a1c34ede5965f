"""What the loop knows of the actuators from its own commands: their air (:class:`ActuatorModel`,
the plant of :mod:`softtwin.model.actuator` driven by the pulses sent) and the firmware's
cumulative-inflation counter (:class:`FillBudget`)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from softtwin.control.config import FILL_MAX_S
from softtwin.model.actuator import ActuatorParams, Plant, PlantState, Valve, pulse_for_elongation
from softtwin.serial.protocol import (
    VENT_RATIO,  # the firmware's fill counter drops by 1/VENT_RATIO ms per ms of venting
)

__all__ = ["ActuatorModel", "FillBudget"]


class ActuatorModel:
    """The actuator model (:class:`softtwin.model.actuator.Plant`, the one the twin simulates, with
    the robot's ``[actuator]`` table) driven by the pulses the loop commands: the controller's copy of the robot's air.

    It tracks the state (held elongation y, creep c, stretch memory m) from the commands alone,
    with their dead time, and predicts what a pulse will do (:meth:`simulate`) or which pulse
    gives a wanted change (:meth:`durations_for`, through :func:`pulse_for_elongation` refined on
    the plant). The plant's equations, per actuator (SI)::

        inflate: dy/dt = (S - y) / tau_in        vent: dy/dt = (s - y) / tau_out
        creep:   dc/dt = (k y - c) / tau_creep   length: L = rest + y - c

    Parameters
    ----------
    params : sequence (N,) of ActuatorParams
    """

    def __init__(self, params: Sequence[ActuatorParams]):
        self.params = list(params)
        self.n = len(self.params)
        a = lambda name, s=1.0: np.array([getattr(p, name) * s for p in self.params], float)  # noqa: E731
        self.rest = a("rest_length_mm", 1e-3)
        self.S = a("stroke_mm", 1e-3)
        self.k = a("creep_fraction")
        self.O = a("first_cycle_offset_mm", 1e-3)
        self.dead = a("dead_time_s")
        self.tin = a("tau_in_s")
        self.tout = a("tau_out_s")
        self.plant: Plant | None = None
        # commanded pulses (before dead time): actuator -> (valve, t_on, t_off) [s]
        self.pulses: dict[int, tuple[int, float, float]] = {}
        self._busy = -math.inf  # when the last commanded pulse stops acting [s]

    # --- state -----------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        """:meth:`reset` has started the model from an observation."""
        return self.plant is not None

    def _live(self) -> Plant:
        """The plant, started (:meth:`reset`): without it there is no state to read or predict from."""
        if self.plant is None:
            raise RuntimeError("ActuatorModel: no state before reset() from an observation")
        return self.plant

    @property
    def t(self) -> float:
        """Time the model has been advanced to [s] (NaN before :meth:`reset`)."""
        return self.plant.t_s if self.plant is not None else math.nan

    @property
    def elongation(self) -> np.ndarray:
        """Held elongation y (N,) [m]."""
        return self._live().state.x_m.copy()

    def lengths(self) -> np.ndarray:
        """Model lengths now, (N,) [m]: L = rest + y - c."""
        return self._live().lengths_m.copy()

    def settled_lengths(self) -> np.ndarray:
        """Lengths once creep has settled with the valves closed, (N,) [m]: rest + (1 - k) y."""
        return self.rest + (1.0 - self.k) * self._live().state.x_m

    def vent_floor(self) -> np.ndarray:
        """Length a long vent approaches now, (N,) [m]: the first-cycle set s = O m / S holds
        y >= s, settled rest + (1 - k) s (it fades with tau_first_cycle)."""
        return self.rest + (1.0 - self.k) * self.O * self._live().state.memory_m / self.S

    def opening_times(self, change_m) -> np.ndarray:
        """Rough valve time (N,) [s] for length changes (N,) [m] from now: the exponential
        approaches inverted, creep ignored; inf where a change cannot be reached (saturation,
        vent floor). Fill: tau_in ln((S - y0) / (S - y1)); vent: tau_out ln((y0 - s) / (y1 - s)).

        Parameters
        ----------
        change_m : array_like (N,) [m]
            The wanted length change of each actuator (> 0: a fill, < 0: a vent).
        """
        state = self._live().state
        y0 = state.x_m
        s = self.O * state.memory_m / self.S  # the set a vent approaches
        y1 = y0 + np.asarray(change_m, float) / (1.0 - 0.5 * self.k)
        with np.errstate(divide="ignore", invalid="ignore"):
            fill = self.tin * np.log((self.S - y0) / (self.S - y1))
            vent = self.tout * np.log((y0 - s) / (y1 - s))
        T = np.where(y1 > y0, np.where(y1 < self.S, fill, np.inf), np.where(y1 > s, vent, np.inf))
        return np.where(np.isfinite(T), np.maximum(T, 0.0), np.inf)

    def reset(self, t_s: float, lengths_m, mask=None) -> None:
        """(Re)initialise actuators (``mask``, default all) from observed lengths, assumed settled.

        Settled: c = k y, so L = rest + (1 - k) y, y = (L - rest) / (1 - k); m = y. Below the
        rest length y = 0 (the difference is left to the loop's mismatch term). Call it when no
        pulse is in flight.

        Parameters
        ----------
        t_s : float [s]
            When the lengths were observed (the model's time from then on).
        lengths_m : array_like (N,) [m]
            Observed actuator lengths.
        mask : array_like (N,) bool, optional
            The actuators to start (default all); the others keep their state.
        """
        L = np.asarray(lengths_m, float)
        mask = np.ones(self.n, bool) if mask is None else np.asarray(mask, bool)
        y = np.clip((L - self.rest) / (1.0 - self.k), 0.0, 0.98 * self.S)
        if self.plant is None:
            st = PlantState.rest(self.n)
        else:
            self.advance_to(t_s)
            st = self._live().state.copy()
        st = PlantState(
            np.where(mask, y, st.x_m),
            np.where(mask, self.k * y, st.creep_m),
            np.where(mask, y, st.memory_m),
            np.zeros(self.n, bool),
        )
        self.plant = Plant(self.params, t0_s=float(t_s), state=st)
        for j in np.flatnonzero(mask):
            self.pulses.pop(int(j), None)

    # --- dynamics --------------------------------------------------------------------------------
    def _commanded(self, t: float) -> np.ndarray:
        v = np.zeros(self.n, int)
        for j, (valve, on, off) in self.pulses.items():
            if on <= t < off:
                v[j] = valve
        return v

    def advance_to(self, t_s: float) -> None:
        """Run the plant up to ``t_s`` [s] with the commanded pulses (the plant adds the dead time).

        Parameters
        ----------
        t_s : float [s]
            The time to advance to (nothing happens at or before the model's time).
        """
        pl = self.plant
        if pl is None or not t_s > pl.t_s:
            return
        cuts = sorted({e for _, on, off in self.pulses.values() for e in (on, off) if pl.t_s < e < t_s})
        for b in [*cuts, float(t_s)]:
            pl.step(self._commanded(pl.t_s + 1e-12), b - pl.t_s)
        self.pulses = {j: q for j, q in self.pulses.items() if q[2] + self.dead[j] > pl.t_s}

    def command(self, j: int, valve: int, t_cmd_s: float, duration_s: float) -> None:
        """Record a pulse sent at ``t_cmd_s`` for ``duration_s`` (it replaces a running one, as in
        the firmware).

        Parameters
        ----------
        j : int
            The actuator (0-based, flat index).
        valve : int
            ``Valve.INFLATE`` (1) or ``Valve.VENT`` (-1).
        t_cmd_s : float [s]
            When the command was sent (before the dead time).
        duration_s : float [s]
            How long the valve stays open.
        """
        self.advance_to(t_cmd_s)
        self.pulses[int(j)] = (int(valve), float(t_cmd_s), float(t_cmd_s) + float(duration_s))
        self._busy = max(self._busy, float(t_cmd_s) + float(duration_s) + float(self.dead[j]))

    def close_all(self, t_s: float) -> None:
        """Every valve commanded closed at ``t_s``.

        Parameters
        ----------
        t_s : float [s]
            When the close command was sent.
        """
        self.advance_to(t_s)
        for j, (valve, on, off) in list(self.pulses.items()):
            if on >= t_s:
                del self.pulses[j]
            elif off > t_s:
                self.pulses[j] = (valve, on, float(t_s))
        if self._busy > t_s:
            self._busy = max((q[2] + self.dead[j] for j, q in self.pulses.items()), default=float(t_s))

    def busy_until(self) -> float:
        """When the last commanded pulse stops (or stopped) acting: its end + dead time, or -inf [s]."""
        return self._busy

    def simulate(self, valve, duration_s, horizon_s: float) -> dict:
        """What pulses sent now (one per actuator) lead to, from the current state.

        Runs two copies of the plant (with and without the pulses) through the pulse ends.
        Only valid when no pulse is in flight.

        Parameters
        ----------
        valve : ndarray (N,) int
        duration_s : ndarray (N,) [s]
        horizon_s : float [s]
            ``L_aim`` is taken this long after each pulse's end (inf: the settled length).

        Returns
        -------
        dict of ndarray (N,) [m]
            ``end``: at the pulse's end (its extremum before creep), ``aim``: ``horizon_s``
            after it, ``inf``: settled, ``free_end``/``free_aim``/``free_inf``: the same
            instants without the pulse, ``y_end``: held elongation at the end.
        """
        valve = np.asarray(valve, int)
        T = np.where(valve != 0, np.asarray(duration_s, float), 0.0)
        st = self._live().state
        on = Plant(self.params, t0_s=0.0, state=st.copy())
        off = Plant(self.params, t0_s=0.0, state=st.copy())
        ends = T + self.dead
        aims = ends + (0.0 if math.isinf(horizon_s) else horizon_s)
        times = sorted({*T[T > 0].tolist(), *ends.tolist(), *(aims.tolist() if math.isfinite(horizon_s) else [])})
        zeros = np.zeros(self.n, int)
        out = {k: np.empty(self.n) for k in ("end", "aim", "free_end", "free_aim", "y_end")}
        t = 0.0
        for e in times:
            cmd = np.where(T > t + 1e-12, valve, 0)
            on.step(cmd, e - t)
            off.step(zeros, e - t)
            t = e
            hit = np.abs(ends - e) < 1e-12
            if hit.any():
                out["end"][hit] = on.lengths_m[hit]
                out["y_end"][hit] = on.state.x_m[hit]
                out["free_end"][hit] = off.lengths_m[hit]
            hit = np.abs(aims - e) < 1e-12
            if hit.any() and math.isfinite(horizon_s):
                out["aim"][hit] = on.lengths_m[hit]
                out["free_aim"][hit] = off.lengths_m[hit]
        out["inf"] = self.rest + (1.0 - self.k) * out["y_end"]  # settled: c = k y
        out["free_inf"] = self.rest + (1.0 - self.k) * st.x_m
        if math.isinf(horizon_s):
            out["aim"], out["free_aim"] = out["inf"], out["free_inf"]
        return out

    def durations_for(self, valve, effect_m, horizon_s: float, max_s: float, rounds: int = 5):
        """Pulse durations (N,) [s] that change the length at the aim time by ``effect_m`` (N,) [m].

        The change is relative to no pulse (L_aim - L_free_aim, creep included). First guess
        from the exponential inverse (:func:`pulse_for_elongation` on the held elongation),
        then ``rounds`` corrections of the elongation goal by the plant's own prediction.

        Parameters
        ----------
        valve : ndarray (N,) int
            ``Valve.INFLATE`` (1), ``Valve.VENT`` (-1) or 0 (no pulse) per actuator.
        effect_m : ndarray (N,) [m]
            The wanted length change at the aim time, relative to no pulse.
        horizon_s : float [s]
            The aim time after each pulse's end (inf: the settled length), as :meth:`simulate`.
        max_s : float [s]
            The longest opening.
        rounds : int
            Corrections on the plant at most.

        Returns
        -------
        T : ndarray (N,) [s]
            0 where ``valve`` is 0; ``max_s`` where the change is beyond one pulse.
        sim : dict
            :meth:`simulate` at ``T``.
        """
        valve = np.asarray(valve, int)
        effect = np.where(valve != 0, np.asarray(effect_m, float), 0.0)
        y0 = self._live().state.x_m.copy()
        y_goal = y0 + effect
        T = np.zeros(self.n)
        sim = None
        for _ in range(rounds):
            for j in np.flatnonzero(valve):
                p = self.params[j]
                pulse = pulse_for_elongation(
                    p.rest_length_mm + y0[j] * 1e3,
                    p.rest_length_mm + y_goal[j] * 1e3,
                    p,
                    max_pulse_s=max_s,
                    settled=False,
                    tolerance_mm=1e-6,
                )
                T[j] = pulse.duration_s if int(pulse.valve) == int(valve[j]) else 0.0
            sim = self.simulate(valve, T, horizon_s)
            got = sim["aim"] - sim["free_aim"]
            err = effect - got
            if np.all(np.abs(err[valve != 0]) < 2e-5):
                break
            dy = sim["y_end"] - y0
            slope = np.clip(np.where(np.abs(dy) > 1e-6, got / np.where(np.abs(dy) > 1e-6, dy, 1.0), 1.0), 0.5, 1.2)
            y_goal = np.clip(y_goal + err / slope, 0.0, self.S * (1 - 1e-6))
        return np.where(valve != 0, np.clip(T, 0.0, max_s), 0.0), sim


class FillBudget:
    """Mirror of the firmware's cumulative-inflation counter, per actuator.

    fill += T_inflate; fill -= T_vent / 3.5; fill >= 0 (protocol/serial/README.md). The firmware
    refuses an ``INF`` that would take the counter past ``fill_max_s``.

    Parameters
    ----------
    n : int
    fill_max_s : float [s]
    """

    def __init__(self, n: int, fill_max_s: float = FILL_MAX_S):
        self.fill_s = np.zeros(n)
        self.fill_max_s = float(fill_max_s)

    def room_s(self) -> np.ndarray:
        """Inflation time left per actuator (N,) [s]."""
        return self.fill_max_s - self.fill_s

    def add(self, j: int, valve: int, duration_s: float) -> None:
        """Count ``duration_s`` [s] of ``valve`` on actuator j (negative: a pulse cut short).

        Parameters
        ----------
        j : int
            The actuator (0-based, flat index).
        valve : int
            ``Valve.INFLATE`` (1) adds to the counter, ``Valve.VENT`` (-1) takes 1/3.5 of it off.
        duration_s : float [s]
            The opening (negative: the part of a pulse that did not run).
        """
        if valve == Valve.INFLATE:
            self.fill_s[j] = max(0.0, self.fill_s[j] + duration_s)
        elif valve == Valve.VENT:
            self.fill_s[j] = max(0.0, self.fill_s[j] - duration_s / VENT_RATIO)

    def sync(self, reported_s) -> None:
        """Take the firmware's reported counters (STA fills) when they are higher.

        Parameters
        ----------
        reported_s : array_like (N,) [s]
            The firmware's counters; ignored unless of shape (N,).
        """
        r = np.asarray(reported_s, float)
        if r.shape == self.fill_s.shape:
            self.fill_s = np.maximum(self.fill_s, r)
