"""Session recordings in MCAP: sensor frames, estimates, commands, events, and a 3D scene.

Every ``softtwin serve`` session is recorded to one ``.mcap`` file (JSON messages, each channel
with a JSON Schema) that Foxglove opens directly:

================  ==========================  ===================================================
topic             schema                      content
================  ==========================  ===================================================
/robot            softtwin.Robot              the description in force (``_mm`` keys) + revision
/sensors/tof      softtwin.TofSample          every TOF frame (SI; firmware + host times)
/sensors/imu      softtwin.ImuSample          every IMU frame
/sensors/status   softtwin.StatusSample       every STA frame (faults, valves, fills)
/observer/input   softtwin.ObserverInput      each observer update: the exact rows it was fed
/estimate         softtwin.Estimate           each estimate: platforms, normals, tip, lengths
/truth            softtwin.Truth              the twin's ground truth (``--sim`` sessions only)
/commands         softtwin.Command            client messages acted on, commands to the robot
/events           softtwin.Event              the API's events, and the server's own
/tf               foxglove.FrameTransform     world -> platform_i and world -> tip
/tip_pose         foxglove.PoseInFrame        the observed tip in the world frame
/scene            foxglove.SceneUpdate        platforms (discs), actuators (lines), target
================  ==========================  ===================================================

``/scene`` and ``/tip_pose`` have the names and schemas of the live Foxglove view
(:mod:`softtwin.foxglove_live`), so ``docs/foxglove-layout.json``'s 3D panel shows a recording too.
Lengths in recordings are in metres (SI, as Foxglove expects); keys carry ``_m``/``_rad``/``_s``.
Log times are nanoseconds on a monotonic clock anchored once to the wall clock when the
recording starts (wall-clock jumps during a session never reorder it).

Writing happens in a child process fed in batches (:class:`Recorder`): :meth:`Recorder.write`
never blocks the server's event loop and the encoding never takes its GIL; when the disk cannot
keep up, messages are dropped and counted (:attr:`Recorder.dropped`).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

# The Foxglove messages' schemas and builders are in softtwin.viz.foxglove (shared with the live view).
from softtwin.viz.foxglove import FOXGLOVE_SCHEMAS

__all__ = [
    "Recorder",
    "SCHEMAS",
    "TOPICS",
    "read_recording",
    "recording_path",
]

log = logging.getLogger(__name__)

# --- JSON Schemas ---------------------------------------------------------------------------

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_VEC3_M = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}


def _obj(title: str, description: str, props: dict, required: tuple = ()) -> dict:
    out = {"title": title, "description": description, "type": "object", "properties": props}
    if required:
        out["required"] = list(required)
    return out


_T = {
    "t_s": {**_NUM, "description": "observer time [s] (firmware sample time, continued across reconnections)"},
    "host_t_s": {**_NUM, "description": "server monotonic arrival time [s] since the server started"},
}

SOFTTWIN_SCHEMAS: dict[str, dict] = {
    "softtwin.Robot": _obj(
        "softtwin.Robot",
        "The robot description in force (TOML keys, _mm)",
        {
            "revision": {"type": "integer"},
            "robot": {"type": "object"},
            "source": {"type": "string"},
            "tare_s": {**_NUM, "description": "IMU calibration window of the observer at the start [s] (0: none)"},
        },
        ("revision", "robot"),
    ),
    "softtwin.TofSample": _obj(
        "softtwin.TofSample",
        "One TOF frame",
        {
            "module": {"type": "integer"},
            "distance_m": _NUM_OR_NULL,
            "status": {"type": "integer"},
            "fw_t_s": {**_NUM, "description": "firmware sample time [s] (unwrapped)"},
            **_T,
            "seq": {"type": ["integer", "null"]},
        },
        ("module", "distance_m", "status", "t_s"),
    ),
    "softtwin.ImuSample": _obj(
        "softtwin.ImuSample",
        "One IMU frame (n = Rx(roll) Ry(pitch) e_z)",
        {
            "module": {"type": "integer"},
            "roll_rad": _NUM,
            "pitch_rad": _NUM,
            "calib": {"type": "integer"},
            "status": {"type": "integer"},
            "fw_t_s": _NUM,
            **_T,
            "seq": {"type": ["integer", "null"]},
        },
        ("module", "roll_rad", "pitch_rad", "status", "t_s"),
    ),
    "softtwin.StatusSample": _obj(
        "softtwin.StatusSample",
        "One STA frame",
        {
            "faults": {"type": "integer"},
            "fault_names": {"type": "array", "items": {"type": "string"}},
            "valves": {"type": "string"},
            "fills_s": {"type": "array", "items": _NUM},
            "rx_bad": {"type": "integer"},
            "fw_t_s": _NUM,
            **_T,
            "seq": {"type": ["integer", "null"]},
        },
        ("faults", "valves", "t_s"),
    ),
    "softtwin.ObserverInput": _obj(
        "softtwin.ObserverInput",
        "One observer update: t [s], TOF readings [m], roll/pitch [rad]; null = no new reading",
        {
            "t_s": _NUM,
            "tof_m": {"type": "array", "items": _NUM_OR_NULL},
            "roll_rad": {"type": "array", "items": _NUM_OR_NULL},
            "pitch_rad": {"type": "array", "items": _NUM_OR_NULL},
            "epoch": {"type": "integer", "description": "incremented when the observer is reset"},
            "estimate": {
                "type": "boolean",
                "description": "an /estimate follows this update "
                "(false: readings fed as they came, estimated with the cycle's last; default true)",
            },
        },
        ("t_s", "tof_m", "roll_rad", "pitch_rad"),
    ),
    "softtwin.Estimate": _obj(
        "softtwin.Estimate",
        "One observation of the robot (SI)",
        {
            "t_s": _NUM,
            "observer": {"type": "string"},
            "valid": {"type": "boolean"},
            "tip_m": {"oneOf": [_VEC3_M, {"type": "null"}]},
            "upper_m": {"type": "array", "items": _VEC3_M},
            "normals": {"type": "array", "items": _VEC3_M},
            "height_m": {"type": "array", "items": _NUM_OR_NULL},
            "lengths_m": {"type": "array", "items": _NUM_OR_NULL},
            "epoch": {"type": "integer"},
        },
        ("t_s", "valid", "tip_m"),
    ),
    "softtwin.Truth": _obj(
        "softtwin.Truth",
        "The digital twin's true pose (SI), on the observer's time axis",
        {
            "t_s": _NUM,
            "tip_m": _VEC3_M,
            "upper_m": {"type": "array", "items": _VEC3_M},
            "lengths_m": {"type": "array", "items": _NUM},
        },
        ("t_s", "tip_m"),
    ),
    "softtwin.Command": _obj(
        "softtwin.Command",
        "A client message acted on, or a command sent to the robot",
        {
            "source": {"enum": ["client", "server"]},
            "session": {"type": ["string", "null"]},
            "type": {"type": "string"},
            "message": {"type": "object"},
            "ok": {"type": "boolean"},
            "reason": {"type": "string"},
            "t_s": _NUM,
        },
        ("source", "type"),
    ),
    "softtwin.Event": _obj(
        "softtwin.Event",
        "An event of the session",
        {"kind": {"type": "string"}, "message": {"type": "string"}, "data": {"type": "object"}, "t_s": _NUM},
        ("kind", "message"),
    ),
}

SCHEMAS: dict[str, dict] = {**FOXGLOVE_SCHEMAS, **SOFTTWIN_SCHEMAS}

#: topic -> schema name
TOPICS: dict[str, str] = {
    "/robot": "softtwin.Robot",
    "/sensors/tof": "softtwin.TofSample",
    "/sensors/imu": "softtwin.ImuSample",
    "/sensors/status": "softtwin.StatusSample",
    "/observer/input": "softtwin.ObserverInput",
    "/estimate": "softtwin.Estimate",
    "/truth": "softtwin.Truth",
    "/commands": "softtwin.Command",
    "/events": "softtwin.Event",
    "/tf": "foxglove.FrameTransform",
    "/tip_pose": "foxglove.PoseInFrame",
    "/scene": "foxglove.SceneUpdate",
}


# --- helpers -----------------------------------------------------------------------------------


def recording_path(directory: str | Path, prefix: str = "softtwin") -> Path:
    """A new file name in ``directory``: ``softtwin-YYYYmmdd-HHMMSS[-N].mcap``.

    Parameters
    ----------
    directory : str or Path
        Folder of the recordings.
    prefix : str
        Start of the file name.
    """
    directory = Path(directory)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = directory / f"{prefix}-{stamp}.mcap"
    n = 1
    while path.exists():
        path = directory / f"{prefix}-{stamp}-{n}.mcap"
        n += 1
    return path


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _finite(o):
    """Replace non-finite floats by None (JSON has no NaN)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, np.ndarray):
        return _finite(o.tolist())
    if isinstance(o, np.generic):
        return _finite(o.item())
    return o


class Recorder:
    """Record a session to one MCAP file from any thread, without blocking.

    The MCAP writer runs in a child process (``python -m softtwin.recording``): the server's
    threads only append messages to a list; a feeder thread wakes every ``batch_period_s``,
    pickles what came in and writes it to the child's stdin in one piece. So the JSON encoding,
    the chunking and the compression never compete with the event loop for the GIL (they used to
    delay the state messages by up to a millisecond), and the file is finished even when the
    server is killed (the child reads end-of-file and writes the summary).

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file to create (its folder is created).
    metadata : dict of str, optional
        Written as the MCAP metadata record ``softtwin``.
    queue_size : int
        Messages waiting for the feeder thread; beyond it new ones are dropped and counted.
    flush_period_s : float [s]
        The open chunk is written out at least this often (a crash of the machine loses at most
        that much).
    batch_period_s : float [s]
        How often queued messages go to the writer process.
    max_bytes : int, optional
        The recording stops (:attr:`stopped` says why, one log line) once its file is this large,
        or once its disk has less than ``min_free_bytes`` free; None: no size cap.
    min_free_bytes : int

    Examples
    --------
    >>> rec = Recorder("/tmp/x.mcap")                       # doctest: +SKIP
    >>> rec.write("/events", {"kind": "note", "message": "hello"})
    >>> rec.close()
    """

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, str] | None = None,
        queue_size: int = 20000,
        flush_period_s: float = 2.0,
        batch_period_s: float = 0.05,
        max_bytes: int | None = None,
        min_free_bytes: int = 512 * 1024 * 1024,
    ) -> None:
        import os
        import subprocess
        import sys

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.queue_size = int(queue_size)
        self.batch_period_s = float(batch_period_s)
        self.dropped = 0
        self.max_bytes = max_bytes
        self.min_free_bytes = int(min_free_bytes)
        #: Why the recording stopped before :meth:`close` (None: it records)
        self.stopped: str | None = None
        self._checked_t = 0.0
        self._buf: list = []
        self._lock = threading.Lock()
        self._wall0_ns = time.time_ns()
        self._mono0_ns = time.monotonic_ns()
        self._closed = False
        self._failed = False
        src = str(Path(__file__).resolve().parents[1])
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join([src] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])),
        }
        self._proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "softtwin.recording",
                str(self.path),
                json.dumps({str(k): str(v) for k, v in (metadata or {}).items()}),
                str(float(flush_period_s)),
            ],
            stdin=subprocess.PIPE,
            env=env,
            start_new_session=True,
        )  # Ctrl-C stops the server, not it
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._feed, name="mcap-feeder", daemon=True)
        self._thread.start()

    def now_ns(self) -> int:
        """Log time [ns] of now: wall clock at the start + monotonic time since."""
        return self._wall0_ns + (time.monotonic_ns() - self._mono0_ns)

    def mono_to_ns(self, t_mono_s: float) -> int:
        """Log time [ns] of a ``time.monotonic()`` instant.

        Parameters
        ----------
        t_mono_s : float [s]
            The instant, on ``time.monotonic()``'s clock.
        """
        return self._wall0_ns + int(round(t_mono_s * 1e9)) - self._mono0_ns

    def write(self, topic: str, obj: dict[str, Any], t_ns: int | None = None) -> bool:
        """Queue one message (``obj`` must not be modified afterwards); False if dropped.

        Parameters
        ----------
        topic : str
            One of :data:`TOPICS`.
        obj : dict
            The message (numpy values and non-finite floats are converted: NaN -> null).
        t_ns : int, optional
            Log time [ns] (default: now, see :meth:`now_ns`).
        """
        if topic not in TOPICS:
            raise ValueError(f"Recorder.write: unknown topic {topic!r} (known: {', '.join(TOPICS)})")
        if self._closed or self._failed or self.stopped is not None:
            return False
        item = (topic, obj, self.now_ns() if t_ns is None else int(t_ns))
        with self._lock:
            if len(self._buf) >= self.queue_size:
                self.dropped += 1
                return False
            self._buf.append(item)
        return True

    def flush_soon(self) -> None:
        """Hand what is queued to the writer process now rather than at the next
        ``batch_period_s`` tick (the server calls it when a telemetry cycle's state is out)."""
        self._wake.set()

    def close(self, timeout_s: float = 5.0) -> None:
        """Write what is queued, finish the file (summary, index). Idempotent.

        Parameters
        ----------
        timeout_s : float [s]
            How long to wait for the writer thread, then for the writer process (killed after).
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._wake.set()
        self._thread.join(timeout_s)
        try:
            self._proc.wait(timeout_s)
        except Exception:
            log.error("recording %s: the writer did not finish in %g s", self.path, timeout_s)
            self._proc.kill()
        if self._proc.returncode:
            log.error("recording %s: the writer exited with status %s", self.path, self._proc.returncode)
        if self.dropped:
            log.warning("recording %s: %d messages dropped (disk too slow)", self.path, self.dropped)

    # --- feeder thread ---------------------------------------------------------------------
    #: How often the file's size and the disk's free space are looked at [s].
    CHECK_PERIOD_S = 1.0

    def _check_room(self) -> None:
        """Feeder thread: stop recording at the size cap or when the disk is nearly full."""
        import shutil

        now = time.monotonic()
        if now - self._checked_t < self.CHECK_PERIOD_S:
            return
        self._checked_t = now
        try:
            size = self.path.stat().st_size if self.path.exists() else 0
            free = shutil.disk_usage(self.path.parent).free
        except OSError:
            return
        if self.max_bytes is not None and size >= self.max_bytes:
            self.stopped = f"the recording reached its size cap ({self.max_bytes / 1e6:g} MB)"
        elif free < self.min_free_bytes:
            self.stopped = f"the disk has {free / 1e6:.0f} MB free (less than {self.min_free_bytes / 1e6:.0f} MB)"
        if self.stopped is not None:
            with self._lock:
                self._buf.clear()
            log.error("recording %s stopped: %s; the session goes on unrecorded", self.path, self.stopped)

    def _feed(self) -> None:
        import pickle
        import struct

        pipe = self._proc.stdin
        assert pipe is not None  # started with stdin=PIPE
        try:
            while True:
                self._wake.wait(self.batch_period_s)  # a timer, not a wake-up per message
                self._wake.clear()  # (close() sets _closed before it wakes us: never missed)
                with self._lock:
                    batch, self._buf = self._buf, []
                    closing = self._closed
                if batch and not self._failed and self.stopped is None:
                    self._check_room()
                if batch and not self._failed and self.stopped is None:
                    data = pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL)
                    try:
                        pipe.write(struct.pack("<I", len(data)) + data)
                        pipe.flush()
                    except (BrokenPipeError, OSError) as exc:
                        self._failed = True
                        log.error("recording %s: the writer process is gone (%s); not recording", self.path, exc)
                if closing:
                    break
        finally:
            try:
                pipe.close()
            except OSError:
                pass


def _writer_main(argv: list[str]) -> int:
    """The writer process: length-prefixed pickled batches of ``(topic, obj, t_ns)`` on stdin
    (from its parent :class:`Recorder` only) -> one MCAP file; finishes it at end-of-file."""
    import pickle
    import struct
    import sys

    from mcap.writer import CompressionType, Writer

    path, metadata, flush_period_s = argv[0], json.loads(argv[1]), float(argv[2])
    f = open(path, "wb")
    writer = Writer(f, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
    writer.start(profile="", library="softtwin")
    if metadata:
        writer.add_metadata("softtwin", metadata)
    schema_ids: dict[str, int] = {}
    channels: dict[str, int] = {}
    seq: dict[str, int] = {}

    def channel(topic: str) -> int:
        cid = channels.get(topic)
        if cid is None:
            name = TOPICS[topic]
            if name not in schema_ids:
                schema_ids[name] = writer.register_schema(
                    name=name, encoding="jsonschema", data=json.dumps(SCHEMAS[name]).encode()
                )
            cid = channels[topic] = writer.register_channel(
                topic=topic, message_encoding="json", schema_id=schema_ids[name]
            )
            seq[topic] = 0
        return cid

    import os
    import select

    fd = sys.stdin.fileno()
    buf = bytearray()
    next_flush = time.monotonic() + flush_period_s
    dirty = False
    status = 0
    try:
        while True:
            ready, _, _ = select.select([fd], [], [], max(0.0, next_flush - time.monotonic()))
            if ready:
                chunk = os.read(fd, 1 << 20)
                if not chunk:
                    break  # the server closed the pipe (or died): finish the file
                buf += chunk
                while len(buf) >= 4:
                    (n,) = struct.unpack_from("<I", buf)
                    if len(buf) < 4 + n:
                        break
                    batch = pickle.loads(bytes(buf[4 : 4 + n]))
                    del buf[: 4 + n]
                    for topic, obj, t_ns in batch:
                        try:
                            payload = json.dumps(
                                _finite(obj), separators=(",", ":"), default=_json_default, allow_nan=False
                            ).encode()
                        except (TypeError, ValueError) as exc:
                            log.error("recording: cannot encode a %s message: %s", topic, exc)
                            continue
                        cid = channel(topic)
                        seq[topic] += 1
                        writer.add_message(cid, log_time=t_ns, publish_time=t_ns, data=payload, sequence=seq[topic])
                        dirty = True
            if time.monotonic() >= next_flush:
                if dirty:
                    writer.flush()
                    f.flush()
                    dirty = False
                next_flush = time.monotonic() + flush_period_s
    except Exception:  # a broken disk must not take the server down
        log.exception("recording %s failed", path)
        status = 1
    finally:
        try:
            writer.finish()
        except Exception:
            log.exception("recording %s: cannot finish the file", path)
            status = 1
        f.close()
    return status


def read_recording(path: str | Path, topics=None) -> Iterator[tuple[str, int, dict]]:
    """Messages of a recording, in log-time order: ``(topic, log_time_ns, message dict)``.

    A file whose writer did not finish (the server was killed) is read up to its last
    complete chunk.

    Parameters
    ----------
    path : str or Path
    topics : iterable of str, optional
        Only these topics.
    """
    from mcap.reader import NonSeekingReader, make_reader

    topics = list(topics) if topics is not None else None
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            out = [
                (ch.topic, msg.log_time, msg.data)
                for _, ch, msg in reader.iter_messages(topics=topics)
                if ch.message_encoding == "json"
            ]
        except Exception:  # no summary/footer: scan the file from the start
            f.seek(0)
            out = []
            try:
                for _, ch, msg in NonSeekingReader(f).iter_messages(topics=topics, log_time_order=False):
                    if ch.message_encoding == "json":
                        out.append((ch.topic, msg.log_time, msg.data))
            except Exception:
                pass  # truncated at the end
            out.sort(key=lambda r: r[1])
    for topic, t, data in out:
        yield topic, t, json.loads(data)


if __name__ == "__main__":  # the writer process of a Recorder
    import signal
    import sys

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, format="softtwin recording: %(message)s")
    sys.exit(_writer_main(sys.argv[1:]))
