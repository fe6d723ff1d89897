"""Benchmark: MPC trajectory adjuster (eqs. 10-13), persistent proxsuite vs one-shot qpsolvers.

Run as ``python benchmarks/bench_mpc.py``. N_p = 20, n = 3, 100 Hz tick sequences with a
moving reference and band and a nonzero score gradient, in two scenarios:

* ``open loop``: a lagging, noisy measured state and a score that rises through the bound
  (so the score slack and, when bound and band conflict, the band slack become active);
* ``closed loop``: the state starts outside the band (0.15 rad on one joint, too fast on
  another) with the score above ``s_max``, and each tick's state is the previous tick's
  plan ``x_pred[1]`` (the adjusted reference the session follows), so the slack and
  reachability handling of a state outside the band is timed.

For each scenario the persistent warm-started ``proxsuite.proxqp.dense.QP`` (update +
solve) runs first; ``qpsolvers.solve_qp(..., solver="proxqp")`` one-shot then solves the
same QPs (the recorded inputs) in the same run. Prints the machine, median / p99 solve time
of both and their ratio, iterations, fallbacks, slack activity and the largest difference
of the two plans. Goal (PASS/MISS, never asserted): persistent p99 <= 1 ms. A last line
times the unblocked problem (``n_blocks=None, constraint_steps="all"``) for reference.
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
GOAL_US = 1000.0
AMP = np.array([0.8, 1.2, 1.0])
OMEGA = 2 * np.pi / 4.0  # 4 s cycle


def _reference(cfg: MPCConfig, k: int):
    N = cfg.horizon
    t = k * cfg.dt + np.arange(1, N + 1) * cfg.dt
    q_ref = AMP * np.sin(OMEGA * t[:, None] + np.arange(N_J))
    v_ref = AMP * OMEGA * np.cos(OMEGA * t[:, None] + np.arange(N_J))
    half = 0.05 + 0.03 * np.sin(0.5 * t)[:, None]
    x_ref = np.concatenate([np.zeros((N, 1)), q_ref, v_ref], axis=1)
    return x_ref, q_ref - half, q_ref + half


def ticks(cfg: MPCConfig, n_ticks: int, seed: int = 0):
    """Open loop: yield (x0, x_ref, band_lo, band_hi, dfdq) for a reach-like motion."""
    rng = np.random.default_rng(seed)
    q_meas = None
    for k in range(n_ticks):
        x_ref, lo, hi = _reference(cfg, k)
        q0 = AMP * np.sin(OMEGA * k * cfg.dt + np.arange(N_J))
        if q_meas is None:
            q_meas = q0
        q_meas = 0.9 * q_meas + 0.1 * (q0 + 0.02 * rng.standard_normal(N_J))
        s0 = 3.0 + 2.5 * np.sin(2 * np.pi * k / 150)  # crosses s_max = 5 now and then
        v0 = AMP * OMEGA * np.cos(OMEGA * k * cfg.dt + np.arange(N_J))
        x0 = np.concatenate([[s0], q_meas, v0])
        dfdq = np.array([1.5, -0.8, 0.6]) + 0.2 * rng.standard_normal(N_J)
        yield x0, x_ref, lo, hi, dfdq


def run_open(adj: TrajectoryAdjuster, data: list) -> list:
    return [adj.step(*d) for d in data]


def run_closed(adj: TrajectoryAdjuster, cfg: MPCConfig, n_ticks: int, seed: int = 1):
    """Closed loop: the state follows the plan; returns (results, recorded inputs)."""
    rng = np.random.default_rng(seed)
    x_ref, _, _ = _reference(cfg, 0)
    x = np.concatenate([[5.6], x_ref[0, 1:1 + N_J] + [0.15, 0.0, -0.05],
                        x_ref[0, 1 + N_J:] + [0.0, 0.8, 0.0]])  # outside band, too fast
    out, rec = [], []
    for k in range(n_ticks):
        x_ref, lo, hi = _reference(cfg, k)
        dfdq = np.array([1.5, -0.8, 0.6]) + 0.2 * rng.standard_normal(N_J)
        if k % 100 == 50:  # a disturbance pushes the state out of the band again
            x[1:1 + N_J] += [0.0, -0.12, 0.0]
            x[0] = 5.8
        rec.append((x.copy(), x_ref, lo, hi, dfdq))
        r = adj.step(x, x_ref, lo, hi, dfdq)
        out.append(r)
        x = r.x_pred[1].copy() if r.status == "solved" else np.concatenate(
            [[x[0]], r.q_d, r.qd_d])
        x[0] += 0.02 * np.sin(2 * np.pi * k / 80)  # the score also has its own drift
    return out, rec


def _stats(res: list, skip: int = 1) -> dict:
    t = np.array([r.solve_time_us for r in res[skip:]])
    it = np.array([r.iterations for r in res[skip:]])
    return {"med": float(np.median(t)), "p99": float(np.percentile(t, 99)),
            "max": float(t.max()), "it_med": float(np.median(it)),
            "it_p99": float(np.percentile(it, 99)), "it_max": int(it.max()),
            "fallbacks": sum(r.status != "solved" for r in res),
            "build_med": float(np.median([r.build_time_us for r in res[skip:]])),
            "first": res[0].solve_time_us,
            "q_slack": sum(r.status == "solved" and r.q_slack > 1e-6 for r in res),
            "s_slack": sum(r.status == "solved" and r.slack > 1e-6 for r in res)}


def report(name: str, pers: list, one: list) -> float:
    a, b = _stats(pers), _stats(one, skip=0)
    both = [(p, o) for p, o in zip(pers, one, strict=True) if p.status == o.status == "solved"]
    dx = max((float(np.max(np.abs(p.x_pred - o.x_pred))) for p, o in both), default=np.nan)
    print(f"[{name}] ticks {len(pers)}; plans with band slack {a['q_slack']}, with score "
          f"excess {a['s_slack']}")
    print(f"  (a) persistent warm proxsuite: first tick (init) {a['first']:.0f} us; median "
          f"{a['med']:.0f} us, p99 {a['p99']:.0f} us, max {a['max']:.0f} us; iterations "
          f"median {a['it_med']:.0f}, p99 {a['it_p99']:.0f}, max {a['it_max']}; "
          f"fallbacks {a['fallbacks']}")
    print(f"  (b) qpsolvers.solve_qp proxqp one-shot: median {b['med']:.0f} us, p99 "
          f"{b['p99']:.0f} us, max {b['max']:.0f} us; iterations median {b['it_med']:.0f}, "
          f"p99 {b['it_p99']:.0f}; failures {b['fallbacks']}")
    print(f"  ratio one-shot / persistent: median {b['med'] / a['med']:.2f}, p99 "
          f"{b['p99'] / a['p99']:.2f}; max |x_pred(a) - x_pred(b)| {dx:.1e}; build_qp median "
          f"{a['build_med']:.0f} us")
    print(f"  goal persistent p99 <= {GOAL_US:.0f} us: "
          f"{'PASS' if a['p99'] <= GOAL_US else 'MISS'} ({a['p99']:.0f} us)")
    return a["p99"]


def main() -> None:
    import proxsuite
    import qpsolvers

    print(machine())
    print(f"platform {platform.platform()}; cpu_count {os.cpu_count()}; "
          f"Python {platform.python_version()}; proxsuite {proxsuite.__version__}; "
          f"qpsolvers {qpsolvers.__version__}")
    cfg = MPCConfig(v_max=3.0, a_max=10.0)
    nb, S = len(cfg.blocks()), cfg.steps()
    print(f"N_p={cfg.horizon}, n={N_J}, blocks {cfg.blocks()}, constrained steps {S}: "
          f"{nb * N_J + 3} variables, {4 * len(S) * N_J + len(S)} inequality rows; "
          f"backend {cfg.dense_backend}, warm_max_iter {cfg.warm_max_iter}")

    data = list(ticks(cfg, N_TICKS))
    pers = run_open(TrajectoryAdjuster(cfg, N_J), data)
    one = run_open(TrajectoryAdjuster(cfg, N_J, solver="proxqp"), data)
    report("open loop", pers, one)

    pers, rec = run_closed(TrajectoryAdjuster(cfg, N_J), cfg, N_TICKS)
    one = run_open(TrajectoryAdjuster(cfg, N_J, solver="proxqp"), rec)
    report("closed loop, state starts outside the band", pers, one)

    full = MPCConfig(v_max=3.0, a_max=10.0, n_blocks=None, constraint_steps="all")
    f = _stats(run_open(TrajectoryAdjuster(full, N_J), data))
    print(f"[reference: unblocked, all steps, {full.horizon * N_J + 3} variables] persistent "
          f"open loop: first {f['first']:.0f} us, median {f['med']:.0f} us, p99 "
          f"{f['p99']:.0f} us; iterations p99 {f['it_p99']:.0f}; fallbacks {f['fallbacks']}")


if __name__ == "__main__":
    main()
