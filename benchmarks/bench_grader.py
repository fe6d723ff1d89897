"""Safety grader: per-call cost of score + gradients (eq. 9, every MPC tick) and training time.

Same run, same model, same inputs: torch eager with autograd against the numpy fast
evaluator (``GraderModel.score_and_grad``). Goals: fast median <= 50 us, p99 <= 100 us per
call with 3 joints; training on 21 synthetic demonstrations x 500 samples with the default
config <= 60 s.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _machine import machine  # noqa: E402

from exocli.grader import (  # noqa: E402
    GraderConfig,
    make_features,
    synthetic_demonstrations,
    torch_score_and_grad,
    train_grader,
)

JOINTS = ("J1", "J2", "J4")
N_CALLS = 5000
N_TORCH = 2000


def per_call_us(fn, args: list[tuple], n: int) -> np.ndarray:
    """Wall time of each call in microseconds."""
    out = np.empty(n)
    for i in range(n):
        a = args[i % len(args)]
        t0 = time.perf_counter_ns()
        fn(*a)
        out[i] = (time.perf_counter_ns() - t0) / 1e3
    return out


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def main() -> None:
    torch.set_num_threads(1)
    print(machine())
    print(f"platform {platform.platform()}; os.cpu_count() {os.cpu_count()}; "
          f"python {platform.python_version()}; torch {torch.__version__} "
          f"(threads {torch.get_num_threads()})")

    demos = synthetic_demonstrations(21, 500, seed=1)
    feats = [make_features(*d) for d in demos]
    cfg = GraderConfig()
    t0 = time.perf_counter()
    model = train_grader(feats, JOINTS, cfg)
    t_train = time.perf_counter() - t0
    print(f"\ntraining: {len(feats)} demos x 500 samples, config {cfg.to_dict()}")
    print(f"  time {t_train:.1f} s (goal <= 60 s) {verdict(t_train <= 60)}; "
          f"{len(model.train_curve)} epochs, best {model.best_epoch}, "
          f"val loss {model.val_curve[model.best_epoch - 1]:.3f} nats/sample")
    print(f"  calibration: held-out {model.n_held_out_samples} samples, "
          f"{100 * model.held_out_exceed_fraction:.2f} % over threshold {model.threshold} "
          f"(e_50 {model.e_median:.3f}, e_{cfg.calibration_quantile} {model.e_quantile:.3f})")
    fresh = synthetic_demonstrations(21, 500, seed=99)
    s = np.concatenate([model.score(*d) for d in fresh])
    print(f"  fresh healthy demos (21, other seed): {100 * np.mean(s > model.threshold):.2f} % "
          f"over threshold, median score {np.median(s):.3f}")
    m2 = model.recalibrate([make_features(*d) for d in synthetic_demonstrations(60, 500, seed=50)])
    s2 = np.concatenate([m2.score(*d) for d in fresh])
    print(f"  recalibrated on 60 other healthy demos: same fresh demos "
          f"{100 * np.mean(s2 > m2.threshold):.2f} % over threshold, median {np.median(s2):.3f}")

    rng = np.random.default_rng(0)
    x = np.concatenate(feats)
    rows = x[rng.integers(0, len(x), 256)]
    args = [(r[:3].copy(), r[3:6].copy(), r[6:].copy()) for r in rows]
    # agreement on the benchmark inputs
    err = 0.0
    for a in args[:50]:
        f, t = model.score_and_grad(*a), torch_score_and_grad(model, *a)
        for u, v in zip(f, t, strict=True):
            uu, vv = np.asarray(u), np.asarray(v)
            err = max(err, float(np.max(np.abs(uu - vv) / (1 + np.abs(vv)))))
    print(f"\nscore + ds/dq + ds/dqd + ds/dtau, one sample, {len(JOINTS)} joints, "
          f"hidden {cfg.hidden}, latent {cfg.latent_dim}")
    print(f"  max relative difference fast vs torch autograd: {err:.2e} (goal < 1e-6) "
          f"{verdict(err < 1e-6)}")
    ev = model.evaluator()
    per_call_us(ev, args, 500)  # warm-up
    per_call_us(lambda *a: torch_score_and_grad(model, *a), args, 100)
    t_torch = per_call_us(lambda *a: torch_score_and_grad(model, *a), args, N_TORCH)
    t_fast = per_call_us(ev, args, N_CALLS)
    t_api = per_call_us(model.score_and_grad, args, N_CALLS)
    print(f"  {'evaluator':34s} {'median us':>10s} {'p99 us':>10s}")
    for name, t in [("torch eager + autograd", t_torch), ("fast numpy (FastEvaluator)", t_fast),
                    ("fast via GraderModel.score_and_grad", t_api)]:
        print(f"  {name:34s} {np.median(t):10.1f} {np.percentile(t, 99):10.1f}")
    med, p99 = np.median(t_fast), np.percentile(t_fast, 99)
    print(f"  speed-up (median) {np.median(t_torch) / med:.1f}x")
    print(f"  fast median {med:.1f} us (goal <= 50) {verdict(med <= 50)}; "
          f"p99 {p99:.1f} us (goal <= 100) {verdict(p99 <= 100)}")
    xb = np.concatenate(feats[:2])
    model.score_features(xb)  # warm-up
    t0 = time.perf_counter()
    model.score_features(xb)
    print(f"  vectorised score of {len(xb)} samples: "
          f"{(time.perf_counter() - t0) * 1e6 / len(xb):.2f} us/sample")


if __name__ == "__main__":
    main()
