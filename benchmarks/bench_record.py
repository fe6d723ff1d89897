"""Benchmark: recording speed (simulated s per wall s), single process and parallel.

Run: ``python benchmarks/bench_record.py [--rounds 3]``

Three figures, each the best of ``--rounds`` interleaved rounds (the machine is shared):

1. the simulation loop of one process (:func:`record_demonstration`: 1 kHz physics,
   controller, observer, wearer, 100 Hz logging) with the C plant core, against the same
   loop with the pure-Python reference plant of ``tests/test_sim_physics.py`` (the plant
   exo had before the C core) in the same run;
2. ``exo record`` end to end (:func:`record_demonstrations`: simulation, message encoding
   and the MCAP file) with ``--workers 1`` and with the default worker count; the ratio
   is the parallel speed-up in the same run;
3. a per-tick split of the hot path (us per call).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the reference plant

from _machine import machine  # noqa: E402

from exocli.pipeline import RECORD_SETTLE_S, default_record_workers, record_demonstrations  # noqa: E402
from exocli.sim.demo import record_demonstration, transparent_rig  # noqa: E402
from exocli.sim.params import load_plant  # noqa: E402
from exocli.sim.wearers import HealthySubject  # noqa: E402

SUBJECTS, REPETITIONS = 3, 2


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


def _record_speed(workers: int, out: Path) -> tuple[float, float]:
    """Simulated s and wall s of ``exo record`` (SUBJECTS x REPETITIONS demonstrations)."""
    from exocli.demos import load_demonstrations

    t0 = time.perf_counter()
    record_demonstrations(out, subjects=SUBJECTS, repetitions=REPETITIONS, seed=0,
                          progress=False, workers=workers)
    wall = time.perf_counter() - t0
    sim = sum(d.duration for d in load_demonstrations(out))
    return sim, wall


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
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_pool_init) as pool:
        list(pool.map(_pool_init_done, range(workers)))  # workers up, rigs made
        for _ in range(args.rounds):
            keep("loop_c", *_loop_speed(rig))
            keep("loop_py", *_loop_speed(ref))
            keep("loop_par", *_parallel_loop_speed(pool, workers))
            keep("record_1", *_record_speed(1, Path(tmp) / "w1.mcap"))
            keep(f"record_{workers}", *_record_speed(workers, Path(tmp) / "wn.mcap"))
    ref.close()
    print(f"load average (1 min) at the end: {os.getloadavg()[0]:.2f}")

    def speed(name: str) -> float:
        return best[name][0] / best[name][1]

    print(f"best of {args.rounds} interleaved rounds; goal: >= 20x real time")
    print("1) simulation loop, one process, 3 demonstrations (1 kHz physics + controller + "
          "observer + wearer, 100 Hz logging):")
    for name, label in (("loop_c", "C plant core"), ("loop_py", "pure-Python plant (before)")):
        sim, wall = best[name]
        print(f"   {label:28s} {sim:6.2f} s simulated in {wall:5.2f} s wall = "
              f"{speed(name):5.1f}x real time ({wall / sim * 1e3:5.1f} us per 1 ms tick)")
    print(f"   ratio C / Python: {speed('loop_c') / speed('loop_py'):.2f}")
    sim, wall = best["loop_par"]
    print(f"   {workers} processes side by side  {sim:6.2f} s simulated in {wall:5.2f} s wall = "
          f"{speed('loop_par'):5.1f}x real time (ratio to one process: "
          f"{speed('loop_par') / speed('loop_c'):.2f})")
    print(f"2) exo record end to end, {SUBJECTS} x {REPETITIONS} demonstrations (simulation, "
          "encoding, MCAP file):")
    for name in ("record_1", f"record_{workers}"):
        sim, wall = best[name]
        label = f"--workers {name.split('_')[1]}" + (" (default)" if name != "record_1"
                                                      else "")
        print(f"   {label:28s} {sim:6.2f} s simulated in {wall:5.2f} s wall = "
              f"{speed(name):5.1f}x real time")
    print(f"   ratio default / 1 worker: {speed(f'record_{workers}') / speed('record_1'):.2f}")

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
