"""Server latency: a sensor frame read from the serial port -> the state message sent to every
viewer, with 10 viewers connected, at 50 Hz telemetry.

For each robot (robots/peter.toml, 2 modules; robots/peter-9.toml, 9 modules) this runs the
digital twin behind a real pty in its own process (``python -m softtwin.server.sim``, its
emulated UART at 1 Mbaud so that 9 modules fit in 50 Hz, its transmit buffer large enough for
one cycle), the server in this process on that
port (``softtwin serve --serial PTY``: SerialLink, the full serial path), 10 viewers in a third
process (they read and discard everything), and lets it run.

Measured inside the server (:class:`softtwin.server.latency.LatencyLog`), on ``time.monotonic``:

- **latency**: from the moment the link's reader thread got the bytes of the frame that
  completed a telemetry cycle (``host_t_s`` of the last IMU frame; the firmware sends STA, then
  IMU 1..M) to the moment the *last* of the 10 viewers' copies of the state was written to its
  socket (after ``await ws.send`` returned);
- **age**: the same end, from the *oldest* frame the state carries for the first time (the
  cycle's STA): it adds the time the rest of the cycle spends on the wire (an IMU frame is
  about 45 bytes: 0.45 ms at 1 Mbaud).

The state rate is set to the telemetry rate (``--state-rate 50``): every cycle pushes a state.
Target: p99 latency <= 2 ms.

Alongside (``--reference-ms``, default 0.7: the server's median CPU time per state), a fourth
process wakes at 50 Hz and spends that much CPU time: the wall time it took and how late it woke
are the machine's own floor at that moment, which no server on it can beat.

::

    .venv/bin/python benchmarks/bench_server_latency.py [--seconds 10] [--viewers 10] [--reference-ms 0.7] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))


async def _viewers(url: str, token: str, n: int, seconds: float) -> dict:
    from websockets.asyncio.client import connect

    counts = [0] * n
    stop = time.monotonic() + seconds

    async def one(i: int) -> None:
        async with connect(url, compression=None, max_size=2**22) as ws:
            await ws.send(json.dumps({"type": "hello", "token": token, "role": "viewer", "client": f"bench-{i}"}))
            while time.monotonic() < stop:
                try:
                    m = await asyncio.wait_for(ws.recv(), max(0.01, stop - time.monotonic()))
                except TimeoutError:
                    break
                if m.startswith('{"type":"state"'):
                    counts[i] += 1

    await asyncio.gather(*(one(i) for i in range(n)))
    return {"states": counts, "seconds": seconds}


def viewers_child(argv: list[str]) -> int:
    url, token, n, seconds = argv[0], argv[1], int(argv[2]), float(argv[3])
    print(json.dumps(asyncio.run(_viewers(url, token, n, seconds))), flush=True)
    return 0


def reference_child(argv: list[str]) -> int:
    """The machine's own floor, measured alongside the server: at 50 Hz, wake up (a sleep to
    the next 20 ms tick) and spend ``work_ms`` of CPU time (the server's median per state);
    report the wall time that took and how late the wake-ups were, in ms."""
    import numpy as np

    seconds, work_s = float(argv[0]), float(argv[1]) * 1e-3
    wall, late = [], []
    t_next = time.monotonic() + 0.02
    end = time.monotonic() + seconds
    while t_next < end:
        time.sleep(max(0.0, t_next - time.monotonic()))
        t0 = time.monotonic()
        late.append(t0 - t_next)
        c0 = time.thread_time()
        while time.thread_time() - c0 < work_s:
            pass
        wall.append(time.monotonic() - t0)
        t_next += 0.02
    pct = lambda a, q: float(np.percentile(np.asarray(a) * 1e3, q))  # noqa: E731
    print(
        json.dumps(
            {
                "work_ms": work_s * 1e3,
                "n": len(wall),
                "wall_p50": pct(wall, 50),
                "wall_p99": pct(wall, 99),
                "late_p50": pct(late, 50),
                "late_p99": pct(late, 99),
            }
        ),
        flush=True,
    )
    return 0


def bench_robot(
    robot: Path, viewers: int, seconds: float, warmup_s: float = 1.5, record: bool = True, reference_ms: float = 0.7
) -> dict:
    from softtwin.serve import build_parser, serve_async

    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    twin = subprocess.Popen(
        [sys.executable, "-m", "softtwin.server.sim", "--robot", str(robot), "--baud", "1000000"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    port = twin.stdout.readline().split("port:", 1)[1].strip()
    import tempfile

    rec_dir = tempfile.mkdtemp(prefix="bench-rec-")
    args = build_parser().parse_args(
        [
            "serve",
            "--serial",
            port,
            "--port",
            "0",
            "--robot",
            str(robot),
            *(["--record", rec_dir] if record else ["--no-record"]),
            "--state-rate",
            "50",
            "--log-level",
            "WARNING",
        ]
    )
    box: dict = {}
    ready = threading.Event()

    def run():
        def on_ready(h):
            box["h"] = h
            ready.set()

        asyncio.run(serve_async(args, on_ready))

    t = threading.Thread(target=run, daemon=True)
    t.start()
    assert ready.wait(15), "server did not start"
    h = box["h"]
    svc = h.service
    deadline = time.monotonic() + 10
    while svc.link_api_state != "ready" and time.monotonic() < deadline:
        time.sleep(0.02)
    child = subprocess.Popen(
        [sys.executable, __file__, "--viewers-child", h.ws_url, h.token, str(viewers), str(seconds + warmup_s)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    while len(svc.clients) < viewers and time.monotonic() < deadline + 10:
        time.sleep(0.02)
    time.sleep(warmup_s)
    ref = (
        subprocess.Popen(
            [sys.executable, __file__, "--reference-child", str(seconds), str(reference_ms)],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        if reference_ms > 0
        else None
    )
    svc.latency.clear()
    time.sleep(seconds)
    stats = svc.latency.percentiles_ms((50, 99))
    counts = json.loads(child.communicate(timeout=30)[0])
    reference = json.loads(ref.communicate(timeout=30)[0]) if ref is not None else None
    h.stop()
    t.join(10)
    twin.stdin.close()
    twin.wait(10)
    import shutil

    shutil.rmtree(rec_dir, ignore_errors=True)
    n_states = stats["latency"]["n"]
    return {
        "robot": robot.name,
        "modules": svc.robot.n_modules,
        "viewers": viewers,
        "seconds": seconds,
        "states_per_s": n_states / seconds,
        "latency_ms": stats["latency"],
        "age_ms": stats["age"],
        "cpu_ms": stats["cpu"],
        "wake_ms": stats["wake"],
        "viewer_states_min": min(counts["states"]),
        "loop_longest_gap_ms": svc.watchdog.longest_s * 1e3,
        "load_avg_1min": os.getloadavg()[0],
        "cpus": os.cpu_count(),
        "reference_ms": reference,
    }


def bench_safety(repeats: int = 8) -> dict:
    """E-stop and heartbeat-loss latencies on the twin (``--sim``, in this process), repeated.

    - e-stop: a viewer's ``estop`` sent -> ``ESTOP`` received by the firmware (its input log),
      and -> the first state showing every valve venting (``V``) received by the viewer;
    - heartbeat loss: the operator's last message -> ``CLOSE`` received by the firmware
      (the limit is 500 ms: the figure is the time past it).
    """
    import numpy as np
    from websockets.sync.client import connect

    from softtwin.model.kinematics import Geometry, fk_lengths
    from softtwin.serve import build_parser, serve_async

    args = build_parser().parse_args(["serve", "--sim", "--port", "0", "--no-record", "--log-level", "ERROR"])
    box: dict = {}
    ready = threading.Event()

    def run():
        asyncio.run(serve_async(args, lambda h: (box.setdefault("h", h), ready.set())))

    threading.Thread(target=run, daemon=True).start()
    assert ready.wait(15)
    h = box["h"]
    svc, twin = h.service, h.twin
    while svc.link_api_state != "ready":
        time.sleep(0.02)
    geo = Geometry.of(svc.robot)

    def client(role):
        ws = connect(h.ws_url, compression=None, max_size=2**22).__enter__()
        ws.send(json.dumps({"type": "hello", "token": h.token, "role": role}))
        return ws

    def until(ws, pred, timeout=5.0):
        end = time.monotonic() + timeout
        while True:
            m = json.loads(ws.recv(timeout=max(0.01, end - time.monotonic())))
            if pred(m):
                return m, time.monotonic()

    def twin_rx(verb, t0, timeout=1.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, line in list(twin.lines_in):
                if t >= t0 and line.startswith(verb.encode() + b" "):
                    return t
            time.sleep(0.002)
        return float("nan")

    op, viewer = client("operator"), client("viewer")
    rng = np.random.default_rng(1)
    estop_wire, estop_state, hb = [], [], []
    stop_hb = threading.Event()

    def heartbeats():
        while not stop_hb.wait(0.1):
            op.send('{"type":"heartbeat"}')

    skipped = 0
    for k in range(repeats):
        for j, kind in enumerate(("estop", "heartbeat")):
            until(op, lambda m: m["type"] == "state" and m["valid"] and m["mode"] in ("idle", "stopped"))
            lo, hi = (53e-3, 57e-3) if j == 0 else (47e-3, 50e-3)  # far from where the robot is
            L = rng.uniform(lo, hi, geo.n_actuators)
            target = (fk_lengths(geo, L).p_tip * 1e3).tolist()
            stop_hb.clear()
            hb_thread = threading.Thread(target=heartbeats, daemon=True)
            hb_thread.start()
            op.send(json.dumps({"type": "move", "position_mm": target}))
            until(op, lambda m: m["type"] == "event" and m["kind"] == "move_started")
            time.sleep(0.3)
            if kind == "estop":
                t0 = time.monotonic()
                viewer.send('{"type":"estop"}')
                _, t_state = until(
                    viewer, lambda m: m["type"] == "state" and set(m["valves"]) == {"V"} and svc.t0 + m["t_s"] >= t0
                )  # not one still buffered from before
                estop_wire.append(twin_rx("ESTOP", t0) - t0)
                estop_state.append(t_state - t0)
                stop_hb.set()
                hb_thread.join()
                op.send('{"type":"reset"}')
                until(op, lambda m: m["type"] == "event" and m["kind"] == "reset")
                time.sleep(2.1)  # the e-stop's venting ends (pulse_max)
            else:
                stop_hb.set()
                hb_thread.join()
                t0 = time.monotonic()
                op.send('{"type":"heartbeat"}')
                ev, _ = until(op, lambda m: m["type"] == "event" and m["kind"] != "move_started")
                if ev["kind"] == "operator_lost":
                    hb.append(twin_rx("CLOSE", t0) - t0)
                else:  # the move ended before the silence did
                    skipped += 1
    op.close()
    viewer.close()
    h.stop()

    def st(v):
        a = np.asarray(v) * 1e3
        return {"p50": float(np.median(a)), "max": float(a.max()), "n": int(a.size)}

    return {
        "estop_to_firmware_ms": st(estop_wire),
        "estop_to_vent_state_ms": st(estop_state),
        "heartbeat_close_after_last_message_ms": st(hb),
        "skipped": skipped,
    }


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--viewers-child":
        return viewers_child(argv[1:])
    if argv and argv[0] == "--reference-child":
        return reference_child(argv[1:])
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--viewers", type=int, default=10)
    p.add_argument("--robots", nargs="*", default=["robots/peter.toml", "robots/peter-9.toml"])
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--no-record", action="store_true", help="without the MCAP recording (default: recording, as serve does)"
    )
    p.add_argument(
        "--reference-ms",
        type=float,
        default=0.7,
        metavar="MS",
        help="alongside, a process doing MS of CPU work at 50 Hz measures the machine's own "
        "floor (wall time and wake-up lateness; 0: off)",
    )
    p.add_argument(
        "--safety", type=int, default=0, metavar="N", help="also measure N e-stops and N heartbeat losses on the twin"
    )
    a = p.parse_args(argv)
    results = [
        bench_robot(REPO / r, a.viewers, a.seconds, record=not a.no_record, reference_ms=a.reference_ms)
        for r in a.robots
    ]
    safety = bench_safety(a.safety) if a.safety else None
    if a.json:
        print(json.dumps({"latency": results, "safety": safety}, indent=1))
        return 0
    print(
        f"server latency, frame read -> state sent to all {a.viewers} viewers, 50 Hz telemetry, "
        f"{'no recording' if a.no_record else 'recording to MCAP'} "
        f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)"
    )
    print(
        f"{'robot':16s}{'modules':>8s}{'states/s':>10s}{'p50 ms':>9s}{'p99 ms':>9s}{'max ms':>9s}"
        f"{'age p50':>9s}{'age p99':>9s}{'cpu p50':>9s}{'cpu p99':>9s}{'wake p50':>9s}{'wake p99':>9s}"
    )
    ok = True
    for r in results:
        L, A, C, W = r["latency_ms"], r["age_ms"], r["cpu_ms"], r["wake_ms"]
        print(
            f"{r['robot']:16s}{r['modules']:8d}{r['states_per_s']:10.1f}{L['p50']:9.3f}{L['p99']:9.3f}"
            f"{L['max']:9.2f}{A['p50']:9.3f}{A['p99']:9.3f}{C['p50']:9.3f}{C['p99']:9.3f}"
            f"{W['p50']:9.3f}{W['p99']:9.3f}"
        )
        ok &= L["p99"] <= 2.0
    print("target p99 <= 2 ms:", "met" if ok else "NOT met")
    for r in results:
        ref = r["reference_ms"]
        if ref:
            print(
                f"  meanwhile on this machine ({r['robot']}): {ref['work_ms']:.1f} ms of CPU work every 20 ms took "
                f"p50 {ref['wall_p50']:.2f} / p99 {ref['wall_p99']:.2f} ms of wall time; its wake-ups were late by "
                f"p50 {ref['late_p50']:.2f} / p99 {ref['late_p99']:.2f} ms (the floor any server here shares)"
            )
    if safety:
        e1, e2, hb = (
            safety[k]
            for k in ("estop_to_firmware_ms", "estop_to_vent_state_ms", "heartbeat_close_after_last_message_ms")
        )
        print(
            f"e-stop (n={e1['n']}): ESTOP at the firmware p50 {e1['p50']:.1f} ms, max {e1['max']:.1f} ms; "
            f"state with every valve venting p50 {e2['p50']:.1f} ms, max {e2['max']:.1f} ms (limit 100 ms)"
        )
        print(
            f"heartbeat loss (n={hb['n']}): CLOSE at the firmware p50 {hb['p50']:.1f} ms, max {hb['max']:.1f} ms "
            f"after the operator's last message (limit 500 ms)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
