"""An OpenIGTLink server that steers a needle live: ``needle-opt serve``.

Protocol (TCP, OpenIGTLink v1/v2 headers, big-endian; docs/guide/openigtlink.md):

* the tracker/robot client sends a ``TRANSFORM`` named ``NeedleTip`` (4×4, mm, in the plan's scene
  coordinates; only the translation is the measurement) once at the entry and once after each
  executed command; the header timestamp orders the frames;
* for every ``NeedleTip`` the server answers with a ``STRING`` named ``NeedleCommand`` holding JSON
  ``{"step", "theta" (rad), "length" (mm), "curvature" (1/mm), "duty_cycle", "status",
  "inserted" (mm), "compute_ms"}`` (plus ``"reason"`` for ``hold`` and ``stop``), and with a
  ``TRANSFORM`` named ``NeedleTipEstimate`` (the estimator's pose: rotation columns = the needle's
  body axes, translation = tip, mm) sent to every connected client;
* ``status``: ``continue`` (execute the command, then send a frame), ``done`` (the plan's length is
  inserted), ``stop`` (with a ``reason``) or ``hold`` (this frame was not used: not finite, not
  later than the last frame, after the end, or a damaged message; do not move, send the next frame);
* other messages are ignored; clients may disconnect and reconnect at any time, the insertion
  goes on from where it was.

The server is its own socket loop (``selectors``, one thread): a frame is answered as soon as it
is read. pyigtl's message classes only pack and unpack.

Every frame and reply is logged to ``OUT/serve.jsonl`` (JSON lines with a ``_key``, read by
:func:`needle_opt.experiments.results_file.read`; the ``session`` line names the plan by its
``plan_digest``, :attr:`~needle_opt.Plan.digest`), every fused frame with the command answered to it
to ``OUT/trials.csv`` (the format of ``simulate --out``: ``needle-opt view PLAN --trials OUT`` shows
the tracked and estimated tip), and ``OUT/record.toml`` holds the plan followed, the tracker's noise
and the entry's spread: the folder is a record ``needle-opt calibrate OUT`` reads
(:func:`needle_opt.loop.calibrate.read_records`), as one written by ``simulate --out``.
"""

from __future__ import annotations

import json
import logging
import math
import selectors
import socket
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any, Callable

import numpy as np

from needle_opt._files import optional_import
from needle_opt.errors import InvalidInputError
from needle_opt.loop.calibrate import write_record_file
from needle_opt.loop.live import CONTINUE, DONE, HOLD, STOP, LiveReply, LiveSession
from needle_opt.model.kinematics import Pose
from needle_opt.model.rotations import quat_to_matrix

__all__ = ["IGTServer", "ServeSummary", "FRAME_DEVICE", "COMMAND_DEVICE", "ESTIMATE_DEVICE", "DEFAULT_PORT"]

log = logging.getLogger(__name__)

DEFAULT_PORT = 18944
FRAME_DEVICE = "NeedleTip"
COMMAND_DEVICE = "NeedleCommand"
ESTIMATE_DEVICE = "NeedleTipEstimate"
_HEADER = struct.Struct("> H 12s 20s II Q Q")
#: Largest message body accepted (bytes); a larger announced size closes the connection.
MAX_BODY = 16 << 20


def _pyigtl():
    return optional_import("pyigtl", "needle-opt serve (OpenIGTLink)", InvalidInputError, extra="igt")


@dataclass
class ServeSummary:
    """What a serve run did (times in s)."""

    frames: int = 0
    held: int = 0
    commands: int = 0
    connections: int = 0
    ended: str = ""
    compute_seconds: list[float] = field(default_factory=list)
    last: LiveReply | None = None

    @property
    def compute_ms_median(self) -> float:
        return 1e3 * float(np.median(self.compute_seconds)) if self.compute_seconds else math.nan


class _Connection:
    def __init__(self, sock: socket.socket, number: int) -> None:
        self.sock = sock
        self.number = number
        self.buffer = bytearray()


def _pose_matrix(pose: Pose) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(pose.quaternion)
    m[:3, 3] = pose.position
    return m


class IGTServer:
    """The OpenIGTLink front of a :class:`~needle_opt.loop.live.LiveSession` (see the module docstring).

    Parameters
    ----------
    session : LiveSession
    host : str
        Interface to listen on (default: localhost only).
    port : int
        TCP port; 0 lets the system choose (read :attr:`port`).
    out : path, optional
        Folder of the logs (``serve.jsonl``, ``trials.csv``, ``record.toml``); None: no files.
    """

    def __init__(self, session: LiveSession, host: str = "127.0.0.1", port: int = DEFAULT_PORT, out: str | FilePath | None = None) -> None:
        self._igtl = _pyigtl()
        from pyigtl.messages import CRC64

        self._crc = CRC64
        self.session = session
        self._listener = socket.create_server((host, port), reuse_port=False)
        self._listener.setblocking(False)
        self.host, self.port = self._listener.getsockname()[:2]
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._connections: dict[int, _Connection] = {}
        self.summary = ServeSummary()
        self._jsonl = None
        self._csv = None
        if out is not None:
            from needle_opt.app.trials_csv import TrialsCSV

            folder = FilePath(out)
            folder.mkdir(parents=True, exist_ok=True)
            plan, config = session.plan, session.config
            # the record first (as simulate --out): an insertion cut short can still be calibrated from
            write_record_file(folder, plan, measurement_sigma=max(config.sensor.noise, 1e-3), entry_position_sigma=max(config.initial_position_sigma, 1e-3),
                              entry_heading_sigma=max(config.initial_heading_sigma, 1e-4), entry_roll_sigma=max(config.initial_roll_sigma, 1e-4),
                              plant_model=config.plant.model)
            self._jsonl = (folder / "serve.jsonl").open("w", encoding="utf-8")
            self._csv = TrialsCSV(folder / "trials.csv")
            self._log({"_key": "session", "plan_digest": plan.digest, "scene_digest": plan.scene.digest, "record": "record.toml", "controller": session.name,
                       "estimator": str(getattr(session.estimator, "name", type(session.estimator).__name__)),
                       "path_length_mm": plan.length, "target_mm": plan.target.tolist(), "host": self.host, "port": self.port})

    # ------------------------------------------------------------------------------------ logs
    def _log(self, record: dict[str, Any]) -> None:
        if self._jsonl is not None:
            self._jsonl.write(json.dumps(record) + "\n")
            self._jsonl.flush()

    def _record(self, number: int, connection: int, timestamp: float, position: np.ndarray, reply: LiveReply, note: str = "") -> None:
        finite = bool(np.all(np.isfinite(position)))
        record = {"_key": f"frame-{number:06d}", "frame": number, "connection": connection, "received_unix": time.time(), "timestamp": timestamp,
                  "measured_mm": position.tolist() if finite else None, "reply": reply.message(), "estimate": reply.estimate.as_vector().tolist()}
        if note:
            record["note"] = note
        self._log(record)
        if self._csv is not None and reply.status != HOLD:
            nan3, nan7 = np.full(3, np.nan), np.full(7, np.nan)
            from needle_opt.app.trials_csv import trial_rows

            command = np.array([[reply.theta, reply.length, reply.curvature]]) if reply.status == CONTINUE else None
            row = trial_rows(0, np.array([reply.inserted - reply.length]), nan7[None], reply.estimate.as_vector()[None], position[None],
                             np.array([np.nan]), np.array([reply.estimated_error]), command)
            self._csv.append(row[0] if finite else np.concatenate([row[0][:16], nan3, row[0][19:]]))

    # ------------------------------------------------------------------------------- messages
    def _send(self, conn: _Connection, payload: bytes) -> bool:
        try:
            conn.sock.sendall(payload)
            return True
        except OSError as exc:
            log.info("client %d: send failed (%s); dropping the connection", conn.number, exc)
            self._drop(conn)
            return False

    def _reply(self, conn: _Connection, reply: LiveReply) -> None:
        igtl = self._igtl
        command = igtl.StringMessage(json.dumps(reply.message()), device_name=COMMAND_DEVICE).pack()
        self._send(conn, command)
        estimate = igtl.TransformMessage(_pose_matrix(reply.estimate), device_name=ESTIMATE_DEVICE).pack()
        for other in list(self._connections.values()):
            self._send(other, estimate)

    def _hold(self, conn: _Connection, reason: str) -> LiveReply:
        s = self.session
        return LiveReply(s.counts.commands, HOLD, 0.0, 0.0, 0.0, 0.0, reason, s.estimate, s.inserted, float(s.path.distances(s.estimate.position[None])[1][0]), 0.0)

    def _handle(self, conn: _Connection, header: bytes, body: bytes) -> None:
        version, kind, device, seconds, fraction, size, crc = _HEADER.unpack(header)
        kind = kind.decode("ascii", "replace").rstrip("\0 ")
        device = device.decode("ascii", "replace").rstrip("\0 ")
        if kind != "TRANSFORM" or device != FRAME_DEVICE:
            log.debug("client %d: ignoring %s %r", conn.number, kind, device)
            return
        self.summary.frames += 1
        number = self.summary.frames
        fields = self._igtl.MessageBase.parse_header(header)
        timestamp = float(fields["timestamp"])
        if self._crc(body) != crc:
            reply = self._hold(conn, "damaged message (CRC mismatch); send the frame again")
            self.summary.held += 1
            self._reply(conn, reply)
            self._record(number, conn.number, timestamp, np.full(3, np.nan), reply, "crc")
            return
        try:
            message = self._igtl.TransformMessage()
            message.unpack(fields, body)
            position = np.asarray(message.matrix, dtype=float)[:3, 3]
        except (struct.error, ValueError, UnicodeDecodeError) as exc:
            reply = self._hold(conn, f"unreadable TRANSFORM body ({exc}); send the frame again")
            self.summary.held += 1
            self._reply(conn, reply)
            self._record(number, conn.number, timestamp, np.full(3, np.nan), reply, "unreadable")
            return
        reply = self.session.frame(position, timestamp)
        self._reply(conn, reply)
        self.summary.last = reply
        if reply.status == HOLD:
            self.summary.held += 1
        else:
            self.summary.compute_seconds.append(reply.compute_seconds)
        if reply.status == CONTINUE:
            self.summary.commands += 1
        elif reply.status in (DONE, STOP) and not self.summary.ended:
            self.summary.ended = reply.status if reply.status == DONE else f"stop: {reply.reason}"
        self._record(number, conn.number, timestamp, position, reply)

    # ---------------------------------------------------------------------------------- loop
    def _accept(self) -> None:
        sock, address = self._listener.accept()
        sock.setblocking(True)
        sock.settimeout(2.0)  # a send to a stuck client gives up instead of stalling the loop
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.summary.connections += 1
        conn = _Connection(sock, self.summary.connections)
        self._connections[sock.fileno()] = conn
        self._selector.register(sock, selectors.EVENT_READ, conn)
        log.info("client %d connected from %s:%s", conn.number, *address[:2])

    def _drop(self, conn: _Connection) -> None:
        if self._connections.pop(conn.sock.fileno(), None) is None:
            return
        try:
            self._selector.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        conn.sock.close()
        log.info("client %d disconnected", conn.number)

    def _read(self, conn: _Connection) -> None:
        try:
            data = conn.sock.recv(65536)
        except OSError:
            data = b""
        if not data:
            self._drop(conn)
            return
        conn.buffer += data
        while len(conn.buffer) >= _HEADER.size:
            size = _HEADER.unpack_from(conn.buffer)[5]
            if size > MAX_BODY:
                log.warning("client %d announced a %d-byte message; closing the connection", conn.number, size)
                self._drop(conn)
                return
            end = _HEADER.size + size
            if len(conn.buffer) < end:
                return
            header, body = bytes(conn.buffer[: _HEADER.size]), bytes(conn.buffer[_HEADER.size : end])
            del conn.buffer[:end]
            self._handle(conn, header, body)
            if conn.sock.fileno() not in self._connections:
                return

    @property
    def clients(self) -> int:
        """Number of connected clients."""
        return len(self._connections)

    def poll(self, timeout: float) -> None:
        """Serve whatever arrives within ``timeout`` s (one pass of the loop)."""
        for key, _ in self._selector.select(timeout):
            if key.data is None:
                self._accept()
            else:
                self._read(key.data)

    def serve(self, stop: Callable[[], bool] | None = None, idle_timeout: float | None = None, keep_serving: bool = False) -> ServeSummary:
        """Run until the insertion has ended and no client is connected (unless ``keep_serving``),
        ``stop()`` returns True, or no frame arrived for ``idle_timeout`` s."""
        last_frames, last_time = -1, time.monotonic()
        try:
            while True:
                self.poll(0.05)
                if stop is not None and stop():
                    break
                if self.summary.ended and not self._connections and not keep_serving:
                    break
                if self.summary.frames != last_frames:
                    last_frames, last_time = self.summary.frames, time.monotonic()
                elif idle_timeout is not None and time.monotonic() - last_time > idle_timeout:
                    self.summary.ended = self.summary.ended or f"idle: no frame for {idle_timeout:g} s"
                    break
        finally:
            self.close()
        return self.summary

    def close(self) -> None:
        """Close every socket and the logs."""
        for conn in list(self._connections.values()):
            self._drop(conn)
        try:
            self._selector.unregister(self._listener)
        except (KeyError, ValueError):
            pass
        self._listener.close()
        self._selector.close()
        if self._jsonl is not None:
            self._log({"_key": "end", "ended": self.summary.ended, "frames": self.summary.frames, "held": self.summary.held,
                       "commands": self.summary.commands, "connections": self.summary.connections,
                       "compute_ms_median": None if not self.summary.compute_seconds else self.summary.compute_ms_median})
            self._jsonl.close()
            self._jsonl = None
        if self._csv is not None:
            self._csv.close()
            self._csv = None
