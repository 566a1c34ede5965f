"""The attack trials of docs/safety.md ("Attacks from outside") at their full counts.

- orphaned moves: move, then the operator leaves 0-50 ms later (TCP drop, WebSocket close or
  lease release; every other trial a second client takes the lease and heartbeats naming no
  move): pulses at the robot later than one telemetry period after the leave, moves seen
  running without their operator;
- e-stop, reset, move: e-stop at a random time during a random move, reset 0-1 s later, then a
  move to a reachable target: how many reach it.

Each on a real ``softtwin serve --sim`` in this process (the twin behind a pty).

    python benchmarks/bench_attacks.py [--orphans 200] [--resets 100] [--seed 0] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

_FAULTS = Path(__file__).resolve().parents[1] / "tests" / "faults"
sys.path[:0] = [str(_FAULTS), str(_FAULTS.parent / "server")]

from attack_trials import estop_reset_trials, orphan_move_trials  # noqa: E402
from faults_helpers import ServerThread  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--orphans", type=int, default=200, help="orphaned-move trials (default 200)")
    p.add_argument("--resets", type=int, default=100, help="e-stop / reset / move trials (default 100)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    out: dict = {}
    srv = ServerThread(["--no-record"]).start()
    try:
        if args.orphans:
            t = time.monotonic()
            f = orphan_move_trials(srv, args.orphans, seed=args.seed)
            out["orphans"] = {
                "trials": f.trials,
                "with_pulse_after_leave": f.started,
                "pulses_after_leave_plus_20ms": f.openings_after,
                "ownerless_moves": f.ownerless,
                "latest_pulse_after_leave_ms": round(f.worst_last_pulse_ms, 1),
                "failures": f.failures,
                "wall_s": round(time.monotonic() - t, 1),
            }
        if args.resets:
            t = time.monotonic()
            r = estop_reset_trials(srv, args.resets, seed=args.seed)
            kinds: dict[str, int] = {}
            for _, kind, _msg in r.outcomes:
                kinds[kind] = kinds.get(kind, 0) + 1
            out["estop_reset_move"] = {
                "trials": r.trials,
                "reached": r.reached,
                "outcomes": kinds,
                "not_reached": [o for o in r.outcomes if o[1] != "reached"],
                "wall_s": round(time.monotonic() - t, 1),
            }
    finally:
        srv.stop()
    if args.json:
        print(json.dumps(out))
    else:
        for name, fig in out.items():
            print(name)
            for k, v in fig.items():
                print(f"  {k}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
