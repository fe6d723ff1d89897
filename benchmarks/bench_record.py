"""Benchmark: recording speed (simulated s per wall s), single process and end to end.

Run: ``python benchmarks/bench_record.py [--rounds 3]``

Three figures, each the best of ``--rounds`` interleaved rounds (the machine is shared):

1. the simulation loop of one process (:func:`record_demonstration`: 1 kHz physics,
   controller, observer, wearer, 100 Hz logging) with the C plant core, against the same
   loop with the pure-Python reference plant of ``tests/test_sim_physics.py`` (the plant
   exo had before the C core) in the same run;
2. the command ``exo record -o FILE --quiet`` with its defaults (3 subjects x 7
   demonstrations, 113.5 s simulated; process start included; wall time of the command
   and the CPU time of it and its workers), with the default worker count, with
   ``--workers 1`` and, as the baseline in the same run, the default command with the
   previous record path (``before``: the pure-Python observer of
   ``tests/test_observer_core.py``, the messages encoded by ``json.dumps`` of dicts, the
   ``mcap`` library's ``Writer.add_message``); the median is printed next to the best;
3. a per-tick split of the hot path (us per call).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the reference plant

from _machine import machine  # noqa: E402

from exocli.pipeline import RECORD_SETTLE_S, default_record_workers  # noqa: E402
from exocli.sim.demo import record_demonstration, transparent_rig  # noqa: E402
from exocli.sim.params import load_plant  # noqa: E402
from exocli.sim.wearers import HealthySubject  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EXO = Path(sys.executable).with_name("exo")
#: ``exo record`` with the record path before this version (see the module docstring).
_BEFORE = """
import sys
sys.path.insert(0, {root!r})
import exocli.observer, exocli.demos, exocli.mcapio.writer as mw
from tests.test_observer_core import _ReferenceObserver
exocli.observer.InteractionObserver = _ReferenceObserver
exocli.demos._series_messages = lambda *a: None
exocli.demos._joint_states_messages = lambda *a: None
mw._MessageAppender.for_writer = classmethod(lambda cls, w: None)
from exocli.cli import main
sys.argv = ["exo", *sys.argv[1:]]
main()
"""


def _per_call(fn, n: int = 3000) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def _loop_speed(rig) -> tuple[float, float]:
    """Simulated s and wall s of 3 demonstrations on ``rig`` (one process)."""
    sim, wall = 0.0, 0.0
    for s in range(3):
        w = HealthySubject(s, "drink", seed=0)
        t0 = time.perf_counter()
        record_demonstration(rig.plant, rig.model, w, rig.controller, rig.observer,
                             settle=RECORD_SETTLE_S)
        wall += time.perf_counter() - t0
        sim += w.duration + RECORD_SETTLE_S
    return sim, wall


_POOL_RIG = None


def _pool_init() -> None:
    global _POOL_RIG
    _POOL_RIG = transparent_rig(load_plant(), seed=0)


def _pool_loop(_: int) -> tuple[float, float]:
    return _loop_speed(_POOL_RIG)


def _pool_init_done(_: int) -> bool:
    return _POOL_RIG is not None


def _parallel_loop_speed(pool, workers: int) -> tuple[float, float]:
    """Simulated s and wall s of ``workers`` processes each running :func:`_loop_speed`."""
    t0 = time.perf_counter()
    results = list(pool.map(_pool_loop, range(workers)))
    wall = time.perf_counter() - t0
    return sum(sim for sim, _ in results), wall


def _reference_rig(params):
    from tests.test_sim_physics import _ReferencePlant

    rig = transparent_rig(params, seed=0)
    rig.plant.close()
    rig.plant = _ReferencePlant(params, seed=0)
    return rig


def _exo_record(variant: str, out: Path) -> tuple[float, float, float]:
    """Run ``exo record -o out --quiet`` (default settings) as a command.

    ``variant``: ``default`` (the default workers), ``w1`` (``--workers 1``) or ``before``
    (the default workers, the previous record path). Returns the wall time of the
    command, s, the CPU time of it and its children (user + sys), s, and the load
    average (1 min) when it started.
    """
    args = ["record", "-o", str(out), "--quiet"] + (["--workers", "1"] if variant == "w1"
                                                     else [])
    cmd = ([sys.executable, "-c", _BEFORE.format(root=str(ROOT)), *args] if variant == "before"
           else [str(EXO), *args])
    load = os.getloadavg()[0]
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return wall, cpu, load


def _simulated_s(path: Path) -> float:
    """Simulated time of a recording: the sum of its demonstrations' durations, s."""
    from exocli.demos import load_demonstrations

    return sum(d.duration for d in load_demonstrations(path))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(machine())
    print(f"load average (1 min) at the start: {os.getloadavg()[0]:.2f} "
          "(other processes share the cores)")
    p = load_plant()
    rig, ref = transparent_rig(p, seed=0), _reference_rig(p)
    best: dict[str, tuple[float, float]] = {}

    def keep(name: str, sim: float, wall: float) -> None:
        if name not in best or sim / wall > best[name][0] / best[name][1]:
            best[name] = (sim, wall)

    workers = default_record_workers()
    ctx = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods()
                                      else "spawn")
    runs: dict[str, list[tuple[float, float, float]]] = {"default": [], "w1": [], "before": []}
    with tempfile.TemporaryDirectory() as tmp:
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_pool_init) as pool:
            list(pool.map(_pool_init_done, range(workers)))  # workers up, rigs made
            for _ in range(args.rounds):
                keep("loop_c", *_loop_speed(rig))
                keep("loop_py", *_loop_speed(ref))
                keep("loop_par", *_parallel_loop_speed(pool, workers))
        ref.close()
        for _ in range(args.rounds):  # interleaved: the three commands see the same load
            for variant in runs:
                runs[variant].append(_exo_record(variant, Path(tmp) / f"{variant}.mcap"))
        sim = _simulated_s(Path(tmp) / "default.mcap")
    print(f"load average (1 min) at the end: {os.getloadavg()[0]:.2f}")

    def speed(name: str) -> float:
        return best[name][0] / best[name][1]

    print(f"best of {args.rounds} interleaved rounds; goal: >= 20x real time")
    print("1) simulation loop, one process, 3 demonstrations (1 kHz physics + controller + "
          "observer + wearer, 100 Hz logging):")
    for name, label in (("loop_c", "C plant core"), ("loop_py", "pure-Python plant (before)")):
        lsim, wall = best[name]
        print(f"   {label:28s} {lsim:6.2f} s simulated in {wall:5.2f} s wall = "
              f"{speed(name):5.1f}x real time ({wall / lsim * 1e3:5.1f} us per 1 ms tick)")
    print(f"   ratio C / Python: {speed('loop_c') / speed('loop_py'):.2f}")
    lsim, wall = best["loop_par"]
    print(f"   {workers} processes side by side  {lsim:6.2f} s simulated in {wall:5.2f} s wall = "
          f"{speed('loop_par'):5.1f}x real time (ratio to one process: "
          f"{speed('loop_par') / speed('loop_c'):.2f})")
    print(f"2) exo record -o FILE --quiet, its defaults (3 x 7 demonstrations, {sim:.1f} s "
          "simulated; wall time of the command, process start included):")
    labels = {"default": f"--workers {workers} (default)", "w1": "--workers 1",
              "before": f"before, --workers {workers}"}
    for variant, rs in runs.items():
        walls = [w for w, _, _ in rs]
        wbest = min(walls)
        i = walls.index(wbest)
        print(f"   {labels[variant]:28s} best {wbest:5.2f} s wall = {sim / wbest:5.1f}x real time"
              f" (median {statistics.median(walls):5.2f} s = "
              f"{sim / statistics.median(walls):5.1f}x); CPU {rs[i][1]:5.2f} s; "
              f"load at its start {rs[i][2]:.2f}")
    b = {v: min(w for w, _, _ in rs) for v, rs in runs.items()}
    print(f"   ratio default / --workers 1: {b['w1'] / b['default']:.2f}; "
          f"default / before: {b['before'] / b['default']:.2f}")

    plant, model, ctl, obs = rig.plant, rig.model, rig.controller, rig.observer
    w = HealthySubject(0, "drink", seed=0)
    plant.set_wearer(w.segments)
    w.attach(plant.wearer_arm())
    plant.reset(w.intent(0.0)[0], sea_torque=model.gravity(w.intent(0.0)[0]))
    mq, mqd, mtau, _mth, mthd = plant.measure_l()
    u = ctl.update_l(mq, mqd, mtau, mthd)
    tau_h = w.torque_l(0.0, plant._q, plant._qd)
    print("3) per-tick breakdown, hot path as called by record_demonstration (us per call):")
    rows = [
        ("plant.step_l (C core + PyBullet)", lambda: plant.step_l(u, tau_h)),
        ("observer.update_l (bias shared with controller)",
         lambda: obs.update_l(mq, mqd, mtau, 0.001)),
        ("controller.update_l (bias cached)", lambda: ctl.update_l(mq, mqd, mtau, mthd)),
        ("wearer.torque_l", lambda: w.torque_l(1.0, plant._q, plant._qd)),
    ]
    total = 0.0
    for name, fn in rows:
        us = _per_call(fn)
        total += us
        print(f"   {name:58s} {us:7.1f}")
    print(f"   {'sum':58s} {total:7.1f}")
    b = plant._body
    ql, qdl, z = list(plant._q), list(plant._qd), [0.0] * plant.n
    print("   raw PyBullet calls inside (us per call):")
    for name, fn in (
        ("stepSimulation", plant._pb_step),
        ("getJointStates", plant._pb_states),
        ("setJointMotorControlArray (torques)", lambda: plant._pb_force(forces=u)),
        ("calculateInverseDynamics (model bias, 1/tick)", lambda: b.id_l(ql, qdl, z)),
        ("calculateMassMatrix (plant 1/5, observer 1/4 ticks)", lambda: b.mm_l(ql)),
    ):
        print(f"   {name:58s} {_per_call(fn):7.1f}")
    rig.close()


if __name__ == "__main__":
    main()
