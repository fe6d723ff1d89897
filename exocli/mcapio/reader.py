"""Reading and validating exo MCAP files.

:func:`read_mcap` reads a whole file sequentially, validating the chunk CRCs and the
data-section CRC, and turns every way a file can be wrong into one
:class:`~exocli.errors.ExoError` subclass whose message names the file and the problem:

* missing, unreadable, empty, not MCAP (bad magic), truncated, CRC mismatch
  -> :class:`~exocli.errors.InputFileError`;
* a registered topic with another schema, a schema of an unknown ``x-exo-version``,
  a message encoding other than JSON, a required channel missing
  -> :class:`~exocli.errors.SchemaError`;
* undecodable JSON, NaN or infinity, a per-joint array whose length differs from the
  joint names, joint names that differ between messages or from the expected joint set
  -> :class:`~exocli.errors.DataError`.

Topics that exo does not know are kept (``unknown_topics``) but not decoded, so files
from other tools can carry extra channels.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import InvalidMagic, McapError, RecordLengthLimitExceeded
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from exocli.errors import DataError, InputFileError, SchemaError
from exocli.mcapio.registry import CHANNELS, load_schema, schema_version
from exocli.mcapio.writer import PROVENANCE

_NS = 1e-9


@dataclass
class ChannelSummary:
    """What one channel holds: its schema, message count and time span (ns)."""

    topic: str
    schema_name: str
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None

    @property
    def rate_hz(self) -> float:
        """Mean message rate over the channel's span (0 for fewer than two messages)."""
        if self.count < 2 or self.first_ns is None or self.last_ns == self.first_ns:
            return 0.0
        return (self.count - 1) / ((self.last_ns - self.first_ns) * _NS)


@dataclass
class AttachmentInfo:
    """An attachment: name, media type, log time (ns) and its bytes."""

    name: str
    media_type: str
    log_time_ns: int
    data: bytes


@dataclass
class McapFile:
    """The decoded content of an exo MCAP file.

    Attributes
    ----------
    path : Path
    channels : dict of str to ChannelSummary
        Every channel in the file, including unknown ones.
    messages : dict of str to list of (int, dict)
        Decoded messages of every registered topic, as (log_time_ns, message).
    metadata : dict of str to dict of str to str
    attachments : dict of str to AttachmentInfo
    unknown_topics : list of str
    """

    path: Path
    channels: dict[str, ChannelSummary] = field(default_factory=dict)
    messages: dict[str, list[tuple[int, dict[str, Any]]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, AttachmentInfo] = field(default_factory=dict)
    unknown_topics: list[str] = field(default_factory=list)

    @property
    def provenance(self) -> dict[str, Any]:
        """The provenance record, with its JSON values decoded (empty if absent)."""
        raw = self.metadata.get(PROVENANCE, {})
        out: dict[str, Any] = {}
        for k, v in raw.items():
            try:
                out[k] = json.loads(v) if k in ("seeds", "parameters", "inputs_sha256") else v
            except json.JSONDecodeError:
                out[k] = v
        return out

    @property
    def duration_s(self) -> float:
        """Span of all message log times, s."""
        firsts = [c.first_ns for c in self.channels.values() if c.first_ns is not None]
        lasts = [c.last_ns for c in self.channels.values() if c.last_ns is not None]
        if not firsts:
            return 0.0
        return (max(lasts) - min(firsts)) * _NS

    def require(self, *topics: str, hint: str = "") -> None:
        """Raise :class:`SchemaError` unless every topic has at least one message."""
        for t in topics:
            if not self.messages.get(t):
                extra = f"; {hint}" if hint else ""
                raise SchemaError(f"has no channel {t} (or it is empty){extra}", self.path)

    def joint_names(self) -> tuple[str, ...]:
        """The file's joint set (from the first message that names joints)."""
        for topic, msgs in self.messages.items():
            if CHANNELS[topic].joint_arrays and msgs:
                return tuple(msgs[0][1]["name"])
        raise SchemaError("has no joint data", self.path)


def _reject_constant(token: str) -> float:
    raise ValueError(f"non-finite value {token}")


def _decode(data: bytes) -> Any:
    return json.loads(data, parse_constant=_reject_constant)


def _has_nonfinite(obj: Any) -> bool:
    # Large numbers such as 1e999 decode to inf without passing parse_constant.
    if isinstance(obj, float):
        return obj != obj or obj in (float("inf"), float("-inf"))
    if isinstance(obj, dict):
        return any(_has_nonfinite(v) for v in obj.values())
    if isinstance(obj, list):
        return any(_has_nonfinite(v) for v in obj)
    return False


def read_mcap(
    path: str | Path,
    *,
    require: Sequence[str] = (),
    joint_names: Sequence[str] | None = None,
    topics: Sequence[str] | None = None,
    hint: str = "",
) -> McapFile:
    """Read, validate and decode an exo MCAP file.

    Parameters
    ----------
    path : path
        The file.
    require : sequence of str
        Topics that must be present with at least one message.
    joint_names : sequence of str, optional
        Expected joint set; per-joint data with other names is refused.
    topics : sequence of str, optional
        Decode only these registered topics (others are counted, not decoded).
    hint : str
        Appended to a missing-channel message (for example which command makes it).

    Returns
    -------
    McapFile
    """
    p = Path(path)
    if not p.exists():
        raise InputFileError("no such file", p)
    if p.is_dir():
        raise InputFileError("is a directory, not an MCAP file", p)
    try:
        size = p.stat().st_size
        stream = open(p, "rb")
    except OSError as e:
        raise InputFileError(f"cannot be read ({e.strerror})", p) from None
    if size == 0:
        stream.close()
        raise InputFileError("is empty, not an MCAP file", p)

    out = McapFile(path=p)
    schemas: dict[int, Schema] = {}
    chan_by_id: dict[int, Channel] = {}
    decode_ids: dict[int, str] = {}
    joint_set: tuple[str, ...] | None = tuple(joint_names) if joint_names is not None else None
    footer_seen = False
    with stream:
        reader = StreamReader(stream, validate_crcs=True, record_size_limit=1 << 31)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas.setdefault(rec.id, rec)
                elif isinstance(rec, Channel):
                    if rec.id in chan_by_id:  # repeated in the summary section
                        continue
                    chan_by_id[rec.id] = rec
                    _register_channel(out, rec, schemas, decode_ids, topics)
                elif isinstance(rec, Message):
                    ch = chan_by_id.get(rec.channel_id)
                    if ch is None:
                        raise InputFileError("corrupt: a message refers to an unknown channel", p)
                    summ = out.channels[ch.topic]
                    summ.count += 1
                    if summ.first_ns is None or rec.log_time < summ.first_ns:
                        summ.first_ns = rec.log_time
                    if summ.last_ns is None or rec.log_time > summ.last_ns:
                        summ.last_ns = rec.log_time
                    topic = decode_ids.get(rec.channel_id)
                    if topic is not None:
                        msg = _decode_message(p, topic, rec, summ.count)
                        joint_set = _check_joints(p, topic, msg, joint_set, summ.count)
                        out.messages[topic].append((rec.log_time, msg))
                elif isinstance(rec, Metadata):
                    out.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    out.attachments[rec.name] = AttachmentInfo(
                        rec.name, rec.media_type, rec.log_time, bytes(rec.data))
                elif isinstance(rec, Footer):
                    footer_seen = True
        except InvalidMagic:
            raise InputFileError(
                "not an MCAP file (bad magic bytes); give a file written by exo", p) from None
        except CRCValidationError:
            raise InputFileError("corrupt: CRC mismatch; the file was damaged after writing",
                                 p) from None
        except RecordLengthLimitExceeded:
            raise InputFileError("corrupt: a record length is impossible", p) from None
        except (McapError, EOFError, struct.error, ValueError, IndexError) as e:
            if not footer_seen:
                raise InputFileError(
                    "truncated or corrupt MCAP (ends before its footer); it was not written "
                    f"completely ({type(e).__name__})", p) from None
            raise InputFileError(f"corrupt MCAP ({e})", p) from None
        except Exception as e:  # zstd/lz4 decompression errors have no common base class
            if type(e).__module__.startswith(("zstandard", "lz4")):
                raise InputFileError("corrupt: a compressed chunk cannot be decompressed",
                                     p) from None
            raise
    if not footer_seen:
        raise InputFileError("truncated MCAP (no footer); it was not written completely", p)
    if require:
        out.require(*require, hint=hint)
    return out


def _register_channel(out: McapFile, ch: Channel, schemas: dict[int, Schema],
                      decode_ids: dict[int, str], topics: Sequence[str] | None) -> None:
    p = out.path
    sch = schemas.get(ch.schema_id)
    schema_name = sch.name if sch is not None else ""
    out.channels[ch.topic] = ChannelSummary(ch.topic, schema_name)
    spec = CHANNELS.get(ch.topic)
    if spec is None:
        out.unknown_topics.append(ch.topic)
        return
    if sch is None:
        raise SchemaError(f"channel {ch.topic} has no schema", p)
    if sch.name != spec.schema_name:
        raise SchemaError(f"channel {ch.topic} has schema '{sch.name}', exo expects "
                          f"'{spec.schema_name}'", p)
    if ch.message_encoding != "json" or sch.encoding != "jsonschema":
        raise SchemaError(f"channel {ch.topic} is encoded as '{ch.message_encoding}' with "
                          f"'{sch.encoding}' schemas; exo reads JSON with jsonschema", p)
    try:
        embedded = json.loads(sch.data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise SchemaError(f"the schema of {ch.topic} is not valid JSON", p) from None
    got = schema_version(embedded)
    want = schema_version(load_schema(spec.schema_name))
    if got != want:
        raise SchemaError(f"channel {ch.topic} uses schema version {got} of {sch.name}; this "
                          f"exo reads version {want} (upgrade exo or re-create the file)", p)
    if topics is None or ch.topic in topics:
        decode_ids[ch.id] = ch.topic
        out.messages.setdefault(ch.topic, [])


def _decode_message(p: Path, topic: str, rec: Message, index: int) -> dict[str, Any]:
    try:
        msg = _decode(rec.data)
    except ValueError as e:
        if "non-finite" in str(e):
            raise DataError(f"NaN or infinity in {topic} message {index}; JSON data must be "
                            "finite", p) from None
        raise DataError(f"message {index} of {topic} is not valid JSON", p) from None
    if not isinstance(msg, dict):
        raise DataError(f"message {index} of {topic} is not a JSON object", p)
    if _has_nonfinite(msg):
        raise DataError(f"NaN or infinity in {topic} message {index}; JSON data must be finite",
                        p)
    return msg


def _check_joints(p: Path, topic: str, msg: dict[str, Any], joint_set: tuple[str, ...] | None,
                  index: int) -> tuple[str, ...] | None:
    spec = CHANNELS[topic]
    fields = spec.joint_arrays
    if not fields:
        return joint_set
    names = msg.get("name")
    if not isinstance(names, list) or not names:
        raise DataError(f"message {index} of {topic} has no joint names", p)
    names_t = tuple(names)
    if joint_set is None:
        joint_set = names_t
    elif names_t != joint_set:
        raise DataError(f"wrong joint count or names in {topic} message {index}: "
                        f"{list(names_t)} where {list(joint_set)} was expected", p)
    for f in fields + tuple(o for o in spec.optional_arrays if o in msg):
        v = msg.get(f)
        if not isinstance(v, list) or len(v) != len(names_t):
            n = len(v) if isinstance(v, list) else "no"
            raise DataError(f"wrong joint count in {topic} message {index}: field '{f}' has "
                            f"{n} values for {len(names_t)} joints", p)
    return joint_set
