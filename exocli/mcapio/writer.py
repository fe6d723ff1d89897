"""Writing exo MCAP files safely.

* The file is written to ``<output>.partial`` and renamed over the output only when
  everything succeeded; an error removes the partial file, so no half-written output is
  left behind. A hard kill leaves ``<output>.partial`` with everything up to the last
  flush (at least once per second of recorded time).
* An output path that is one of the inputs is refused before anything is written.
* Every file carries an ``exo.provenance`` metadata record: exo version, command line,
  seeds, parameters and the SHA-256 of every input.
* Metadata values are always strings (the ``mcap`` writer corrupts a file otherwise).
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from itertools import chain
from pathlib import Path
from typing import IO, Any, Protocol

import mcap
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from exocli import __version__
from exocli.errors import OutputFileError
from exocli.mcapio.registry import channel, schema_bytes

#: Metadata record name of the provenance record.
PROVENANCE = "exo.provenance"

_NS = 1_000_000_000
#: The data written so far is flushed to the file at least this often, in seconds of log time.
FLUSH_INTERVAL_S = 1.0

#: A Message record's opcode, length, channel id, sequence, log and publish time (MCAP spec).
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_OPCODE = 0x05
#: The ``mcap`` release whose Writer internals :class:`_MessageAppender` uses (pinned).
_MCAP_FAST_VERSION = "1.6.0"


class _PackedMessageIndex(MessageIndex):
    """``MessageIndex`` whose ``write`` packs its (time, offset) pairs in one call (same bytes)."""

    def write(self, stream: Any) -> None:
        recs = self.records
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(recs) * 16)
        stream.write(struct.pack(f"<{2 * len(recs)}Q", *chain.from_iterable(recs)))
        stream.finish_record()


class _MessageAppender:
    """Adds messages to an ``mcap`` 1.6.0 ``Writer``'s open chunk without its per-call objects.

    ``Writer.add_message`` builds a ``Message`` record object and writes it field by field
    (about 12 us per message); this writes the same bytes (one packed header and the data)
    into the writer's chunk buffer and does the same bookkeeping (chunk time range, message
    index, statistics, chunk finalisation at ``chunk_size``), so the file is the file the
    library writes, byte for byte (tests/test_record.py checks this).

    Parameters
    ----------
    writer : mcap.writer.Writer
        A started writer with chunking; its private state is used, so only the pinned
        ``mcap`` release is accepted (see :meth:`for_writer`).
    """

    def __init__(self, writer: Writer) -> None:
        self._w = writer
        self._cb = writer._Writer__chunk_builder  # type: ignore[attr-defined]
        self._st = writer._Writer__statistics  # type: ignore[attr-defined]
        self._chunk_size = writer._Writer__chunk_size  # type: ignore[attr-defined]
        self._finalize = writer._Writer__maybe_finalize_chunk  # type: ignore[attr-defined]

    @classmethod
    def for_writer(cls, writer: Writer) -> _MessageAppender | None:
        """The appender of ``writer``, or None (another ``mcap`` release, no chunking)."""
        if getattr(mcap, "__version__", None) != _MCAP_FAST_VERSION:
            return None
        try:
            app = cls(writer)
            ok = app._cb is not None and hasattr(app._cb.record_writer, "_buffer")
        except AttributeError:
            return None
        return app if ok else None

    def add(self, channel_id: int, log_time: int, data: bytes, sequence: int) -> None:
        """``writer.add_message(channel_id, log_time, data, log_time, sequence)``."""
        cb, st = self._cb, self._st
        buf = cb.record_writer._buffer
        offset = buf.tell()
        if cb.num_messages == 0:
            cb.message_start_time = log_time
        elif log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        index = cb.message_indices.get(channel_id)
        if index is None:
            index = cb.message_indices[channel_id] = _PackedMessageIndex(
                channel_id=channel_id, records=[])
        index.records.append((log_time, offset))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(_MESSAGE_OPCODE, 22 + len(data), channel_id, sequence,
                                     log_time, log_time))
        buf.write(data)
        if st.message_count == 0:
            st.message_start_time = log_time
        elif log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        if buf.tell() > self._chunk_size:
            self._finalize()


def sha256_file(path: str | Path) -> str:
    """SHA-256 hex digest of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_output_path(output: str | Path, inputs: Iterable[str | Path]) -> Path:
    """Refuse an output path that would replace an input, or that cannot be written.

    Parameters
    ----------
    output : path
        The requested output file.
    inputs : iterable of path
        Every file the command reads.

    Returns
    -------
    Path
        The output path.
    """
    out = Path(output)
    out_res = out.resolve()
    for inp in inputs:
        ip = Path(inp)
        same = out_res == ip.resolve()
        if not same and out.exists() and ip.exists():
            same = os.path.samefile(out, ip)
        if same:
            raise OutputFileError(
                f"the output would replace the input {ip}; choose another -o path", out)
    if out.is_dir():
        raise OutputFileError("is a directory; give a file name with -o", out)
    if not out_res.parent.is_dir():
        raise OutputFileError(f"folder {out_res.parent} does not exist; create it first", out)
    return out


def _clean(value: Any) -> Any:
    """Make parameters JSON-serialisable (paths, tuples, numpy scalars)."""
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item") and callable(value.item):
        return value.item()
    return value


class EncodedSink(Protocol):
    """Where JSON-encoded messages go: an :class:`McapWriter`, or a collector or forwarder
    with the same :meth:`McapWriter.write_encoded`."""

    def write_encoded(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """Take one JSON-encoded message on ``topic`` at ``log_time_ns`` (ns)."""
        ...


class McapWriter:
    """Context manager that writes one exo MCAP file.

    Parameters
    ----------
    output : path
        Final output path.
    inputs : sequence of path
        Input files (hashed into the provenance record; the output may not be one of them).
    parameters : mapping
        The stage's parameters, recorded in the provenance.
    seeds : mapping
        Random seeds used, recorded in the provenance.
    command : str, optional
        Command line; defaults to ``sys.argv``.

    Attributes
    ----------
    tee : callable(topic, log_time_ns, data), optional
        Called with every message written (after it is written), for example to publish
        it live as well; None (default): nothing else happens.

    Examples
    --------
    >>> with McapWriter("demos.mcap", parameters={"n": 1}) as w:   # doctest: +SKIP
    ...     w.write("/robot/joint_state", 0, {...})
    """

    def __init__(
        self,
        output: str | Path,
        *,
        inputs: Sequence[str | Path] = (),
        parameters: Mapping[str, Any] | None = None,
        seeds: Mapping[str, int] | None = None,
        command: str | None = None,
    ) -> None:
        self.output = check_output_path(output, inputs)
        self.partial = self.output.with_name(self.output.name + ".partial")
        self._inputs = [Path(p) for p in inputs]
        self._parameters = dict(parameters or {})
        self._seeds = dict(seeds or {})
        self._command = command if command is not None else " ".join(
            [Path(sys.argv[0]).name, *sys.argv[1:]])
        self._flush_ns = int(FLUSH_INTERVAL_S * _NS)
        self._stream: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._append: _MessageAppender | None = None
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._last_flush_ns = 0
        self.message_count = 0
        self.tee: Callable[[str, int, bytes], None] | None = None

    # -- life cycle -------------------------------------------------------------------
    def __enter__(self) -> McapWriter:
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:  # noqa: ANN001
        if exc_type is None:
            self.close()
        elif issubclass(exc_type, KeyboardInterrupt):
            self._abort(keep=True)
        else:
            self._abort(keep=False)

    def open(self) -> None:
        """Open ``<output>.partial`` and write the header and provenance."""
        digests = {str(p): sha256_file(p) for p in self._inputs}
        self._stream = open(self.partial, "wb")
        self._writer = Writer(self._stream, compression=CompressionType.ZSTD,
                              chunk_size=512 * 1024, enable_data_crcs=True)
        self._writer.start(profile="", library=f"exo {__version__}")
        self._append = _MessageAppender.for_writer(self._writer)
        self.add_metadata(PROVENANCE, {
            "exo_version": __version__,
            "command": self._command,
            "seeds": json.dumps(_clean(self._seeds), sort_keys=True),
            "parameters": json.dumps(_clean(self._parameters), sort_keys=True),
            "inputs_sha256": json.dumps(digests, sort_keys=True),
        })

    def close(self) -> None:
        """Finish the file and rename it over the output."""
        if self._writer is None or self._stream is None:
            return
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()
        os.replace(self.partial, self.output)
        self._writer = None
        self._stream = None

    def _abort(self, keep: bool) -> None:
        if self._stream is not None:
            try:
                if keep and self._writer is not None:
                    self._writer.flush()
            finally:
                self._stream.close()
        self._writer = None
        self._stream = None
        if not keep and self.partial.exists():
            self.partial.unlink()

    # -- content ----------------------------------------------------------------------
    def _open(self) -> Writer:
        """The MCAP writer of the open file (a bug to call it outside ``open``/``close``)."""
        if self._writer is None:
            raise RuntimeError("McapWriter is not open: use it in a with block")
        return self._writer

    def _channel_id(self, topic: str) -> int:
        cid = self._channel_ids.get(topic)
        if cid is not None:
            return cid
        spec = channel(topic)
        sid = self._schema_ids.get(spec.schema_name)
        if sid is None:
            sid = self._open().register_schema(spec.schema_name, "jsonschema",
                                              schema_bytes(spec.schema_name))
            self._schema_ids[spec.schema_name] = sid
        cid = self._open().register_channel(topic, "json", sid)
        self._channel_ids[topic] = cid
        self._seq[cid] = 0
        return cid

    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any]) -> None:
        """Write one JSON message.

        Parameters
        ----------
        topic : str
            A registered topic (see :mod:`exocli.mcapio.registry`).
        log_time_ns : int
            Nanoseconds from the start of the file; also used as publish time.
        message : mapping
            The message; NaN or infinity is refused (JSON has no such values).
        """
        self.write_encoded(topic, log_time_ns,
                           json.dumps(message, separators=(",", ":"), allow_nan=False).encode())

    def write_encoded(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """Write one already JSON-encoded message (see :meth:`write`)."""
        cid = self._channel_ids.get(topic)
        if cid is None:
            cid = self._channel_id(topic)
        seq = self._seq[cid]
        self._seq[cid] = seq + 1
        if self._append is not None:
            self._append.add(cid, log_time_ns, data, seq)
        else:
            self._open().add_message(cid, log_time_ns, data, log_time_ns, seq)
        self.message_count += 1
        if log_time_ns - self._last_flush_ns >= self._flush_ns:
            self._open().flush()
            self._last_flush_ns = log_time_ns
        if self.tee is not None:
            self.tee(topic, log_time_ns, data)

    def write_encoded_all(self, messages: Iterable[tuple[str, int, bytes]]) -> None:
        """:meth:`write_encoded` of every ``(topic, log_time_ns, data)`` in order."""
        put = self.write_encoded
        for topic, log_time_ns, data in messages:
            put(topic, log_time_ns, data)

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Add a metadata record; every value is converted to a string."""
        self._open().add_metadata(name, {str(k): v if isinstance(v, str) else json.dumps(_clean(v))
                                         for k, v in data.items()})

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int = 0) -> None:
        """Add an attachment (models travel this way); create time is 0 for determinism."""
        self._open().add_attachment(0, log_time_ns, name, media_type, data)

