"""MCAP logging throughput: exo's writer against the raw mcap library, same bytes, same run.

Both write the same 100 Hz joint-state messages (the dicts are JSON-encoded in both cases);
exo's writer adds the channel registry, the temporary file and rename, flushing once per
second of log time and the provenance record. Goal: exo >= 0.5 of the raw throughput.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine  # noqa: E402
from mcap.writer import CompressionType, Writer  # noqa: E402

from exocli.mcapio import McapWriter  # noqa: E402
from exocli.mcapio.registry import schema_bytes  # noqa: E402

N = 20_000
NAMES = ["J1", "J2", "J4"]


def messages() -> list[dict]:
    return [{"demo": 0, "t": i * 0.01, "name": NAMES, "position": [0.1 * i, 0.2, 0.3 + i * 1e-4],
             "velocity": [0.01, -0.02, 0.03]} for i in range(N)]


def raw(path: Path, msgs: list[dict]) -> None:
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=512 * 1024)
        w.start()
        sid = w.register_schema("exo.JointState", "jsonschema", schema_bytes("exo.JointState"))
        cid = w.register_channel("/robot/joint_state", "json", sid)
        for i, m in enumerate(msgs):
            ns = i * 10_000_000
            w.add_message(cid, ns, json.dumps(m, separators=(",", ":")).encode(), ns, i)
        w.finish()


def exo(path: Path, msgs: list[dict]) -> None:
    with McapWriter(path, parameters={"bench": True}) as w:
        for i, m in enumerate(msgs):
            w.write("/robot/joint_state", i * 10_000_000, m)


def main() -> None:
    print(machine())
    msgs = messages()
    res: dict[str, list[float]] = {"raw": [], "exo": []}
    with tempfile.TemporaryDirectory() as d:
        for _ in range(5):  # interleaved so machine noise hits both alike
            for name, fn in (("raw", raw), ("exo", exo)):
                p = Path(d) / f"{name}.mcap"
                t0 = time.perf_counter()
                fn(p, msgs)
                res[name].append(time.perf_counter() - t0)
    rate = {k: N / statistics.median(v) for k, v in res.items()}
    ratio = rate["exo"] / rate["raw"]
    print(f"mcap writer: raw mcap {rate['raw']:,.0f} msg/s, exo {rate['exo']:,.0f} msg/s "
          f"({N} messages, median of 5)")
    print(f"mcap writer throughput ratio exo/raw = {ratio:.2f} (goal >= 0.5: "
          f"{'PASS' if ratio >= 0.5 else 'MISS'})")


if __name__ == "__main__":
    main()
