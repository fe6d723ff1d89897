"""Why the closed-loop grader does not separate new healthy people from patients.

Measures, on people of a seed never used in training (``--new-seed``), the closed-loop
grader (``train-grader``'s defaults: score weights (0, 1), a quarter of the
demonstrations held out for calibration) trained on ``--train-subjects`` healthy people
of seed 0 (each guided ``--reps`` times along the ProMP mean and ``--reps`` times along
his own plan, as ``make reproduce`` makes them):

* per new healthy person: the share of his samples above the threshold, his median and
  interquartile score and his mean interaction torque per joint (Nm);
* the share of the pooled new-healthy score variance that lies *between* people (the
  variance of the per-person means over the total variance);
* the simulated trait behind it: the Spearman correlation of a person's median score
  with his largest constant pull ``max_j |offset_j| K_h,j`` (Nm; intended-posture offset
  times human stiffness, :class:`exocli.sim.wearers.HealthySubject`) and with his tempo;
* per-sample ROC AUC of new healthy against ``damped-elbow`` and ``weak-shoulder`` (the
  same new people), for the score as it is, for a person-relative score (each person's
  own median subtracted, patients included) and for the other score weights (1, 1) (the
  paper's state-and-torque input) and (1, 0.25), recalibrated on the training people;
* the same AUC for two fixed statistics of ``tau_e`` alone: its Mahalanobis distance
  under the training people's covariance, and its norm.

``--transparent N ...`` also trains the transparent-mode grader (weights (1, 0.25)) on
the recordings (``exo record``, 7 trials per person) of N people of seed 0, calibrated on
a quarter of the *people* held out (:func:`exocli.grader.subject_split`), and scores
recordings of the new people (3 trials each): the same per-person and AUC lines.

All sessions run without a grader and without the MPC (``exo run-session --no-mpc``), so
the score does not feed back into the motion: this isolates what the score sees from
what the closed loop does with it (``bench_grader_generalisation.py`` runs the closed
loop). Training uses every ``--subsample``-th sample (100 Hz sessions; neighbouring
samples are nearly equal) for ``--epochs`` epochs, so that more people cost no more
optimiser steps.

Usage::

    python benchmarks/bench_grader_people.py [--models out] [--work DIR]
        [--train-subjects 3 8] [--reps 4] [--new-seed 1000] [--new-subjects 8]
        [--subsample 2] [--epochs 75]

``--models`` holds ``promp.mcap`` and ``friction.mcap`` (``make reproduce``'s ``out``;
without it they are made as ``make reproduce`` makes them).
Files are made in ``--work`` (default a temporary folder) and reused when present; the
training sessions have the names ``bench_grader_generalisation.py`` uses, so both can
share one ``--work``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _machine import machine  # noqa: E402
from bench_grader_generalisation import IMPAIRED, auc, default_models, once  # noqa: E402
from scipy.stats import spearmanr  # noqa: E402

from exocli import pipeline  # noqa: E402
from exocli.demos import load_demonstrations  # noqa: E402
from exocli.grader import (  # noqa: E402
    GraderConfig,
    make_features,
    subject_split,
    train_grader,
)
from exocli.sim.wearers import HealthySubject  # noqa: E402

JOINTS = ("J1", "J2", "J4")


def features(path: Path) -> list[np.ndarray]:
    """Grader features ``[q, qd, tau_e]`` (T, 9) of every repetition of a session file."""
    return [make_features(d.q, d.qd, d.tau_e) for d in load_demonstrations(path)]


def training_people(w: Path, promp: Path, friction: Path, n: int, reps: int
                    ) -> dict[int, list[np.ndarray]]:
    """Healthy people 0..n-1 of seed 0, guided along the mean and along their own plan."""
    demos = once(w / "grader_demos.mcap", lambda p: pipeline.record_demonstrations(
        p, subjects=n, seed=0, progress=False))
    out = {}
    for s in range(n):
        mean = once(w / f"healthy_session_{s}.mcap", lambda p, s=s: pipeline.run_session_stage(
            promp, None, friction, "healthy", p, repetitions=reps, seed=0, subject=s,
            adjust=False, progress=False))
        own = once(w / f"promp_own_{s}.mcap", lambda p, s=s: pipeline.fit_promp_stage(
            demos, p, subject=f"S{s + 1}"))
        guided = once(w / f"healthy_own_{s}.mcap", lambda p, own=own, s=s: (
            pipeline.run_session_stage(own, None, friction, "healthy", p, repetitions=reps,
                                       seed=0, subject=s, adjust=False, progress=False)))
        out[s] = features(mean) + features(guided)
    return out


def new_people(w: Path, promp: Path, friction: Path, seed: int, n: int
               ) -> dict[str, dict[int, list[np.ndarray]]]:
    """Per profile (healthy and IMPAIRED), per new person: guided along the mean, no MPC."""
    out: dict[str, dict[int, list[np.ndarray]]] = {}
    for prof in ("healthy", *IMPAIRED):
        out[prof] = {}
        for s in range(n):
            f = once(w / f"new_nompc_{prof}_{s}.mcap", lambda p, prof=prof, s=s: (
                pipeline.run_session_stage(promp, None, friction, prof, p, repetitions=3,
                                           seed=seed, subject=s, adjust=False,
                                           progress=False)))
            out[prof][s] = features(f)
    return out


def scores(model, people: dict[int, list[np.ndarray]]) -> dict[int, np.ndarray]:  # noqa: ANN001
    return {s: np.concatenate([model.score_features(x) for x in v]) for s, v in people.items()}


def between_share(per: dict[int, np.ndarray]) -> float:
    """Variance of the per-person means (sample-weighted) over the pooled variance."""
    allv = np.concatenate(list(per.values()))
    mu = np.array([v.mean() for v in per.values()])
    n = np.array([len(v) for v in per.values()])
    return float(np.average((mu - allv.mean()) ** 2, weights=n) / allv.var())


def separation(model, new: dict[str, dict[int, list[np.ndarray]]]) -> str:  # noqa: ANN001
    h = scores(model, new["healthy"])
    hh = np.concatenate(list(h.values()))
    rel_h = np.concatenate([v - np.median(v) for v in h.values()])
    parts = [f"{100 * np.mean(hh > model.threshold):.1f} % above"]
    for prof in IMPAIRED:
        p = scores(model, new[prof])
        pp = np.concatenate(list(p.values()))
        rel_p = np.concatenate([v - np.median(v) for v in p.values()])
        parts.append(f"AUC {prof} {auc(hh, pp):.3f} (person-relative {auc(rel_h, rel_p):.3f}, "
                     f"{100 * np.mean(pp > model.threshold):.1f} % above)")
    return "; ".join(parts)


def transparent(w: Path, n_people: list[int], seed: int, n_new: int, subsample: int,
                epochs: int) -> None:
    """Transparent-mode grader on recordings of more people, calibrated on held-out people."""
    demos = once(w / "grader_demos.mcap", lambda p: pipeline.record_demonstrations(
        p, subjects=max(n_people), seed=0, progress=False))
    rec = load_demonstrations(demos)
    new: dict[str, dict[int, list[np.ndarray]]] = {}
    for prof in ("healthy", *IMPAIRED):
        f = once(w / f"new_rec_{prof}_{n_new}.mcap", lambda p, prof=prof: (
            pipeline.record_demonstrations(p, subjects=n_new, repetitions=3, seed=seed,
                                           wearer=prof, progress=False)))
        new[prof] = {}
        for d in load_demonstrations(f):
            k = int(d.subject[1:]) - 1
            new[prof].setdefault(k, []).append(make_features(d.q, d.qd, d.tau_e))
    for n in n_people:
        people = [f"S{k + 1}" for k in range(n)]
        train_p, cal_p = subject_split(people, GraderConfig().held_out_fraction, 0)
        feats = {p: [make_features(d.q, d.qd, d.tau_e) for d in rec if d.subject == p]
                 for p in people}
        cfg = GraderConfig(epochs=epochs, seed=0, state_weight=1.0, torque_weight=0.25)
        t1 = time.perf_counter()
        model = train_grader([x[::subsample] for p in train_p for x in feats[p]], JOINTS, cfg,
                             held_out=[x for p in cal_p for x in feats[p]])
        print(f"\ntransparent mode, {n} people of seed 0 ({len(train_p)} train, calibrated on "
              f"{', '.join(cal_p)}), trained in {time.perf_counter() - t1:.0f} s")
        for s, v in scores(model, new["healthy"]).items():
            print(f"  new healthy S{s + 1}: {100 * np.mean(v > model.threshold):5.1f} % above, "
                  f"median {np.median(v):6.2f}")
        print(f"  weights (1, 0.25): {separation(model, new)}")


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path)
    ap.add_argument("--work", type=Path)
    ap.add_argument("--train-subjects", type=int, nargs="*", default=[3, 8])
    ap.add_argument("--reps", type=int, default=4)
    ap.add_argument("--new-seed", type=int, default=1000)
    ap.add_argument("--new-subjects", type=int, default=8)
    ap.add_argument("--subsample", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=75)
    ap.add_argument("--transparent", type=int, nargs="*", default=[])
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
    if a.transparent:
        transparent(w, a.transparent, a.new_seed, a.new_subjects, a.subsample, a.epochs)
    if not a.train_subjects:
        return
    train = training_people(w, promp, friction, max(a.train_subjects), a.reps)
    new = new_people(w, promp, friction, a.new_seed, a.new_subjects)
    print(f"sessions ready in {time.perf_counter() - t0:.0f} s; new people: "
          f"{a.new_subjects} of seed {a.new_seed}, guided along the mean, no grader, no MPC")
    # the best a fixed per-sample torque statistic does: Mahalanobis distance of tau_e
    # under the training people's covariance, and the norm of tau_e
    xt = np.concatenate([x for v in train.values() for x in v])[:, 6:]
    ci = np.linalg.inv(np.cov(xt.T))

    def maha(people: dict[int, list[np.ndarray]]) -> np.ndarray:
        r = np.concatenate([x for v in people.values() for x in v])[:, 6:] - xt.mean(axis=0)
        return np.einsum("ij,jk,ik->i", r, ci, r)

    for prof in IMPAIRED:
        norm_h, norm_p = (np.linalg.norm(np.concatenate(
            [x for v in new[k].values() for x in v])[:, 6:], axis=1) for k in ("healthy", prof))
        print(f"  tau_e statistics, healthy vs {prof}: AUC of the Mahalanobis distance "
              f"({max(a.train_subjects)} training people's covariance) "
              f"{auc(maha(new['healthy']), maha(new[prof])):.3f}, of |tau_e| "
              f"{auc(norm_h, norm_p):.3f}")
    traits = {s: HealthySubject(s, seed=a.new_seed) for s in range(a.new_subjects)}
    pull = {s: float(np.max(np.abs(t.offset) * t.K_h)) for s, t in traits.items()}
    for n in a.train_subjects:
        cfg = GraderConfig(epochs=a.epochs, seed=0, state_weight=0.0, torque_weight=1.0)
        t1 = time.perf_counter()
        model = train_grader([x[::a.subsample] for s in range(n) for x in train[s]], JOINTS,
                             cfg)
        print(f"\n{n} training people (seed 0), trained in {time.perf_counter() - t1:.0f} s; "
              f"default weights (0, 1), calibrated on a quarter of their demonstrations")
        h = scores(model, new["healthy"])
        for s, v in h.items():
            tau = np.concatenate(new["healthy"][s])[:, 6:].mean(axis=0)
            q1, q2, q3 = np.quantile(v, [0.25, 0.5, 0.75])
            print(f"  new healthy S{s + 1}: {100 * np.mean(v > model.threshold):5.1f} % above, "
                  f"median {q2:6.2f} (IQR {q1:.2f} .. {q3:.2f}); mean tau_e "
                  f"{np.array2string(tau, precision=2)} Nm; max |offset| K_h {pull[s]:.1f} Nm, "
                  f"duration {traits[s].duration:.2f} s")
        for prof in IMPAIRED:
            p = np.concatenate(list(scores(model, new[prof]).values()))
            tau = np.concatenate([x for v in new[prof].values() for x in v])[:, 6:].mean(axis=0)
            print(f"  {prof}: median {np.median(p):.2f}; mean tau_e "
                  f"{np.array2string(tau, precision=2)} Nm")
        med = [float(np.median(h[s])) for s in h]
        print(f"  between-person share of the healthy score variance: {between_share(h):.2f}; "
              f"Spearman(median, max |offset| K_h) {spearmanr(med, list(pull.values()))[0]:.2f}, "
              f"(median, duration) "
              f"{spearmanr(med, [traits[s].duration for s in h])[0]:.2f}")
        print(f"  weights (0, 1): {separation(model, new)}")
        cal = [x for s in range(n) for x in train[s]]
        for sw, tw in ((1.0, 1.0), (1.0, 0.25)):
            other = replace(model, config=replace(model.config, state_weight=sw,
                                                  torque_weight=tw)).recalibrate(cal)
            print(f"  weights ({sw:g}, {tw:g}), recalibrated on the training people: "
                  f"{separation(other, new)}")


if __name__ == "__main__":
    main(sys.argv[1:])
