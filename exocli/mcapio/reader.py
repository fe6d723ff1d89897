"""Reading and validating exo MCAP files.

:func:`read_mcap` reads a whole file sequentially, validating the chunk CRCs and the
data-section CRC, and turns every way a file can be wrong into one
:class:`~exocli.errors.ExoError` subclass whose message names the file and the problem:

* missing, unreadable, empty, not MCAP (bad magic), truncated, CRC mismatch
  -> :class:`~exocli.errors.InputFileError`;
* a registered topic with another schema, a schema of an unknown ``x-exo-version``,
  a message encoding other than JSON, a required channel missing
  -> :class:`~exocli.errors.SchemaError`;
* a message that is not JSON, breaks its schema, holds NaN or infinity, has a per-joint
  array whose length differs from the joint names, joint names that differ between
  messages or from the expected joint set, time that does not increase, or a
  demonstration index without a ``/demos`` record
  -> :class:`~exocli.errors.MessageError` (a :class:`~exocli.errors.DataError`), naming
  the channel, the message and the field (:mod:`exocli.mcapio.validation`).

Every message of every registered channel is validated, also of channels the caller does
not ask for (``topics``), so a stage never works on a file that is not sound.
:func:`check_mcap` runs the same checks and reports every problem instead of the first
(``exo inspect --check``). Topics that exo does not know are kept (``unknown_topics``) but
not decoded, so files from other tools can carry extra channels.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import InvalidMagic, McapError, RecordLengthLimitExceeded
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from exocli.errors import ExoError, InputFileError, SchemaError
from exocli.mcapio.msgtypes import plain_decode
from exocli.mcapio.registry import CHANNELS, load_schema, schema_version
from exocli.mcapio.validation import FileValidator, decode_error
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
        if self.count < 2 or self.first_ns is None or self.last_ns is None \
                or self.last_ns == self.first_ns:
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


def read_mcap(
    path: str | Path,
    *,
    require: Sequence[str] = (),
    joint_names: Sequence[str] | None = None,
    topics: Sequence[str] | None = None,
    hint: str = "",
    validate: bool = True,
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
    validate : bool
        Check every message (:mod:`exocli.mcapio.validation`). ``False`` only decodes the
        requested topics, unchecked: for measuring what validation costs, never for a
        stage.

    Returns
    -------
    McapFile

    Raises
    ------
    InputFileError, SchemaError, MessageError
        The first problem of the file.
    """
    validator = FileValidator(Path(path), joint_names) if validate else None
    return _read(path, require, topics, hint, validator)


@dataclass
class CheckResult:
    """What :func:`check_mcap` found.

    Attributes
    ----------
    path : Path
    problems : list of ExoError
        Every problem, in file order (a file that cannot be read further ends the list).
    messages : int
        Messages of registered channels that were checked.
    """

    path: Path
    problems: list[ExoError]
    messages: int


def check_mcap(path: str | Path, *, joint_names: Sequence[str] | None = None) -> CheckResult:
    """Run every check of :func:`read_mcap` on a file and collect every problem.

    Parameters
    ----------
    path : path
    joint_names : sequence of str, optional
        Expected joint set.

    Returns
    -------
    CheckResult
    """
    validator = FileValidator(Path(path), joint_names, collect=True)
    try:
        _read(path, (), (), "", validator)
    except ExoError as e:  # the file cannot be read on: the last problem
        validator.problems.append(e)
    return CheckResult(Path(path), validator.problems, validator.messages)


def _read(path: str | Path, require: Sequence[str], topics: Sequence[str] | None, hint: str,
          validator: FileValidator | None) -> McapFile:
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
    decode_ids: dict[int, str] = {}  # channel id -> topic, of every channel decoded
    keep: set[int] = set()  # the channels whose messages are returned
    readers: dict[int, Callable[[int, bytes], Any]] = {}  # channel id -> validator.decoder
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
                    _register_channel(out, rec, schemas, decode_ids, keep, topics, validator)
                    if validator is not None and rec.id in decode_ids:
                        readers[rec.id] = validator.decoder(rec.topic,
                                                            out.channels[rec.topic])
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
                        if validator is None:
                            msg = _decode(rec.data, p, topic, summ.count)
                        else:
                            msg = readers[rec.channel_id](summ.count, rec.data)
                            if msg is None:  # a problem, collected
                                continue
                        if rec.channel_id in keep:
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
    if validator is not None:
        validator.finish()
    if require:
        out.require(*require, hint=hint)
    return out


def _decode(data: bytes, path: Path, topic: str, index: int) -> Any:
    """A message decoded without any check (``validate=False``): msgspec's untyped decode,
    the decode of the validated read (:meth:`FileValidator.decoder`) less its checks, with
    :func:`json.loads` for what msgspec refuses (``NaN``, ``1e999``, UTF-16)."""
    try:
        return plain_decode(data)
    except (ValueError, RecursionError):  # msgspec.DecodeError, UnicodeDecodeError
        try:
            return json.loads(data)
        except (ValueError, RecursionError) as e:  # also UnicodeDecodeError
            raise decode_error(path, topic, index, isinstance(e, RecursionError)) from None


def _register_channel(out: McapFile, ch: Channel, schemas: dict[int, Schema],
                      decode_ids: dict[int, str], keep: set[int], topics: Sequence[str] | None,
                      validator: FileValidator | None) -> None:
    try:
        _check_channel(out, ch, schemas)
    except SchemaError as e:
        if validator is None or not validator.collect:
            raise
        validator.problem(e)  # its messages are counted, not decoded
        return
    if ch.topic not in CHANNELS:
        return
    wanted = topics is None or ch.topic in topics
    if wanted:
        keep.add(ch.id)
        out.messages.setdefault(ch.topic, [])
    if wanted or validator is not None:
        decode_ids[ch.id] = ch.topic


def _check_channel(out: McapFile, ch: Channel, schemas: dict[int, Schema]) -> None:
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
