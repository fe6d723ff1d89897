"""Measurement: a score model that predicts against an MPC that lowers the score (#23 goal 4).

Run as ``python benchmarks/score_model_tradeoff.py``. The sample models
(``sample_sessions/``), every impaired profile, trials 7 and 8 of subject 0, sensor seed 7:
the sessions of ``tests/test_closed_loop_metrics.py``. Printed per score model and profile:
the correlation of the MPC's predicted change of ``s_hat`` over its 0.2 s horizon with the
actual change (:func:`exocli.closed_loop_metrics.score_forecast_correlation`, goal >= 0.6)
and the share of MPC ticks with ``s > 3`` (goal: lower than with the MPC off, also printed).

Score models (what the planner hands the MPC as ``g``, ``h`` and the drift ``c`` of eq. 10):

* ``linearised``: the shipped planner (eq. 9 at the current sample, the torque path
  ``- w K_d df/dtau`` of eq. 16 in ``g``);
* ``forecast k``: the grader evaluated at the state one horizon ahead along the ProMP
  reference (measured ``q``, ``q'`` plus the reference's change over the horizon,
  ``tau_e_hat`` relaxing with a 0.5 s time constant), passed through the score filter's
  own first-order dynamics (``score_filter_s``, a ramp input) and compressed; ``c`` makes
  the MPC's prediction along the reference equal that forecast, and ``g``, ``h`` are the
  forecast's gradient at that state with the torque path weighted ``k`` (``k = 1`` is eq.
  16's full impedance coupling, ``k = 0`` none);
* ``... slack 30``: the same with the score slack's linear weight 30 instead of the
  session's 1 (:func:`exocli.runtime.session_mpc_config`), so that the MPC acts on it.

This is an exploration, not the shipped planner: docs/decisions.md, "MPC score model:
prediction against shaping" has its numbers.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _machine import machine  # noqa: E402

from exocli import closed_loop_metrics as clm  # noqa: E402
from exocli.pipeline import load_friction, load_grader, load_promp  # noqa: E402
from exocli.runtime import Planner, RuntimeConfig  # noqa: E402
from exocli.runtime.reference import compressed_score  # noqa: E402
from exocli.sim.params import load_plant  # noqa: E402
from exocli.sim.patients import Patient, load_profile  # noqa: E402
from exocli.sim.session import run_session, session_config  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "sample_sessions"
TAU_RELAX_S = 0.5


class ForecastPlanner(Planner):
    """The planner with the ``forecast k`` score model (module docstring)."""

    def __init__(self, *args: object, kappa: float) -> None:
        super().__init__(*args)  # type: ignore[arg-type]
        self.kappa = kappa

    def _score_model(self, s, ds_dq, ds_dtau, w, req):  # type: ignore[no-untyped-def]
        _, _, c, s_hat = super()._score_model(s, ds_dq, ds_dtau, w, req)
        tab, n_p = self.tables, self._horizon
        k0 = min(req.clock, tab.last)
        k1 = min(req.clock + n_p * self.every, tab.last)
        dq, dv = tab.q_a[k1] - tab.q_a[k0], tab.qd_a[k1] - tab.qd_a[k0]
        lead = n_p * self.every * self.dt
        tau = np.asarray(req.tau_e) * math.exp(-lead / TAU_RELAX_S)
        s1, a_q, a_v, a_t = self._ev((np.asarray(req.q) + dq).tolist(),
                                     (np.asarray(req.qd) + dv).tolist(), tau.tolist())
        tf = self.config.score_filter_s
        e = math.exp(-lead / tf)
        kf = 1.0 - tf / lead * (1.0 - e)  # a ramp from s to s1 through the filter
        s_f = self._s_f if self._s_f is not None else s
        f_end, comp = compressed_score(s1 - (s1 - s) * (1.0 - kf) + (s_f - s) * e,
                                       self._s_bound)
        gt = w * self.kappa * np.asarray(a_t)
        g = kf * comp * (np.asarray(a_q) - self._kd * gt)
        h = kf * comp * (np.asarray(a_v) - self._cd * gt)
        c = np.zeros_like(c)
        c[0] = (f_end - s_hat - g @ dq - h @ dv) / n_p
        return g, h, c, s_hat


def main() -> None:
    print(machine())
    params = load_plant()
    names = params.active_names
    pr = load_promp(SAMPLE / "promp.mcap", names)
    gr = load_grader(SAMPLE / "grader.mcap", names)
    fr = load_friction(SAMPLE / "friction.mcap", names)
    cfg = session_config(params, band_k=pr.band_k)
    heavy = cfg.with_overrides(mpc=dataclasses.replace(cfg.mpc_config, slack_linear=30.0))
    models: list[tuple[str, float | None, RuntimeConfig]] = [("linearised", None, cfg)] + [
        (f"forecast {k:g}", k, cfg) for k in (0.0, 0.05, 0.15, 0.3, 1.0)] + [
        (f"forecast {k:g} slack 30", k, heavy) for k in (0.0, 0.05)]
    for prof in clm.IMPAIRED_PROFILES:
        def wearer(trial: int, prof: str = prof) -> Patient:
            return Patient(0, "drink", seed=0, repetition=trial, joint_names=names,
                           profile=load_profile(prof, names))
        off = [float(np.mean(run_session(params, pr.model, gr, fr, wearer(k), seed=7,
                                         config=cfg, adjust=False).repetitions[0].mpc_s
                             > clm.SAFE_SCORE)) for k in (7, 8)]
        print(f"{prof}: MPC off, s > 3 in {off[0]:.3f} / {off[1]:.3f} of the ticks")
        for label, kappa, conf in models:
            out = []
            for k in (7, 8):
                planner = None if kappa is None else ForecastPlanner(pr.model, gr, conf,
                                                                     kappa=kappa)
                r = run_session(params, pr.model, gr, fr, wearer(k), seed=7, config=conf,
                                planner=planner).repetitions[0]
                out.append((clm.score_forecast_correlation(r.score_forecast),
                            float(np.mean(r.mpc_s > clm.SAFE_SCORE))))
            print(f"  {label:22s} correlation {out[0][0]:+.3f} / {out[1][0]:+.3f}, "
                  f"s > 3 in {out[0][1]:.3f} / {out[1][1]:.3f} of the ticks", flush=True)


if __name__ == "__main__":
    main()
