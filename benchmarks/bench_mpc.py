"""Benchmark: MPC trajectory adjuster (eqs. 10-13): DAQP, persistent proxsuite, one-shot qpsolvers.

Run as ``python benchmarks/bench_mpc.py [--repeat R]``. N_p = 20, n = 3, 100 Hz tick
sequences with a moving reference and band and a nonzero score gradient, in two scenarios:

* ``open loop``: a lagging, noisy measured state and a score that rises through the bound
  (so the score slack and, when bound and band conflict, the band slack become active);
* ``closed loop``: the state starts outside the band (0.15 rad on one joint, too fast on
  another) with the score above ``s_max``, and each tick's state is the previous tick's
  plan ``x_pred[1]`` of (a) (the adjusted reference the session follows), so the slack and
  reachability handling of a state outside the band is timed.

Three solvers get the same QP of every tick, interleaved tick by tick (same machine load):

(a) the shipped :class:`~exocli.mpc.TrajectoryAdjuster` (``solver="daqp"``): DAQP
    hot-started from the previous tick's active set, else a cold DAQP solve;
(p) ``solver="proxsuite"``: the persistent warm-started ``proxsuite.proxqp.dense.QP``
    (update + solve), else a cold solve on a fresh problem;
(b) one-shot ``qpsolvers.solve_problem(..., solver="proxqp")`` (a new problem per tick).

Printed per solver: solve time median / p99 / max as wall time and as the thread's CPU
time (``time.thread_time``: the machine is shared, and a wall p99 above ~1 ms is often a
preemption, which the CPU time does not count), the QP build time, solver iterations, how
(a) and (p) solved their ticks (warm / cold), fallbacks, and the largest difference of the
plans to (b). Goal (PASS/MISS, never asserted): (a) solve p99 <= 1 ms. A last line times
the unblocked problem (``n_blocks=None, constraint_steps="all"``) for reference.
"""

from __future__ import annotations

import os
import platform
import sys
import time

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


def _timed(adj: TrajectoryAdjuster, args: tuple):
    """One step, with the thread's CPU time of the call (us)."""
    c0 = time.thread_time()
    r = adj.step(*args)
    return r, (time.thread_time() - c0) * 1e6


def run(adjs: dict, cfg: MPCConfig, data: list | None, n_ticks: int, seed: int = 1):
    """Step every adjuster on the same inputs, interleaved tick by tick.

    ``data`` given: the open-loop inputs; None: the closed loop, whose state follows the
    plan of the first adjuster. Returns ``{name: [(result, cpu_us), ...]}``.
    """
    out: dict = {k: [] for k in adjs}
    names = list(adjs)
    rng = np.random.default_rng(seed)
    x_ref, _, _ = _reference(cfg, 0)
    x = np.concatenate([[5.6], x_ref[0, 1:1 + N_J] + [0.15, 0.0, -0.05],
                        x_ref[0, 1 + N_J:] + [0.0, 0.8, 0.0]])  # outside band, too fast
    for k in range(n_ticks):
        if data is not None:
            args = data[k]
        else:
            x_ref, lo, hi = _reference(cfg, k)
            dfdq = np.array([1.5, -0.8, 0.6]) + 0.2 * rng.standard_normal(N_J)
            if k % 100 == 50:  # a disturbance pushes the state out of the band again
                x[1:1 + N_J] += [0.0, -0.12, 0.0]
                x[0] = 5.8
            args = (x.copy(), x_ref, lo, hi, dfdq)
        order = names if k % 2 == 0 else names[::-1]  # alternate who goes first
        for name in order:
            out[name].append(_timed(adjs[name], args))
        if data is None:
            r = out[names[0]][-1][0]
            x = r.x_pred[1].copy() if r.status == "solved" else np.concatenate(
                [[x[0]], r.q_d, r.qd_d])
            x[0] += 0.02 * np.sin(2 * np.pi * k / 80)  # the score also has its own drift
    return out


def _stats(res: list, skip: int = 1) -> dict:
    rs = [r for r, _ in res[skip:]]
    t = np.array([r.solve_time_us for r in rs])
    cpu = np.array([c for _, c in res[skip:]])
    b = np.array([r.build_time_us for r in rs])
    it = np.array([r.iterations for r in rs])
    return {"med": float(np.median(t)), "p99": float(np.percentile(t, 99)),
            "max": float(t.max()), "cpu_med": float(np.median(cpu)),
            "cpu_p99": float(np.percentile(cpu, 99)), "b_med": float(np.median(b)),
            "b_p99": float(np.percentile(b, 99)), "it_med": float(np.median(it)),
            "it_p99": float(np.percentile(it, 99)), "it_max": int(it.max()),
            "fallbacks": sum(r.status != "solved" for r, _ in res),
            "q_slack": sum(r.status == "solved" and r.q_slack > 1e-6 for r, _ in res),
            "s_slack": sum(r.status == "solved" and r.slack > 1e-6 for r, _ in res)}


LABELS = {"a": "(a) shipped: DAQP hot-started, else cold",
          "p": "(p) proxsuite: persistent warm problem, else cold",
          "b": "(b) qpsolvers.solve_problem proxqp one-shot"}


def report(name: str, out: dict, adjs: dict) -> dict:
    st = {k: _stats(v, skip=0 if k == "b" else 1) for k, v in out.items()}
    a, p = adjs["a"], adjs["p"]
    print(f"[{name}] ticks {len(out['a'])}; plans with band slack {st['a']['q_slack']}, with "
          f"score excess {st['a']['s_slack']}; (a) DAQP hot-started {a.n_warm}, cold "
          f"{a.n_cold}; (p) proxsuite warm {p.n_warm}, cold {p.n_cold}")
    for k, s in st.items():
        print(f"  {LABELS[k]}: solve median {s['med']:.0f} us, p99 {s['p99']:.0f} us, max "
              f"{s['max']:.0f} us (CPU median {s['cpu_med']:.0f}, p99 {s['cpu_p99']:.0f} us "
              f"per step incl. build); build median {s['b_med']:.0f}, p99 {s['b_p99']:.0f} "
              f"us; solver iterations median {s['it_med']:.0f}, p99 {s['it_p99']:.0f}, "
              f"max {s['it_max']}; fallbacks {s['fallbacks']}")
    for k in ("a", "p"):
        both = [(p, o) for (p, _), (o, _) in zip(out[k], out["b"], strict=True)
                if p.status == o.status == "solved"]
        dx = max((float(np.max(np.abs(p.x_pred - o.x_pred))) for p, o in both),
                 default=np.nan)
        print(f"  {k} vs b: median ratio b/{k} {st['b']['med'] / st[k]['med']:.2f}, p99 "
              f"ratio {st['b']['p99'] / st[k]['p99']:.2f}; max |x_pred({k}) - x_pred(b)| "
              f"{dx:.1e}")
    pa = st["a"]["p99"]
    print(f"  goal (a) solve p99 <= {GOAL_US:.0f} us: {'PASS' if pa <= GOAL_US else 'MISS'} "
          f"({pa:.0f} us wall, {st['a']['cpu_p99']:.0f} us CPU incl. build)")
    return st


def _adjusters(cfg: MPCConfig) -> dict:
    return {"a": TrajectoryAdjuster(cfg, N_J),
            "p": TrajectoryAdjuster(cfg, N_J, solver="proxsuite"),
            "b": TrajectoryAdjuster(cfg, N_J, solver="proxqp")}


def main() -> None:
    from importlib.metadata import version

    import proxsuite
    import qpsolvers

    repeat = int(sys.argv[sys.argv.index("--repeat") + 1]) if "--repeat" in sys.argv else 1
    print(machine())
    print(f"platform {platform.platform()}; cpu_count {os.cpu_count()}; "
          f"Python {platform.python_version()}; proxsuite {proxsuite.__version__}; "
          f"qpsolvers {qpsolvers.__version__}; daqp {version('daqp')}")
    cfg = MPCConfig(v_max=3.0, a_max=10.0)
    nb, S = len(cfg.blocks()), cfg.steps()
    print(f"N_p={cfg.horizon}, n={N_J}, blocks {cfg.blocks()}, constrained steps {S}: "
          f"{nb * N_J + 3} variables, {4 * len(S) * N_J + len(S)} inequality rows; "
          f"proxsuite backend {cfg.dense_backend}, warm_max_iter {cfg.warm_max_iter}")
    data = list(ticks(cfg, N_TICKS))
    p99 = {"open": [], "closed": []}
    for rep in range(repeat):
        if repeat > 1:
            print(f"--- repeat {rep + 1}/{repeat}")
        adjs = _adjusters(cfg)
        p99["open"].append(report("open loop", run(adjs, cfg, data, N_TICKS), adjs)["a"]["p99"])
        adjs = _adjusters(cfg)
        p99["closed"].append(report("closed loop, state starts outside the band",
                                    run(adjs, cfg, None, N_TICKS), adjs)["a"]["p99"])
    if repeat > 1:
        for k, v in p99.items():
            print(f"(a) solve p99 over {repeat} repeats, {k} loop: "
                  + ", ".join(f"{x:.0f}" for x in v) + " us")

    full = MPCConfig(v_max=3.0, a_max=10.0, n_blocks=None, constraint_steps="all")
    f = _stats(run({"a": TrajectoryAdjuster(full, N_J)}, full, data, N_TICKS)["a"])
    print(f"[reference: unblocked, all steps, {full.horizon * N_J + 3} variables] shipped "
          f"solver, open loop: median {f['med']:.0f} us, p99 {f['p99']:.0f} us; DAQP "
          f"iterations p99 {f['it_p99']:.0f}; fallbacks {f['fallbacks']}")


if __name__ == "__main__":
    main()
