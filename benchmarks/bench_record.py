"""Benchmark: recording speed of demonstrations (simulated s per wall s) and a per-tick split.

Run: ``python benchmarks/bench_record.py``
"""

from __future__ import annotations

import os
import platform
import time

from exocli.sim.demo import record_demonstration, transparent_rig
from exocli.sim.params import load_plant
from exocli.sim.wearers import HealthySubject


def _per_call(fn, n: int = 3000) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}")
    p = load_plant()
    rig = transparent_rig(p, seed=0)
    plant, model, ctl, obs = rig.plant, rig.model, rig.controller, rig.observer
    sim, wall = 0.0, 0.0
    for s in range(3):
        w = HealthySubject(s, "drink", seed=0)
        t0 = time.perf_counter()
        record_demonstration(plant, model, w, ctl, obs)  # 1 kHz physics, 100 Hz logging
        wall += time.perf_counter() - t0
        sim += w.duration
    ratio = sim / wall
    print(f"record: {sim:.2f} s simulated in {wall:.2f} s wall = {ratio:.1f}x real time "
          f"({wall / sim * 1e3:.1f} us per 1 ms tick, all included; target >= 20x)")
    w = HealthySubject(0, "drink", seed=0)
    plant.set_wearer(w.segments)
    w.attach(plant.wearer_arm())
    plant.reset(w.intent(0.0)[0], sea_torque=model.gravity(w.intent(0.0)[0]))
    mq, mqd, mtau, _mth, mthd = plant.measure_l()
    u = ctl.update_l(mq, mqd, mtau, mthd)
    tau_h = w.torque_l(0.0, plant._q, plant._qd)
    print("per-tick breakdown, hot path as called by record_demonstration (us per call):")
    rows = [
        ("plant.step_l (SEA, limits, friction, PyBullet, sensors)",
         lambda: plant.step_l(u, tau_h)),
        ("observer.update_l (bias shared with controller)",
         lambda: obs.update_l(mq, mqd, mtau, 0.001)),
        ("controller.update_l (bias cached)", lambda: ctl.update_l(mq, mqd, mtau, mthd)),
        ("wearer.torque_l", lambda: w.torque_l(1.0, plant._q, plant._qd)),
    ]
    total = 0.0
    for name, fn in rows:
        us = _per_call(fn)
        total += us
        print(f"  {name:58s} {us:7.1f}")
    print(f"  {'sum':58s} {total:7.1f}")
    b = plant._body
    ql, qdl, z = list(plant._q), list(plant._qd), [0.0] * plant.n
    print("raw PyBullet calls inside (us per call):")
    for name, fn in (
        ("stepSimulation", plant._pb_step),
        ("getJointStates", plant._pb_states),
        ("setJointMotorControlArray (torques)", lambda: plant._pb_force(forces=u)),
        ("calculateInverseDynamics (model bias, 1/tick)", lambda: b.id_l(ql, qdl, z)),
        ("calculateMassMatrix (plant 1/5, observer 1/4 ticks)", lambda: b.mm_l(ql)),
    ):
        print(f"  {name:58s} {_per_call(fn):7.1f}")
    print("public numpy API (not in the hot loop; us per call):")
    m = plant.measure()
    print(f"  {'plant.truth (log rate)':58s} {_per_call(plant.truth):7.1f}")
    print(f"  {'controller.update(m)':58s} {_per_call(lambda: ctl.update(m)):7.1f}")
    print(f"  {'observer.update(q, qd, tau_o, dt)':58s} "
          f"{_per_call(lambda: obs.update(m.q, m.qd, m.tau_sea, 0.001)):7.1f}")


if __name__ == "__main__":
    main()
