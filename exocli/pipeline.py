"""The stages of exo, composed from the library modules.

Each function here is one subcommand's work without its command-line parsing: it reads
its inputs, validates them, does one step of the paper and writes one MCAP file through
:class:`~exocli.mcapio.McapWriter` (temporary file, rename on success, provenance).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from exocli.csvlog import read_demo_csv
from exocli.demos import Demonstration, write_demonstration
from exocli.errors import DataError, ParameterError
from exocli.mcapio import McapWriter, read_mcap

Progress = Callable[[int], None]


@dataclass(frozen=True)
class StageResult:
    """What a stage wrote."""

    output: Path
    messages: int
    summary: dict[str, Any]


def import_csv(files: Sequence[str | Path], output: str | Path, *, units: str = "deg",
               joints: Sequence[str] | None = None, task: str = "unknown",
               subject: str | None = None) -> StageResult:
    """``exo import-csv``: one demonstration per CSV file into one MCAP file.

    Every CSV is read and validated before anything is written, so a bad file leaves no
    output behind. All files must have the same joints.
    """
    if not files:
        raise ParameterError("give at least one CSV file")
    demos: list[Demonstration] = []
    reps: dict[str, int] = {}
    first_names: tuple[str, ...] | None = tuple(joints) if joints else None
    for path in files:
        d0 = read_demo_csv(path, units=units, joint_names=first_names, subject=subject,
                           task=task)
        if first_names is None:
            first_names = d0.joint_names
        rep = reps.get(d0.subject, 0)
        reps[d0.subject] = rep + 1
        demos.append(Demonstration(**{**d0.__dict__, "repetition": rep}))
    with McapWriter(output, inputs=files, parameters={
            "stage": "import-csv", "units": units, "joints": list(first_names or ()),
            "task": task, "files": [str(f) for f in files]}) as w:
        start = 0
        for i, d in enumerate(demos):
            start = write_demonstration(w, i, d, start)
    return StageResult(Path(output), w.message_count, {
        "demos": len(demos), "joints": list(first_names or ())})


def inspect_file(path: str | Path) -> dict[str, Any]:
    """``exo inspect``: what an exo MCAP file holds, as a JSON-ready dict.

    Keys: ``file``, ``duration_s``, ``channels`` (per topic: schema, count, rate_hz),
    ``demos`` (count, subjects, tasks, durations_s, items), ``provenance``,
    ``attachments`` (name, media_type, bytes), ``metadata`` (record names).
    """
    f = read_mcap(path, topics=("/demos",))
    demo_msgs = [m for _, m in f.messages.get("/demos", [])]
    durations = [float(m["duration_s"]) for m in demo_msgs]
    for m in demo_msgs:
        if not isinstance(m.get("duration_s"), (int, float)):
            raise DataError("a /demos message has no duration_s", f.path)
    return {
        "file": str(f.path),
        "duration_s": f.duration_s,
        "channels": {t: {"schema": c.schema_name, "count": c.count, "rate_hz": c.rate_hz}
                     for t, c in sorted(f.channels.items())},
        "demos": {
            "count": len(demo_msgs),
            "subjects": sorted({str(m["subject"]) for m in demo_msgs}),
            "tasks": sorted({str(m["task"]) for m in demo_msgs}),
            "durations_s": durations,
            "items": [{k: m.get(k) for k in ("demo", "subject", "repetition", "task", "wearer",
                                             "source", "duration_s", "n_samples")}
                      for m in demo_msgs],
        },
        "provenance": f.provenance,
        "attachments": [{"name": a.name, "media_type": a.media_type, "bytes": len(a.data)}
                        for a in f.attachments.values()],
        "metadata": sorted(f.metadata),
        "unknown_topics": f.unknown_topics,
    }
