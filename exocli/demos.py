"""Demonstrations: the unit of data that ``record`` and ``import-csv`` produce.

A demonstration file holds, per demonstration, a ``/demos`` message (subject,
repetition, task, start, duration) and the time series of ``/robot/...`` channels
(and, for simulated ones, ``/sim/...`` truth). Samples carry their demonstration index
(``demo``) and their time from the demonstration start (``t``, s); the MCAP log time is
nanoseconds from the file start.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from exocli.errors import DataError, ParameterError
from exocli.mcapio import EncodedSink, McapFile, McapWriter, read_mcap

FloatArray = NDArray[np.float64]

#: What a demonstration file must contain, and how to make it.
DEMO_TOPICS = ("/demos", "/robot/joint_state")
DEMO_HINT = "make demonstrations with 'exo record' or 'exo import-csv'"


@dataclass(frozen=True)
class Demonstration:
    """One demonstration of a task.

    Attributes
    ----------
    joint_names : tuple of str
    t : ndarray, shape (T,), s
        Time from the demonstration start, strictly increasing.
    q : ndarray, shape (T, n), rad
        Measured joint angles.
    qd : ndarray, shape (T, n), rad/s
        Measured joint velocities.
    tau_e : ndarray, shape (T, n), Nm, or None
        Interaction torque estimate (see :mod:`exocli.observer`), if recorded.
    tau_sea : ndarray, shape (T, n), Nm, or None
        SEA output torque, if recorded.
    subject, task, source, wearer : str
    repetition : int
    """

    joint_names: tuple[str, ...]
    t: FloatArray
    q: FloatArray
    qd: FloatArray
    tau_e: FloatArray | None = None
    tau_sea: FloatArray | None = None
    subject: str = "unknown"
    repetition: int = 0
    task: str = "unknown"
    source: str = "sim"
    wearer: str = "healthy"
    extra: Mapping[str, FloatArray] = field(default_factory=dict)

    @property
    def duration(self) -> float:
        """Duration, s."""
        return float(self.t[-1] - self.t[0])


def _encode(obj: Mapping) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _json(obj: object) -> str:
    """``obj`` as :func:`_encode` writes it inside a message (a key, the joint names)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def _columns(a: np.ndarray, rows: int) -> tuple[str, list] | None:
    """The ``%`` conversion and the per-row values of one field, as :func:`_encode` writes them.

    Parameters
    ----------
    a : ndarray, shape (rows,) or (rows, n)
    rows : int

    Returns
    -------
    (spec, values) or None
        ``spec``: the field's text with one ``%`` conversion per value (``%r`` for a float,
        which is what :mod:`json` writes, ``%d`` for an int, ``%s`` with ``true``/``false``
        for a bool); ``values``: one tuple per row. None when the array is of another kind
        or shape, or holds NaN or infinity (the caller then encodes with :mod:`json`, which
        refuses non-finite values).
    """
    if a.ndim not in (1, 2) or a.shape[0] != rows:
        return None
    kind = a.dtype.kind
    if kind == "f":
        if not np.isfinite(a).all():
            return None
        spec = "%r"
        vals = a.tolist()
    elif kind == "b":
        spec = "%s"
        vals = np.where(a, "true", "false").tolist()
    elif kind in "iu":
        spec = "%d"
        vals = a.tolist()
    else:
        return None
    if a.ndim == 1:
        return spec, [(v,) for v in vals]
    return "[" + ",".join([spec] * a.shape[1]) + "]", vals


def _series_messages(demo: int, t: list[float], names: list[str],
                     fields: Mapping[str, NDArray]) -> list[bytes] | None:
    """The messages of :func:`write_series`, encoded without building dicts.

    The same bytes as ``_encode({"demo": demo, "t": t[i], "name": names, **fields_i})``
    (float text by ``repr``, as :mod:`json` writes it; tests/test_record.py checks the
    equality); None when that cannot be done this way (see :func:`_columns`).
    """
    if type(demo) is not int or not all(math.isfinite(x) for x in t) \
            or any(k in ("demo", "t", "name") or not isinstance(k, str) for k in fields):
        return None
    parts, cols = [], []
    for k, v in fields.items():
        c = _columns(np.asarray(v), len(t))
        if c is None:
            return None
        parts.append("," + _json(k).replace("%", "%%") + ":" + c[0])
        cols.append(c[1])
    fmt = (f'{{"demo":{demo},"t":' + "%r" + ',"name":' + _json(names).replace("%", "%%")
           + "".join(parts) + "}")
    if len(cols) == 1:
        return [(fmt % (ti, *a)).encode() for ti, a in zip(t, cols[0], strict=True)]
    if len(cols) == 2:
        return [(fmt % (ti, *a, *b)).encode()
                for ti, a, b in zip(t, cols[0], cols[1], strict=True)]
    return [(fmt % (ti, *(x for c in row for x in c))).encode()
            for ti, *row in zip(t, *cols, strict=True)]


def write_series(writer: EncodedSink, topic: str, demo: int, start_ns: int, t: FloatArray,
                 names: Sequence[str], fields: Mapping[str, NDArray]) -> None:
    """Write a per-joint time series, one message per sample.

    Parameters
    ----------
    writer : McapWriter or EncodedSink
    topic : str
        Registered topic whose schema has ``demo``, ``t``, ``name`` and the given fields.
    demo : int
        Demonstration index.
    start_ns : int
        Log time of ``t = 0``, ns from the file start.
    t : ndarray, shape (T,), s
    names : sequence of str, length n
    fields : mapping of str to ndarray, shape (T, n)
    """
    names_l = list(names)
    t_l = np.asarray(t, dtype=float).tolist()
    fast = _series_messages(demo, t_l, names_l, fields)
    if fast is not None:
        put = writer.write_encoded
        for ti, data in zip(t_l, fast, strict=True):
            put(topic, start_ns + int(round(ti * 1e9)), data)
        return
    cols = {k: np.asarray(v).tolist() for k, v in fields.items()}
    for i, ti in enumerate(t_l):
        msg = {"demo": demo, "t": ti, "name": names_l}
        for k, v in cols.items():
            msg[k] = v[i]
        writer.write_encoded(topic, start_ns + int(round(ti * 1e9)), _encode(msg))


def _joint_states_messages(ns: list[int], names: Sequence[str], q: FloatArray, qd: FloatArray,
                           effort: FloatArray | None) -> list[bytes] | None:
    """The messages of :func:`write_foxglove_joint_states` without dicts (same bytes), or None."""
    arrays = [np.asarray(q), np.asarray(qd)] + ([] if effort is None else [np.asarray(effort)])
    n = len(names)
    if not all(isinstance(x, str) for x in names) or any(
            a.ndim != 2 or a.shape != (len(ns), n) or a.dtype.kind != "f"
            or not np.isfinite(a).all() for a in arrays):
        return None
    keys = ("position", "velocity", "effort")[:len(arrays)]
    joints = ",".join(
        '{"name":' + _json(name).replace("%", "%%") + "".join(f',"{k}":%r' for k in keys) + "}"
        for name in names)
    fmt = '{"timestamp":{"sec":%d,"nsec":%d},"joints":[' + joints + "]}"
    rows = np.stack(arrays, axis=2).reshape(len(ns), -1).tolist()  # per joint: q, qd, effort
    return [(fmt % (t // 1_000_000_000, t % 1_000_000_000, *r)).encode()
            for t, r in zip(ns, rows, strict=True)]


def write_foxglove_joint_states(writer: EncodedSink, start_ns: int, t: FloatArray,
                                names: Sequence[str], q: FloatArray, qd: FloatArray,
                                effort: FloatArray | None = None) -> None:
    """Publish the joint state as ``foxglove.JointStates`` on ``/foxglove/joint_states``."""
    ns_l = [start_ns + int(round(ti * 1e9)) for ti in np.asarray(t, dtype=float).tolist()]
    fast = _joint_states_messages(ns_l, names, q, qd, effort)
    if fast is not None:
        put = writer.write_encoded
        for ns, data in zip(ns_l, fast, strict=True):
            put("/foxglove/joint_states", ns, data)
        return
    ql, qdl = q.tolist(), qd.tolist()
    el = effort.tolist() if effort is not None else None
    for i, ns in enumerate(ns_l):
        joints = []
        for j, name in enumerate(names):
            js = {"name": name, "position": ql[i][j], "velocity": qdl[i][j]}
            if el is not None:
                js["effort"] = el[i][j]
            joints.append(js)
        writer.write_encoded("/foxglove/joint_states", ns, _encode(
            {"timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
             "joints": joints}))


def write_demo_header(writer: McapWriter, index: int, demo: Demonstration, start_ns: int) -> None:
    """Write the ``/demos`` message of one demonstration."""
    writer.write("/demos", start_ns, {
        "demo": index, "subject": demo.subject, "repetition": int(demo.repetition),
        "task": demo.task, "source": demo.source, "start_time_ns": int(start_ns),
        "duration_s": demo.duration, "wearer": demo.wearer, "n_samples": int(len(demo.t))})


def write_demonstration(writer: McapWriter, index: int, demo: Demonstration,
                        start_ns: int) -> int:
    """Write one demonstration's robot channels; returns the log time after its end, ns.

    Writes ``/demos``, ``/robot/joint_state``, ``/foxglove/joint_states`` and, when present,
    ``/robot/interaction_torque`` and ``/robot/sea_torque``.
    """
    names = demo.joint_names
    write_demo_header(writer, index, demo, start_ns)
    write_series(writer, "/robot/joint_state", index, start_ns, demo.t, names,
                 {"position": demo.q, "velocity": demo.qd})
    write_foxglove_joint_states(writer, start_ns, demo.t, names, demo.q, demo.qd, demo.tau_sea)
    if demo.tau_sea is not None:
        write_series(writer, "/robot/sea_torque", index, start_ns, demo.t, names,
                     {"torque": demo.tau_sea})
    if demo.tau_e is not None:
        write_series(writer, "/robot/interaction_torque", index, start_ns, demo.t, names,
                     {"torque": demo.tau_e})
    return next_start_ns(start_ns, demo.t)


def next_start_ns(start_ns: int, t: FloatArray) -> int:
    """Log time at which the next demonstration starts: one sample period after this one."""
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.01
    return start_ns + int(round((float(t[-1]) + dt) * 1e9))


def demos_from_file(f: McapFile) -> list[Demonstration]:
    """Collect the demonstrations of a read file (see :func:`load_demonstrations`)."""
    f.require(*DEMO_TOPICS, hint=DEMO_HINT)
    names = f.joint_names()
    headers = {m["demo"]: m for _, m in f.messages["/demos"]}

    def by_demo(topic: str, *keys: str) -> dict[int, dict[str, list]]:
        out: dict[int, dict[str, list]] = {}
        for _, m in f.messages.get(topic, []):
            d = out.setdefault(m["demo"], {k: [] for k in ("t", *keys)})
            d["t"].append(m["t"])
            for k in keys:
                d[k].append(m[k])
        return out

    js = by_demo("/robot/joint_state", "position", "velocity")
    te = by_demo("/robot/interaction_torque", "torque")
    ts = by_demo("/robot/sea_torque", "torque")
    demos: list[Demonstration] = []
    for idx in sorted(headers):
        h = headers[idx]
        if idx not in js:
            raise DataError(f"demonstration {idx} has no /robot/joint_state samples", f.path)
        t = np.asarray(js[idx]["t"], dtype=float)
        if len(t) < 2 or np.any(np.diff(t) <= 0):
            raise DataError(f"demonstration {idx}: time is not strictly increasing or has fewer "
                            "than two samples", f.path)

        def aligned(src: dict[int, dict[str, list]], idx: int = idx,
                    t: FloatArray = t) -> FloatArray | None:
            if idx not in src:
                return None
            tt = np.asarray(src[idx]["t"], dtype=float)
            val = np.asarray(src[idx]["torque"], dtype=float)
            if len(tt) == len(t) and np.allclose(tt, t):
                return val
            return np.column_stack([np.interp(t, tt, val[:, j]) for j in range(val.shape[1])])

        demos.append(Demonstration(
            joint_names=names, t=t,
            q=np.asarray(js[idx]["position"], dtype=float),
            qd=np.asarray(js[idx]["velocity"], dtype=float),
            tau_e=aligned(te), tau_sea=aligned(ts),
            subject=str(h["subject"]), repetition=int(h["repetition"]), task=str(h["task"]),
            source=str(h["source"]), wearer=str(h.get("wearer", "healthy"))))
    return demos


def load_demonstrations(path: str | Path, joint_names: Sequence[str] | None = None
                        ) -> list[Demonstration]:
    """Read every demonstration of a file written by ``exo record`` or ``exo import-csv``.

    Parameters
    ----------
    path : path
    joint_names : sequence of str, optional
        Expected joint set; a file for other joints is refused.

    Returns
    -------
    list of Demonstration
    """
    return read_demonstrations(path, joint_names)[0]


def read_demonstrations(path: str | Path, joint_names: Sequence[str] | None = None
                        ) -> tuple[list[Demonstration], McapFile]:
    """:func:`load_demonstrations` and the file it read (its provenance and metadata, so
    a caller that needs them does not read and validate the file a second time).

    Returns
    -------
    (list of Demonstration, McapFile)
    """
    f = read_mcap(path, require=DEMO_TOPICS, joint_names=joint_names, hint=DEMO_HINT,
                  topics=("/demos", "/robot/joint_state", "/robot/interaction_torque",
                          "/robot/sea_torque"))
    return demos_from_file(f), f


def select_subject(demos: Sequence[Demonstration], subject: str | None, path: str | Path
                   ) -> list[Demonstration]:
    """The demonstrations of one subject (all of them for ``subject=None``).

    Parameters
    ----------
    demos : sequence of Demonstration
        Every demonstration of a file.
    subject : str or None
        A subject name of the file's ``/demos`` records (``exo record``: ``S1``, ``S2``...).
    path : path
        The file, for the error message.

    Returns
    -------
    list of Demonstration
        Those of ``subject``, in file order.

    Raises
    ------
    ParameterError
        No demonstration of ``subject`` in the file (the message lists the subjects), or
        only one (a ProMP needs at least two).
    """
    if subject is None:
        return list(demos)
    sel = [d for d in demos if d.subject == subject]
    if len(sel) < 2:
        names = sorted({d.subject for d in demos})
        have = ", ".join(names[:6]) + (f", ... ({len(names)} subjects)" if len(names) > 6
                                       else "")
        what = ("no demonstration" if not sel else
                "only one demonstration (a ProMP needs at least 2)")
        raise ParameterError(f"--subject {subject}: {what} of that subject in {path} "
                             f"(its subjects: {have})")
    return sel
