"""Benchmark: exocli.promp EM fit vs movement_primitives.promp.ProMP.imitate, and update cost.

Run as ``python benchmarks/bench_promp.py``.  Prints the machine, median wall times, the
speed ratio and each fit's mean-trajectory error against the data's true mean, then the
median cost of one ``update_promp`` call after 7 and after 700 trajectories.  Goals
(printed as PASS/MISS, never asserted; the machine is noisy): ours >= 10x faster,
mean error no worse, update <= 5 ms and flat.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from exocli.promp import ProMP, fit_promp, update_promp

T_result = TypeVar("T_result")
N_STEPS = 500
N_BASES = 20
AMP = np.array([0.8, 1.2, 1.9])  # rad, J1, J2, J4
OFFSET = np.array([0.1, -0.05, 0.2])  # rad


def _profile(z: np.ndarray) -> np.ndarray:
    """Reach-and-return profile on phase z, shape (T,) -> (T,), in [0, 1]."""
    s = 10 * z**3 - 15 * z**4 + 6 * z**5
    return np.sin(np.pi * s)


def make_data(n_demos: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Demos of 3 joints x 500 steps, durations 4-6 s, amplitude/offset spread, noise 0.5 deg.

    The true mean is ``OFFSET + AMP * _profile(z)`` (the random factors have mean 1 / 0);
    it is neither ProMP's basis expansion.
    """
    rng = np.random.default_rng(seed)
    ts, qs = [], []
    for _ in range(n_demos):
        dur = rng.uniform(4.0, 6.0)
        t = np.linspace(0.0, dur, N_STEPS)
        amp = AMP * (1.0 + 0.1 * rng.standard_normal(3))
        off = OFFSET + np.radians(2.0) * rng.standard_normal(3)
        q = off + amp * _profile(t / dur)[:, None]
        q = q + np.radians(0.5) * rng.standard_normal(q.shape)
        ts.append(t)
        qs.append(q)
    return ts, qs


def median_time(
    fn: Callable[[], T_result], repeats: int, warmup: bool = True
) -> tuple[float, T_result]:
    """Median wall time of ``fn()`` in seconds and its last result."""
    result = fn() if warmup else None
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result  # type: ignore[return-value]


def rmse_deg_vs_truth(q_mean: np.ndarray, z: np.ndarray) -> np.ndarray:
    truth = OFFSET + AMP * _profile(z)[:, None]
    return np.degrees(np.sqrt(np.mean((q_mean - truth) ** 2, axis=0)))


def main() -> int:
    from movement_primitives.promp import ProMP as AnchorProMP

    print(f"machine: {platform.platform()} | {platform.processor() or platform.machine()}")
    print(f"python {sys.version.split()[0]} | numpy {np.__version__} | cpus {os.cpu_count()}")
    blas_env = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    print(f"OPENBLAS_NUM_THREADS={blas_env}")
    z_eval = np.linspace(0.0, 1.0, N_STEPS)
    names = ["j1", "j2", "j4"]
    ok = True
    for n_demos, repeats in ((7, 21), (50, 9)):
        ts, qs = make_data(n_demos, seed=n_demos)
        demos = list(zip(ts, qs, strict=True))

        def ours(demos=demos) -> ProMP:
            return fit_promp(demos, names, n_bases=N_BASES)

        def anchor(ts=ts, qs=qs) -> AnchorProMP:
            # imitate() normalises T in place (T /= max(T)): give it copies
            p = AnchorProMP(n_dims=3, n_weights_per_dim=N_BASES)
            p.imitate(np.array([t.copy() for t in ts]), np.array(qs))
            return p

        t_ours, model = median_time(ours, repeats)
        t_anchor, anchor_model = median_time(anchor, 3, warmup=False)
        err_ours = rmse_deg_vs_truth(model.mean_trajectory(z=z_eval)[0], z_eval)
        err_anchor = rmse_deg_vs_truth(anchor_model.mean_trajectory(z_eval.copy()), z_eval)
        ratio = t_anchor / t_ours
        speed_ok = ratio >= 10.0
        err_ok = bool(np.mean(err_ours) <= np.mean(err_anchor) + 1e-9)
        ok &= speed_ok and err_ok
        print(f"\nfit {n_demos} demos x 3 joints x {N_STEPS} steps, {N_BASES} bases/joint")
        print(f"  ours   : median {t_ours * 1e3:8.2f} ms  (EM iterations {model.em_iterations}, "
              f"converged {model.em_converged})")
        print(f"  anchor : median {t_anchor * 1e3:8.2f} ms  (movement_primitives.ProMP.imitate)")
        verdict = "PASS" if speed_ok else "MISS"
        print(f"  ratio anchor/ours = {ratio:6.1f}x   goal >= 10x: {verdict}")
        print(f"  mean-trajectory RMSE vs true mean [deg]  ours {np.round(err_ours, 3)}  "
              f"anchor {np.round(err_anchor, 3)}   goal ours <= anchor: "
              f"{'PASS' if err_ok else 'MISS'}")

    # update cost after 7 and after 700 trajectories (session of 5 s at 100 Hz)
    ts, qs = make_data(7, seed=7)
    base = fit_promp(list(zip(ts, qs, strict=True)), names, n_bases=N_BASES)
    t_s = np.linspace(0.0, 5.0, N_STEPS)
    q_s = OFFSET + 0.8 * AMP * _profile(t_s / 5.0)[:, None]
    seen700 = base
    for _ in range(693):
        seen700 = update_promp(seen700, t_s, q_s)
    times = {}
    for label, m in (("7", base), ("700", seen700)):
        times[label] = median_time(lambda m=m: update_promp(m, t_s, q_s), 51)[0]
    flat = times["700"] <= 1.5 * times["7"] + 2e-4
    fast = max(times.values()) <= 5e-3
    ok &= flat and fast
    # the first update adds the band's fixed width (band_Sigma_w, band_noise_var); from
    # then on the state's size does not grow
    once = update_promp(base, t_s, q_s)
    same_state = {k: v.shape for k, v in once.to_arrays().items()} == {
        k: v.shape for k, v in seen700.to_arrays().items()
    }
    print(f"\nupdate_promp, one {N_STEPS}-step trajectory (n_trajectories "
          f"{base.n_trajectories} vs {seen700.n_trajectories}; state shapes after 1 and 693 "
          f"updates equal: {same_state})")
    print(f"  seen 7  : median {times['7'] * 1e3:6.3f} ms")
    print(f"  seen 700: median {times['700'] * 1e3:6.3f} ms   goal <= 5 ms and flat: "
          f"{'PASS' if (flat and fast) else 'MISS'}")
    print(f"\noverall: {'PASS' if ok else 'MISS'} (timings are not asserted)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
