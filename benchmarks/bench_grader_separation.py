"""Safety grader: separation of impaired from healthy wearers on simulated recordings.

Trains the grader with the *default* config on the healthy training recording, then
scores new healthy trials and the impaired profiles and prints, per profile, the ROC AUC
(healthy new trials = negatives, impaired = positives) of the per-sample score and of
the per-100 ms-window mean score (10 samples at 100 Hz, windows do not cross
demonstrations), the fraction of the new healthy samples above the threshold, the
training time and the machine. Goals (issue "Safety grader"): AUC >= 0.95 for
``damped-elbow`` and ``weak-shoulder`` (per sample or per window); 0.5-2 % of new healthy
samples above the threshold; training <= 60 s.

Usage::

    python benchmarks/bench_grader_separation.py [TRAIN.mcap] [r_<profile>.mcap ...]

Without arguments the recordings are made first, in a temporary folder, with ``exo
record``'s defaults (seed 0): ``train.mcap`` = 3 subjects x 7 trials; ``r_<profile>.mcap``
= the same subjects, trials 7-9, for healthy, damped-elbow, weak-shoulder, spastic-elbow and
spasm. The file ``r_healthy.mcap`` is the healthy reference, the profile name is the part
after ``r_``.
"""

from __future__ import annotations

import glob
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _machine import machine  # noqa: E402

from exocli.demos import load_demonstrations  # noqa: E402
from exocli.grader import GraderConfig, make_features, train_grader  # noqa: E402

WINDOW = 10  # samples = 100 ms at 100 Hz


def auc(neg: np.ndarray, pos: np.ndarray) -> float:
    """P(random positive scores above random negative), ties count 1/2."""
    from scipy.stats import rankdata

    r = rankdata(np.concatenate([neg, pos]))
    n0, n1 = len(neg), len(pos)
    return float((r[n0:].sum() - n1 * (n1 + 1) / 2) / (n0 * n1))


def window_means(scores: list[np.ndarray], k: int = WINDOW) -> np.ndarray:
    return np.concatenate([s[: len(s) // k * k].reshape(-1, k).mean(axis=1) for s in scores])


def load(path: str) -> tuple[list[np.ndarray], tuple[str, ...]]:
    demos = load_demonstrations(path)
    return [make_features(d.q, d.qd, d.tau_e) for d in demos], tuple(demos[0].joint_names)


def main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    tmp = None
    if argv:
        train_path, rec = argv[0], argv[1:] or sorted(glob.glob(str(Path(argv[0]).parent
                                                                   / "r_*.mcap")))
    else:
        import tempfile

        from exocli.pipeline import record_demonstrations

        tmp = tempfile.TemporaryDirectory()
        d = Path(tmp.name)
        t0 = time.perf_counter()
        train_path = str(d / "train.mcap")
        record_demonstrations(train_path, progress=False)
        rec = []
        for prof in ("healthy", "damped-elbow", "weak-shoulder", "spastic-elbow", "spasm"):
            rec.append(str(d / f"r_{prof}.mcap"))
            record_demonstrations(rec[-1], repetitions=3, first_repetition=7, wearer=prof,
                                  progress=False)
        print(f"recorded the data in {time.perf_counter() - t0:.1f} s")
    profiles = {Path(p).stem.removeprefix("r_"): p for p in rec}
    if "healthy" not in profiles:
        raise SystemExit("need an r_healthy.mcap recording (the healthy reference)")
    print(machine())
    print(f"torch {torch.__version__} (threads {torch.get_num_threads()})")
    feats, joints = load(train_path)
    cfg = GraderConfig()
    t0 = time.perf_counter()
    model = train_grader(feats, joints, cfg)
    t_train = time.perf_counter() - t0
    print(f"\ntraining: {train_path}, {len(feats)} demos, {sum(len(f) for f in feats)} samples, "
          f"joints {list(joints)}")
    print(f"  config {cfg.to_dict()}")
    print(f"  time {t_train:.1f} s (goal <= 60 s) {'PASS' if t_train <= 60 else 'MISS'}; "
          f"best epoch {model.best_epoch}/{len(model.train_curve)}; held-out "
          f"{model.n_held_out_samples} samples, {100 * model.held_out_exceed_fraction:.2f} % "
          "over threshold")
    hf, _ = load(profiles["healthy"])
    hs = [model.score_features(x) for x in hf]
    h = np.concatenate(hs)
    frac = float(np.mean(h > model.threshold))
    print(f"\nhealthy new trials ({profiles['healthy']}): {len(hf)} demos, {len(h)} samples, "
          f"{100 * frac:.2f} % above threshold {model.threshold} (goal 0.5-2 %) "
          f"{'PASS' if 0.005 <= frac <= 0.02 else 'MISS'}; median score {np.median(h):.2f}")
    print(f"\n  {'profile':16s} {'demos':>5s} {'AUC/sample':>10s} {'AUC/100ms':>10s} "
          f"{'>thr %':>7s} {'median s':>9s}")
    for name, path in profiles.items():
        if name == "healthy":
            continue
        pf, _ = load(path)
        ps = [model.score_features(x) for x in pf]
        p = np.concatenate(ps)
        a1, a2 = auc(h, p), auc(window_means(hs), window_means(ps))
        goal = " (goal >= 0.95: " + ("PASS" if max(a1, a2) >= 0.95 else "MISS") + ")" \
            if name in ("damped-elbow", "weak-shoulder") else ""
        print(f"  {name:16s} {len(pf):5d} {a1:10.3f} {a2:10.3f} "
              f"{100 * np.mean(p > model.threshold):7.1f} {np.median(p):9.2f}{goal}")


if __name__ == "__main__":
    main(sys.argv[1:])
