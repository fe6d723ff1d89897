"""Benchmark of ``make reproduce``: CPU and wall time per step, an idle-machine estimate,
and the outputs of two trees compared number for number.

Standalone::

    python benchmarks/bench_reproduce.py [--baseline TREE] [--work DIR] [--jobs N]

runs ``make reproduce`` of this tree (and, with ``--baseline``, of another checkout, e.g.
``git worktree add /tmp/exo-main main && make -C /tmp/exo-main setup``; both at the same
time, so both see the same load) with a ``SHELL`` wrapper that times every recipe line
(``/usr/bin/time``: user + sys CPU of the line and its children, start and end). Printed
per tree: every ``exo`` step with its CPU and wall seconds, the sum of CPU, the measured
wall time with the load average, and the **idle estimate**: the steps replayed on
``--jobs`` free cores in the order they ran, each lasting its CPU time, each waiting for
the steps whose outputs it reads (a step's inputs and outputs are the paths on its command
line; ``-o`` / ``-d`` name its output). CPU time hardly changes with the load; wall time
does, so only the estimate and ratios measured in one run say anything.

``--compare A B`` compares two output folders of ``make reproduce`` (every ``.mcap``
file, also inside the run and report folders): decoded messages, metadata and attachments
equal, except the solvers' wall-clock times (``*_us`` fields, ``/mpc/status``
``solve_time_us``) and the provenance's command line and paths. A run is then the same
run to the last bit of every number.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import os
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _machine import machine  # noqa: E402

#: The SHELL make runs each recipe line with: the line under /usr/bin/time, one
#: tab-separated record per line in $EXO_BENCH_LOG (start, end, user, sys, rc, command).
_WRAPPER = r"""#!/bin/bash
shift
cmd="$1"
tf=$(mktemp)
start=$(date +%s.%N)
/usr/bin/time -o "$tf" -f "%U %S" /bin/bash -c "$cmd"
rc=$?
end=$(date +%s.%N)
read -r u s < <(tail -n 1 "$tf")
rm -f "$tf"
printf '%s\t%s\t%s\t%s\t%s\t%s\n' "$start" "$end" "$u" "$s" "$rc" \
  "$(printf '%s' "$cmd" | tr '\n\t' '  ')" >> "$EXO_BENCH_LOG"
exit $rc
"""

#: Fields whose values are wall-clock times (differ between any two runs).
_WALL_FIELDS = ("solve_time_us",)


@dataclass
class Step:
    """One ``exo`` command of a run: what it reads and writes, and what it cost."""

    name: str
    start: float
    end: float
    cpu: float
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]

    @property
    def wall(self) -> float:
        return self.end - self.start


def _paths(words: list[str], out_dir: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(inputs, outputs) of one exo command: the words that are paths under ``out_dir``."""
    outs, ins = [], []
    for i, w in enumerate(words):
        if not w.startswith(out_dir):
            continue
        flag = words[i - 1] if i else ""
        (outs if flag in ("-o", "-d", "--plot") else ins).append(os.path.normpath(w))
    return tuple(ins), tuple(outs)


def read_steps(log: Path, out_dir: str) -> list[Step]:
    """The ``exo`` steps of a timing log (recipe lines that run ``exo``; a line running
    several, as a shell loop, is one step)."""
    steps = []
    for line in log.read_text().splitlines():
        start, end, user, sys_, _rc, cmd = line.split("\t", 5)
        if "/exo " not in cmd or cmd.lstrip().startswith(("make", "test ", "if ")):
            continue
        words = shlex.split(cmd.replace("&&", " ").replace(";", " "))
        ins, outs = _paths(words, out_dir)
        exo = [w for w in words if w.endswith("/exo")]
        sub = words[words.index(exo[0]) + 1] if exo else "?"
        name = f"{sub} -> {Path(outs[0]).name if outs else '?'}"
        steps.append(Step(name, float(start), float(end), float(user) + float(sys_),
                          ins, outs))
    return sorted(steps, key=lambda s: s.start)


def idle_estimate(steps: list[Step], jobs: int) -> float:
    """Wall time of ``steps`` on ``jobs`` free cores (list scheduling in run order; a step
    lasts its CPU time and starts when the steps writing its inputs have ended)."""
    writer: dict[str, int] = {}
    deps: list[set[int]] = []
    for i, s in enumerate(steps):
        d = set()
        for p in s.inputs:
            for q, j in writer.items():
                if p == q or p.startswith(q + os.sep):
                    d.add(j)
        deps.append(d)
        for p in s.outputs:
            writer[p] = i
    done_at: dict[int, float] = {}
    cores = [0.0] * jobs
    heapq.heapify(cores)
    pending = list(range(len(steps)))
    while pending:
        free = heapq.heappop(cores)
        # of the steps whose inputs are scheduled, the first in run order that can start
        # soonest (deps only name earlier steps, so the first pending one is always ready)
        ready = [k for k in pending if deps[k] <= done_at.keys()]
        i = min(ready, key=lambda k: (max([done_at[d] for d in deps[k]] + [0.0]), k))
        begin = max([free] + [done_at[d] for d in deps[i]])
        done_at[i] = begin + steps[i].cpu
        heapq.heappush(cores, done_at[i])
        pending.remove(i)
    return max(done_at.values()) if done_at else 0.0


def run_reproduce(tree: Path, out: Path, log: Path, wrapper: Path) -> subprocess.Popen:
    """Start ``make reproduce OUT=out`` in ``tree`` with the timing shell (niced); its
    output goes to ``log`` with the suffix ``.out``."""
    log.unlink(missing_ok=True)
    env = {**os.environ, "EXO_BENCH_LOG": str(log)}
    with open(log.with_suffix(".out"), "w") as sink:
        return subprocess.Popen(["nice", "-n", "10", "make", "-C", str(tree), "reproduce",
                                 f"OUT={out}", f"SHELL={wrapper}"], env=env, stdout=sink,
                                stderr=subprocess.STDOUT, start_new_session=True)


def print_steps(label: str, steps: list[Step], wall: float, load: tuple[str, str],
                jobs: int, sequential: bool) -> float:
    total = sum(s.cpu for s in steps)
    est = idle_estimate(steps, 1 if sequential else jobs)
    print(f"\n== {label}: {len(steps)} exo steps")
    print(f"{'step':<46}{'cpu s':>8}{'wall s':>9}")
    for s in steps:
        print(f"{s.name:<46}{s.cpu:>8.1f}{s.wall:>9.1f}")
    print(f"sum of CPU {total:.1f} s; measured wall {wall:.1f} s (load average {load[0]} at "
          f"the start, {load[1]} at the end); idle estimate on "
          f"{1 if sequential else jobs} core(s): {est:.1f} s = {est / 60:.1f} min")
    return est


# ----------------------------------------------------------------------------- comparison

def _strip(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items()
                if k not in _WALL_FIELDS and not k.endswith("_us")}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def file_content(path: Path) -> tuple[Any, Any, Any]:
    """(messages, metadata, attachments) of an exo MCAP file without wall-clock fields and
    without the provenance's command line and paths (its seeds and parameters kept)."""
    from exocli.mcapio import read_mcap
    from exocli.mcapio.writer import PROVENANCE

    f = read_mcap(path, topics=None)
    meta = {}
    for k, v in f.metadata.items():
        if k == PROVENANCE:
            v = {kk: vv for kk, vv in v.items() if kk in ("seeds", "parameters", "exo_version")}
        elif k == "exo.session.summary":
            v = {"json": json.dumps(_strip(json.loads(v["json"])), sort_keys=True)}
        meta[k] = v
    msgs = {t: [(ts, _strip(m)) for ts, m in ms] for t, ms in f.messages.items()}
    att = {k: (a.media_type, a.log_time_ns, a.data) for k, a in f.attachments.items()}
    return msgs, meta, att


def compare_outputs(a: Path, b: Path) -> bool:
    """Every ``.mcap`` of output folder ``a`` against the same file of ``b`` (or two
    files); prints each difference and returns whether all are equal."""
    if a.is_file() and b.is_file():
        pairs, missing = [(a, b)], []
    else:
        rels = sorted(p.relative_to(a) for p in a.rglob("*.mcap"))
        pairs = [(a / r, b / r) for r in rels]
        missing = sorted(str(p.relative_to(b)) for p in b.rglob("*.mcap")
                         if not (a / p.relative_to(b)).exists())
    same = not missing
    for m in missing:
        print(f"only in {b}: {m}")
    n_msgs = 0
    for x_path, y_path in pairs:
        if not y_path.exists():
            print(f"only in {a}: {x_path}")
            same = False
            continue
        x, y = file_content(x_path), file_content(y_path)
        n_msgs += sum(len(v) for v in x[0].values())
        for part, u, v in zip(("messages", "metadata", "attachments"), x, y, strict=True):
            if u != v:
                bad = sorted(k for k in set(u) | set(v) if u.get(k) != v.get(k))
                print(f"DIFFERENT {x_path} / {y_path}: {part} {bad[:6]}")
                same = False
    print(f"compared {len(pairs)} files ({n_msgs} messages): "
          f"{'all the same' if same else 'DIFFERENCES'}")
    return same


def _load() -> str:
    return Path("/proc/loadavg").read_text().split()[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path, help="another checkout to run beside this one")
    ap.add_argument("--baseline-sequential", action="store_true",
                    help="the baseline's Makefile runs its steps one at a time (idle "
                         "estimate on one core)")
    ap.add_argument("--work", type=Path, help="folder for outputs and logs (default: a "
                    "new temporary folder, kept)")
    ap.add_argument("--jobs", type=int, default=2, help="cores of the idle estimate")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"),
                    help="only compare two output folders")
    ap.add_argument("--analyze", nargs=2, type=Path, metavar=("LOG", "OUT"),
                    help="only print the steps of an earlier run's timing log (OUT: its "
                         "output folder; with --baseline-sequential: on one core)")
    args = ap.parse_args()
    if args.analyze:
        log, out = args.analyze
        print_steps(str(log), read_steps(log, str(out)), math.nan, ("?", "?"), args.jobs,
                    args.baseline_sequential)
        return
    if args.compare:
        sys.exit(0 if compare_outputs(*args.compare) else 1)
    print(machine())
    here = Path(__file__).resolve().parents[1]
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_reproduce_"))
    work.mkdir(parents=True, exist_ok=True)
    if any(work.glob("out_*")):
        sys.exit(f"{work} holds the outputs of an earlier run; give a new --work folder")
    wrapper = work / "timeshell"
    wrapper.write_text(_WRAPPER)
    wrapper.chmod(0o755)
    trees = [("this tree", here, work / "out_this", work / "this.log")]
    if args.baseline:
        trees.append(("baseline", args.baseline.resolve(), work / "out_baseline",
                      work / "baseline.log"))
    load0 = _load()
    t0 = time.perf_counter()
    procs = [(lbl, run_reproduce(tree, out, log, wrapper), out, log)
             for lbl, tree, out, log in trees]
    walls: dict[str, tuple[float, str]] = {}
    while any(p.poll() is None for _, p, _, _ in procs):
        for lbl, p, _, _ in procs:
            if p.poll() is not None and lbl not in walls:
                walls[lbl] = (time.perf_counter() - t0, _load())
        time.sleep(1.0)
    for lbl, p, _, _ in procs:
        walls.setdefault(lbl, (time.perf_counter() - t0, _load()))
        if p.returncode != 0:
            out_log = [lg for lb, _, _, lg in procs if lb == lbl][0].with_suffix(".out")
            print(f"{lbl}: make reproduce failed ({p.returncode}), see {out_log}")
            sys.exit(1)
    est = {}
    for lbl, _, out, log in procs:
        steps = read_steps(log, str(out))
        est[lbl] = print_steps(lbl, steps, walls[lbl][0], (load0, walls[lbl][1]), args.jobs,
                               lbl == "baseline" and args.baseline_sequential)
    if args.baseline:
        print(f"\nwall baseline / this tree (same run, same load): "
              f"{walls['baseline'][0] / walls['this tree'][0]:.2f}; idle estimates "
              f"{est['baseline'] / est['this tree']:.2f}")
        compare_outputs(work / "out_baseline", work / "out_this")


if __name__ == "__main__":
    main()
