"""Safety grader on people it has never seen: exceedance per new subject and ROC AUC.

A patient is by definition someone the grader was not trained or calibrated on. This
benchmark trains both graders of the README the way ``make reproduce`` does, with
``train-grader``'s ``--split`` (default here ``subjects``: leave-subjects-out), on
``--subjects`` simulated healthy people of seed 0, then meets ``--new-subjects`` people
of a seed never used (``--new-seed``):

* closed loop (``--state-weight 0 --torque-weight 1``, the default): trained on healthy
  robot-guided sessions (along the ProMP mean and along each one's own plan, ``--reps``
  trials each); the new people run ``exo run-session`` *with* the grader and the MPC
  (healthy, damped-elbow, weak-shoulder, 3 trials each); the session's ``/grader/score``
  is scored;
* transparent mode (``--state-weight 1 --torque-weight 0.25``): trained on ``exo record``
  recordings (7 trials per person); the new people's recordings are scored offline.

Printed per grader: the calibration split, the fraction of each new healthy person's
samples above the threshold, pooled, and the per-sample ROC AUC of healthy against
damped-elbow and weak-shoulder on the same new people. Goals (issue #24): at most 3 %
above the threshold, AUC >= 0.95. ``--baseline DIR`` also scores the graders of an
earlier ``make reproduce`` output (``DIR/grader.mcap``; the transparent one trained
as before: 3 subjects, a quarter of the demonstrations held out) for a before/after.

Usage::

    python benchmarks/bench_grader_generalisation.py [--models out] [--work DIR]
        [--subjects 8] [--reps 4] [--new-seed 1000] [--new-subjects 4] [--baseline DIR]
        [--split subjects|demonstrations]

``--models`` holds ``promp.mcap`` and ``friction.mcap`` (``make reproduce``'s ``out``;
without it they are made as ``make reproduce`` makes them). Files are made in ``--work``
(default a temporary folder) and reused when present.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _machine import machine  # noqa: E402

from exocli import pipeline  # noqa: E402
from exocli.demos import load_demonstrations  # noqa: E402
from exocli.grader import make_features  # noqa: E402
from exocli.mcapio import read_mcap  # noqa: E402

IMPAIRED = ("damped-elbow", "weak-shoulder")


def auc(neg: np.ndarray, pos: np.ndarray) -> float:
    """P(random positive scores above random negative), ties count 1/2."""
    from scipy.stats import rankdata

    r = rankdata(np.concatenate([neg, pos]))
    n0, n1 = len(neg), len(pos)
    return float((r[n0:].sum() - n1 * (n1 + 1) / 2) / (n0 * n1))


def once(path: Path, make) -> Path:  # noqa: ANN001 - a callable writing path
    if not path.exists():
        make(path)
    return path


def default_models(w: Path) -> Path:
    """make reproduce's ProMP and friction model (seed 0), made in ``w`` once; returns ``w``."""
    demos = once(w / "demos.mcap", lambda p: pipeline.record_demonstrations(
        p, seed=0, progress=False))
    once(w / "promp.mcap", lambda p: pipeline.fit_promp_stage(demos, p))
    once(w / "friction.mcap", lambda p: pipeline.identify_friction_stage(
        w / "promp.mcap", p, seed=0, progress=False))
    return w


def session_scores(path: Path) -> np.ndarray:
    f = read_mcap(path, topics=("/grader/score",))
    return np.array([m["s"] for _, m in f.messages["/grader/score"]])


def recording_scores(path: Path, grader) -> list[np.ndarray]:  # noqa: ANN001
    return [grader.score_features(make_features(d.q, d.qd, d.tau_e))
            for d in load_demonstrations(path)]


def closed_loop_data(w: Path, promp: Path, friction: Path, n: int, reps: int) -> list[Path]:
    demos = once(w / "grader_demos.mcap", lambda p: pipeline.record_demonstrations(
        p, subjects=n, seed=0, progress=False))
    files = []
    for s in range(n):
        files.append(once(w / f"healthy_session_{s}.mcap", lambda p, s=s: (
            pipeline.run_session_stage(promp, None, friction, "healthy", p, repetitions=reps,
                                       seed=0, subject=s, adjust=False, progress=False))))
        own = once(w / f"promp_own_{s}.mcap", lambda p, s=s: pipeline.fit_promp_stage(
            demos, p, subject=f"S{s + 1}"))
        files.append(once(w / f"healthy_own_{s}.mcap", lambda p, own=own, s=s: (
            pipeline.run_session_stage(own, None, friction, "healthy", p, repetitions=reps,
                                       seed=0, subject=s, adjust=False, progress=False))))
    return files


def report(name: str, grader_path: Path, healthy: dict[str, np.ndarray],
           impaired: dict[str, np.ndarray]) -> None:
    g = pipeline.load_grader(grader_path)
    sp = g.split or {}
    print(f"\n{name}: {grader_path}")
    print(f"  split: {sp.get('by', 'not recorded')}; training subjects "
          f"{sp.get('train_subjects', '?')}; calibration subjects "
          f"{sp.get('calibration_subjects', '?')}")
    h = np.concatenate(list(healthy.values()))
    for who, s in healthy.items():
        print(f"  new healthy {who}: {100 * np.mean(s > g.threshold):6.2f} % of {len(s)} "
              f"samples above the threshold {g.threshold:g} (median s {np.median(s):.2f})")
    frac = float(np.mean(h > g.threshold))
    print(f"  pooled: {100 * frac:.2f} % (goal <= 3 %) {'PASS' if frac <= 0.03 else 'MISS'}")
    for prof, p in impaired.items():
        a = auc(h, p)
        print(f"  AUC healthy vs {prof}: {a:.3f} (goal >= 0.95) {'PASS' if a >= 0.95 else 'MISS'}"
              f"; {100 * np.mean(p > g.threshold):.1f} % of its samples above the threshold")


def closed_loop(w: Path, tag: str, grader: Path, promp: Path, friction: Path, seed: int,
                n_new: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    healthy, impaired = {}, {}
    for prof in ("healthy", *IMPAIRED):
        for s in range(n_new):
            out = once(w / f"new_{tag}_{prof}_{s}.mcap", lambda p, prof=prof, s=s: (
                pipeline.run_session_stage(promp, grader, friction, prof, p, repetitions=3,
                                           seed=seed, subject=s, progress=False)))
            sc = session_scores(out)
            if prof == "healthy":
                healthy[f"S{s + 1}@{seed}"] = sc
            else:
                impaired[prof] = np.concatenate([impaired.get(prof, np.empty(0)), sc])
    return healthy, impaired


def transparent(w: Path, grader: Path, seed: int, n_new: int
                ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    g = pipeline.load_grader(grader)
    healthy, impaired = {}, {}
    for prof in ("healthy", *IMPAIRED):
        rec = once(w / f"new_rec_{prof}.mcap", lambda p, prof=prof: (
            pipeline.record_demonstrations(p, subjects=n_new, repetitions=3, seed=seed,
                                           wearer=prof, progress=False)))
        demos = load_demonstrations(rec)
        scores = recording_scores(rec, g)
        if prof == "healthy":
            for d, s in zip(demos, scores, strict=True):
                key = f"{d.subject}@{seed}"
                healthy[key] = np.concatenate([healthy.get(key, np.empty(0)), s])
        else:
            impaired[prof] = np.concatenate(scores)
    return healthy, impaired


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path)
    ap.add_argument("--work", type=Path)
    ap.add_argument("--subjects", type=int, default=8)
    ap.add_argument("--reps", type=int, default=4)
    ap.add_argument("--new-seed", type=int, default=1000)
    ap.add_argument("--new-subjects", type=int, default=4)
    ap.add_argument("--baseline", type=Path)
    ap.add_argument("--split", choices=pipeline.GRADER_SPLITS, default="subjects")
    a = ap.parse_args(argv)
    tmp = None
    if a.work is None:
        tmp = tempfile.TemporaryDirectory()
        a.work = Path(tmp.name)
    w = a.work
    w.mkdir(parents=True, exist_ok=True)
    print(machine())
    t0 = time.perf_counter()
    if a.models is None:
        a.models = default_models(w)
    promp, friction = a.models / "promp.mcap", a.models / "friction.mcap"
    files = closed_loop_data(w, promp, friction, a.subjects, a.reps)
    cl = once(w / f"grader_{a.split}.mcap", lambda p: pipeline.train_grader_stage(
        files, p, seed=0, split=a.split, progress=False))
    tm = once(w / f"grader_transparent_{a.split}.mcap", lambda p: pipeline.train_grader_stage(
        w / "grader_demos.mcap", p, seed=0, state_weight=1.0, torque_weight=0.25,
        split=a.split, progress=False))
    graders = [("closed loop, default weights (0, 1)", cl, "closed"),
               ("transparent mode, weights (1, 0.25)", tm, "transparent")]
    tags = [f"cl_{a.split}", f"tm_{a.split}"]
    if a.baseline is not None:
        base_tm = once(w / "grader_transparent_base.mcap", lambda p: (
            pipeline.train_grader_stage(a.baseline / "demos.mcap", p, seed=0,
                                        state_weight=1.0, torque_weight=0.25,
                                        split="demonstrations", progress=False)))
        graders += [("baseline closed loop", a.baseline / "grader.mcap", "closed"),
                    ("baseline transparent mode", base_tm, "transparent")]
        tags += ["cl_base", "tm_base"]
    print(f"training data and graders ready in {time.perf_counter() - t0:.0f} s; "
          f"{a.subjects} subjects of seed 0, new people: {a.new_subjects} of seed "
          f"{a.new_seed}")
    for (name, g, mode), tag in zip(graders, tags, strict=True):
        if mode == "closed":
            healthy, impaired = closed_loop(w, tag, g, promp, friction, a.new_seed, a.new_subjects)
        else:
            healthy, impaired = transparent(w, g, a.new_seed, a.new_subjects)
        report(name, g, healthy, impaired)


if __name__ == "__main__":
    main(sys.argv[1:])
