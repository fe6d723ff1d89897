"""Real joint logs in: one CSV file per demonstration.

Format (documented in the README): a header row, then one row per sample.

=================  ========  ==========================================================
column             required  meaning
=================  ========  ==========================================================
``time``           yes       time in seconds, strictly increasing (any start)
``q_<joint>``      yes       joint angle of each joint, deg or rad (``--units``)
``qd_<joint>``     no        joint velocity, deg/s or rad/s; else differentiated
``tau_<joint>``    no        interaction torque estimate, Nm
``tau_sea_<joint>``  no      SEA output torque, Nm
=================  ========  ==========================================================

The joints are the ``q_`` columns in their order (for example ``q_J1,q_J2,q_J4``).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from exocli.demos import Demonstration
from exocli.errors import DataError, InputFileError, ParameterError

UNITS = ("deg", "rad")


def read_demo_csv(path: str | Path, units: str = "deg", joint_names: Sequence[str] | None = None,
                  subject: str | None = None, repetition: int = 0, task: str = "unknown"
                  ) -> Demonstration:
    """Read one demonstration from a CSV log.

    Parameters
    ----------
    path : path
        The CSV file.
    units : {"deg", "rad"}
        Units of the ``q_`` and ``qd_`` columns.
    joint_names : sequence of str, optional
        Required joints; the file must have exactly these ``q_`` columns, in this order.
    subject : str, optional
        Subject identifier; defaults to the file name without extension.
    repetition : int
    task : str

    Returns
    -------
    Demonstration
        Angles in rad, velocities in rad/s (``np.gradient`` of the angles when the file has
        no ``qd_`` columns), time shifted to start at 0.
    """
    p = Path(path)
    if units not in UNITS:
        raise ParameterError(f"--units must be one of {', '.join(UNITS)}, not '{units}'")
    if not p.exists():
        raise InputFileError("no such file", p)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise InputFileError(f"cannot be read as UTF-8 text ({type(e).__name__})", p) from None
    rows = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
    if not rows:
        raise InputFileError("is empty; expected a header row 'time,q_J1,...' and samples", p)
    header = [c.strip() for c in rows[0]]
    if len(set(header)) != len(header):
        raise DataError("has duplicate column names", p)
    if "time" not in header:
        raise DataError("has no 'time' column (seconds); see the README for the CSV format", p)
    q_cols = [c for c in header if c.startswith("q_")]
    if not q_cols:
        raise DataError("has no joint angle columns 'q_<joint>'; see the README for the CSV "
                        "format", p)
    names = tuple(c[2:] for c in q_cols)
    if joint_names is not None and tuple(joint_names) != names:
        raise DataError(f"has joints {list(names)} but {list(joint_names)} are required "
                        "(wrong joint count or order)", p)
    data_rows = rows[1:]
    if len(data_rows) < 2:
        raise DataError("has fewer than two samples", p)
    values = np.empty((len(data_rows), len(header)))
    for i, r in enumerate(data_rows):
        if len(r) != len(header):
            raise DataError(f"row {i + 2} has {len(r)} fields, the header has {len(header)}", p)
        for j, c in enumerate(r):
            try:
                v = float(c)
            except ValueError:
                raise DataError(f"row {i + 2}, column '{header[j]}': '{c}' is not a number",
                                p) from None
            if not math.isfinite(v):
                raise DataError(f"row {i + 2}, column '{header[j]}' is {c}; values must be "
                                "finite", p)
            values[i, j] = v
    col = {c: values[:, k] for k, c in enumerate(header)}
    t = col["time"]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise DataError(f"time is not strictly increasing at row {bad[0] + 3}", p)
    scale = math.pi / 180.0 if units == "deg" else 1.0
    q = np.column_stack([col[f"q_{n}"] for n in names]) * scale
    t0 = t - t[0]
    qd_cols = [f"qd_{n}" for n in names]
    present = [c in col for c in qd_cols]
    if any(present) and not all(present):
        raise DataError("has qd_ columns for some joints only; give all or none", p)
    if all(present):
        qd = np.column_stack([col[c] for c in qd_cols]) * scale
    else:
        qd = np.gradient(q, t0, axis=0)

    def torques(prefix: str) -> np.ndarray | None:
        cols = [f"{prefix}{n}" for n in names]
        have = [c in col for c in cols]
        if any(have) and not all(have):
            raise DataError(f"has {prefix} columns for some joints only; give all or none", p)
        return np.column_stack([col[c] for c in cols]) if all(have) else None

    return Demonstration(
        joint_names=names, t=t0, q=q, qd=qd, tau_e=torques("tau_"),
        tau_sea=torques("tau_sea_"), subject=subject if subject is not None else p.stem,
        repetition=repetition, task=task, source="csv", wearer="unknown")
