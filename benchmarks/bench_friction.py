"""The plain-float friction twins (eq. 14) against the numpy forms, as the 1 kHz loop calls them.

The hot path holds the joint velocities as a plain list and wants a plain list back
(:mod:`exocli.control`, :mod:`exocli.impedance`, :mod:`exocli.observer` each evaluate
``F_hat`` once per tick; the gradient laws update ``psi_hat`` once per tick), so each numpy
form is timed with its conversions (``np.array(list)`` in, ``.tolist()`` out). The pairs,
on 3 joints (the shipped J1, J2, J4) with Table II-like parameters:

- ``friction_curve_l`` / ``friction_curve``;
- ``FrictionModel.curve_l`` / ``FrictionModel.curve`` (curve_l checks that ``params`` did
  not change since its rows were cached);
- one step of ``AdaptiveFrictionLaw.update_l`` (the regressor rows on plain floats) /
  the same step with the regressor from the numpy :func:`exocli.friction.regressor`.

Interleaved in the same run, process CPU time, fastest of ``ROUNDS`` rounds of ``CALLS``
calls. A twin pays if numpy / plain >= 2 (the docstrings of the twins quote the ratio).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine  # noqa: E402

from exocli.friction import (  # noqa: E402
    AdaptiveFrictionLaw,
    FrictionModel,
    friction_curve,
    friction_curve_l,
    regressor,
)

ROUNDS = 7
CALLS = 5000
PAYS = 2.0
PSI = np.array([[1.2, 0.8, -0.3], [0.9, 0.5, 0.1], [6.0, -10.0, 8.8]])
EPS = 0.01
DT = 1e-3


def _numpy_update(law: AdaptiveFrictionLaw, q: list[float], qd: list[float], q_f: list[float],
                  qd_f: list[float], dt: float) -> list[list[float]]:
    """The gradient law's step (eq. 15, our sign) with the numpy regressor."""
    s = (np.array(qd) - np.array(qd_f)) + law.alpha * (np.array(q) - np.array(q_f))
    y = regressor(np.array(qd_f), law.eps)  # (n, 3)
    g = law.gain_scale * dt * np.array(law.gamma)
    psi = np.array(law._psi) - g * y * s[:, None]
    law._psi = psi.tolist()
    return law._psi


def main() -> None:
    print(machine())
    rng = np.random.default_rng(0)
    vs = rng.uniform(-1.0, 1.0, (CALLS, 3)).tolist()
    rows = [tuple(r) for r in PSI.tolist()]
    fm = FrictionModel(("J1", "J2", "J4"), PSI, EPS)
    la, lb = (AdaptiveFrictionLaw(("J1", "J2", "J4"), psi0=PSI) for _ in range(2))
    q = [0.1, 0.2, 0.3]
    pairs = {
        "friction_curve_l vs friction_curve": (
            lambda v: friction_curve_l(v, rows, EPS),
            lambda v: friction_curve(np.array(v), PSI, EPS).tolist()),
        "FrictionModel.curve_l vs .curve": (
            fm.curve_l, lambda v: fm.curve(np.array(v)).tolist()),
        "AdaptiveFrictionLaw.update_l vs numpy regressor": (
            lambda v: la.update_l(q, v, q, v, DT),
            lambda v: _numpy_update(lb, q, v, q, v, DT)),
    }
    for plain, vec in pairs.values():  # the two give the same numbers
        np.testing.assert_allclose(plain(vs[0]), vec(vs[0]), rtol=1e-12, atol=1e-12)
    best: dict[str, list[float]] = {k: [np.inf, np.inf] for k in pairs}
    for _ in range(ROUNDS):
        for name, fns in pairs.items():
            for j, fn in enumerate(fns):
                t0 = time.process_time()
                for v in vs:
                    fn(v)
                best[name][j] = min(best[name][j], time.process_time() - t0)
    for name, (tp, tv) in best.items():
        ratio = tv / tp
        print(f"{name}: plain {tp / CALLS * 1e6:.2f} us, numpy {tv / CALLS * 1e6:.2f} us per "
              f"call (3 joints, CPU time, fastest of {ROUNDS}); numpy/plain = {ratio:.1f} "
              f"({'pays' if ratio >= PAYS else 'does not pay'}: threshold {PAYS})")


if __name__ == "__main__":
    main()
