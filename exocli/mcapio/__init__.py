"""MCAP reading and writing: the only place in exo that imports ``mcap``.

See :mod:`~exocli.mcapio.registry` (channels and schemas), :mod:`~exocli.mcapio.writer`
(safe writing with provenance), :mod:`~exocli.mcapio.reader` (reading),
:mod:`~exocli.mcapio.validation` (the checks of every message read) and
:mod:`~exocli.mcapio.msgtypes` (the msgspec decoders that do most of them in one pass).
"""

from exocli.mcapio.reader import CheckResult, McapFile, check_mcap, read_mcap
from exocli.mcapio.registry import CHANNELS, SCHEMA_DIR, ChannelSpec, load_schema
from exocli.mcapio.writer import (
    PROVENANCE,
    EncodedSink,
    McapWriter,
    check_output_path,
    sha256_file,
)

__all__ = [
    "CHANNELS",
    "CheckResult",
    "PROVENANCE",
    "SCHEMA_DIR",
    "ChannelSpec",
    "EncodedSink",
    "McapFile",
    "McapWriter",
    "check_mcap",
    "check_output_path",
    "load_schema",
    "read_mcap",
    "sha256_file",
]
