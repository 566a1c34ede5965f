"""Latency samples of the state path (frame read -> state sent to every client)."""

from __future__ import annotations

import collections
import math
import time

import numpy as np

__all__ = ["LatencyLog"]


class LatencyLog:
    """Latency samples of the state path, on ``time.monotonic``.

    For every state pushed by telemetry, ``add_probe`` opens a sample with two times: the
    arrival of the frame that completed it (the link's reader thread got its bytes:
    ``host_t_s``) and of the oldest frame it carries that no earlier state carried. Each
    client's sender reports when its copy has been written to the socket; the sample is closed
    when the last client's copy is out. So ``latency`` = newest frame read -> state sent to
    every client, ``age`` = oldest new frame read -> the same instant (it includes the time the
    rest of the telemetry cycle took on the wire). Bounded: the newest ``maxlen`` samples.

    Parameters
    ----------
    maxlen : int
        samples kept per series.
    """

    def __init__(self, maxlen: int = 100000) -> None:
        self.latency: collections.deque = collections.deque(maxlen=maxlen)
        self.age: collections.deque = collections.deque(maxlen=maxlen)
        self.cpu: collections.deque = collections.deque(maxlen=maxlen)
        self.wake: collections.deque = collections.deque(maxlen=maxlen)
        self._open: dict[float, list] = {}
        self.cpu0 = 0.0  # event-loop thread CPU time when the current telemetry burst came in
        self.t_drain = 0.0  # monotonic time the loop started on the current burst

    def clear(self) -> None:
        self.latency.clear()
        self.age.clear()
        self.cpu.clear()
        self.wake.clear()

    def add_probe(self, probe_t: float, oldest_t: float, n_clients: int) -> None:
        """Open a sample: a state went to the clients' queues.

        Parameters
        ----------
        probe_t : float [s]
            arrival of the frame that completed the state (its key).
        oldest_t : float [s]
            arrival of the oldest frame it carries that no earlier state carried.
        n_clients : int
            clients it was queued for (0: no sample).
        """
        if n_clients > 0:
            self.wake.append(max(0.0, self.t_drain - probe_t))
            self._open[probe_t] = [n_clients, 0.0, oldest_t, self.cpu0]
            if len(self._open) > 1000:  # clients that never send: forget the oldest
                for k in list(self._open)[:500]:
                    del self._open[k]

    def sent(self, probe_t: float, sent_t: float) -> None:
        """One client's copy of a state is written to its socket.

        Parameters
        ----------
        probe_t : float [s]
            the sample's key (:meth:`add_probe`).
        sent_t : float [s]
            when the copy was written.
        """
        entry = self._open.get(probe_t)
        if entry is None:
            return
        entry[0] -= 1
        entry[1] = max(entry[1], sent_t)
        if entry[0] <= 0:
            del self._open[probe_t]
            self.latency.append(entry[1] - probe_t)
            self.age.append(entry[1] - entry[2])
            self.cpu.append(time.thread_time() - entry[3])

    @staticmethod
    def _pct(values, qs) -> dict:
        a = np.asarray(values, float) * 1e3
        if a.size == 0:
            return {f"p{q}": math.nan for q in qs} | {"n": 0, "max": math.nan}
        return {f"p{q}": float(np.percentile(a, q)) for q in qs} | {"n": int(a.size), "max": float(a.max())}

    def percentiles_ms(self, qs=(50, 99)) -> dict[str, dict]:
        """``{"latency": {"p50", "p99", "max", "n"}, "age": {...}, "cpu": {...}, "wake": {...}}``
        in ms.

        ``cpu``: CPU time of the event-loop thread from the burst's arrival to the last send
        (observer, state, JSON, every client's send): the part that does not depend on how
        busy the machine is. ``wake``: from the frame's read to the loop starting on it (the
        thread hand-over).

        Parameters
        ----------
        qs : sequence of float
            percentiles, 0..100.
        """
        return {
            "latency": self._pct(self.latency, qs),
            "age": self._pct(self.age, qs),
            "cpu": self._pct(self.cpu, qs),
            "wake": self._pct(self.wake, qs),
        }
