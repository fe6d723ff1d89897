"""The Foxglove-native channels of exo files: robot description, safety log, time base.

* ``/robot_description`` (``std_msgs/String``, JSON ``{"data": urdf}``): Foxglove's 3D
  panel loads a URDF from this topic (or from any ``std_msgs/String`` topic chosen as a
  URDF layer's source) and animates its joints from a ``foxglove.JointStates`` topic
  (``/foxglove/joint_states``; the joint names are the plant's). It is written at the
  start of every demonstration / repetition, so a viewer that seeks still finds it.
  Sessions add ``/robot_description/adjusted``: the same arm, semi-transparent, links
  prefixed ``adjusted/``, driven by ``/foxglove/adjusted_joint_states`` (the adjusted
  reference).
* ``/safety/log`` (``foxglove.Log``): each ``/safety/events`` message as a log line; the
  level follows the kind (:func:`event_level`).
* The time base: log times are nanoseconds from the file's start (the Unix epoch), unless
  a start time is given (``--start-time``): then every log time, and every timestamp inside
  a message, is shifted by it, so files of one study line up on a real timeline.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta
from typing import TYPE_CHECKING, Any

from exocli.errors import ParameterError

if TYPE_CHECKING:
    from exocli.mcapio.writer import EncodedSink

#: foxglove.Log levels.
INFO, WARNING, ERROR = 2, 3, 4

#: Safety event kinds logged as errors (the robot holds) and as information (an episode
#: or a fault that ended); every other kind (a limit enforced, an MPC fallback, a clamp,
#: unknown kinds) is a warning.
ERROR_KINDS = frozenset({"hold_start", "sensor_nan", "sensor_frozen", "planner_lost",
                         "planner_refused"})
INFO_KINDS = frozenset({"score_unsafe", "hold_end", "sensor_recovered", "brake_released",
                        "band_return_end", "planner_lost_end"})

#: Name of the metadata record with the file's time base.
TIME_METADATA = "exo.time"




def event_level(kind: str) -> int:
    """The ``foxglove.Log`` level of a safety event kind.

    Parameters
    ----------
    kind : str
        ``/safety/events`` kind, for example ``hold_start``, ``range``, ``score_unsafe``.

    Returns
    -------
    int
        4 (error) for a hold or what causes one, 2 (info) for a grader score episode or
        something that ended, 3 (warning) otherwise.
    """
    if kind in ERROR_KINDS:
        return ERROR
    if kind in INFO_KINDS or kind.endswith("_end"):
        return INFO
    return WARNING


def encode(message: dict[str, Any]) -> bytes:
    """The JSON bytes exo writes for a message (as :meth:`McapWriter.write`)."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()


def log_message(log_time_ns: int, demo: int, event: dict[str, Any]) -> dict[str, Any]:
    """The ``foxglove.Log`` message of one safety event.

    Parameters
    ----------
    log_time_ns : int
        Its log time, ns (also its timestamp).
    demo : int
        Repetition index.
    event : dict
        ``{"t", "kind", "joint", "detail"}`` as on ``/safety/events``.
    """
    kind = str(event["kind"])
    joint = event.get("joint")
    where = f" {joint}" if joint is not None else ""
    return {"timestamp": {"sec": log_time_ns // 1_000_000_000, "nsec": log_time_ns % 1_000_000_000},
            "level": event_level(kind),
            "message": f"repetition {demo}, t = {float(event['t']):.3f} s: {kind}{where}: "
                       f"{event.get('detail', '')}",
            "name": "exo.safety", "file": "", "line": 0}


def robot_description(urdf: str) -> bytes:
    """The ``/robot_description`` message (``std_msgs/String``) of a URDF document."""
    return encode({"data": urdf})


def robot_descriptions(params: Any, adjusted: bool) -> list[tuple[str, bytes]]:
    """``(topic, message)`` of the robot description(s) of a file.

    Parameters
    ----------
    params : PlantParams
    adjusted : bool
        Also the semi-transparent arm of the adjusted reference (sessions).
    """
    from exocli.sim.urdf import urdf_text

    out = [("/robot_description", robot_description(urdf_text(params, visuals=True)))]
    if adjusted:
        out.append(("/robot_description/adjusted", robot_description(urdf_text(
            params, visuals=True, link_prefix="adjusted/", alpha=0.35,
            robot_name="exo_adjusted"))))
    return out


class Retopic:
    """A writer that forwards every message to ``writer`` under another topic.

    Parameters
    ----------
    writer : McapWriter (or anything with ``write_encoded``)
    topic : str
        The topic every message is written on.
    """

    def __init__(self, writer: EncodedSink, topic: str) -> None:
        self._w, self._topic = writer, topic

    def write_encoded(self, topic: str, log_time_ns: int, data: bytes) -> None:
        self._w.write_encoded(self._topic, log_time_ns, data)


def parse_start_time(value: str | None) -> int:
    """The file's start time in ns since the Unix epoch (0: no start time, as before).

    Parameters
    ----------
    value : str or None
        ``now``, or an ISO-8601 date-time (``2026-03-02T09:30:00+01:00``; without an offset
        it is taken as UTC), or None.

    Raises
    ------
    ParameterError
        When the text is not a date-time, or lies before 1970.
    """
    if value is None:
        return 0
    if value.strip().lower() == "now":
        return int(datetime.now(UTC).timestamp() * 1e6) * 1000
    try:
        when = datetime.fromisoformat(value.strip())
    except ValueError:
        raise ParameterError(f"--start-time '{value}' is not an ISO-8601 date-time (for "
                             "example 2026-03-02T09:30:00+01:00) or 'now'") from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    delta = when - datetime(1970, 1, 1, tzinfo=UTC)
    ns = (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000
    if ns < 0:
        raise ParameterError(f"--start-time '{value}' lies before 1970")
    return ns


def iso_time(ns: int) -> str:
    """ISO-8601 UTC text of a time in ns since the epoch (microsecond precision)."""
    when = datetime(1970, 1, 1, tzinfo=UTC) + timedelta(microseconds=ns // 1000)
    return when.isoformat().replace("+00:00", "Z")


def time_metadata(start_ns: int) -> dict[str, str]:
    """The ``exo.time`` metadata record: the time base of the file's log times."""
    if start_ns == 0:
        return {"base": "file start", "start_time_ns": "0"}
    return {"base": "wall clock (UTC)", "start_time": iso_time(start_ns),
            "start_time_ns": str(start_ns)}
