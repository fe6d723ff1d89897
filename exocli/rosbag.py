"""Real joint logs in: ROS 2 bags in MCAP (``exo import-mcap``), one per demonstration.

A bag holds ``sensor_msgs/msg/JointState`` messages on one topic (``/joint_states`` by
default): joint names, positions (rad), velocities (rad/s, optional: else differentiated)
and efforts. Torques come from other ``JointState`` topics' ``effort`` (or the joint
topic's own, when the torque topic is the joint topic): one for the interaction torque
estimate, one for the SEA / motor output torque, Nm, interpolated onto the joint samples.
Messages are decoded with ``mcap-ros2-support`` (no ROS install needed); the time of a
sample is its ``header.stamp`` (the log time when every stamp is zero).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exocli.demos import Demonstration
from exocli.errors import DataError, InputFileError, MessageError, ParameterError, SchemaError

JOINT_STATE = "sensor_msgs/msg/JointState"


@dataclass(frozen=True)
class BagMap:
    """Which topics and joints of a ROS 2 bag make a demonstration.

    Attributes
    ----------
    joint_topic : str
        Topic of the ``sensor_msgs/msg/JointState`` joint samples.
    joints : tuple of (str, str) or None
        ``(exo joint name, ROS joint name)`` pairs, in order. None: the joints of the first
        message, under their ROS names.
    interaction_topic, sea_topic : str or None
        ``JointState`` topics whose ``effort`` is the interaction torque estimate / the SEA
        (motor) output torque, Nm; None: not in the bag.
    """

    joint_topic: str = "/joint_states"
    joints: tuple[tuple[str, str], ...] | None = None
    interaction_topic: str | None = None
    sea_topic: str | None = None


@dataclass
class _Series:
    t: list[float]
    names: list[list[str]]
    fields: dict[str, list[Sequence[float]]]


def _open(p: Path, topics: Sequence[str]) -> dict[str, _Series]:
    """Decode the JointState messages of ``topics`` (each must exist with that type)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    if not p.exists():
        raise InputFileError("no such file", p)
    try:
        with p.open("rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            if summary is None:
                raise InputFileError("has no summary section (a truncated recording?); "
                                     "re-index it with 'mcap recover'", p)
            kinds = {c.topic: summary.schemas[c.schema_id].name if c.schema_id in
                     summary.schemas else "" for c in summary.channels.values()}
            for topic in topics:
                if topic not in kinds:
                    have = ", ".join(sorted(kinds)) or "none"
                    raise DataError(f"has no topic '{topic}' (its topics: {have}); name the "
                                    "right one with --joint-topic / --interaction-topic / "
                                    "--sea-topic", p)
                if kinds[topic] != JOINT_STATE:
                    raise SchemaError(f"topic '{topic}' is {kinds[topic] or 'schemaless'}, "
                                      f"not {JOINT_STATE}; give a JointState topic", p)
            out = {t: _Series([], [], {"position": [], "velocity": [], "effort": []})
                   for t in topics}
            for _, channel, message, msg in reader.iter_decoded_messages(topics=list(topics)):
                s = out[channel.topic]
                st = msg.header.stamp
                s.t.append(float(st.sec) + 1e-9 * float(st.nanosec))
                s.fields.setdefault("log", []).append([message.log_time * 1e-9])
                s.names.append(list(msg.name))
                for k in ("position", "velocity", "effort"):
                    s.fields[k].append(list(getattr(msg, k)))
    except (McapError, ValueError, KeyError, IndexError, EOFError, OSError, struct.error,
            UnicodeDecodeError) as e:  # a corrupt file or CDR payload
        raise InputFileError(f"cannot be read as a ROS 2 MCAP bag ({type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else ''})", p) from None
    for topic, s in out.items():
        if not s.t:
            raise DataError(f"topic '{topic}' has no messages", p)
        if not any(s.t):  # unstamped: the log time
            s.t = [x[0] for x in s.fields["log"]]
    return out


def _columns(p: Path, topic: str, s: _Series, ros_names: Sequence[str], key: str,
             optional: bool) -> NDArray[np.float64] | None:
    """``key`` of ``ros_names`` from every message, shape (T, n); None if all are empty."""
    rows: list[list[float]] = []
    for i, (names, vals) in enumerate(zip(s.names, s.fields[key], strict=True)):
        if not vals and optional:
            if rows:
                raise MessageError(p, topic, i + 1, key, f"is empty while earlier messages "
                                   f"have {key}; give it in every message or in none")
            continue
        if len(vals) != len(names):
            raise MessageError(p, topic, i + 1, key, f"has {len(vals)} values for "
                               f"{len(names)} joint names; every array must match 'name'")
        idx = {n: j for j, n in enumerate(names)}
        miss = [n for n in ros_names if n not in idx]
        if miss:
            raise MessageError(p, topic, i + 1, "name", f"has no joint '{miss[0]}' (its "
                               f"joints: {', '.join(names)}); fix --joints")
        rows.append([float(vals[idx[n]]) for n in ros_names])
    if not rows:
        return None
    if len(rows) != len(s.t):
        raise MessageError(p, topic, 1, key, f"is empty while later messages have {key}; "
                           "give it in every message or in none")
    a = np.asarray(rows, dtype=float)
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        raise MessageError(p, topic, int(bad[0, 0]) + 1, f"{key}[{int(bad[0, 1])}]",
                           "is NaN or infinite; values must be finite")
    return a


def _time(p: Path, topic: str, s: _Series) -> NDArray[np.float64]:
    t = np.asarray(s.t, dtype=float)
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise MessageError(p, topic, int(bad[0]) + 2, "header.stamp",
                           f"time {t[bad[0] + 1]:.6f} s is not after the previous message's "
                           f"{t[bad[0]]:.6f} s; time must be strictly increasing")
    return t


def read_demo_bag(path: str | Path, bag_map: BagMap | None = None,
                  joint_names: Sequence[str] | None = None, subject: str | None = None,
                  repetition: int = 0, task: str = "unknown") -> Demonstration:
    """Read one demonstration from a ROS 2 MCAP bag.

    Parameters
    ----------
    path : path
        The bag (``.mcap``, ROS 2 ``cdr`` encoding).
    bag_map : BagMap, optional
        Topics and joint mapping; default ``BagMap()``.
    joint_names : sequence of str, optional
        Required exo joints, in order.
    subject : str, optional
        Default: the file name without extension.
    repetition : int
    task : str

    Returns
    -------
    Demonstration
        ``t`` (T,) s from the first joint sample; ``q`` (T, n) rad; ``qd`` (T, n) rad/s
        (``np.gradient`` of ``q`` when the messages have no velocities); ``tau_e``,
        ``tau_sea`` (T, n) Nm or None.
    """
    p = Path(path)
    bm = bag_map if bag_map is not None else BagMap()
    topics = [bm.joint_topic] + [t for t in (bm.interaction_topic, bm.sea_topic)
                                 if t is not None and t != bm.joint_topic]
    series = _open(p, list(dict.fromkeys(topics)))
    js = series[bm.joint_topic]
    pairs = bm.joints if bm.joints is not None else tuple((n, n) for n in js.names[0])
    names = tuple(n for n, _ in pairs)
    ros = [r for _, r in pairs]
    if joint_names is not None and tuple(joint_names) != names:
        raise DataError(f"has joints {list(names)} but {list(joint_names)} are required "
                        "(wrong joint count or order; map them with --joints)", p)
    if len(js.t) < 2:
        raise DataError(f"topic '{bm.joint_topic}' has fewer than two messages", p)
    t = _time(p, bm.joint_topic, js)
    q = _columns(p, bm.joint_topic, js, ros, "position", optional=False)
    qd = _columns(p, bm.joint_topic, js, ros, "velocity", optional=True)
    t0 = t - t[0]
    if q is None:
        raise DataError(f"topic '{bm.joint_topic}' has no positions", p)
    if qd is None:
        qd = np.gradient(q, t0, axis=0)

    def torque(topic: str | None) -> NDArray[np.float64] | None:
        if topic is None:
            return None
        s = series[topic]
        e = _columns(p, topic, s, ros, "effort", optional=True)
        if e is None:
            raise DataError(f"topic '{topic}' has no efforts; give a torque topic whose "
                            "JointState messages fill 'effort'", p)
        if topic == bm.joint_topic:
            return e
        tt = _time(p, topic, s) - t[0]
        return np.column_stack([np.interp(t0, tt, e[:, j]) for j in range(e.shape[1])])

    # source "csv": the /demos schema's word for an imported real log
    return Demonstration(
        joint_names=names, t=t0, q=q, qd=qd, tau_e=torque(bm.interaction_topic),
        tau_sea=torque(bm.sea_topic), subject=subject if subject is not None else p.stem,
        repetition=repetition, task=task, source="csv", wearer="unknown")


def check_topic(name: str, value: str | None) -> str | None:
    """A topic option, or a :class:`ParameterError` if it is not an absolute ROS name."""
    if value is not None and not value.startswith("/"):
        raise ParameterError(f"{name} '{value}' must be a topic name starting with '/'")
    return value


def bag_map(joint_topic: str = "/joint_states", joints: Any = None,
            interaction_topic: str | None = None, sea_topic: str | None = None) -> BagMap:
    """A checked :class:`BagMap` from command-line values."""
    return BagMap(joint_topic=check_topic("--joint-topic", joint_topic) or "/joint_states",
                  joints=joints, interaction_topic=check_topic("--interaction-topic",
                                                               interaction_topic),
                  sea_topic=check_topic("--sea-topic", sea_topic))
