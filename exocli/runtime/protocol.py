"""The planner protocol, version 1: messages between a robot and ``exo serve``.

Every message is a ZeroMQ message of one or two frames:

1. the payload, UTF-8 JSON: ``{"v": 1, "type": ..., "seq": ..., "session": ..., "body":
   {...}}``, validated against ``schemas/exo.PlannerMessage.json`` (and the checks a schema
   cannot state: vector lengths equal the joint count, finite numbers);
2. with a shared secret, the tag: HMAC-SHA256 (32 raw bytes) of ``session + payload``,
   where ``session`` is the per-session nonce the planner sent in its ``welcome`` (empty
   for the ``hello`` that asks for it). Messages of a session carry strictly increasing
   ``seq``; a replayed or reordered message is refused.

Requests (robot -> planner) and their replies:

``hello`` {joint_names, dt, mpc_every} -> ``welcome`` {session, joint_names, dt,
mpc_every, adjust, duration}; ``reset`` {} -> ``ok`` {}; ``plan`` {a
:class:`~exocli.runtime.types.PlanRequest`} -> ``plan_result`` {a
:class:`~exocli.runtime.types.Plan`}; any refused request -> ``error`` {error}.

docs/runtime.md describes it for clients in other languages.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
from collections.abc import Callable, Mapping, Sequence
from functools import lru_cache
from importlib import resources
from typing import TypedDict, cast

import fastjsonschema

from exocli.errors import DataError
from exocli.jsontypes import JSON
from exocli.runtime.types import Event, Plan, PlanRequest, PlanTelemetry

#: The protocol version this module speaks.
VERSION = 1
#: Name of the JSON schema of a message.
SCHEMA = "exo.PlannerMessage"
TAG_BYTES = 32


class ProtocolError(DataError):
    """A message that breaks the protocol (not JSON, its schema, its version, its tag)."""


class Message(TypedDict):
    """One decoded message (schema ``exo.PlannerMessage``); ``body`` is one of the body
    types below, by ``type`` (the schema checked which)."""

    v: int
    type: str
    seq: int
    session: str
    body: dict[str, JSON]


class HelloBody(TypedDict):
    """``hello`` (robot -> planner): the robot's joints, control period (s) and control
    ticks per planner tick."""

    joint_names: list[str]
    dt: float
    mpc_every: int


class WelcomeBody(TypedDict):
    """``welcome`` (planner -> robot): the session nonce and what the planner plans for."""

    session: str
    joint_names: list[str]
    dt: float
    mpc_every: int
    adjust: bool
    duration: float


class ErrorBody(TypedDict):
    """``error`` (planner -> robot): why the planner refused a request."""

    error: str


class PlanBody(TypedDict):
    """``plan`` (robot -> planner): a :class:`PlanRequest`."""

    tick: int
    clock: int
    q: list[float]
    qd: list[float]
    tau_e: list[float]
    q_d: list[float] | None
    qd_d: list[float] | None
    resumed: bool


class TelemetryBody(TypedDict):
    """The :class:`PlanTelemetry` of a ``plan_result`` (``q_slack`` null for NaN)."""

    status: str
    solve_time_us: float
    build_time_us: float
    grader_us: float
    mpc_us: float
    in_band: bool
    band_excess: float
    q_slack: float | None


class PlanResultBody(TypedDict):
    """``plan_result`` (planner -> robot): a :class:`Plan`; ``events`` as ``[tick, event]``
    pairs."""

    clock: int
    q_d: list[list[float]]
    qd_d: list[list[float]]
    qdd_d: list[list[float]]
    s: float
    w: float
    events: list[tuple[int, Event]]
    telemetry: TelemetryBody


@lru_cache(maxsize=1)
def _validator() -> Callable[[object], object]:
    text = resources.files("exocli").joinpath("schemas", f"{SCHEMA}.json").read_text()
    return fastjsonschema.compile(json.loads(text))


def _reject_constant(name: str) -> float:
    raise ProtocolError(f"{name} is not a JSON number; send finite numbers (null where the "
                        "schema allows it)")


def tag(secret: bytes, session: str, payload: bytes) -> bytes:
    """HMAC-SHA256 of ``session + payload`` under ``secret``."""
    return hmac.new(secret, session.encode() + payload, hashlib.sha256).digest()


def encode(kind: str, seq: int, body: Mapping[str, object], *, session: str = "",
           secret: bytes | None = None) -> list[bytes]:
    """The frames of one message (the tag frame only with a secret)."""
    msg = {"v": VERSION, "type": kind, "seq": seq, "session": session, "body": body}
    payload = json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
    return [payload] if secret is None else [payload, tag(secret, session, payload)]


def decode(frames: list[bytes], *, secret: bytes | None = None) -> Message:
    """Parse and check one message.

    Parameters
    ----------
    frames : list of bytes -- the ZeroMQ frames
    secret : bytes or None
        The shared secret (None: no tags); the tag covers the message's own ``session``
        nonce, which the receiver then compares with its session's.

    Raises
    ------
    ProtocolError
        Anything that is not a valid version-1 message (the message says what).
    """
    if not frames or len(frames) > 2:
        raise ProtocolError(f"a message has 1 or 2 frames, not {len(frames)}")
    payload = frames[0]
    try:
        msg = json.loads(payload, parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ProtocolError(f"payload is not UTF-8 JSON ({e})") from None
    if not isinstance(msg, dict):
        raise ProtocolError("payload must be a JSON object")
    if msg.get("v") != VERSION:
        raise ProtocolError(f"protocol version {msg.get('v')!r}; this planner speaks "
                            f"version {VERSION}")
    try:
        _validator()(msg)
    except fastjsonschema.JsonSchemaValueException as e:
        raise ProtocolError(f"message breaks {SCHEMA}: {e.message}") from None
    if secret is not None:
        if len(frames) != 2 or not hmac.compare_digest(
                frames[1], tag(secret, msg["session"], payload)):
            raise ProtocolError("authentication failed: missing or invalid HMAC tag (the "
                                "robot and the planner must share the same secret)")
    return cast("Message", msg)  # the schema checked its shape


def _vec(x: Sequence[float], n: int, what: str) -> list[float]:
    if len(x) != n:
        raise ProtocolError(f"{what} has {len(x)} values; the robot has {n} joints")
    return [float(v) for v in x]


def request_to_body(req: PlanRequest) -> PlanBody:
    """A :class:`PlanRequest` as a ``plan`` body."""
    return {"tick": req.tick, "clock": req.clock, "q": req.q, "qd": req.qd,
            "tau_e": req.tau_e, "q_d": req.q_d, "qd_d": req.qd_d, "resumed": req.resumed}


def body_to_request(b: PlanBody, n: int) -> PlanRequest:
    """A ``plan`` body as a :class:`PlanRequest` (vector lengths checked)."""
    if (b["q_d"] is None) != (b["qd_d"] is None):
        raise ProtocolError("q_d and qd_d are both given or both null")
    for key in ("q", "qd", "tau_e"):  # NaN cannot be sent: the robot validates its state
        _vec(b[key], n, key)
    return PlanRequest(
        tick=b["tick"], clock=b["clock"], q=_vec(b["q"], n, "q"), qd=_vec(b["qd"], n, "qd"),
        tau_e=_vec(b["tau_e"], n, "tau_e"),
        q_d=None if b["q_d"] is None else _vec(b["q_d"], n, "q_d"),
        qd_d=None if b["qd_d"] is None else _vec(b["qd_d"], n, "qd_d"),
        resumed=bool(b["resumed"]))


def plan_to_body(p: Plan) -> PlanResultBody:
    """A :class:`Plan` as a ``plan_result`` body (a NaN slack as null)."""
    tel = p.telemetry
    return {"clock": p.clock, "q_d": p.q_d, "qd_d": p.qd_d, "qdd_d": p.qdd_d, "s": p.s,
            "w": p.w, "events": [(i, e) for i, e in p.events],
            "telemetry": {
                "status": tel.status, "solve_time_us": tel.solve_time_us,
                "build_time_us": tel.build_time_us, "grader_us": tel.grader_us,
                "mpc_us": tel.mpc_us, "in_band": tel.in_band, "band_excess": tel.band_excess,
                "q_slack": None if math.isnan(tel.q_slack) else tel.q_slack}}


def body_to_plan(b: PlanResultBody) -> Plan:
    """A ``plan_result`` body as a :class:`Plan` (its limits are the controller's to
    check)."""
    t = b["telemetry"]
    tel = PlanTelemetry(
        status=t["status"], solve_time_us=float(t["solve_time_us"]),
        build_time_us=float(t["build_time_us"]), grader_us=float(t["grader_us"]),
        mpc_us=float(t["mpc_us"]), in_band=bool(t["in_band"]),
        band_excess=float(t["band_excess"]),
        q_slack=math.nan if t["q_slack"] is None else float(t["q_slack"]))
    return Plan(clock=b["clock"], q_d=b["q_d"], qd_d=b["qd_d"], qdd_d=b["qdd_d"],
                s=float(b["s"]), w=float(b["w"]), telemetry=tel,
                events=[(int(i), e) for i, e in b["events"]])
