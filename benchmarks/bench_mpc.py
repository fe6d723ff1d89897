"""Benchmark: MPC trajectory adjuster (eqs. 10-13), persistent proxsuite vs one-shot qpsolvers.

Run as ``python benchmarks/bench_mpc.py``. N_p = 20, n = 3, a 100 Hz tick sequence with a
moving reference and band, a nonzero score gradient and a score that rises through the
bound (so slacks become active). Prints the machine, median and p99 solve time of
(a) the persistent warm-started ``proxsuite.proxqp.dense.QP`` (update + solve) and
(b) ``qpsolvers.solve_qp(..., solver="proxqp")`` one-shot on the same QPs, in the same
run, plus the build time. Goal (PASS/MISS, never asserted): persistent p99 <= 1 ms.
"""

from __future__ import annotations

import os
import platform
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _machine import machine  # noqa: E402

from exocli.mpc import MPCConfig, TrajectoryAdjuster  # noqa: E402

N_TICKS = 400
N_J = 3


def ticks(cfg: MPCConfig, n_ticks: int, seed: int = 0):
    """Yield (x0, x_ref, band_lo, band_hi, dfdq) for a reach-like moving reference."""
    rng = np.random.default_rng(seed)
    N = cfg.horizon
    amp = np.array([0.8, 1.2, 1.0])
    w = 2 * np.pi / 4.0  # 4 s cycle
    q_meas = None
    for k in range(n_ticks):
        t = k * cfg.dt + np.arange(1, N + 1) * cfg.dt
        q_ref = amp * np.sin(w * t[:, None] + np.arange(N_J))
        v_ref = amp * w * np.cos(w * t[:, None] + np.arange(N_J))
        half = 0.05 + 0.03 * np.sin(0.5 * t)[:, None]
        x_ref = np.concatenate([np.zeros((N, 1)), q_ref, v_ref], axis=1)
        q0 = amp * np.sin(w * k * cfg.dt + np.arange(N_J))
        if q_meas is None:
            q_meas = q0
        q_meas = 0.9 * q_meas + 0.1 * (q0 + 0.02 * rng.standard_normal(N_J))
        s0 = 3.0 + 2.5 * np.sin(2 * np.pi * k / 150)  # crosses s_max = 5 now and then
        v0 = amp * w * np.cos(w * k * cfg.dt + np.arange(N_J))
        x0 = np.concatenate([[s0], q_meas, v0])
        dfdq = np.array([1.5, -0.8, 0.6]) + 0.2 * rng.standard_normal(N_J)
        yield x0, x_ref, q_ref - half, q_ref + half, dfdq


def main() -> None:
    import proxsuite
    import qpsolvers

    print(machine())
    print(f"platform {platform.platform()}; cpu_count {os.cpu_count()}; "
          f"Python {platform.python_version()}; proxsuite {proxsuite.__version__}; "
          f"qpsolvers {qpsolvers.__version__}")
    cfg = MPCConfig(v_max=3.0, a_max=10.0)
    data = list(ticks(cfg, N_TICKS))
    adj = TrajectoryAdjuster(cfg, N_J)
    t_pers, t_build, iters, status = [], [], [], []
    for x0, xr, lo, hi, g in data:
        r = adj.step(x0, xr, lo, hi, g)
        t_pers.append(r.solve_time_us)
        t_build.append(r.build_time_us)
        iters.append(r.iterations)
        status.append(r.status)
    one = TrajectoryAdjuster(cfg, N_J, solver="proxqp")  # one-shot qpsolvers, same scaled QP
    t_one, n_fail_one = [], 0
    for x0, xr, lo, hi, g in data:
        r = one.step(x0, xr, lo, hi, g)
        t_one.append(r.solve_time_us)
        n_fail_one += r.status != "solved"
    skip = 1  # the first persistent tick includes init; reported separately
    tp = np.array(t_pers[skip:])
    to = np.array(t_one[skip:])
    tb = np.array(t_build[skip:])
    nz = N_J * cfg.horizon + cfg.horizon + 2
    print(f"N_p={cfg.horizon}, n={N_J}, ticks={N_TICKS}, vars={nz}")
    print(f"first persistent tick (init): {t_pers[0]:.0f} us")
    print(f"(a) persistent warm proxsuite: median {np.median(tp):.0f} us, "
          f"p99 {np.percentile(tp, 99):.0f} us; iterations median {np.median(iters):.0f}, "
          f"max {max(iters)}; fallbacks {status.count('fallback')}")
    print(f"(b) qpsolvers.solve_qp proxqp one-shot: median {np.median(to):.0f} us, "
          f"p99 {np.percentile(to, 99):.0f} us; failures {n_fail_one}")
    print(f"build_qp: median {np.median(tb):.0f} us, p99 {np.percentile(tb, 99):.0f} us")
    p99 = float(np.percentile(tp, 99))
    print(f"goal persistent p99 <= 1000 us: {'PASS' if p99 <= 1000 else 'MISS'} ({p99:.0f} us)")


if __name__ == "__main__":
    main()
