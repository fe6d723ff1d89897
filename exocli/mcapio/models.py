"""Models inside MCAP files: plain arrays as an ``.npz`` attachment, never pickle.

A model (ProMP weights, grader weights, friction estimates) is stored as

* an attachment ``<kind>.npz`` (media type ``application/x-npz``): the arrays, written
  with fixed zip timestamps so the same model gives the same bytes, and loaded with
  ``allow_pickle=False`` so loading a file never runs code from it;
* a metadata record ``exo.model.<kind>``: the model kind, its format version, the joint
  names and any scalar settings (JSON strings).

:func:`read_model` refuses a model of another kind, another format version or another
joint set with a one-line :class:`~exocli.errors.ModelError`.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from exocli.errors import ModelError
from exocli.mcapio.reader import McapFile
from exocli.mcapio.writer import McapWriter

MEDIA_TYPE = "application/x-npz"


@dataclass(frozen=True)
class StoredModel:
    """A model read back from a file: its arrays and its metadata."""

    kind: str
    version: int
    joint_names: tuple[str, ...]
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """Deterministic ``.npz`` bytes (``np.load`` reads them) of plain numeric arrays."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            arr = np.asarray(arrays[name])
            if arr.dtype == object:
                raise ModelError(f"model array '{name}' is not numeric")
            member = io.BytesIO()
            np.lib.format.write_array(member, arr if arr.flags.c_contiguous else arr.copy(),
                                     allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def write_model(writer: McapWriter, kind: str, version: int, joint_names: Sequence[str],
                arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any] | None = None) -> None:
    """Store a model in the file being written.

    Parameters
    ----------
    writer : McapWriter
    kind : str
        Model kind, for example ``"promp"``, ``"grader"``, ``"friction"``.
    version : int
        Format version of this kind; bump it when the arrays change meaning.
    joint_names : sequence of str
        The joints the model is for.
    arrays : mapping of str to ndarray
    meta : mapping, optional
        JSON-serialisable settings.
    """
    writer.add_attachment(f"{kind}.npz", MEDIA_TYPE, npz_bytes(arrays))
    writer.add_metadata(f"exo.model.{kind}", {
        "kind": kind, "version": str(version), "joint_names": json.dumps(list(joint_names)),
        "meta": json.dumps(dict(meta or {}), sort_keys=True)})


def read_model(f: McapFile, kind: str, version: int,
               joint_names: Sequence[str] | None = None, hint: str = "") -> StoredModel:
    """Load and check a model stored by :func:`write_model`.

    Parameters
    ----------
    f : McapFile
    kind : str
    version : int
        The format version this exo reads.
    joint_names : sequence of str, optional
        Required joint set.
    hint : str
        How to make such a model (appended to the missing-model message).
    """
    rec = f.metadata.get(f"exo.model.{kind}")
    att = f.attachments.get(f"{kind}.npz")
    if rec is None or att is None:
        extra = f"; {hint}" if hint else ""
        raise ModelError(f"holds no {kind} model{extra}", f.path)
    try:
        got_version = int(rec["version"])
        names = tuple(json.loads(rec["joint_names"]))
        meta = json.loads(rec.get("meta", "{}"))
    except (KeyError, ValueError, TypeError):
        raise ModelError(f"the {kind} model's metadata is corrupt", f.path) from None
    if got_version != version:
        raise ModelError(f"{kind} model format version {got_version}; this exo reads version "
                         f"{version} (re-create the model with this exo)", f.path)
    if joint_names is not None and tuple(joint_names) != names:
        raise ModelError(f"the {kind} model is for joints {list(names)}, not "
                         f"{list(joint_names)}", f.path)
    try:
        with np.load(io.BytesIO(att.data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception:  # zipfile/format errors of a damaged attachment
        raise ModelError(f"the {kind} model's arrays are corrupt", f.path) from None
    for k, a in arrays.items():
        if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
            raise ModelError(f"the {kind} model's array '{k}' holds NaN or infinity", f.path)
    return StoredModel(kind, got_version, names, arrays, meta)
