"""Validation on read: reading a session file with every check against decoding it only.

All read the committed closed-loop session (``sample_sessions/session_damped-elbow.mcap``,
every channel decoded) with the same reader:

* ``validated``: ``read_mcap(path)``, every check of :mod:`exocli.mcapio.validation`
  (msgspec's decoder typed from the schema, which decodes and checks the schema and finite
  numbers in one pass; joint count, time order, demonstration indices);
* ``decoded``: ``read_mcap(path, validate=False)``, the same reader less the checks:
  msgspec's untyped decode of every message (the baseline of the goal);
* ``json.loads``, for comparison only: the same unchecked read with :func:`json.loads` as
  the decoder (the unchecked read before msgspec).

Interleaved in the same run, the order alternating from round to round, so machine noise
hits each alike; the ratio is taken on the process CPU time (other processes on the
machine inflate wall time, not it), on the fastest of the rounds (the least disturbed) and
on the median. Goal: validated / decoded <= 1.5, for both.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine  # noqa: E402

import exocli.mcapio.reader as reader  # noqa: E402
from exocli.mcapio import McapFile, read_mcap  # noqa: E402

SESSION = Path(__file__).resolve().parents[1] / "sample_sessions" / "session_damped-elbow.mcap"
ROUNDS = 30
GOAL = 1.5


def _with_json_loads() -> McapFile:
    msgspec_decode = reader.plain_decode
    reader.plain_decode = json.loads  # type: ignore[assignment]
    try:
        return read_mcap(SESSION, validate=False)
    finally:
        reader.plain_decode = msgspec_decode


def main() -> None:
    print(machine())
    read_mcap(SESSION)  # the schemas compiled once, as in any stage
    ways = {"validated": lambda: read_mcap(SESSION),
            "decoded": lambda: read_mcap(SESSION, validate=False),
            "json.loads": _with_json_loads}
    res: dict[str, list[float]] = {k: [] for k in ways}
    names = list(ways)
    n = sum(len(m) for m in read_mcap(SESSION).messages.values())
    for r in range(ROUNDS):
        for name in names[r % 3:] + names[:r % 3]:
            t0 = time.process_time()
            f = ways[name]()
            res[name].append(time.process_time() - t0)
            del f  # freed outside the timing: each way times its own read only
    best = {k: min(v) for k, v in res.items()}
    med = {k: statistics.median(v) for k, v in res.items()}
    print(f"read {SESSION.name} ({n} messages, CPU time, fastest / median of {ROUNDS}): "
          + "; ".join(f"{k} {best[k] * 1e3:.1f} / {med[k] * 1e3:.1f} ms "
                      f"({best[k] / n * 1e6:.1f} us/msg)" for k in ways))
    ratio, ratio_med = best["validated"] / best["decoded"], med["validated"] / med["decoded"]
    print(f"for comparison, validated / decoded with json.loads = "
          f"{best['validated'] / best['json.loads']:.2f} (median "
          f"{med['validated'] / med['json.loads']:.2f})")
    ok = ratio <= GOAL and ratio_med <= GOAL
    print(f"validation overhead ratio validated/decoded = {ratio:.2f}, median {ratio_med:.2f} "
          f"(goal <= {GOAL}: {'PASS' if ok else 'MISS'})")


if __name__ == "__main__":
    main()
