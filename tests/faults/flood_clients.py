"""Clients for the e-stop flood test, in a process of their own (the server's GIL stays the
server's): ``python flood_clients.py URL TOKEN VIEWERS RATE_HZ SECONDS``.

Connects an operator and ``VIEWERS`` viewers, each reading everything it is sent; viewer 0
sends ``estop`` at ``RATE_HZ`` for ``SECONDS``. Prints one JSON object: per client whether the
server closed it, the messages and the ``estop`` events it received.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time

from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed


async def _client(
    url: str, token: str, role: str, name: str, out: dict, stop: asyncio.Event, ready: asyncio.Event | None = None
) -> None:
    rec = out.setdefault(name, {"closed": None, "messages": 0, "estop_events": 0})
    async with connect(url, max_size=2**22, compression=None) as ws:
        await ws.send(json.dumps({"type": "hello", "token": token, "role": role, "client": name}))
        if ready is not None:
            ready.set()
        try:
            while not stop.is_set():
                try:
                    text = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    if role == "operator":
                        await ws.send('{"type":"heartbeat"}')
                    continue
                rec["messages"] += 1
                if '"kind":"estop"' in text:
                    rec["estop_events"] += 1
        except ConnectionClosed as e:
            rec["closed"] = f"{e.rcvd.code if e.rcvd else None} {e.rcvd.reason if e.rcvd else 'no close frame'}"


async def _flood(url: str, token: str, rate_hz: float, seconds: float, out: dict) -> None:
    async with connect(url, compression=None) as ws:
        await ws.send(json.dumps({"type": "hello", "token": token, "role": "viewer", "client": "flooder"}))
        t0 = time.monotonic()
        sent = 0
        while time.monotonic() - t0 < seconds:
            due = int((time.monotonic() - t0) * rate_hz) - sent
            for _ in range(max(0, due)):
                await ws.send('{"type":"estop"}')
                sent += 1
            await asyncio.sleep(0.005)
        out["flooder"] = {"sent": sent, "seconds": time.monotonic() - t0}


async def main(url: str, token: str, viewers: int, rate_hz: float, seconds: float) -> dict:
    out: dict = {}
    stop = asyncio.Event()
    tasks = [asyncio.create_task(_client(url, token, "operator", "operator", out, stop))]
    tasks += [asyncio.create_task(_client(url, token, "viewer", f"viewer-{i}", out, stop)) for i in range(viewers)]
    await asyncio.sleep(1.0)  # everyone in, a few states each
    await _flood(url, token, rate_hz, seconds, out)
    await asyncio.sleep(1.0)
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    return out


if __name__ == "__main__":
    u, tok, n, rate, secs = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])
    print(json.dumps(asyncio.run(main(u, tok, n, rate, secs))))
