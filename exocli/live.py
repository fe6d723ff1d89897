"""``exo run-session --live``: the running session over the Foxglove WebSocket protocol.

A :class:`LiveSession` starts a WebSocket server of the Foxglove SDK (``foxglove-sdk``)
and advertises every channel of a session file, with the same topics, schemas (the
registry's JSON schemas, ``jsonschema`` encoding) and JSON messages. While the session
runs, every logged sample (100 Hz) is published on the sample channels of
:data:`LIVE_TOPICS`, with the log time the file gives it; the robot descriptions go out at
the start of every repetition. The rest (the demonstration headers, MPC status, safety
events and their ``foxglove.Log`` lines, the truth channels, the impedance error) is known
only when the session ends: it is published while the file is written. The file is the
same, byte for byte in every message, with or without ``--live``.

Messages are encoded only for channels that a client subscribes to; without a client the
server costs almost nothing. Samples are published in batches of :data:`BATCH` (0.1 s of
session at 100 Hz): the server then writes many messages per wake-up, several times cheaper
than one at a time (``benchmarks/bench_live.py``). ``realtime`` paces the simulation to the
wall clock (one simulated second per second).

The server binds the loopback interface (127.0.0.1) unless another host is given
(``--host 0.0.0.0`` for every interface: anyone who reaches the port sees the session).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from exocli.demos import next_start_ns, write_foxglove_joint_states, write_series
from exocli.errors import ParameterError
from exocli.mcapio import CHANNELS
from exocli.mcapio import foxglove as fox
from exocli.mcapio.registry import schema_bytes

#: The per-sample channels published while the session runs (the others at its end).
LIVE_TOPICS = ("/foxglove/joint_states", "/foxglove/adjusted_joint_states",
               "/robot/interaction_torque", "/plan/reference", "/plan/adjusted", "/plan/band",
               "/grader/score")

#: Every channel of a session file (advertised when the server starts).
SESSION_TOPICS = ("/robot_description", "/robot_description/adjusted", "/demos",
                  "/robot/joint_state", "/foxglove/joint_states", "/robot/sea_torque",
                  "/robot/interaction_torque", "/robot/motor_command", "/plan/reference",
                  "/plan/adjusted", "/foxglove/adjusted_joint_states", "/plan/phase",
                  "/plan/band", "/control/impedance_error", "/sim/joint_state",
                  "/sim/interaction_torque", "/grader/score", "/mpc/status",
                  "/mpc/score_forecast", "/safety/events", "/safety/log")

#: Logged samples published together.
BATCH = 10

#: The per-joint arrays of a sample that the live channels need.
_SAMPLE_KEYS = ("q", "qd", "tau_sea", "tau_e_hat", "q_ref", "qd_ref", "q_d", "qd_d",
                "band_lo", "band_hi")  # t, s and w besides

#: Seconds the server keeps running after the session, while a client is connected, so
#: that the messages published last (the session's end) reach it.
GRACE_S = 0.5

#: Messages buffered per client before the oldest is dropped (a session's end publishes
#: every message not streamed during the run).
BACKLOG = 1 << 20


@dataclass(frozen=True)
class LiveOptions:
    """Settings of the live view.

    Attributes
    ----------
    host : str
        Address to bind; 127.0.0.1 (loopback) by default.
    port : int
        TCP port, 1..65535, or 0 for one the system chooses (printed on stderr).
    realtime : bool
        Pace the simulation to the wall clock.
    announce : bool
        Print the server's address on stderr.
    """

    host: str = "127.0.0.1"
    port: int = 8765
    realtime: bool = False
    announce: bool = True

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ParameterError(f"--port must be 0..65535, not {self.port}")
        if not self.host:
            raise ParameterError("--host must not be empty")


class _Collect:
    """Stands in for a writer: keeps the ``(topic, log time, bytes)`` written."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, int, bytes]] = []

    def write_encoded(self, topic: str, log_time_ns: int, data: bytes) -> None:
        self.messages.append((topic, log_time_ns, data))


class LiveSession:
    """A Foxglove WebSocket server for one running session (module docstring).

    Parameters
    ----------
    options : LiveOptions
    params : PlantParams
        The simulated robot (its robot descriptions).
    joint_names : sequence of str, length n
    start_ns : int
        Log time of the first repetition's start, ns (the file's).
    threshold : float
        The grader's safe-region threshold (``/grader/score`` ``safe``; inf: none).

    Raises
    ------
    ParameterError
        When the server cannot listen on the address (port in use, unknown host).
    """

    def __init__(self, options: LiveOptions, params: Any, joint_names: Any, start_ns: int,
                 threshold: float) -> None:
        import foxglove

        self.options = options
        self._names = list(joint_names)
        self._threshold = float(threshold)
        self._descriptions = fox.robot_descriptions(params, adjusted=True)
        self._ctx = foxglove.Context()
        try:
            self._server: foxglove.WebSocketServer | None = foxglove.start_server(
                name="exo run-session", host=options.host, port=options.port,
                context=self._ctx, message_backlog_size=BACKLOG)
            self._port = int(self._server.port)
        except Exception as e:  # the SDK raises its own error type for bind failures
            raise ParameterError(f"cannot serve on {options.host}:{options.port} "
                                 f"({e}); choose another --port") from None
        self._channels = {topic: foxglove.Channel(
            topic, message_encoding="json", context=self._ctx,
            schema=foxglove.Schema(name=CHANNELS[topic].schema_name, encoding="jsonschema",
                                   data=schema_bytes(CHANNELS[topic].schema_name)))
            for topic in SESSION_TOPICS}
        self._live = {t: self._channels[t] for t in LIVE_TOPICS}
        self._rep = -1
        self._start = int(start_ns)
        self._t: list[float] = []
        self._pending: list[dict[str, Any]] = []
        self._wall0: float | None = None
        self._first_ns = int(start_ns)
        self.published = 0
        if options.announce:
            print(f"live: ws://{options.host}:{self.port} (open it in Foxglove: Open "
                  "connection -> Foxglove WebSocket)", file=sys.stderr, flush=True)

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return self._port

    def _publish(self, topic: str, log_time_ns: int, data: bytes) -> None:
        ch = self._channels.get(topic)
        if ch is not None and ch.has_sinks():
            ch.log(data, log_time=log_time_ns)
            self.published += 1

    def on_sample(self, row: dict[str, Any]) -> None:
        """Publish one logged sample (the ``on_sample`` of :func:`exocli.sim.session.run_session`).

        Parameters
        ----------
        row : dict
            ``repetition``, ``t`` (s), ``s``, ``w`` and the per-joint arrays
            of shape (n,) (``q``, ``qd``, ``tau_sea``, ``tau_e_hat``, ``q_ref``, ...).
        """
        rep = int(row["repetition"])
        if rep != self._rep:
            self.flush()
            if self._rep >= 0 and self._t:
                self._start = next_start_ns(self._start, np.asarray(self._t))
            self._rep, self._t = rep, []
            for topic, data in self._descriptions:
                self._publish(topic, self._start, data)
        t = float(row["t"])
        self._t.append(t)
        ns = self._start + int(round(t * 1e9))
        if any(ch.has_sinks() for ch in self._live.values()):
            self._pending.append({"t": t, "s": float(row["s"]),
                                  "w": float(row["w"]),
                                  **{k: np.array(row[k], dtype=float) for k in _SAMPLE_KEYS}})
            if len(self._pending) >= BATCH:
                self.flush()
        if self.options.realtime:
            now = time.perf_counter()
            if self._wall0 is None:
                self._wall0, self._first_ns = now, ns
            wait = self._wall0 + (ns - self._first_ns) * 1e-9 - now
            if wait > 0:
                time.sleep(wait)

    def flush(self) -> None:
        """Encode the pending samples' messages exactly as the file does, and publish them."""
        rows, self._pending = self._pending, []
        if not rows:
            return
        rep, start = self._rep, self._start
        out = _Collect()
        names = self._names
        tt = np.array([r["t"] for r in rows])

        def one(key: str) -> np.ndarray:
            return np.stack([r[key] for r in rows])

        live = self._live
        if live["/foxglove/joint_states"].has_sinks():
            write_foxglove_joint_states(out, start, tt, names, one("q"), one("qd"),
                                        one("tau_sea"))
        if live["/foxglove/adjusted_joint_states"].has_sinks():
            write_foxglove_joint_states(fox.Retopic(out, "/foxglove/adjusted_joint_states"),
                                        start, tt, names, one("q_d"), one("qd_d"))
        for topic, fields in (("/robot/interaction_torque", {"torque": "tau_e_hat"}),
                              ("/plan/reference", {"position": "q_ref", "velocity": "qd_ref"}),
                              ("/plan/adjusted", {"position": "q_d", "velocity": "qd_d"}),
                              ("/plan/band", {"lower": "band_lo", "upper": "band_hi"})):
            if live[topic].has_sinks():
                write_series(out, topic, rep, start, tt, names,
                             {k: one(v) for k, v in fields.items()})
        if live["/grader/score"].has_sinks():
            for r in rows:
                t = r["t"]
                out.write_encoded("/grader/score", start + int(round(t * 1e9)), fox.encode(
                    {"demo": rep, "t": t, "s": r["s"], "w": r["w"],
                     "safe": r["s"] < self._threshold}))
        for topic, log_time, data in out.messages:
            self._publish(topic, log_time, data)

    def tee(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """Publish a message of the file not streamed during the run."""
        if self._pending:
            self.flush()
        if topic not in LIVE_TOPICS and not topic.startswith("/robot_description"):
            self._publish(topic, log_time_ns, data)

    def close(self) -> None:
        """Publish what is pending and stop the server (idempotent)."""
        if self._server is not None:
            self.flush()
            if any(ch.has_sinks() for ch in self._channels.values()):
                time.sleep(GRACE_S)
            self._server.stop()
            self._server = None
            for ch in self._channels.values():
                ch.close()
