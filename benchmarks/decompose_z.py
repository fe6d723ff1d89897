"""Where the impedance vector ``z`` of eq. 18 and the observer error come from (issue #23,
goals 1 and 2), on the committed sample models (``sample_sessions/``, wearer trial 7, seed
7, one repetition, logged at 1 kHz): the fixture of tests/test_closed_loop_metrics.py.

Not a timing benchmark: it prints numbers (docs/decisions.md, "Closed-loop goals not met"
quotes them). Modes::

    python benchmarks/decompose_z.py split PROFILE     # z by joint, band, phase; z_true - z_est
    python benchmarks/decompose_z.py oracle PROFILE    # the law fed the truth: tau_e, q', F
    python benchmarks/decompose_z.py slow PROFILE      # the plan slowed (ProMP time-scaled)
    python benchmarks/decompose_z.py nostick PROFILE   # J4's true friction without its
                                                       # falling branch (b = c = 0)
    python benchmarks/decompose_z.py observer PROFILE  # observer error: the filter's own
                                                       # lag (F - 1) tau_e and the rest
    python benchmarks/decompose_z.py settings JSON     # goals 1-3 of impedance settings
        # over 4 impaired profiles x wearer trials 7, 8, 9 (session seeds 7, 8, 9), e.g.
        # '[{}, {"friction_velocity": "hybrid"}, {"k_z": 60}]' (ImpedanceParams fields;
        # the variants of docs/decisions.md's table that are not options any more are at
        # commit 6c47c64: friction at q_r', the integral k_i)

The oracles replace, inside :class:`exocli.runtime.Controller`, the observer's output by
the simulator's ``tau_e`` of the same step, the impedance law's velocity by the true ``q'``,
or its friction compensation by the plant's true curve at the true ``q'``; nothing else
changes (the grader then scores the oracle torque too).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from exocli import closed_loop_metrics as clm
from exocli.friction import FrictionModel
from exocli.observer import DEFAULT_CUTOFF_HZ, DEFAULT_LEAD, observer_filter
from exocli.pipeline import load_friction, load_grader, load_promp
from exocli.runtime.controller import Controller
from exocli.sim import session as S
from exocli.sim.params import load_plant
from exocli.sim.patients import Patient, load_profile

SAMPLE = Path(__file__).resolve().parent.parent / "sample_sessions"
CD, KD = 30.0, 50.0
_CAP: dict[str, Any] = {}


class _CapturedPlant(S.ExoPlant):
    def __init__(self, *a: Any, **k: Any) -> None:
        super().__init__(*a, **k)
        _CAP["plant"] = self


S.ExoPlant = _CapturedPlant  # type: ignore[misc]  # the session's plant, for the oracles
_CTRL_INIT = Controller.__init__


def _oracles(kinds: set[str]) -> None:
    def init(self: Controller, *a: Any, **k: Any) -> None:
        _CTRL_INIT(self, *a, **k)
        if "tau" in kinds:
            obs = self._observe

            def true_tau(q: Any, qd: Any, to: Any, dt: float) -> list[float]:
                obs(q, qd, to, dt)
                return list(_CAP["plant"].truth_l()["tau_e"])
            self._observe = true_tau  # type: ignore[method-assign]
        if "vel" in kinds:
            law = self._law

            def true_vel(qv: Any, qdc: Any, *rest: Any) -> list[float]:
                q, qd = _CAP["plant"].state_l()
                return law(list(q), list(qd), *rest[:-1], None)
            self._law = true_vel  # type: ignore[method-assign]
        if "fric" in kinds:
            p = _CAP["plant"].params
            true = FrictionModel(p.active_names, p.friction, p.friction_eps)
            self.law._fric = lambda v: true.curve_l(list(_CAP["plant"].state_l()[1]))
    Controller.__init__ = init  # type: ignore[method-assign]


def models(params: Any) -> tuple[Any, Any, Any]:
    names = params.active_names
    pr = load_promp(SAMPLE / "promp.mcap", names)
    return pr, load_grader(SAMPLE / "grader.mcap", names), load_friction(
        SAMPLE / "friction.mcap", names)


def session(profile: str, params: Any = None, promp: Any = None, friction: Any = None,
            rate: float = 1000.0) -> list[clm.Trace]:
    base = load_plant()
    pr, gr, fr = models(base)
    params = params or base
    wearer = Patient(0, "drink", seed=0, repetition=7, joint_names=base.active_names,
                     profile=load_profile(profile, base.active_names))
    log = S.run_session(params, promp or pr.model, gr, friction or fr, wearer, seed=7,
                        band_k=pr.band_k, log_rate_hz=rate)
    return [clm.Trace.from_repetition(r) for r in log.repetitions]


def goals(trs: list[clm.Trace]) -> str:
    tk = clm.impedance_tracking(trs, CD, KD)
    ob = clm.observer_accuracy(trs, clm.true_torque_rms(trs))
    return (f"z/qd_d truth {tk.truth:.3f} (0-2 Hz {tk.truth_low:.3f}), estimate "
            f"{tk.estimate:.3f} ({tk.estimate_low:.3f}) | observer pooled {ob.pooled:.3f}, "
            f"moving {ob.pooled_moving:.3f}, J2 {ob.per_joint['J2']:.3f}, J4 "
            f"{ob.per_joint['J4']:.3f}, J1 {ob.j1_abs_nm:.2f} Nm")


def bands(x: np.ndarray, fs: float, edges: tuple[float, ...] = (0, 2, 10, 50, 500)
          ) -> np.ndarray:
    """Share of each column's variance per band, shape (bands, columns)."""
    spec = np.abs(np.fft.rfft(x - x.mean(0), axis=0)) ** 2
    f = np.fft.rfftfreq(x.shape[0], 1 / fs)
    tot = spec[1:].sum(0)
    return np.array([spec[(f > a) & (f <= b)].sum(0) / tot
                     for a, b in zip(edges[:-1], edges[1:], strict=True)])


def _rms(x: np.ndarray, axis: int | None = 0) -> np.ndarray:
    return np.sqrt(np.mean(x ** 2, axis=axis))


def split(trs: list[clm.Trace]) -> None:
    tr = trs[0]
    live = ~tr.hold
    zt = clm.impedance_vector(tr.q_true, tr.qd_true, tr.q_d, tr.qd_d, tr.tau_e_true, tr.w,
                              CD, KD)[live]
    ze = clm.impedance_vector(tr.q, tr.qd, tr.q_d, tr.qd_d, tr.tau_e_hat, tr.w, CD, KD)[live]
    v = tr.qd_d[live]
    w = tr.w[live][:, None]
    print("per joint", tr.joint_names)
    print("  RMS q_d' [rad/s]", _rms(v).round(4), " RMS z_true", _rms(zt).round(4),
          " share of sum z^2", ((zt ** 2).sum(0) / (zt ** 2).sum()).round(3))
    b = bands(zt, tr.fs)
    for k, name in enumerate(("0-2 Hz", "2-10 Hz", "10-50 Hz", "50-500 Hz")):
        print(f"  z_true variance share {name:9s}", b[k].round(3))
    mov = np.abs(v) > clm.MOVING_RAD_S
    print("  RMS z_true, reference moving / at rest (share moving)",
          [f"{_rms(zt[mov[:, j], j], None):.4f} / {_rms(zt[~mov[:, j], j], None):.4f} "
           f"({mov[:, j].mean():.2f})" for j in range(zt.shape[1])])
    print("  z_true = z_est + (q'_true - q'_ctrl) + Lambda (q_true - q) - "
          "(tau_e - tau_e_hat) / (w C_d); RMS of each:")
    print("    z_est", _rms(ze).round(4), " velocity", _rms((tr.qd_true - tr.qd)[live]).round(4),
          " angle", _rms(KD / CD * (tr.q_true - tr.q)[live]).round(4), " observer",
          _rms((tr.tau_e_true - tr.tau_e_hat)[live] / (CD * w)).round(4))


def observer(trs: list[clm.Trace]) -> None:
    from scipy import signal

    tr = trs[0]
    live = ~tr.hold
    ref = clm.true_torque_rms([tr])[0]
    a, b = observer_filter(DEFAULT_CUTOFF_HZ, 1.0 / tr.fs, DEFAULT_LEAD)
    te = tr.tau_e_true
    fe = signal.lfilter(b[:3], [1, *b[3:]], signal.lfilter(a[:3], [1, *a[3:]], te - te[0],
                                                           axis=0), axis=0) + te[0]
    err, lag = (tr.tau_e_hat - te)[live], (fe - te)[live]
    rest = err - lag
    print(f"true RMS {ref:.3f} Nm pooled, per joint", _rms(te[live]).round(3))
    print("  error RMS [Nm]", _rms(err).round(3), f"pooled / true {_rms(err, None) / ref:.3f}")
    print("  the filter's own lag (F - 1) tau_e [Nm]", _rms(lag).round(3),
          f"pooled / true {_rms(lag, None) / ref:.3f}")
    print("  the rest (friction, noise, model) [Nm]", _rms(rest).round(3),
          f"pooled / true {_rms(rest, None) / ref:.3f}")
    mov = np.abs(tr.qd_true[live]) > clm.MOVING_RAD_S
    print("  the rest moving / at rest [Nm]", [f"{_rms(rest[mov[:, j], j], None):.3f} / "
                                               f"{_rms(rest[~mov[:, j], j], None):.3f}"
                                               for j in range(rest.shape[1])])
    bb = bands(err, tr.fs)
    for k, name in enumerate(("0-2 Hz", "2-10 Hz", "10-50 Hz", "50-500 Hz")):
        print(f"  error variance share {name:9s}", bb[k].round(3))


IMPAIRED = ("damped-elbow", "weak-shoulder", "spastic-elbow", "spasm")


def compare(variants: list[dict[str, Any]]) -> None:
    """Median over the 12 sessions, then the mean per profile, of goals 1-3 (each session's
    own true-torque RMS as the observer's denominator)."""
    from exocli.impedance import ImpedanceParams

    base = load_plant()
    pr, gr, fr = models(base)
    cols = ("z", "z 0-2Hz", "obs", "obs moving", "J1 Nm", "max(J2,J4)", "rip q-q_d",
            "rip w", "w cross/s")
    for v in variants:
        rows = []
        for prof in IMPAIRED:
            for rep in (7, 8, 9):
                wearer = Patient(0, "drink", seed=0, repetition=rep,
                                 joint_names=base.active_names,
                                 profile=load_profile(prof, base.active_names))
                log = S.run_session(base, pr.model, gr, fr, wearer, seed=rep, band_k=pr.band_k,
                                    impedance=ImpedanceParams(**v))
                trs = [clm.Trace.from_repetition(r) for r in log.repetitions]
                tk = clm.impedance_tracking(trs, CD, KD)
                ob = clm.observer_accuracy(trs, clm.true_torque_rms(trs))
                rp = clm.ripple(trs, 10.5)
                rows.append((tk.truth, tk.truth_low, ob.pooled, ob.pooled_moving, ob.j1_abs_nm,
                             max(ob.per_joint["J2"], ob.per_joint["J4"]),
                             max(rp.error_fraction.values()), rp.w_fraction,
                             rp.w_crossings_per_s))
        a = np.array(rows)
        print(json.dumps(v), "median:", ", ".join(
            f"{c} {x:.3f}" for c, x in zip(cols, np.median(a, axis=0), strict=True)),
            f"| max w cross/s {a[:, 8].max():.2f}, max rip q-q_d {a[:, 6].max():.3f}")
        for prof, r in zip(IMPAIRED, a.reshape(len(IMPAIRED), 3, -1).mean(axis=1),
                           strict=True):
            print(f"   {prof:13s}", ", ".join(f"{c} {x:.3f}" for c, x in zip(cols, r,
                                                                              strict=True)))
        sys.stdout.flush()


def main() -> None:
    mode, profile = sys.argv[1], sys.argv[2]
    if mode == "split":
        trs = session(profile)
        print(profile, goals(trs))
        split(trs)
    elif mode == "oracle":
        print(profile, "as shipped:", goals(session(profile)))
        for kinds in ({"tau"}, {"vel"}, {"fric"}, {"tau", "vel", "fric"}):
            _oracles(kinds)
            print(profile, "oracle", "+".join(sorted(kinds)), goals(session(profile)))
    elif mode == "slow":
        pr = models(load_plant())[0]
        for f in (1.0, 1.25, 1.5, 2.0):
            trs = session(profile, promp=pr.model.time_scaled(f), rate=100.0)
            tr = trs[0]
            live = ~tr.hold
            zt = clm.impedance_vector(tr.q_true, tr.qd_true, tr.q_d, tr.qd_d, tr.tau_e_true,
                                      tr.w, CD, KD)[live]
            print(f"{profile} plan x{f}: RMS z {_rms(zt, None):.4f} rad/s, RMS q_d' "
                  f"{_rms(tr.qd_d[live], None):.4f} rad/s; {goals(trs)}")
    elif mode == "nostick":
        base = load_plant()
        joints = tuple(dataclasses.replace(j, friction=(j.friction[0], 0.0, 0.0))
                       if j.name == "J4" else j for j in base.joints)
        p2 = dataclasses.replace(base, joints=joints)
        fr = models(base)[2]
        trs = session(profile, params=p2, friction=FrictionModel(fr.names, p2.friction, fr.eps))
        print(profile, "J4 friction a only:", goals(trs))
        split(trs)
    elif mode == "observer":
        trs = session(profile)
        print(profile, goals(trs))
        observer(trs)
    elif mode == "settings":
        compare(json.loads(profile))
    else:
        raise SystemExit(f"unknown mode {mode!r}: split, oracle, slow, nostick, observer or "
                         "settings")


if __name__ == "__main__":
    main()
