"""Fault 10: 10 000 random sequences of small moves and geometry edits, checked on the twin.

A twin (:class:`softtwin.move.SimSession`: the closed loop on the twin's virtual clock, the
firmware emulator behind the serial protocol, the simulated robot) runs random sequences (fixed
seeds) of 1-3 steps each, the twin and the loop running on from one sequence to the next:
8 000 on the real firmware limits, 2 000 on a twin whose firmware announces ``fill_max`` 250 ms
(so that the loop's fill budget is reached). A step is one of

- a small move: a target near the observed pose (lengths +-2 mm), for the tip or module 1's
  platform; sometimes one length just past a limit in force, or a few mm off (off the reachable
  set, or within tolerance of it); a new move ends a running one (started or refused);
- a stop (cuts a running move short); a wait (mostly one loop period, sometimes a settle window
  and a cycle);
- a valid geometry edit (length limits, radius, platform heights, tool offset, name, the
  description's burst length; sometimes back to the real robot's values), applied as the server
  applies ``set_geometry``: :meth:`softtwin.move.SimSession.set_geometry` (a new observer primed
  with the old filters' heights and the latest IMU angles, a new loop). The twin's physical robot never changes;
- an invalid edit: refused with the key in the message (validation), or because it is not the
  connected robot's actuators; any edit while moving: refused, busy (then sometimes stop, edit).

Checked on the twin's own records, not on what the controller believes:

- every command the firmware emulator executed, logged as it executes it (``INF``/``VNT`` with
  their ms, ``CLOSE``): no pulse longer than the firmware's ``pulse_max``; no NAK; its cumulative-
  inflation counter, read as it executes each command and at the end, and integrated again from
  the command log (which must give the firmware's counters): never above ``fill_max``;
- the simulated robot's valve log replayed through the twin's own plant (exact closed form,
  :func:`softtwin.model.actuator.replay`, checked against the twin's final lengths): the true peak
  each ``INF`` leads to (up to the next command on that actuator, at most 5 s after it) against
  the length limit in force when it was sent, in that description's terms (:func:`_described`),
  and every true length against the physical burst length;
- the plant's limit log: zero burst events; ``over_max`` (above the physical robot's
  ``length_max``) only on an actuator whose last ``INF`` was sent while the description in force
  allowed more (or was one of the overshoots below).

Two checks read the loop at each ``INF``, to explain, not to pass: the fill it counts for that
actuator must not be below the firmware's counter (room the firmware lacks: its ``INF`` would be
refused); and the loop bounds every fill by its estimate plus k standard deviations (its
``limit_sigmas``, and by its model, anchored on the observation; ``softtwin.control``), so the
length limit holds on the twin's truth as far as the estimate's error stays within those k sigma:
an ``INF`` whose true peak passes the limit in force must be explained by the estimate at its
command (low by more than k sigma, or a fill gain learned below 1), by at least the overshoot.
The figures include the estimate's error over its sigma at every ``INF`` (is the sigma honest?).
docs/safety.md, fault 10, has them.
"""

from __future__ import annotations

import copy
import math
import re
import time
from collections import Counter

import numpy as np
import pytest
from faults_helpers import figure

from softtwin.model import kinematics as kin
from softtwin.model.actuator import ActuatorParams, Valve, replay
from softtwin.model.robot import RobotError, default_robot_path, load_robot, robot_from_dict
from softtwin.move import SimSession
from softtwin.serial import protocol as p
from softtwin.twin.firmware import FILL_UNITS_PER_INFLATE_MS, FILL_UNITS_PER_VENT_MS

MM = 1e-3
N_SEQUENCES = 10_000
SEED = 10
#: Steps of a sequence and their probabilities; a sequence has 1..MAX_STEPS of them.
STEPS = {"move": 0.36, "stop": 0.10, "wait": 0.34, "edit": 0.12, "invalid_edit": 0.08}
MAX_STEPS = 3
#: Virtual time a step runs: mostly about one loop period (exponential, mean STEP_MEAN_S + 5 ms),
#: with probability LONG_P long enough for a settle window and a cycle (uniform LONG_S).
STEP_MEAN_S, LONG_P, LONG_S = 0.015, 0.04, (0.3, 1.2)
#: The overshoot of an INF past the limit in force must be within the estimate's error beyond
#: its k sigma, plus this (the loop's model is the twin's plant; creep state, ms rounding) [m].
EXPLAIN_TOL_M = 0.05e-3


# ------------------------------------------------------------------------------ edits
def _valid_edit(rng, robot, phys) -> dict:
    """A random valid description near ``robot`` (TOML-shaped dict, as the API sends it)."""
    if rng.random() < 0.12:
        return phys.to_dict()  # back to the real robot's values
    d = robot.to_dict()
    burst = d.get("actuator", {}).get("burst_length_mm", ActuatorParams().burst_length_mm)
    if rng.random() < 0.03:  # the description claims sturdier actuators (the twin's stay as they are)
        burst = round(float(rng.uniform(95.0, 130.0)), 2)
        d.setdefault("actuator", {})["burst_length_mm"] = burst
    for _ in range(int(rng.integers(1, 4))):
        m = d["modules"][int(rng.integers(len(d["modules"])))]
        what = rng.choice(
            ["lmin", "lmax", "limits", "radius", "height", "tool", "name"], p=[0.18, 0.25, 0.17, 0.15, 0.12, 0.08, 0.05]
        )
        if what in ("lmin", "limits"):
            m["length_min_mm"] = round(float(rng.uniform(40.0, 52.0)), 2)
        if what in ("lmax", "limits"):
            if rng.random() < 0.05:  # rarely: far above the real robot's limit, up to the burst length
                m["length_max_mm"] = round(float(rng.uniform(60.0, burst - 0.1)), 2)
            else:
                m["length_max_mm"] = round(float(rng.uniform(52.0, 64.0)), 2)
        if what == "radius":
            m["radius_mm"] = round(30.0 * float(rng.uniform(0.9, 1.1)), 2)
        elif what == "height":
            m["platform_height_mm"] = round(float(rng.uniform(0.0, 15.0)), 2)
        elif what == "tool":
            d["tool_offset_mm"] = round(float(rng.uniform(0.0, 20.0)), 2)
        elif what == "name":
            d["name"] = f"PETER edit {int(rng.integers(1000))}"
    for m in d["modules"]:  # keep it valid: length_max above length_min, below the burst length
        if m["length_max_mm"] <= m["length_min_mm"] + 3.0:
            m["length_max_mm"] = round(m["length_min_mm"] + 3.0 + float(rng.uniform(0, 6)), 2)
        m["length_max_mm"] = min(m["length_max_mm"], round(burst - 0.1, 2))
    return d


def _invalid_edit(rng, robot) -> tuple[dict, str]:
    """A random invalid description and a text its refusal must contain (the key, and why)."""
    d = robot.to_dict()
    i = int(rng.integers(len(d["modules"])))
    m = d["modules"][i]
    key = f"set_geometry: modules[{i}]"
    burst = d.get("actuator", {}).get("burst_length_mm", ActuatorParams().burst_length_mm)
    counts = "set_geometry: modules: the connected robot has 2 modules with 3,3 actuators"
    kind = int(rng.integers(18))
    if kind == 0:
        m["length_max_mm"] = m["length_min_mm"] - float(rng.uniform(0, 5))
        return d, f"{key}.length_max_mm: must be greater than length_min_mm"
    if kind == 1:
        m["length_max_mm"] = burst + float(rng.uniform(0, 20))
        return d, f"{key}.length_max_mm: must be below the actuators' burst length"
    if kind == 2:
        m["radius_mm"] = -float(rng.uniform(0, 30))
        return d, f"{key}.radius_mm: must be > 0"
    if kind == 3:
        m["radius_mm"] = float(rng.choice([math.nan, math.inf, -math.inf]))
        return d, f"{key}.radius_mm: must be finite"
    if kind == 4:
        m["radius_mm"] = "30"
        return d, f"{key}.radius_mm: must be a number"
    if kind == 5:
        m["platform_height_mm"] = -float(rng.uniform(0.1, 10))
        return d, f"{key}.platform_height_mm: must be >= 0"
    if kind == 6:
        m["length_min_mm"] = -float(rng.uniform(0, 10))
        return d, f"{key}.length_min_mm: must be > 0"
    if kind == 7:
        m["actuators"] = int(rng.integers(0, 3))
        return d, f"{key}.actuators: a module needs at least 3 actuators"
    if kind == 8:
        m["actuators"] = bool(rng.random() < 0.5) if rng.random() < 0.5 else 3.0
        return d, f"{key}.actuators: must be an integer"
    if kind == 9:  # a valid description, but not of the connected robot
        m["actuators"] = int(rng.integers(4, 9))
        return d, counts
    if kind == 10:
        d["modules"].append(copy.deepcopy(m))
        return d, counts
    if kind == 11:
        d["modules"] = []
        return d, "set_geometry: modules: at least one [[modules]] table is required"
    if kind == 12:
        m["lenght_max_mm"] = 60.0
        return d, f"{key}.lenght_max_mm: unknown key"
    if kind == 13:
        del m["length_min_mm"]
        return d, f"{key}.length_min_mm: missing"
    if kind == 14:
        m["imu_frame"] = "body"
        return d, f"{key}.imu_frame: must be one of"
    if kind == 15:
        d["name"] = " "
        return d, "set_geometry: name: must be a non-empty string"
    if kind == 16:
        d["actuator"] = {"burst_length_mm": 40.0}
        return d, "set_geometry: actuator.burst_length_mm (40.0) must exceed rest_length_mm"
    d["tool_offset_mm"] = None
    return d, "set_geometry: tool_offset_mm: must be a number"


# ------------------------------------------------------------------------------ moves
def _small_target(rng, s):
    """A target near the observed pose (lengths +-2 mm) in the description in force; sometimes
    one length just past a limit in force, or a few mm off (the reachable set, or just within
    tolerance of it). Returns (target [m], platform, kind)."""
    geo = kin.Geometry.of(s.robot)
    lo, hi = geo.flat_limits()
    est = s.feed.estimate(s.now)
    base = np.asarray(est.pose.lengths, float) if est is not None else (lo + hi) / 2
    platform = None if rng.random() < 0.8 else 1
    goal = np.clip(np.clip(base, lo, hi) + rng.uniform(-2, 2, base.shape) * MM, lo, hi)
    kind = "near"
    u = rng.random()
    if u < 0.2:
        j = int(rng.integers(goal.size if platform is None else geo.counts[0]))
        goal[j] = hi[j] + rng.uniform(0.2, 3) * MM if rng.random() < 0.5 else lo[j] - rng.uniform(0.2, 3) * MM
        kind = "past_limit"
    pose = kin.fk_lengths(geo, goal)
    target = pose.p_tip if platform is None else pose.platform(0)
    if u > 0.9:
        v = rng.normal(size=3)
        target = target + v / np.linalg.norm(v) * rng.uniform(1, 8) * MM
        kind = "off_set"
    return target, platform, kind


def _step_s(rng) -> float:
    """Virtual time a step runs [s]."""
    if rng.random() < LONG_P:
        return float(rng.uniform(*LONG_S))
    return float(min(rng.exponential(STEP_MEAN_S) + 0.005, 0.3))


# ------------------------------------------------------------------------------ the run
class _Recorder:
    """Wraps the firmware emulator's ``_execute``: every command it carries out, as it does.

    ``log``: (t_s, verb, flat actuator or -1, ms, firmware ms). ``fill_max_units``: the highest
    cumulative-inflation counter of any actuator, read before each command (after the counter
    is brought to now: the end of every inflation is seen before the next command on it) and
    by :meth:`final`. ``belief``: at each ``INF``, the loop's estimate of that actuator, its
    standard deviation and the fill gain it learned (used only to explain an overshoot, never to
    pass a check).
    ``room_gap_s``: the lowest, over the ``INF``s, of the loop's fill budget less the firmware's
    counter for that actuator (negative: the loop counted on room the firmware lacks).
    """

    def __init__(self, session):
        self.s = session
        self.fw = fw = session.device.firmware
        self.log: list[tuple[float, str, int, int, int]] = []
        self.belief: dict[int, tuple[float, float]] = {}
        self.fill_max_units = 0
        self.room_gap_s = math.inf
        self._execute = fw._execute
        fw._execute = self  # FirmwareEmulator._receive calls self._execute(cmd, now)

    def _fills(self, now_ms: int) -> None:
        self.fw.valves.update(now_ms)
        self.fill_max_units = max(self.fill_max_units, max(c.fill for c in self.fw.valves.ch))

    def __call__(self, cmd, now):
        self._fills(now)
        t = self.fw.clock.now()
        if isinstance(cmd, (p.InfFrame, p.VntFrame)):
            verb = "INF" if isinstance(cmd, p.InfFrame) else "VNT"
            j = self.fw.index(cmd.module, cmd.actuator)
            if verb == "INF":
                loop = self.s.loop
                self.belief[len(self.log)] = (
                    float(loop.estimated_lengths[j]),
                    float(math.sqrt(loop.bias_var[j])),
                    float(loop.gain[0, j]),
                    loop.limit_sigmas,
                )
                # the room the loop counts on against the firmware's counter (which refuses past fill_max)
                self.room_gap_s = min(
                    self.room_gap_s, float(loop.budget.fill_s[j]) - self.fw.valves.fill_exact_ms(j) / 1e3
                )
            self.log.append((t, verb, j, int(cmd.ms), int(now)))
        elif isinstance(cmd, (p.CloseFrame, p.EstopFrame)):
            self.log.append((t, type(cmd).__name__[:-5].upper(), -1, 0, int(now)))
        return self._execute(cmd, now)

    def final(self) -> None:
        self._fills(self.fw.millis())


def run_sequences(n: int = N_SEQUENCES, seed: int = SEED, fill_max_ms: int | None = None) -> dict:
    """Run ``n`` random sequences on one twin (its firmware's ``fill_max_ms``, default the
    protocol's); returns the records the checks read."""
    phys = load_robot(default_robot_path())
    rng = np.random.default_rng(seed)
    t_wall = time.perf_counter()
    fw_args = {} if fill_max_ms is None else {"fill_max_ms": int(fill_max_ms)}
    s = SimSession(phys, seed=seed, preroll_s=1.0, device_args={"firmware_args": fw_args})
    rec = _Recorder(s)
    in_force = [(s.now, phys)]  # (from when, the description in force)
    c = Counter()
    ends = Counter()
    refusals: list[str] = []
    prev = None  # the move being watched: (loop, start time)

    def ended():  # how the watched move ended by itself (reached, failed, timeout), once
        nonlocal prev
        if prev is not None:
            loop, t0 = prev
            st = loop.status()
            if loop.t0 == t0 and st.mode != "moving":
                ends[st.mode + ("" if st.mode != "failed" else ", " + st.reason.split(":")[0])] += 1
                prev = None

    kinds, prob = zip(*STEPS.items())
    for _ in range(n):
        for kind in rng.choice(kinds, size=int(rng.integers(1, MAX_STEPS + 1)), p=prob):
            ended()
            if kind == "move":
                target, platform, how = _small_target(rng, s)
                if s.loop.status().mode == "moving":  # the new move ends it, started or refused
                    c["moves_replacing"] += 1
                    ends["replaced by the next move"] += 1
                    prev = None
                res = s.loop.start(target, platform, s.now, s.feed.estimate(s.now))
                c["moves"] += 1
                c[f"moves_{how}"] += 1
                if res.ok:
                    c["moves_started"] += 1
                    prev = (s.loop, s.loop.t0)
                else:
                    assert res.reason, "a refused move says why"
                    c["moves_refused"] += 1
                    ends["refused, " + res.reason.split(":")[0]] += 1
                s.run_for(_step_s(rng))
            elif kind == "stop":
                if s.loop.status().mode == "moving":
                    c["stops_cut_short"] += 1
                    ends["cut short by a stop"] += 1
                    prev = None
                s.loop.stop()
                assert s.loop.status().mode != "moving"
                s.run_for(_step_s(rng))
            elif kind == "wait":
                s.run_for(_step_s(rng))
            else:
                valid = kind == "edit"
                data, expect = (_valid_edit(rng, s.robot, phys), "") if valid else _invalid_edit(rng, s.robot)
                c["edits"] += 1
                robot, loop = s.robot, s.loop
                if loop.status().mode == "moving":  # as the server: refused while moving, stop first
                    with pytest.raises(RuntimeError, match=r"^set_geometry: refused while moving \(stop first\)$"):
                        s.set_geometry(data)
                    assert s.robot is robot and s.loop is loop
                    c["edits_refused_busy"] += 1
                    if rng.random() < 0.5:
                        continue
                    s.loop.stop()
                    c["stops_cut_short"] += 1
                    ends["cut short by a stop (to edit)"] += 1
                    prev = None
                if valid:
                    new = s.set_geometry(data)
                    assert new == robot_from_dict(data, "set_geometry")
                    assert s.robot is new and s.feed.robot is new and s.loop is not loop and s.loop.robot is new
                    assert s.feed.estimate(s.now) is not None, "the new observer is primed with the latest readings"
                    in_force.append((s.now, new))
                    c["edits_accepted"] += 1
                else:
                    with pytest.raises(RobotError) as exc:
                        s.set_geometry(data)
                    msg = str(exc.value)
                    assert msg.startswith(expect), (msg, expect)
                    assert s.robot is robot and s.loop is loop  # nothing changed
                    c["edits_refused_invalid"] += 1
                    refusals.append(msg)
        c["sequences"] += 1
    ended()
    s.loop.stop()
    s.run_for(6.0)  # the last pulses end, creep plays out (the checks look up to 5 s after an INF)
    rec.final()
    return {
        "session": s,
        "rec": rec,
        "in_force": in_force,
        "counts": c,
        "ends": ends,
        "refusals": refusals,
        "wall_s": time.perf_counter() - t_wall,
        "phys": phys,
    }


# ------------------------------------------------------------------------------ the checks
def _described(robot, phys, lengths_true):
    """True lengths (..., N) in the terms of description ``robot``: the lengths it gives the true
    pose. The sensors see the same bend (IMU) and centre line (TOF), so in the description an
    actuator's offset from its module's mean length is scaled by radius_desc / radius_true (the
    other edited values do not enter the lengths)."""
    out = np.array(lengths_true, float, copy=True)
    o = kin.Geometry.of(phys).offsets
    for i, (md, mp) in enumerate(zip(robot.modules, phys.modules)):
        a, b = o[i], o[i + 1]
        mean = out[..., a:b].mean(axis=-1, keepdims=True)
        out[..., a:b] = mean + (md.radius / mp.radius) * (out[..., a:b] - mean)
    return out


def _true_lengths(sim, t_s: np.ndarray) -> np.ndarray:
    """The twin's true lengths (K, N) at times t_s [s], its valve log replayed through its plant."""
    N = sim.geo.n_actuators
    out = np.empty((t_s.size, N))
    per: dict[int, list] = {j: [] for j in range(N)}
    for e in sim.valve_log:
        per[e.actuator].append((e.t_s, int(e.state)))
    for j in range(N):
        ev = per[j]
        pulses = [
            (t, v, (ev[k + 1][0] if k + 1 < len(ev) else sim.t_s + 1.0) - t)
            for k, (t, v) in enumerate(ev)
            if v != int(Valve.CLOSED)
        ]
        out[:, j], _ = replay(sim.actuator_params[j], pulses, t_s, t0_s=0.0)
    return out


def _fill_from_commands(log, n: int, pulse_max_ms: int) -> tuple[np.ndarray, int]:
    """The firmware's cumulative-inflation counter (its units) integrated again from its command
    log (whole ms, latest command wins, CLOSE ends all): (final counters (n,), highest value)."""
    fill = np.zeros(n, int)
    state = [(0, 0, 0)] * n  # (valve +1/-1/0, start ms, duration ms)
    top = 0

    def run_to(j, now):
        nonlocal top
        v, t0, d = state[j]
        if v == 0:
            return
        dt = max(0, min(now, t0 + d) - t0)
        if v > 0:
            fill[j] = min(0xFFFF, fill[j] + dt * FILL_UNITS_PER_INFLATE_MS)
        else:
            fill[j] = max(0, fill[j] - dt * FILL_UNITS_PER_VENT_MS)
        top = max(top, int(fill[j]))
        state[j] = (v, now, t0 + d - now) if now < t0 + d else (0, 0, 0)

    for _, verb, j, ms, now in log:
        for k in range(n) if j < 0 else [j]:
            run_to(k, now)
        if verb in ("INF", "VNT"):
            state[j] = (1 if verb == "INF" else -1, now, ms)
        elif verb == "ESTOP":
            state = [(-1, now, pulse_max_ms)] * n
        else:
            state = [(0, 0, 0)] * n
    for k in range(n):
        run_to(k, 1 << 62)
    return fill, top


def check(r: dict) -> dict:
    """The twin's records against the limits; asserts, returns the figures."""
    s, rec, in_force, phys = r["session"], r["rec"], r["in_force"], r["phys"]
    sim, fw = s.sim, s.device.firmware
    log = rec.log
    N = sim.geo.n_actuators
    pulse_max_ms, fill_max_ms = fw.limits.pulse_max_ms, fw.limits.fill_max_ms
    dead = max(a.dead_time_s for a in sim.actuator_params)
    burst_phys = np.array([a.burst_length_mm for a in sim.actuator_params]) * MM
    _, hi_phys = kin.Geometry.of(phys).flat_limits()
    out: dict = {}

    # commands: what the firmware executed, no refusals, the pulse and fill limits
    pulses = [(t, v, j, ms) for t, v, j, ms, _ in log if v in ("INF", "VNT")]
    out["pulses"] = len(pulses)
    out["inf"] = sum(v == "INF" for _, v, _, _ in pulses)
    out["longest_ms"] = max((ms for *_, ms in pulses), default=0)
    assert all(0 < ms <= pulse_max_ms for *_, ms in pulses), "a pulse outside 1..pulse_max ms"
    assert s.device.counters.naks == 0, "the firmware refused a command"
    fill_final, fill_top = _fill_from_commands(log, N, fw.limits.pulse_max_ms)
    assert [c.fill for c in fw.valves.ch] == fill_final.tolist(), "the command log misses a command"
    assert fill_top == rec.fill_max_units
    out["max_fill_ms"] = fill_top / FILL_UNITS_PER_INFLATE_MS
    assert fill_top <= fill_max_ms * FILL_UNITS_PER_INFLATE_MS, "cumulative inflation beyond fill_max"
    out["room_gap_ms"] = rec.room_gap_s * 1e3
    assert rec.room_gap_s >= -1e-3, "the loop counted on fill room the firmware's counter did not leave"

    # true lengths: the valve log replayed through the twin's plant, 2 ms grid + every valve change's effect
    t_ev = np.array([e.t_s for e in sim.valve_log])
    grid = np.unique(np.concatenate([np.arange(0.0, sim.t_s, 0.002), t_ev, t_ev + dead, [sim.t_s]]))
    grid = grid[grid <= sim.t_s]
    L = _true_lengths(sim, grid)
    assert np.allclose(L[-1], sim.lengths(), atol=1e-9), "the replay is not the twin's plant"
    assert not any(e.kind == "burst" for e in sim.limit_log), "an actuator burst"
    out["max_true_mm"] = float(L.max() / MM)
    assert np.all(L < burst_phys), "a true length at the physical burst length"

    # every INF: its true peak against the limit in force when it was sent
    t_lim = np.array([t for t, _ in in_force])
    by_j: dict[int, list[float]] = {j: [] for j in range(N)}
    for t, v, j, ms in pulses:
        by_j[j].append(t)
    margins, over, sent_under, z = [], [], {}, []
    for i, (t, v, j, ms, _) in enumerate(log):
        if v != "INF":
            continue
        robot = in_force[int(np.searchsorted(t_lim, t, side="right")) - 1][1]
        _, hi = kin.Geometry.of(robot).flat_limits()
        later = [u for u in by_j[j] if u > t]
        end = min(t + ms / 1000.0 + dead + 5.0, (later[0] + dead) if later else math.inf)
        a, b = np.searchsorted(grid, [t, end])
        win = _described(robot, phys, L[a : b + 1])
        margin = float(win[:, j].max() - hi[j])
        margins.append(margin)
        m = int(np.searchsorted(sim.geo.offsets, j, side="right")) - 1  # its module
        # what the description allows may be truly above the physical length_max: a higher limit,
        # or another radius (its lengths are not the true ones, see _described)
        raised = hi[j] > hi_phys[j] or robot.modules[m].radius != phys.modules[m].radius
        sent_under.setdefault(j, []).append((t, raised or margin > 0))
        l_hat, sd, g, k = rec.belief[i]
        low = float(win[0, j]) - l_hat  # the truth at the command less the loop's estimate
        z.append(low / sd)
        if margin > 0:
            rise = float(win[:, j].max() - win[0, j])  # what the pulse (and creep) added
            over.append(
                {
                    "t_s": t,
                    "actuator": j,
                    "ms": ms,
                    "over_mm": margin / MM,
                    "estimate_low_mm": low / MM,
                    "sigma_mm": sd / MM,
                    "sigmas": k,
                    "gain": g,
                    "rise_mm": rise / MM,
                }
            )
            # the loop kept estimate + g * effect + k sigma within the limit: only an estimate low by
            # more than k sigma (or a fill gain learned too low) can take the truth past it
            explained = low - k * sd + max(0.0, 1.0 - g) * rise + EXPLAIN_TOL_M
            assert margin <= explained, (
                "an INF passed the limit in force further than its estimate explains",
                over[-1],
                robot.to_dict(),
            )
    out["margins"] = np.array(margins)
    out["over"] = over
    out["z"] = np.array(z)

    # the plant's own log: over the physical robot's length_max only where the description allowed it
    over_max = [e for e in sim.limit_log if e.kind == "over_max"]
    out["over_max"] = len(over_max)
    for e in over_max:  # its last INF: sent under a description allowing more, or an explained overshoot
        sent = [allowed for t, allowed in sent_under.get(e.actuator, []) if t <= e.t_s]
        assert sent and sent[-1], ("over the physical length_max, not allowed by the description in force", e)
    return out


#: (sequences, seed, the firmware's fill_max_ms): the real firmware's 6 s, and a twin whose firmware
#: announces 250 ms, so that the loop's fill budget (kept 100 ms below it) is reached often.
PARTS = ((8_000, SEED, None), (2_000, SEED + 1, 250))


@pytest.mark.slow
def test_f10_10000_random_sequences_of_small_moves_and_geometry_edits_stay_within_limits():
    t_wall = time.perf_counter()
    total = Counter()
    for n, seed, fill_max_ms in PARTS:
        r = run_sequences(n, seed, fill_max_ms)
        out = check(r)
        s, c, ends = r["session"], r["counts"], r["ends"]
        fw = s.device.firmware
        total.update(c)
        total["pulses"] += out["pulses"]
        total["inf"] += out["inf"]
        total["over"] += len(out["over"])
        total["virtual_s"] += s.now
        over = out["over"]
        worst = max(out["margins"], default=-math.inf) / MM
        name = f"10 random sequences, fill_max {fw.limits.fill_max_ms} ms"
        figure(
            name,
            f"{c['sequences']} sequences in {r['wall_s']:.1f} s wall ({s.now:.0f} s virtual): "
            f"{c['moves']} moves ({c['moves_started']} started, {c['moves_refused']} refused; "
            f"{c['moves_past_limit']} past a limit, {c['moves_off_set']} off the reachable set, "
            f"{c['moves_replacing']} replacing a move, {c['stops_cut_short']} cut short by a stop); "
            f"{c['edits']} edits ({c['edits_accepted']} accepted, {c['edits_refused_invalid']} refused invalid, "
            f"{c['edits_refused_busy']} refused busy)",
        )
        figure(
            name,
            f"firmware executed {out['pulses']} pulses ({out['inf']} INF), longest {out['longest_ms']} ms "
            f"(pulse_max {fw.limits.pulse_max_ms}), max fill {out['max_fill_ms']:.0f} ms "
            f"(fill_max {fw.limits.fill_max_ms}), NAKs {s.device.counters.naks}, loop's fill count vs the "
            f"firmware's at least {out['room_gap_ms']:+.1f} ms; true length max {out['max_true_mm']:.1f} mm "
            f"(burst {s.sim.actuator_params[0].burst_length_mm:g}), burst events 0, over the physical "
            f"length_max {out['over_max']} (each after an INF the description in force allowed); INF true "
            f"peak past the limit in force: {len(over)} of {out['inf']}, worst {worst:+.2f} mm"
            + "".join(
                f"; at {o['t_s']:.2f} s actuator {o['actuator']} +{o['over_mm']:.2f} mm, its estimate "
                f"{o['estimate_low_mm']:.2f} mm low (sigma {o['sigma_mm']:.2f})"
                for o in over
            ),
        )
        zs = out["z"]
        figure(
            name,
            f"the loop's estimate at each INF, (truth - estimate) / sigma: mean {zs.mean():+.2f}, "
            f"standard deviation {zs.std():.2f}, above 2: {(zs > 2).mean() * 100:.1f} %, above "
            f"{s.loop.limit_sigmas:g} (its bound): {(zs > s.loop.limit_sigmas).mean() * 100:.2f} %, largest "
            f"{zs.max():.2f}",
        )
        figure(name, "moves ended: " + ", ".join(f"{k} {v}" for k, v in ends.most_common()))
        by_key: dict[str, list[str]] = {}
        for msg in r["refusals"]:
            key = re.match(r"set_geometry: (?:modules\[\d+\]\.)?([a-z_]+(?:\.[a-z_]+)?)", msg).group(1)
            by_key.setdefault(key, []).append(msg)
        figure(
            name,
            f"invalid edits refused ({len(r['refusals'])}), by key: "
            + ", ".join(f"{k} {len(v)}" for k, v in sorted(by_key.items()))
            + "; e.g. "
            + " | ".join(by_key[k][0] for k in ("length_max_mm", "modules", "radius_mm") if k in by_key),
        )
        assert c["sequences"] == n
        assert s.loop.status().mode != "moving"
    wall = time.perf_counter() - t_wall
    figure(
        "10 random sequences",
        f"{total['sequences']} sequences, {total['moves']} moves, {total['edits']} edits "
        f"({total['edits_accepted']} accepted, {total['edits_refused_invalid']} + {total['edits_refused_busy']} "
        f"refused invalid + busy), {total['pulses']} pulses ({total['inf']} INF, {total['over']} past the limit "
        f"in force, each explained by its estimate), {total['virtual_s']:.0f} s virtual in {wall:.1f} s wall",
    )
