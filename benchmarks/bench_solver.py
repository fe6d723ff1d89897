"""Benchmark: the MPC's QP solver, DAQP (the default) against the proxsuite path (#21, item 3).

Run as ``nice python benchmarks/bench_solver.py [--reps R] [--qp-repeat K]
[--parts qps,sessions,determinism]`` (defaults R = 3, K = 2, every part). Two
backends of :class:`~exocli.mpc.TrajectoryAdjuster`, always in the same run and
alternated (the machine is shared: only ratios inside one run mean something):

* ``proxsuite``: ``solver="proxsuite"``, the persistent proxsuite problem warm-started
  from the previous tick's solution, else a cold solve on a fresh problem;
* ``daqp``: ``solver="daqp"`` (the default), DAQP hot-started from the previous tick's
  active set.

Three measurements:

1. **QPs** (``benchmarks/bench_mpc.py``'s tick sequences, N_p = 20, n = 3, 400 ticks):
   the open-loop sequence and the closed loop whose state starts outside the band, both
   solvers on the same QP of every tick, the order alternating tick by tick; solve
   median / p99 (wall, and CPU as ``time.thread_time`` incl. the build), fallbacks,
   DAQP iterations, the largest plan difference. ``K`` repeats of each.
2. **Sessions**: :func:`~exocli.sim.session.quick_models` once, then ``R`` repetitions of
   closed-loop sessions (``run_session(..., mpc_solver=...)``, seed = repetition) on the
   ``damped-elbow`` and ``spasm`` profiles, the solver order alternating per repetition:
   MPC solve median / p99 from ``log.summary()["mpc"]`` (wall), the same from the thread's
   CPU time of each ``TrajectoryAdjuster.step`` call, fallbacks, RMSE (mean over joints,
   deg) and mean w.
3. **Determinism**: one seeded session per solver and profile run twice, each time in a
   separate process (``--child``; the models pickled by this process): every array of
   every ``log.repetitions[i]`` compared bit for bit, the timing fields
   (``mpc_time_us``, ``mpc_build_us``, ``timing``) aside.

Decision rule (issue #21, by which DAQP is the default): its session p99 within 1.2x of
the proxsuite path's on each profile (p99 of the pooled ticks of the R sessions), every
DAQP session's p99 below 1 ms, and DAQP deterministic (the proxsuite path's determinism is
reported, not required). The verdict is printed for the wall-time p99 (the rule as
written) and, for information, for the CPU-time p99 (on a loaded machine
a wall p99 above ~1 ms is usually a preemption, not the solver).
"""

from __future__ import annotations

import os
import pickle
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine  # noqa: E402

from exocli.mpc import MPCConfig, TrajectoryAdjuster  # noqa: E402

SOLVERS = ("proxsuite", "daqp")
BACKEND = {"proxsuite": "proxsuite", "daqp": "daqp"}
PROFILES = ("damped-elbow", "spasm")
N_TICKS = 400
N_J = 3
GOAL_US = 1000.0
RATIO = 1.2
TIMING_FIELDS = frozenset({"mpc_time_us", "mpc_build_us", "timing"})


# ---------------------------------------------------------------------- 1. QPs


def _qp_stats(res: list[tuple[Any, float]], skip: int = 1) -> dict[str, float]:
    """Median / p99 of the solve wall time and the step CPU time (us), fallbacks."""
    rs = [r for r, _ in res[skip:]]
    t = np.array([r.solve_time_us for r in rs])
    cpu = np.array([c for _, c in res[skip:]])
    it = np.array([r.iterations for r in rs])
    return {"med": float(np.median(t)), "p99": float(np.percentile(t, 99)),
            "cpu_med": float(np.median(cpu)), "cpu_p99": float(np.percentile(cpu, 99)),
            "it_med": float(np.median(it)), "it_max": float(it.max()),
            "fallbacks": float(sum(r.status != "solved" for r, _ in res))}


def bench_qps(repeat: int) -> dict[str, dict[str, list[dict[str, float]]]]:
    """Part 1: bench_mpc.py's open- and closed-loop tick sequences, both solvers."""
    from bench_mpc import run, ticks

    cfg = MPCConfig(v_max=3.0, a_max=10.0)
    data = list(ticks(cfg, N_TICKS))
    out: dict[str, dict[str, list[dict[str, float]]]] = {}
    for name, seq in (("open loop", data), ("closed loop, state outside the band", None)):
        out[name] = {s: [] for s in SOLVERS}
        for rep in range(repeat):
            names = SOLVERS if rep % 2 == 0 else SOLVERS[::-1]  # who leads the closed loop
            adjs = {s: TrajectoryAdjuster(cfg, N_J, solver=BACKEND[s]) for s in names}
            res = run(adjs, cfg, seq, N_TICKS)
            dx = max(float(np.max(np.abs(a.x_pred - b.x_pred)))
                     for (a, _), (b, _) in zip(res["proxsuite"], res["daqp"], strict=True)
                     if a.status == b.status == "solved")
            for s in SOLVERS:
                st = _qp_stats(res[s])
                st["dx"] = dx
                out[name][s].append(st)
            d = adjs["daqp"]
            print(f"[QPs, {name}, repeat {rep + 1}/{repeat}] DAQP hot {d.n_warm}, cold "
                  f"{d.n_cold}; max |x_pred(daqp) - x_pred(proxsuite)| {dx:.1e}")
            for s in SOLVERS:
                st = out[name][s][-1]
                print(f"  {s:9s}: solve median {st['med']:.0f} us, p99 {st['p99']:.0f} us; "
                      f"CPU median {st['cpu_med']:.0f}, p99 {st['cpu_p99']:.0f} us (incl. "
                      f"build); iterations median {st['it_med']:.0f}, max "
                      f"{st['it_max']:.0f}; fallbacks {st['fallbacks']:.0f}")
    return out


# ---------------------------------------------------------------------- 2. sessions


class _CPUClock:
    """Records the thread's CPU time of every ``TrajectoryAdjuster.step`` call (us)."""

    def __init__(self) -> None:
        self.us: list[float] = []
        self._orig = TrajectoryAdjuster.step

    def __enter__(self) -> _CPUClock:
        orig, us = self._orig, self.us

        def step(adj: TrajectoryAdjuster, *a: Any, **k: Any) -> Any:
            c0 = time.thread_time()
            r = orig(adj, *a, **k)
            us.append((time.thread_time() - c0) * 1e6)
            return r

        TrajectoryAdjuster.step = step  # type: ignore[method-assign]
        return self

    def __exit__(self, *exc: object) -> None:
        TrajectoryAdjuster.step = self._orig  # type: ignore[method-assign]


def _session(params: Any, promp: Any, grader: Any, profile: str, solver: str,
             seed: int) -> Any:
    """One closed-loop session of ``profile`` (one repetition, seed ``seed``)."""
    from exocli.sim.patients import Patient, load_profile
    from exocli.sim.session import run_session

    names = params.active_names
    pat = Patient(0, "drink", seed=seed, repetition=seed, joint_names=names,
                  profile=load_profile(profile, names))
    return run_session(params, promp, grader, None, pat, seed=seed,
                       mpc_solver=BACKEND[solver])


def bench_sessions(params: Any, promp: Any, grader: Any, reps: int
                   ) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """Part 2: R sessions per profile and solver, the order alternating per repetition."""
    out: dict[str, dict[str, list[dict[str, Any]]]] = {p: {s: [] for s in SOLVERS}
                                                        for p in PROFILES}
    for profile in PROFILES:
        for rep in range(reps):
            for solver in (SOLVERS if rep % 2 == 0 else SOLVERS[::-1]):
                with _CPUClock() as clock:
                    log = _session(params, promp, grader, profile, solver, seed=rep)
                sm = log.summary()
                mt = np.concatenate([r.mpc_time_us for r in log.repetitions])
                status = [s for r in log.repetitions for s in r.mpc_status]
                row = {"p99": sm["mpc"]["p99_us"], "med": sm["mpc"]["median_us"],
                       "cpu_p99": float(np.percentile(clock.us, 99)),
                       "cpu_med": float(np.median(clock.us)), "times": mt,
                       "cpu": np.array(clock.us),
                       "fallbacks": sum(s != "solved" for s in status),
                       "ticks": len(status),
                       "rmse": float(np.mean(list(sm["rmse_deg"].values()))),
                       "mean_w": sm["mean_w"]}
                out[profile][solver].append(row)
                print(f"[session {profile}, seed {rep}, {solver:9s}] MPC median "
                      f"{row['med']:.0f} us, p99 {row['p99']:.0f} us (CPU median "
                      f"{row['cpu_med']:.0f}, p99 {row['cpu_p99']:.0f} us per step); "
                      f"fallbacks {row['fallbacks']}/{row['ticks']}; RMSE "
                      f"{row['rmse']:.3f} deg; mean w {row['mean_w']:.4f}", flush=True)
    return out


# ---------------------------------------------------------------------- 3. determinism


def _arrays(log: Any) -> list[dict[str, np.ndarray]]:
    """Every array field of every repetition (timing fields aside)."""
    out = []
    for r in log.repetitions:
        d = {}
        for k, v in vars(r).items():
            if k in TIMING_FIELDS:
                continue
            if isinstance(v, np.ndarray):
                d[k] = v
            elif isinstance(v, list) and v and isinstance(v[0], str):
                d[k] = np.array(v)
        out.append(d)
    return out


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit-identical arrays (NaNs in the same places count as equal)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype.kind in "fc":
        return bool(np.array_equal(a, b, equal_nan=True))
    return bool(np.array_equal(a, b))


def _child(models: str, profile: str, solver: str, seed: int, dest: str) -> None:
    """``--child``: run one session in this (fresh) process and save its arrays."""
    from exocli.sim.params import load_plant

    with open(models, "rb") as f:
        promp, grader = pickle.load(f)
    log = _session(load_plant(), promp, grader, profile, solver, seed)
    reps = _arrays(log)
    np.savez(dest, **{f"{i}:{k}": v for i, d in enumerate(reps) for k, v in d.items()})


def bench_determinism(promp: Any, grader: Any, seed: int = 3) -> dict[tuple[str, str], bool]:
    """Part 3: the same seeded session twice, each in its own process, compared."""
    out: dict[tuple[str, str], bool] = {}
    with tempfile.TemporaryDirectory() as tmp:
        models = os.path.join(tmp, "models.pkl")
        with open(models, "wb") as f:
            pickle.dump((promp, grader), f)
        for profile in PROFILES:
            for solver in SOLVERS:
                files = []
                for run in range(2):
                    dest = os.path.join(tmp, f"{profile}-{solver}-{run}.npz")
                    subprocess.run([sys.executable, __file__, "--child", models, profile,
                                    solver, str(seed), dest], check=True)
                    files.append(dest)
                a, b = (np.load(p) for p in files)
                diff = [k for k in a.files if k not in b.files or not _same(a[k], b[k])]
                diff += [k for k in b.files if k not in a.files]
                same = not diff and bool(a.files)
                out[(profile, solver)] = same
                gap = ""
                if "0:q" in diff and a["0:q"].shape == b["0:q"].shape:
                    gap = (f" (max |q(run 1) - q(run 2)| "
                           f"{np.nanmax(np.abs(a['0:q'] - b['0:q'])):.1e} rad)")
                print(f"[determinism {profile}, {solver:9s}, seed {seed}] two processes: "
                      f"{len(a.files)} arrays, "
                      + ("identical" if same else f"DIFFERENT: {', '.join(diff[:6])}{gap}"),
                      flush=True)
    return out


# ---------------------------------------------------------------------- decision


def decide(sessions: dict[str, dict[str, list[dict[str, Any]]]],
           determinism: dict[tuple[str, str], bool], key: str) -> tuple[bool, list[str]]:
    """The decision rule on ``key`` (``"times"``: wall, ``"cpu"``: CPU time)."""
    lines, ok = [], bool(sessions)
    for profile, by in sessions.items():
        p = {s: float(np.percentile(np.concatenate([r[key] for r in by[s]]), 99))
             for s in SOLVERS}
        ratio = p["daqp"] / p["proxsuite"]
        worst = max(float(np.percentile(r[key], 99)) for r in by["daqp"])
        good = ratio <= RATIO and worst < GOAL_US
        ok &= good
        lines.append(f"{profile}: pooled p99 daqp {p['daqp']:.0f} us / "
                     f"proxsuite {p['proxsuite']:.0f} us = {ratio:.2f} (<= {RATIO}: "
                     f"{'yes' if ratio <= RATIO else 'no'}); worst DAQP session p99 "
                     f"{worst:.0f} us (< {GOAL_US:.0f}: {'yes' if worst < GOAL_US else 'no'})")
    det = bool(determinism) and all(v for (_, s), v in determinism.items() if s == "daqp")
    lines.append(f"DAQP deterministic across processes: {'yes' if det else 'no'}")
    return ok and det, lines


def main() -> None:
    if "--child" in sys.argv:
        i = sys.argv.index("--child")
        models, profile, solver, seed, dest = sys.argv[i + 1:i + 6]
        _child(models, profile, solver, int(seed), dest)
        return
    import daqp  # noqa: F401  (fails early when the backend is not installed)
    import proxsuite
    import qpsolvers

    from exocli.sim.params import load_plant
    from exocli.sim.session import quick_models

    reps = int(sys.argv[sys.argv.index("--reps") + 1]) if "--reps" in sys.argv else 3
    repeat = (int(sys.argv[sys.argv.index("--qp-repeat") + 1])
              if "--qp-repeat" in sys.argv else 2)
    from importlib.metadata import version
    print(machine())
    print(f"platform {platform.platform()}; load average {os.getloadavg()[0]:.1f}; "
          f"proxsuite {proxsuite.__version__}; qpsolvers {qpsolvers.__version__}; daqp "
          f"{version('daqp')}")
    parts = (sys.argv[sys.argv.index("--parts") + 1].split(",") if "--parts" in sys.argv
             else ["qps", "sessions", "determinism"])
    t0 = time.perf_counter()
    qps = bench_qps(repeat) if "qps" in parts else {}
    sessions: dict[str, dict[str, list[dict[str, Any]]]] = {}
    determinism: dict[tuple[str, str], bool] = {}
    if "sessions" in parts or "determinism" in parts:
        params = load_plant()
        promp, grader = quick_models(params)
        print(f"quick_models: {time.perf_counter() - t0:.0f} s since start", flush=True)
        if "sessions" in parts:
            sessions = bench_sessions(params, promp, grader, reps)
        if "determinism" in parts:
            determinism = bench_determinism(promp, grader)

    print("\n=== summary (ratios inside this run) ===")
    for name, by in qps.items():
        med = {s: float(np.median([r["med"] for r in by[s]])) for s in SOLVERS}
        p99 = {s: float(np.median([r["p99"] for r in by[s]])) for s in SOLVERS}
        cpu = {s: float(np.median([r["cpu_p99"] for r in by[s]])) for s in SOLVERS}
        fb = {s: int(sum(r["fallbacks"] for r in by[s])) for s in SOLVERS}
        px = "proxsuite"
        print(f"QPs {name}: solve median proxsuite {med[px]:.0f} / daqp {med['daqp']:.0f} "
              f"us, p99 proxsuite {p99[px]:.0f} / daqp {p99['daqp']:.0f} us (ratio "
              f"{p99['daqp'] / p99[px]:.2f}), CPU p99 proxsuite {cpu[px]:.0f} / daqp "
              f"{cpu['daqp']:.0f} us (ratio {cpu['daqp'] / cpu[px]:.2f}); fallbacks "
              f"{fb[px]} / {fb['daqp']}; max plan difference "
              f"{max(r['dx'] for r in by['daqp']):.1e}")
    for profile, by in sessions.items():
        for s in SOLVERS:
            rs = by[s]
            print(f"sessions {profile} {s:9s} ({len(rs)}): MPC median "
                  f"{np.median([r['med'] for r in rs]):.0f} us, p99 per session "
                  + ", ".join(f"{r['p99']:.0f}" for r in rs) + " us (CPU p99 "
                  + ", ".join(f"{r['cpu_p99']:.0f}" for r in rs) + " us); fallbacks "
                  f"{sum(r['fallbacks'] for r in rs)}; RMSE "
                  + ", ".join(f"{r['rmse']:.3f}" for r in rs) + " deg; mean w "
                  + ", ".join(f"{r['mean_w']:.4f}" for r in rs))
    for (profile, s), same in determinism.items():
        print(f"determinism {profile} {s}: {'identical' if same else 'DIFFERENT'}")
    verdict, lines = decide(sessions, determinism, "times")
    print("decision rule on the wall-time p99 (log.summary()['mpc']):")
    for line in lines:
        print("  " + line)
    cpu_verdict, cpu_lines = decide(sessions, determinism, "cpu")
    print("for information, the same rule on the CPU-time p99 of the steps:")
    for line in cpu_lines:
        print("  " + line)
    if not (sessions and determinism):
        print("VERDICT: none (the rule needs the sessions and determinism parts)")
        return
    print("VERDICT: " + ("DAQP, the default, still meets the rule" if verdict
                         else "DAQP, the default, misses the rule in this run")
          + f"; on CPU time: {'meets it' if cpu_verdict else 'misses it'}")


if __name__ == "__main__":
    main()
