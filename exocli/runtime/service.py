"""The planner behind a socket, as a real robot has it: :class:`PlannerServer` (``exo
serve``) and the robot side's :class:`RemotePlanner`.

Transport: ZeroMQ (``pyzmq``), a ROUTER socket on the planner and a DEALER on the robot.
ZeroMQ frames messages, reconnects by itself when either side restarts, and has bindings
for C and C++ (``libzmq``, ``cppzmq``), so a robot's own real-time controller can be the
client; replies carry the request's ``seq``, so a late answer is recognised and dropped.
The messages are :mod:`exocli.runtime.protocol`'s.

The server binds loopback by default. Another interface needs ``allow_remote=True`` and a
shared secret: then every message is authenticated (HMAC-SHA256 with a per-session nonce);
a message without a valid tag is refused and logged. Nothing a client sends can stop the
server: a malformed message gets an ``error`` reply and a log line.
"""

from __future__ import annotations

import secrets
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import cast
from urllib.parse import urlsplit

import zmq

from exocli.errors import ExoError, ParameterError
from exocli.runtime import protocol as P
from exocli.runtime.planner import Planner
from exocli.runtime.types import Plan, PlanRequest

_LOOPBACK = {"127.0.0.1", "localhost", "::1", "[::1]"}


class PlannerUnavailable(ExoError):
    """The planner service cannot be reached or does not plan for this robot."""


def is_loopback(address: str) -> bool:
    """Whether a ZeroMQ address stays on this machine (``tcp://`` on a loopback host,
    ``ipc://``, ``inproc://``)."""
    if address.startswith(("ipc://", "inproc://")):
        return True
    if not address.startswith("tcp://"):
        return False
    host = urlsplit(address).hostname or ""
    return host in _LOOPBACK or host.startswith("127.")


class PlannerServer:
    """Serve one :class:`~exocli.runtime.planner.Planner` to one robot at a time.

    Parameters
    ----------
    planner : Planner
    address : str -- ZeroMQ address to bind, e.g. ``tcp://127.0.0.1:5555``
    secret : bytes or None -- shared secret (every message authenticated)
    allow_remote : bool -- allow binding an address that is not loopback (needs a secret)
    log : callable(str), optional
        Where connections and refused messages are reported (default stderr).
    """

    def __init__(self, planner: Planner, address: str, *, secret: bytes | None = None,
                 allow_remote: bool = False, log: Callable[[str], None] | None = None) -> None:
        if not is_loopback(address):
            if not allow_remote:
                raise ParameterError(f"{address} is not a loopback address; binding another "
                                     "interface needs --allow-remote and --secret-file")
            if not secret:
                raise ParameterError(f"binding {address} needs a shared secret "
                                     "(--secret-file): every message is then authenticated")
        self.planner = planner
        self.address = address
        self.secret = secret or None
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.session = ""
        self.last_seq = -1
        self.refused = 0
        self.served = 0
        self._ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.ROUTER)
        self._sock.setsockopt(zmq.LINGER, 0)
        try:
            self.port = self._bind(address)
        except zmq.ZMQError as e:
            self._sock.close()
            raise ParameterError(f"cannot bind {address}: {e}") from None

    def _bind(self, address: str) -> int | None:
        if address.startswith("tcp://") and address.endswith(":0"):
            return self._sock.bind_to_random_port(address[:-2])
        self._sock.bind(address)
        return None

    def close(self) -> None:
        """Unbind."""
        self._sock.close()

    def serve(self, *, stop: Callable[[], bool] | None = None, poll_ms: int = 100) -> None:
        """Answer requests until ``stop()`` is true (checked every ``poll_ms``)."""
        while stop is None or not stop():
            if self._sock.poll(poll_ms, zmq.POLLIN):
                frames = self._sock.recv_multipart()
                self._sock.send_multipart([frames[0], *self.handle(frames[1:])])

    def handle(self, frames: list[bytes]) -> list[bytes]:
        """The reply frames to one request (never raises for a client's mistake)."""
        seq = 0
        try:
            msg = P.decode(frames, secret=self.secret)
            seq = msg["seq"]
            reply_kind, body = self._dispatch(msg)
        except ExoError as e:
            self.refused += 1
            self.log(f"exo serve: refused a message: {e}")
            return P.encode("error", seq, {"error": str(e)}, session=self.session,
                            secret=self.secret)
        except Exception as e:  # a planner fault must not end the service: the robot holds
            self.refused += 1
            self.log(f"exo serve: the planner failed on a request: {type(e).__name__}: {e}")
            return P.encode("error", seq, {"error": f"planner failure ({type(e).__name__})"},
                            session=self.session, secret=self.secret)
        self.served += 1
        return P.encode(reply_kind, seq, body, session=self.session, secret=self.secret)

    def _dispatch(self, msg: P.Message) -> tuple[str, Mapping[str, object]]:
        kind, pl = msg["type"], self.planner
        if kind == "hello":
            body = cast("P.HelloBody", msg["body"])  # the schema checked it
            names = list(pl.joint_names)
            if list(body["joint_names"]) != names or abs(body["dt"] - pl.dt) > 1e-12 or \
                    body["mpc_every"] != pl.every:
                raise P.ProtocolError(
                    f"this planner plans for joints {names} at dt {pl.dt} s every "
                    f"{pl.every} ticks; the robot has {body['joint_names']}, dt {body['dt']}, "
                    f"every {body['mpc_every']}")
            self.session, self.last_seq = secrets.token_hex(16), msg["seq"]
            pl.reset()
            self.log(f"exo serve: a robot connected (session {self.session[:8]})")
            return "welcome", {"session": self.session, "joint_names": names, "dt": pl.dt,
                               "mpc_every": pl.every, "adjust": pl.adjuster is not None,
                               "duration": pl.tables.duration}
        if not self.session or msg["session"] != self.session:
            raise P.ProtocolError("unknown session: send a hello first")
        if msg["seq"] <= self.last_seq:
            raise P.ProtocolError(f"seq {msg['seq']} is not above the last one "
                                  f"{self.last_seq} (replayed or reordered)")
        self.last_seq = msg["seq"]
        if kind == "reset":
            pl.reset()
            return "ok", {}
        if kind == "plan":
            req = P.body_to_request(cast("P.PlanBody", msg["body"]), pl.n)
            return "plan_result", P.plan_to_body(pl.plan(req))
        raise P.ProtocolError(f"a planner does not take {kind!r} messages")


class RemotePlanner:
    """The robot side of the protocol: a plan source that asks ``exo serve``.

    Parameters
    ----------
    address : str -- the server's ZeroMQ address
    joint_names : sequence of str -- the robot's joints
    dt : float, s -- control period
    mpc_every : int -- control ticks per planner tick
    secret : bytes or None
    timeout_s : float, s
        How long :meth:`plan` waits for its answer; later is a missing answer (None).
    connect_timeout_s : float, s -- how long ``hello`` and ``reset`` may take

    Attributes
    ----------
    latencies_s : list of float -- round-trip time of every answered plan request
    missing : int -- plan requests with no valid answer in time
    errors : list of str -- the planner's error replies
    """

    def __init__(self, address: str, joint_names: Sequence[str], dt: float, mpc_every: int, *,
                 secret: bytes | None = None, timeout_s: float = 0.01,
                 connect_timeout_s: float = 5.0) -> None:
        self.address = address
        self.joint_names = list(joint_names)
        self.dt, self.mpc_every = float(dt), int(mpc_every)
        self.secret = secret or None
        self.timeout_s = timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.latencies_s: list[float] = []
        self.missing = 0
        self.errors: list[str] = []
        self.session = ""
        self._seq = 0
        self._lost = False
        self._ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.DEALER)
        self._sock.setsockopt(zmq.LINGER, 0)
        # queue only on a live connection: without a planner a request fails at once
        # (a queue would fill and then block the robot's loop)
        self._sock.setsockopt(zmq.IMMEDIATE, 1)
        self._sock.setsockopt(zmq.SNDHWM, 16)
        self._sock.connect(address)
        self.welcome = self._hello()

    def close(self) -> None:
        """Disconnect."""
        self._sock.close()

    def _exchange(self, kind: str, body: Mapping[str, object], timeout_s: float
                  ) -> P.Message | None:
        """Send one request; its reply (None: none in time, or an error reply)."""
        self._seq += 1
        seq = self._seq
        end = time.perf_counter() + timeout_s
        frames = P.encode(kind, seq, body, session=self.session, secret=self.secret)
        while True:
            try:
                self._sock.send_multipart(frames, flags=zmq.NOBLOCK)
                break
            except zmq.Again:  # no connection (yet): retry until the deadline
                if time.perf_counter() >= end:
                    return None
                time.sleep(min(1e-3, timeout_s / 10))
        while True:
            left = end - time.perf_counter()
            if left <= 0 or not self._sock.poll(max(1, int(left * 1000 + 0.999)), zmq.POLLIN):
                if time.perf_counter() >= end:
                    return None
                continue
            frames = self._sock.recv_multipart()
            try:
                msg = P.decode(frames, secret=self.secret)
            except ExoError as e:
                self.errors.append(str(e))
                continue
            if msg["seq"] != seq or (kind != "hello" and msg["session"] != self.session):
                continue  # a late answer to an earlier request, or another session's
            if msg["type"] == "error":
                self.errors.append(cast("P.ErrorBody", msg["body"])["error"])
                return None
            return msg

    def _hello(self) -> P.WelcomeBody:
        reply = self._exchange("hello", {"joint_names": self.joint_names, "dt": self.dt,
                                         "mpc_every": self.mpc_every},
                               self.connect_timeout_s)
        if reply is None or reply["type"] != "welcome":
            why = self.errors[-1] if self.errors else \
                f"no answer in {self.connect_timeout_s:g} s"
            raise PlannerUnavailable(f"planner at {self.address}: {why}; start it with "
                                     "'exo serve' (same ProMP, plant and secret)")
        welcome = cast("P.WelcomeBody", reply["body"])
        self.session = welcome["session"]
        return cast("P.WelcomeBody", dict(welcome))

    def reset(self) -> None:
        """Start a repetition on the planner (a lost planner stays lost: the controller
        holds)."""
        reply = self._exchange("reset", {}, self.connect_timeout_s)
        self._lost = reply is None or reply["type"] != "ok"

    def plan(self, req: PlanRequest) -> Plan | None:
        """The planner's answer to ``req``, or None if none came within ``timeout_s``."""
        t0 = time.perf_counter()
        reply = self._exchange("plan", P.request_to_body(req),
                               self.timeout_s if not self._lost else 1e-3)
        if reply is None or reply["type"] != "plan_result":
            self.missing += 1
            return None
        self._lost = False
        self.latencies_s.append(time.perf_counter() - t0)
        try:
            return P.body_to_plan(cast("P.PlanResultBody", reply["body"]))
        except (KeyError, TypeError, ValueError) as e:
            self.errors.append(f"unusable plan: {e}")
            self.missing += 1
            return None
