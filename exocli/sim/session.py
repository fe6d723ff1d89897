"""A closed-loop therapy session with a simulated patient (paper sections III-IV).

Per repetition the plant is reset to the ProMP start at rest (the SEA holding the robot
model's gravity, the patient holding his own arm, as in :mod:`exocli.sim.demo`) with the
patient's segments attached. Then, every 1 ms tick:

1. measure; the patient's sensor faults are injected into the link-encoder reading
   (``"nan"``: NaN angle and velocity; ``"frozen"``: the angle stuck at its value when the
   fault began, velocity 0 -- what a filtered difference of a constant gives);
2. :class:`~exocli.safety.SafetySupervisor` validates the reading (faulty joints use the
   motor-side estimate ``theta - tau_sea / K``) and decides the safe hold;
3. :class:`~exocli.observer.InteractionObserver` -> ``tau_e_hat``;
4. every ``1000 / mpc_rate_hz`` ticks (outside a hold): grader score ``s`` and gradients
   at the validated state and ``tau_e_hat``, ``w = w(s)`` (eq. 19), then the MPC
   (:class:`exocli.mpc.TrajectoryAdjuster`, eqs. 9-13) with ``x0 = [s, q_d, q_d']``,
   ``x_ref`` the ProMP mean over the horizon at the session phase, the ProMP position
   band ``mu +- band_k sigma``, ``df/dq`` and the torque drift ``c`` of eq. 9 (``df/dtau``
   times a low-passed rate of ``tau_e_hat``). Between MPC ticks the adjusted reference is
   integrated at 1 kHz with the chosen acceleration ``q_d'' = u_a`` (semi-implicit Euler);
   this tick's step gives the state of the next reference tick, which the supervisor
   clamps to the joint range minus margin;
5. :class:`~exocli.impedance.ImpedanceController` (eqs. 18, 20, 21) -> ``u``, limited by
   the supervisor, on the reference at this tick's clock (the time of the measurement of
   step 1) and the acceleration of its step;
6. patient muscle torque ``patient.torque_l(t, q_true, qd_true)``; ``plant.step_l``; the
   reference clock advances to the next tick's state.

Until the first hold the reference clock of every logged sample equals its physical time
(a hold freezes the clock: after it ``t_ref`` lags ``t`` by the hold's length).

During a safe hold the reference stops at the hold pose (zero velocity and acceleration),
``w`` is set to its upper bound (stiffest impedance), the MPC pauses and the *reference
clock* (the ProMP phase ``z = t_ref / duration_mean``) is frozen, so the session resumes
where it stopped; the repetition lasts until the reference clock reaches
``duration_mean + settle`` (capped at 2x that in wall-clock ticks). The patient's own
clock (his intent and timed events) is the physical time.

Logs are sampled every ``1000 / log_rate_hz`` ticks; the MPC is logged at every MPC tick.

Only this package (``exocli.sim``) imports pybullet.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from exocli.control import SeaTorqueController
from exocli.errors import ParameterError
from exocli.friction import FrictionModel
from exocli.impedance import (
    ImpedanceController,
    ImpedanceParams,
    WeightingFunction,
    impedance_error,
)
from exocli.mpc import MPCConfig, TrajectoryAdjuster, band_barrier, score_drift
from exocli.observer import InteractionObserver, VelocityFilter
from exocli.promp import planned_samples
from exocli.safety import SafetyLimits, SafetySupervisor
from exocli.sim.plant import ExoPlant, RobotModel

#: Seconds simulated after the ProMP mean duration.
SETTLE_S = 0.5

_ARRAY_FIELDS = ("q", "qd", "q_raw", "q_true", "qd_true", "tau_sea", "tau_e_hat",
                 "tau_e_true", "u", "q_ref", "qd_ref", "q_d", "qd_d", "band_lo", "band_hi",
                 "impedance_error", "qd_ctrl")


@dataclass
class _PassResult:
    """Minimal MPC result of :class:`PassThroughAdjuster` (fields used by the session)."""

    u0: np.ndarray
    q_d: np.ndarray
    qd_d: np.ndarray
    status: str
    solve_time_us: float
    q_slack: float = 0.0


class PassThroughAdjuster:
    """Stand-in for :class:`exocli.mpc.TrajectoryAdjuster`: follows the ProMP reference.

    Same ``step(x0, x_ref, band_lo, band_hi, dfdq, c=None, v_band=None)`` interface; the
    acceleration is a PD pull of ``[q_d, q_d']`` onto ``x_ref[0]`` (status ``"passthrough"``).
    The reference of sessions with ``adjust=False`` (the ProMP mean, no MPC).
    """

    def __init__(self, n_joints: int, dt: float) -> None:
        self.n = n_joints
        self.dt = dt

    def reset(self) -> None:
        """No state."""

    def step(self, x0: Any, x_ref: Any, band_lo: Any, band_hi: Any, dfdq: Any, *,
             c: Any = None, v_band: Any = None, dfdqd: Any = None) -> _PassResult:
        n = self.n
        x0 = np.asarray(x0, dtype=float)
        xr = np.asarray(x_ref, dtype=float)[0]
        dq = xr[1:1 + n] - x0[1:1 + n]
        dv = xr[1 + n:] - x0[1 + n:]
        u = (dv + dq / self.dt) / self.dt * 0.5
        return _PassResult(u0=u, q_d=xr[1:1 + n], qd_d=xr[1 + n:], status="passthrough",
                           solve_time_us=0.0)


def _compressed_score(s: float, b: float) -> tuple[float, float]:
    """The MPC's score state ``s_hat = b (1 + 2 ln((s + b) / 2b))`` and its slope
    ``ds_hat/ds = 2b / (s + b)`` (``b`` the MPC's score bound; see :func:`run_session`)."""
    a = max(s + b, 1e-9)
    return b + 2.0 * b * math.log(a / (2.0 * b)), 2.0 * b / a


def _return_to(q: list[float], v: list[float], q_ref: Any, v_ref: Any, a_ref: Any,
               a_max: list[float], omega: float = 10.0) -> list[float]:
    """Acceleration (rad/s^2) that brings ``[q, v]`` back onto a reference ``[q_ref, v_ref]``
    accelerating at ``a_ref``: ``a_ref + 2 omega (v_ref - v) + omega^2 (q_ref - q)`` (a
    critically damped return, ``omega`` 1/s), at most ``a_max``. The way back to the ProMP
    reference after a failed MPC solve, and of a reference outside the band."""
    k_v, k_p = 2.0 * omega, omega * omega
    return [max(-a_max[i], min(a_max[i], float(a_ref[i]) + k_v * (float(v_ref[i]) - v[i])
                               + k_p * (float(q_ref[i]) - q[i]))) for i in range(len(q))]


@dataclass
class RepetitionLog:
    """One repetition of a session, sampled at the log rate (m samples, n joints).

    Attributes
    ----------
    t : ndarray, shape (m,), s from the repetition start (physical time)
    t_ref : ndarray, shape (m,), s -- reference clock (ProMP phase = t_ref / duration_mean)
    q, qd : ndarray, shape (m, n), rad, rad/s
        Validated measurement (faulty joints replaced by the motor-side estimate); ``qd``
        is the plant's velocity channel (30 Hz), as the observer and the grader use it.
    q_raw : ndarray, shape (m, n), rad -- raw link-encoder reading (NaN / frozen faults)
    q_true, qd_true : ndarray, shape (m, n) -- simulator truth
    tau_sea : ndarray, shape (m, n), Nm -- measured SEA torque
    tau_e_hat, tau_e_true : ndarray, shape (m, n), Nm -- observer estimate, truth
    u : ndarray, shape (m, n), Nm -- motor command sent (after the supervisor)
    saturated : ndarray of bool, shape (m, n) -- command limited (supervisor or plant)
    q_ref, qd_ref : ndarray, shape (m, n) -- ProMP mean (the PLANNED trajectory)
    q_d, qd_d : ndarray, shape (m, n) -- adjusted reference (MPC, clamped, held)
    band_lo, band_hi : ndarray, shape (m, n), rad -- ProMP position band
    s, w : ndarray, shape (m,) -- grader score (held between MPC ticks), weighting
    impedance_error : ndarray, shape (m, n), Nm
        ``C_d (q' - q_d') + K_d (q - q_d) - tau_e_hat / w`` (eq. 18, Fig. 7), from the
        validated angle, the controller's velocity :attr:`qd_ctrl` and the observer.
    hold : ndarray of bool, shape (m,) -- safe hold active
    mpc_t : ndarray, shape (k,), s -- MPC ticks (physical time)
    mpc_status : list of str -- ``"solved"``, ``"fallback"`` (or ``"passthrough"``)
    mpc_time_us : ndarray, shape (k,) -- solver wall time (update + solve)
    mpc_build_us : ndarray, shape (k,) -- QP build wall time
    mpc_in_band : ndarray of bool, shape (k,)
        Adjusted reference ``q_d`` at the tick inside the band (``band_tol`` tolerance).
    mpc_band_excess : ndarray, shape (k,), rad -- max distance of ``q_d`` outside the band
    mpc_s : ndarray, shape (k,) -- score at the MPC tick
    mpc_q_slack : ndarray, shape (k,), rad -- the MPC solution's own band slack
        (``eta_q``; NaN on fallback)
    events : list of dict -- ``{"t", "kind", "joint", "detail"}`` (supervisor and MPC)
    joint_names : tuple of str
    repetition : int
    truth_max : dict -- worst truth values over every 1 kHz tick (range, velocity, torque)
    timing : dict of ndarray or None -- per-tick wall times (us) when ``timing=True``
    impedance_error_true : ndarray, shape (m, n), Nm, or None
        The same residual from the simulator truth: ``C_d (q_true' - q_d') +
        K_d (q_true - q_d) - tau_e_true / w`` (what eq. 18 means physically; the measured
        one above also contains the velocity-filter lag/noise and the observer error).
    qd_ctrl : ndarray, shape (m, n), rad/s, or None
        The link velocity the impedance controller used: the
        :class:`~exocli.observer.VelocityFilter` of ``ImpedanceParams.velocity_filter_hz``
        (``qd`` itself when that is None).
    """

    t: np.ndarray
    t_ref: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    q_raw: np.ndarray
    q_true: np.ndarray
    qd_true: np.ndarray
    tau_sea: np.ndarray
    tau_e_hat: np.ndarray
    tau_e_true: np.ndarray
    u: np.ndarray
    saturated: np.ndarray
    q_ref: np.ndarray
    qd_ref: np.ndarray
    q_d: np.ndarray
    qd_d: np.ndarray
    band_lo: np.ndarray
    band_hi: np.ndarray
    s: np.ndarray
    w: np.ndarray
    impedance_error: np.ndarray
    hold: np.ndarray
    mpc_t: np.ndarray
    mpc_status: list[str]
    mpc_time_us: np.ndarray
    mpc_build_us: np.ndarray
    mpc_in_band: np.ndarray
    mpc_band_excess: np.ndarray
    mpc_s: np.ndarray
    mpc_q_slack: np.ndarray
    events: list[dict[str, Any]]
    joint_names: tuple[str, ...]
    repetition: int = 0
    truth_max: dict[str, Any] = field(default_factory=dict)
    timing: dict[str, np.ndarray] | None = None
    impedance_error_true: np.ndarray | None = None
    qd_ctrl: np.ndarray | None = None


@dataclass
class SessionLog:
    """A session: one :class:`RepetitionLog` per repetition plus its settings.

    Attributes
    ----------
    repetitions : list of RepetitionLog
    joint_names : tuple of str
    info : dict -- settings (JSON-able): patient, rates, law, solver, seed, ...
    """

    repetitions: list[RepetitionLog]
    joint_names: tuple[str, ...]
    info: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """Session figures (pooled over repetitions).

        Returns
        -------
        dict
            ``rmse_deg`` {joint: RMSE of the measured ``q - q_ref`` on the planned
            movement (:func:`exocli.promp.planned_samples`: the reference clock running,
            phase <= 1; the stop rule's measure), deg};
            ``mean_abs_tau_e_nm`` (mean |tau_e_hat| over joints and time, Nm; this and
            ``mean_w`` over the whole repetition, settling time and safe holds included),
            ``mean_abs_tau_e_per_joint_nm`` {joint: Nm} and ``mean_abs_tau_e_true_nm``
            {joint: Nm}; ``mean_w``; ``observer_rel_rms`` {joint: RMS(tau_e_hat -
            tau_e_true) / RMS(tau_e_true), and "all": the same pooled over the joints};
            ``impedance_error_rms`` (Nm, pooled over
            joints) and ``impedance_error_rms_per_joint`` {joint: Nm}, with
            ``impedance_error_ratio`` {joint, "all": RMS of the impedance error / RMS of
            ``tau_e_hat / w``}, all outside safe holds;
            ``impedance_error_ratio_true`` (same keys, from the truth: RMS of
            :attr:`RepetitionLog.impedance_error_true` / RMS of ``tau_e_true / w``);
            ``w_range`` [min, max];
            ``s_max``; ``mpc`` {ticks, solved_fraction, in_band_fraction,
            max_band_excess_rad, p99_us, median_us, max_us, build_p99_us};
            ``safety_events`` (list of dicts); ``hold_s`` (time in safe hold);
            ``limits_violated`` (bool, truth at 1 kHz: range, velocity or actuator
            torque) and ``truth_max`` (worst values); ``per_repetition`` (one dict per
            repetition: its ``rmse_deg``, ``mean_abs_tau_e_nm`` and ``mean_w``).
        """
        reps = self.repetitions
        names = self.joint_names
        cat = {k: np.concatenate([getattr(r, k) for r in reps]) for k in
               ("q_true", "q_ref", "tau_e_hat", "tau_e_true", "w", "impedance_error", "hold",
                "s")}
        # planned vs actual as the stop rule takes it (pipeline.session_repetitions): the
        # measured angles on the planned movement (clock running, phase <= 1)
        dur = float(self.info.get("duration_mean_s", math.inf))
        plan = [planned_samples(r.t_ref, r.t_ref / dur) for r in reps]
        dev = np.concatenate([(r.q - r.q_ref)[m] for r, m in zip(reps, plan, strict=True)])
        rmse = np.rad2deg(np.sqrt(np.mean(dev ** 2, axis=0)))
        live = ~cat["hold"]
        ie = cat["impedance_error"][live]
        tw = (cat["tau_e_hat"] / cat["w"][:, None])[live]
        ie_rms = np.sqrt(np.mean(ie ** 2, axis=0))
        tw_rms = np.sqrt(np.mean(tw ** 2, axis=0))
        if all(r.impedance_error_true is not None for r in reps):
            iet = np.concatenate([r.impedance_error_true for r in reps])[live]
            twt = (cat["tau_e_true"] / cat["w"][:, None])[live]
            a_t, b_t = np.sqrt(np.mean(iet ** 2, axis=0)), np.sqrt(np.mean(twt ** 2, axis=0))
            ratio_true: dict[str, float] = {
                **{j: float(a / max(b, 1e-12)) for j, a, b in zip(names, a_t, b_t,
                                                                   strict=True)},
                "all": float(np.sqrt(np.mean(iet ** 2))
                             / max(np.sqrt(np.mean(twt ** 2)), 1e-12))}
        else:
            ratio_true = {}
        err = cat["tau_e_hat"] - cat["tau_e_true"]
        obs = np.sqrt(np.mean(err ** 2, axis=0)) / np.maximum(
            np.sqrt(np.mean(cat["tau_e_true"] ** 2, axis=0)), 1e-12)
        status = [s for r in reps for s in r.mpc_status]
        mt = np.concatenate([r.mpc_time_us for r in reps])
        mb = np.concatenate([r.mpc_build_us for r in reps])
        inb = np.concatenate([r.mpc_in_band for r in reps])
        exc = np.concatenate([r.mpc_band_excess for r in reps])
        qs = np.nan_to_num(np.concatenate([r.mpc_q_slack for r in reps]), nan=0.0)
        band_tol = float(self.info.get("band_tol", 1e-4))
        tm: dict[str, Any] = {}
        for r in reps:
            for k, v in r.truth_max.items():
                tm[k] = max(tm.get(k, -np.inf), v) if not isinstance(v, bool) else \
                    (tm.get(k, False) or v)
        violated = bool(tm.get("range_excess_rad", 0.0) > 0.0
                        or tm.get("velocity_ratio", 0.0) > 1.0
                        or tm.get("plant_saturated", False))
        events = [e for r in reps for e in r.events]
        dt_log = float(np.median(np.diff(reps[0].t))) if reps[0].t.size > 1 else 0.0
        return {
            "rmse_deg": {j: float(v) for j, v in zip(names, rmse, strict=True)},
            "mean_abs_tau_e_nm": float(np.mean(np.abs(cat["tau_e_hat"]))),
            "mean_abs_tau_e_per_joint_nm": {j: float(v) for j, v in zip(
                names, np.mean(np.abs(cat["tau_e_hat"]), axis=0), strict=True)},
            "mean_abs_tau_e_true_nm": {j: float(v) for j, v in zip(
                names, np.mean(np.abs(cat["tau_e_true"]), axis=0), strict=True)},
            "mean_w": float(np.mean(cat["w"])),
            "w_range": [float(np.min(cat["w"])), float(np.max(cat["w"]))],
            "s_max": float(np.max(cat["s"])),
            "observer_rel_rms": {**{j: float(v) for j, v in zip(names, obs, strict=True)},
                                 "all": float(np.sqrt(np.mean(err ** 2)) / max(np.sqrt(
                                     np.mean(cat["tau_e_true"] ** 2)), 1e-12))},
            "impedance_error_rms": float(np.sqrt(np.mean(ie ** 2))),
            "impedance_error_rms_per_joint": {j: float(v) for j, v in zip(names, ie_rms,
                                                                          strict=True)},
            "impedance_error_ratio": {**{j: float(a / max(b, 1e-12)) for j, a, b in zip(
                names, ie_rms, tw_rms, strict=True)},
                "all": float(np.sqrt(np.mean(ie ** 2)) / max(np.sqrt(np.mean(tw ** 2)),
                                                             1e-12))},
            "impedance_error_ratio_true": ratio_true,
            "mpc": {
                "ticks": len(status),
                "solved_fraction": (sum(s == "solved" for s in status) / len(status))
                if status else float("nan"),
                "in_band_fraction": float(np.mean(inb)) if inb.size else float("nan"),
                "max_band_excess_rad": float(np.max(exc)) if exc.size else 0.0,
                "q_slack_max_rad": float(np.nanmax(qs)) if qs.size and np.any(
                    np.isfinite(qs)) else 0.0,
                "q_slack_fraction": float(np.mean(qs > band_tol)) if qs.size else 0.0,
                "p99_us": float(np.percentile(mt, 99)) if mt.size else float("nan"),
                "median_us": float(np.median(mt)) if mt.size else float("nan"),
                "max_us": float(np.max(mt)) if mt.size else float("nan"),
                "build_p99_us": float(np.percentile(mb, 99)) if mb.size else float("nan"),
            },
            "safety_events": events,
            "hold_s": float(np.sum(cat["hold"]) * dt_log),
            "limits_violated": violated,
            "truth_max": tm,
            "per_repetition": [{
                "rmse_deg": {j: float(v) for j, v in zip(names, np.rad2deg(np.sqrt(np.mean(
                    (r.q - r.q_ref)[m] ** 2, axis=0))), strict=True)},
                "mean_abs_tau_e_nm": float(np.mean(np.abs(r.tau_e_hat))),
                "mean_w": float(np.mean(r.w))} for r, m in zip(reps, plan, strict=True)],
        }


def score_episodes(t: Any, s: Any, threshold: float, merge_s: float = 0.1
                   ) -> list[dict[str, Any]]:
    """Safety events for the episodes in which the grader's score left the safe region.

    A spasm, or any interaction the grader has not seen in healthy sessions, shows as the
    score above ``threshold`` (and w raised, eq. 19). Each episode (score samples above
    the threshold; gaps shorter than ``merge_s`` merged) becomes one event ``{"t": start,
    "kind": "score_unsafe", "joint": None, "detail": duration and peak}``.

    Parameters
    ----------
    t : array_like, shape (m,), s
        Times of the score samples (the MPC ticks).
    s : array_like, shape (m,)
        The score.
    threshold : float
        The grader's safe-region threshold (inf: no events).
    merge_s : float, s

    Returns
    -------
    list of dict
    """
    t, s = np.asarray(t, dtype=float), np.asarray(s, dtype=float)
    above = np.flatnonzero(s > threshold)
    if above.size == 0:
        return []
    episodes = [[above[0], above[0]]]
    for i in above[1:]:
        if t[i] - t[episodes[-1][1]] <= merge_s:
            episodes[-1][1] = i
        else:
            episodes.append([i, i])
    return [{"t": round(float(t[a]), 6), "kind": "score_unsafe", "joint": None,
             "detail": f"grader score above the safe-region threshold {threshold:g} for "
                       f"{t[b] - t[a]:.2f} s (peak {float(np.max(s[a:b + 1])):.1f}); w raised"}
            for a, b in episodes]


def _promp_tables(promp: Any, n_ticks: int, dt: float, band_k: float, stop_s: float = 0.0
                  ) -> dict[str, list[list[float]] | np.ndarray]:
    """ProMP mean / band at every reference tick 0..n_ticks-1 (held after z = 1).

    The ProMP mean does not end at rest (its velocity at ``z = 1`` is up to ~0.8 rad/s,
    measured). ``stop_s = 0``: the reference velocity steps to 0 after ``duration_mean``
    (an impossible reference: ``C_d`` times the step, ~25 Nm of impedance error).
    ``stop_s > 0``: the velocity ramps linearly to 0 over ``stop_s`` seconds (constant
    deceleration ``v(D) / stop_s``); the position continues by ``v(D) stop_s / 2`` and the
    position band (from its last tick before ``D``) is shifted with it.
    """
    D = float(promp.duration_mean)
    t = np.arange(n_ticks) * dt
    z = np.minimum(t / D, 1.0)
    q, qd = promp.mean_trajectory(z=z)
    lo, hi = promp.band(z=z, k=band_k)
    n = q.shape[1]
    after = t > D
    qd = qd.copy()
    if stop_s > 0.0 and np.any(after) and not after[0]:
        q, lo, hi = q.copy(), lo.copy(), hi.copy()
        k0 = int(np.flatnonzero(after)[0])
        v0 = qd[k0 - 1].copy()
        tau = t[after] - t[k0 - 1]
        qd[after] = v0 * np.clip(1.0 - tau / stop_s, 0.0, 1.0)[:, None]
        off = v0 * np.where(tau < stop_s, tau - tau ** 2 / (2.0 * stop_s),
                            0.5 * stop_s)[:, None]
        q[after] = q[k0 - 1] + off
        # the band continues from its last tick before D, as the mean does (from its value
        # at z = 1 it stepped by up to half a tick of its edge velocity: 0.4 mrad, measured)
        lo[after, 0::2] = lo[k0 - 1, 0::2] + off
        hi[after, 0::2] = hi[k0 - 1, 0::2] + off
        qdd = np.gradient(qd, dt, axis=0)
    else:
        qdd = np.gradient(qd, dt, axis=0)
        qd[after] = 0.0  # at rest after the movement; no acceleration spike at the step
        qdd[after] = 0.0
        qdd[np.flatnonzero(after)[:1] - 1] = 0.0
    return {"q": q, "qd": qd, "qdd": qdd, "lo": lo[:, 0::2].copy(), "hi": hi[:, 0::2].copy(),
            "vlo": lo[:, 1::2].copy(), "vhi": hi[:, 1::2].copy(), "n": n}


def quick_models(params: Any, *, subjects: int = 2, demos: int = 2, calibration: int = 3,
                 epochs: int = 150, seed: int = 0, state_weight: float = 0.0,
                 torque_weight: float = 1.0) -> tuple[Any, Any]:
    """A small ProMP and session grader, made in memory (tests, benchmarks, examples).

    The same recipe as ``make reproduce`` on a small scale: ``demos`` transparent-mode
    recordings per subject -> ProMP (15 bases); ``calibration`` healthy sessions per
    subject without grader and MPC (trials 10, 11, ...; noise seed ``100 + k``) -> grader
    (``epochs`` epochs, score weights ``state_weight`` / ``torque_weight``: the
    pipeline's, ``train-grader``'s defaults).

    Returns
    -------
    (ProMP, GraderModel)
    """
    from exocli.grader import GraderConfig, NoGrader, make_features, train_grader
    from exocli.promp import fit_promp
    from exocli.sim.demo import record_demonstration, transparent_rig
    from exocli.sim.patients import Patient

    names = params.active_names
    rig = transparent_rig(params, seed=seed)
    try:
        logs = [record_demonstration(rig.plant, rig.model, Patient(
            sj, "drink", seed=seed, repetition=r, joint_names=names), rig.controller,
            rig.observer) for sj in range(subjects) for r in range(demos)]
    finally:
        rig.close()
    promp = fit_promp([(lg.t, lg.q, lg.qd) for lg in logs], names, n_bases=15)
    feats = []
    for k in range(subjects * calibration):
        pat = Patient(k // calibration, "drink", seed=seed, repetition=10 + k % calibration,
                      joint_names=names)
        rl = run_session(params, promp, NoGrader(names), None, pat, adjust=False,
                         seed=100 + k).repetitions[0]
        feats.append(make_features(rl.q, rl.qd, rl.tau_e_hat))
    return promp, train_grader(feats, names, GraderConfig(
        epochs=epochs, seed=seed, state_weight=state_weight, torque_weight=torque_weight))


def session_mpc_config(mpc_rate_hz: float, limits: SafetyLimits) -> Any:
    """The closed loop's MPC settings (:class:`exocli.mpc.MPCConfig`).

    ``dt = 1 / mpc_rate_hz``; the joint range minus the supervisor's margin and its brake
    velocity as limits; velocity tracking ``q_vel = 100``, input weight ``r = 1e-2``; no
    quadratic score cost (``q_s = 0``) and a weak score slack penalty (``1 xi + 0.1
    xi^2``). Measured on damped-elbow (one repetition, seed 1, the ``make reproduce``
    grader): mean |tau_e| 7.68 Nm with the MPC off; MPCConfig's defaults (``q_vel 1,
    r 1e-3, q_s 1``, exact score penalty ``1e3 xi``) 9.30 Nm and mean w 14.6: the score
    stays far above its bound on this patient, so a strong penalty drives the adjustment
    bang-bang between the band edges; this setting yields smoothly towards the patient,
    6.86 Nm (mean w 11.7). Up to 16 active-set corrections before proxsuite
    (``active_set_rounds``; MPCConfig's default 4). With the numpy active-set loop (a round
    ~60-110 us) on damped-elbow with the torque-only grader the MPC solve p99 was 1125 us
    with 4, 735 us with 8 (16, 32: 730 us), the same session to 4 digits
    (``benchmarks/bench_session.py``'s models, seed 7). With the C loop
    (``exocli._kktcore``, a round ~10 us) the p99 of a session is set by its proxsuite
    ticks (0.8-2 ms each): with 8 rounds, the sessions of ``make profiles`` that sent 7 or
    more of their ~600 ticks to proxsuite had a p99 of 0.8-1.05 ms; re-running five of
    them with 8 / 12 / 16 / 24 rounds, their proxsuite ticks were 7-13 / 3-9 / 1-8 / 1-7
    and the p99 0.79-0.85 / 0.21-0.78 / 0.21-0.71 / 0.21-0.69 ms (24: single active-set
    ticks up to 1.5 ms).
    """
    return MPCConfig(
        dt=1.0 / mpc_rate_hz, q_min=limits.inner_lower, q_max=limits.inner_upper,
        v_max=tuple(limits.brake_fraction * v for v in limits.velocity_limit),
        q_vel=100.0, r=1e-2, q_s=0.0, slack_linear=1.0, slack_quadratic=0.1,
        active_set_rounds=16)


def run_session(params: Any, promp: Any, grader: Any, friction_model: FrictionModel | None,
                patient: Any, *, repetitions: int = 1, seed: int = 0, band_k: float = 2.0,
                mpc_config: Any | None = None, mpc_solver: str = "proxsuite",
                mpc_rate_hz: float = 100.0, log_rate_hz: float = 100.0,
                weighting: WeightingFunction | None = None,
                impedance: ImpedanceParams | None = None,
                limits: SafetyLimits | None = None,
                progress: Callable[[int, int], None] | None = None,
                settle: float = SETTLE_S, band_tol: float = 1e-4,
                adjust: bool = True, band_clamp: bool = True,
                timing: bool = False, stop_s: float = 0.15,
                torque_coupling: float = 1.0, score_filter_s: float = 0.05,
                mpc_warm_start: bool = True, band_barrier_s: float = 0.01,
                observer: dict[str, Any] | None = None) -> SessionLog:
    """Run a closed-loop session (module docstring) and return its log.

    Parameters
    ----------
    params : PlantParams
    promp : ProMP
        The planned trajectory distribution (joints must equal the plant's active joints).
    grader : GraderModel
        Safety grader (``evaluator()``, ``threshold``).
    friction_model : FrictionModel or None
        Identified ``F_hat`` used by the controller and the observer; None: the plant
        file's ``[model.friction]`` (factory calibration).
    patient : Patient, or callable(repetition) -> Patient
        The wearer (``segments``, ``attach``, ``torque_l``, optional ``sensor_faults``).
    repetitions : int
    seed : int
        Sensor-noise seed; repetition r uses ``seed + r``.
    band_k : float
        Safe band ``mu +- band_k sigma``.
    mpc_config : MPCConfig, optional
        Default: ``MPCConfig(dt=1/mpc_rate_hz, q_min/q_max = range minus margin,
        v_max = brake threshold)``.
    mpc_solver : str
    mpc_rate_hz, log_rate_hz : float, Hz
        Must divide 1 / dt.
    weighting : WeightingFunction, optional (paper defaults)
    impedance : ImpedanceParams, optional (paper C_d, K_d; cascade law)
    limits : SafetyLimits, optional (from ``params``)
    progress : callable(done, total), optional
        Called after each repetition.
    settle : float, s
        Time after the ProMP mean duration.
    band_tol : float, rad
        Tolerance of ``mpc_in_band``.
    adjust : bool
        False: no MPC, the reference is the ProMP mean itself
        (:class:`PassThroughAdjuster`; the score and ``w`` are still evaluated at the MPC
        rate). A baseline for comparisons.
    band_clamp : bool
        Keep the adjusted reference inside the ProMP position band at every 1 kHz tick, a
        safety net under the MPC's soft band constraint (the MPC's own band slack is logged
        in ``mpc_q_slack``): a barrier bounds the velocity of q_d towards a band edge,
        relative to the edge's own velocity, by ``min(sqrt(2 a_max g), g /
        band_barrier_s)`` at a gap ``g`` (``a_max`` the MPC's acceleration bound): q_d
        brakes at most at ``a_max`` onto a moving edge, then approaches it exponentially,
        never crosses it, and its velocity stays continuous. (The MPC constrains steps 2,
        4, 8, ... of its horizon; between those, with its input held for 10 ms, q_d can
        cross the edge. The earlier projection onto the band set q_d' to the reference
        velocity there: a 0.40 rad/s step in one tick on damped-elbow with a torque-only
        grader, measured.) With or without the barrier, ``|q_d'|`` never exceeds the
        MPC's ``v_max`` (safety before the band: q_d would leave an edge that moves faster
        than that). An edge q_d is outside of bounds nothing; q_d outside the band at an
        MPC tick (a safe hold released outside it, or that cap) returns to the ProMP
        reference (:func:`_return_to`, in place of the MPC's input; those ticks keep the
        QP's status) until it is within ``band_tol`` of the band at an MPC tick, logged as
        ``band_return`` / ``band_return_end`` events.
    band_barrier_s : float, s
        Time constant of that barrier at the edge (> dt).
    timing : bool
        Record per-tick wall times of physics, observer, supervisor, grader, MPC,
        controller (``RepetitionLog.timing``).
    stop_s : float
        Deceleration time of the reference after ``duration_mean`` (s, ``0 <= stop_s <=
        settle``; see :func:`_promp_tables`). 0: the reference velocity steps to zero
        (the ProMP mean does not end at rest: ~25 Nm impedance-error spike, measured).

    torque_coupling : float
        Gain on the impedance path of the score model given to the MPC: the score gradient
        w.r.t. the reference position is ``df/dq - torque_coupling * w K_d df/dtau``
        (eq. 9 with ``tau_e`` from eq. 18: a reference step ``dq_d`` changes the
        interaction torque by ``-w K_d dq_d``; the ``w C_d`` path of the reference
        velocity enters as the score row of ``B``, ``-w C_d df/dtau``, see
        :func:`exocli.mpc.build_qp`'s ``dfdqd``). 1 (default): the adjuster lowers the
        score by yielding to the patient. 0: eq. 9 as printed (``df/dq`` only, the torque
        an exogenous drift): measured on damped-elbow (one repetition, seed 1, the
        default MPC settings) the adjustment then barely moves (0.1-0.3 deg RMS from the
        plan) and mean |tau_e| is 7.62 Nm, against 6.86 Nm with 1 and 7.68 Nm with the
        MPC off.
    mpc_warm_start : bool
        True (default): the persistent proxsuite problem is warm-started from the previous
        tick's result; False: solved cold every tick (``NO_INITIAL_GUESS``). proxsuite's
        dense AVX2 build gives results that differ in their last bits from run to run
        (1e-18 on a fresh problem with the same data: its vectorised sums depend on memory
        alignment) and the closed loop amplified that (two runs of one seeded session
        diverged from 0.06-4.7 s on, measured); the MPC's active-set polish
        (``MPCConfig.polish``) and the acceleration quantised to 1e-6 rad/s^2 make seeded
        sessions reproducible (repeated runs identical, warm and cold alike, with the
        same result). Measured on damped-elbow (one repetition, seed 1), solve incl.
        polish: warm median 0.89 / p99 5.8 ms, cold 1.25 / 5.0 ms.
    score_filter_s : float
        Time constant (s) of the first-order filter on the score and gradient the MPC
        sees (``w`` uses the raw score). The MPC's score state is the log-compressed
        ``s_hat = b (1 + 2 ln((s + b) / 2b))`` (``b`` = the MPC's ``s_max``): equal to ``s``
        with unit slope at the bound, and its gradient ``2b / (s + b) * ds`` stays of the
        bound's order when ``s`` is far above it (the score reaches 10^3 on damped-elbow,
        where its linearisation means nothing). The score's reference (eq. 11: 0) is
        ``s_hat(0) = b (1 - 2 ln 2)``.
    observer : dict, optional
        Keyword arguments of :class:`~exocli.observer.InteractionObserver` (``cutoff_hz``,
        ``lead``, ``prototype``, ...); default: its defaults, the estimator every recording
        and session uses (the grader's torque input).

    Returns
    -------
    SessionLog
    """
    names = tuple(params.active_names)
    if tuple(promp.joint_names) != names or tuple(grader.joint_names) != names:
        raise ParameterError(f"ProMP joints {tuple(promp.joint_names)} / grader joints "
                             f"{tuple(grader.joint_names)} must equal the plant's {names}")
    if repetitions < 1:
        raise ParameterError("repetitions must be >= 1")
    dt = float(params.dt)
    mpc_every = int(round(1.0 / (mpc_rate_hz * dt)))
    log_every = int(round(1.0 / (log_rate_hz * dt)))
    if mpc_every < 1 or abs(mpc_every * mpc_rate_hz * dt - 1.0) > 1e-9:
        raise ParameterError(f"mpc_rate_hz {mpc_rate_hz} must divide the {1 / dt:g} Hz loop")
    if log_every < 1 or abs(log_every * log_rate_hz * dt - 1.0) > 1e-9:
        raise ParameterError(f"log_rate_hz {log_rate_hz} must divide the {1 / dt:g} Hz loop")
    n = len(names)
    weighting = weighting or WeightingFunction()
    imp = impedance or ImpedanceParams()
    limits = limits or SafetyLimits.from_params(params)
    if friction_model is None:
        friction_model = FrictionModel(names, params.model_friction, params.model.friction_eps)
    if adjust:
        cfg = mpc_config or session_mpc_config(mpc_rate_hz, limits)
        if abs(cfg.dt - mpc_every * dt) > 1e-12:
            raise ParameterError(f"MPC dt {cfg.dt} s must equal 1 / mpc_rate_hz")
        adjuster: Any = TrajectoryAdjuster(cfg, n, solver=mpc_solver,
                                           warm_start=mpc_warm_start)
        horizon = cfg.horizon
    else:
        cfg = None
        adjuster = PassThroughAdjuster(n, mpc_every * dt)
        horizon = 1
    D = float(promp.duration_mean)
    n_ref = int(round((D + settle) / dt)) + 1
    if not (math.isfinite(band_barrier_s) and band_barrier_s > dt):
        raise ParameterError(f"band_barrier_s {band_barrier_s} must be larger than the "
                             f"control period {dt} s")
    if not (math.isfinite(stop_s) and 0.0 <= stop_s <= settle):
        raise ParameterError(f"stop_s {stop_s} must be in [0, settle = {settle}] s")
    tab = _promp_tables(promp, n_ref + (horizon + 1) * mpc_every + 1, dt, band_k, stop_s)
    tq, tqd, tqdd = tab["q"].tolist(), tab["qd"].tolist(), tab["qdd"].tolist()
    tlo, thi = tab["lo"], tab["hi"]
    tlo_l, thi_l = tlo.tolist(), thi.tolist()
    w_hi = weighting.bounds[1]
    cd = np.broadcast_to(np.asarray(imp.damping, dtype=float), (n,))
    kd = np.broadcast_to(np.asarray(imp.stiffness, dtype=float), (n,))

    plant = ExoPlant(params, seed=seed)
    model = RobotModel(params)
    observer = InteractionObserver(model, friction_model, **(observer or {}))
    vel = None if imp.velocity_filter_hz is None else VelocityFilter(imp.velocity_filter_hz)
    sea = SeaTorqueController.from_params(params, bandwidth_hz=imp.sea_bandwidth_hz,
                                          damping=imp.sea_damping)
    ctrl = ImpedanceController(model, friction_model, sea, imp, weighting)
    sup = SafetySupervisor(limits, params.stiffness)
    ev = grader.evaluator()
    lo_true, hi_true = params.lower.tolist(), params.upper.tolist()
    vlim_true = params.velocity_limit.tolist()
    logs: list[RepetitionLog] = []
    try:
        for rep in range(repetitions):
            person = patient(rep) if callable(patient) and not hasattr(patient, "torque_l") \
                else patient
            logs.append(_run_repetition(
                rep, plant, model, observer, vel, ctrl, sup, adjuster, ev, weighting, person,
                tab=(tq, tqd, tqdd, tlo, thi, tlo_l, thi_l, tab["q"], tab["qd"]),
                n_ref=n_ref, dt=dt, mpc_every=mpc_every, log_every=log_every,
                horizon=horizon, seed=seed + rep, w_hi=w_hi, cd=cd, kd=kd, imp=imp,
                band_tol=band_tol, band_clamp=band_clamp,
                truth_limits=(lo_true, hi_true, vlim_true),
                names=names, timing=timing,
                torque_coupling=torque_coupling, score_filter_s=score_filter_s,
                barrier_s=band_barrier_s,
                score_threshold=float(getattr(grader, "threshold", math.inf))))
            if progress is not None:
                progress(rep + 1, repetitions)
    finally:
        plant.close()
        model.close()
    info = {
        "patient": getattr(getattr(patient, "profile", None), "name", type(patient).__name__),
        "repetitions": repetitions, "seed": seed, "band_k": band_k,
        "mpc": "exocli.mpc.TrajectoryAdjuster" if isinstance(adjuster, TrajectoryAdjuster)
        else "passthrough",
        "mpc_solver": mpc_solver, "mpc_rate_hz": mpc_rate_hz, "log_rate_hz": log_rate_hz,
        "law": imp.law, "duration_mean_s": D, "band_tol": band_tol,
        "score_threshold": float(getattr(grader, "threshold", math.inf)),
        "band_clamp": band_clamp, "band_barrier_s": band_barrier_s, "settle_s": settle,
        "weighting": {"l1": weighting.l1, "m": weighting.m, "h": weighting.h,
                      "l2": weighting.l2},
    }
    return SessionLog(repetitions=logs, joint_names=names, info=info)


def _run_repetition(rep: int, plant: ExoPlant, model: RobotModel,
                    observer: InteractionObserver, vel: VelocityFilter | None,
                    ctrl: ImpedanceController,
                    sup: SafetySupervisor, adjuster: Any, ev: Any,
                    weighting: WeightingFunction, patient: Any, *, tab: tuple,
                    n_ref: int, dt: float, mpc_every: int, log_every: int, horizon: int,
                    seed: int, w_hi: float, cd: np.ndarray, kd: np.ndarray,
                    imp: ImpedanceParams, band_tol: float, band_clamp: bool,
                    truth_limits: tuple[list[float], list[float], list[float]],
                    names: tuple[str, ...], timing: bool,
                    torque_coupling: float = 1.0, score_filter_s: float = 0.05,
                    barrier_s: float = 0.01, score_threshold: float = math.inf
                    ) -> RepetitionLog:
    """One repetition of :func:`run_session` (the 1 kHz loop)."""
    tq, tqd, tqdd, tlo, thi, tlo_l, thi_l, tq_a, tqd_a = tab  # lists (1 kHz) and arrays
    steps = np.arange(1, horizon + 1) * mpc_every
    last = len(tq) - 1
    n = len(names)
    perf = time.perf_counter
    plant.set_wearer(patient.segments)
    patient.attach(plant.wearer_arm())
    q0 = np.array(tq[0])
    plant.reset(q0, sea_torque=model.gravity(q0), seed=seed)
    observer.reset()
    if vel is not None:
        vel.reset()
    ctrl.reset()
    sup.reset()
    adjuster.reset()
    passthrough = isinstance(adjuster, PassThroughAdjuster)
    faults_fn = getattr(patient, "sensor_faults", None)
    has_faults = faults_fn is not None and bool(getattr(patient, "_dropouts", True))
    l1, m_w, h_w, l2 = weighting.l1, weighting.m, weighting.h, weighting.l2
    max_ticks = 2 * n_ref + 1
    m_log = max_ticks // log_every + 2
    buf = {k: np.full((m_log, n), np.nan) for k in _ARRAY_FIELDS}
    sat_log = np.zeros((m_log, n), dtype=bool)
    hold_log = np.zeros(m_log, dtype=bool)
    s_log, w_log, t_log, tr_log = (np.zeros(m_log) for _ in range(4))
    mpc_t: list[float] = []
    mpc_status: list[str] = []
    mpc_us: list[float] = []
    mpc_build: list[float] = []
    mpc_inb: list[bool] = []
    mpc_exc: list[float] = []
    mpc_s: list[float] = []
    mpc_qs: list[float] = []
    mpc_events: list[dict[str, Any]] = []
    tim = {k: [] for k in ("physics", "observer", "supervisor", "grader", "mpc",
                           "controller", "patient", "tick")} if timing else None
    q_d = list(tq[0])
    qd_d = list(tqd[0])
    qdd_d = [0.0] * n
    q_n, qd_n = [0.0] * n, [0.0] * n  # the reference state one tick on
    u_a = [0.0] * n
    kr = 0  # reference tick (frozen during a hold)
    s = 0.0
    w = float(weighting(0.0))
    te_prev: list[float] | None = None
    k_prev = 0  # the tick of te_prev
    tau_rate = np.zeros(n)
    s_f: float | None = None  # the MPC's filtered score and reference gradient
    g_f = h_f = np.zeros(n)
    a_f = 1.0 - math.exp(-mpc_every * dt / score_filter_s) if score_filter_s > 0 else 1.0
    cfg = getattr(adjuster, "config", None)  # None: no MPC (the ProMP mean itself)
    barrier_a = np.broadcast_to(np.asarray(getattr(cfg, "a_max", 10.0), dtype=float),
                                (n,)).tolist()
    s_mpc_max = float(getattr(cfg, "s_max", 5.0))
    vcap = [math.inf] * n if cfg is None else cfg.limits(n)[2].tolist()  # |q_d'| bound
    # the first tick's reference is clamped and capped as every later one
    sup.clamp_reference_l(0.0, q_d, qd_d, qdd_d)
    qd_d = [max(-c, min(c, v)) for v, c in zip(qd_d, vcap, strict=True)]
    # the score reference of eq. 11 (s = 0) in the MPC's compressed score: s_hat(0), not 0
    # (s_hat = 0 is s = 0.21 b, which the cost pulled the safe region's lower scores up to)
    s_ref = _compressed_score(0.0, s_mpc_max)[0]
    frozen_val: dict[int, float] = {}
    was_holding = False
    returning = False  # q_d on its way back into the band
    return_t = 0.0
    force_mpc = True
    row = 0
    lo_t, hi_t, vl_t = truth_limits
    worst_range = 0.0
    worst_v = 0.0
    plant_sat = False
    max_u = 0.0
    step_l, measure_l = plant.step_l, plant.measure_l
    obs_l, ctrl_l = observer.update_l, ctrl.update_l
    vel_l = None if vel is None else vel.update_l
    torque_l = patient.torque_l
    k = 0
    for k in range(max_ticks):
        t = k * dt
        t0 = perf() if timing else 0.0
        mq, mqd, mtau, mth, mthd = measure_l()
        qraw, qdraw = mq, mqd
        if has_faults:
            faults = faults_fn(t)
            if faults:
                qraw, qdraw = list(mq), list(mqd)
                for j, mode in faults:
                    if mode == "nan":
                        qraw[j] = qdraw[j] = math.nan
                    else:  # frozen: stuck at the reading when the fault began
                        qraw[j] = frozen_val.setdefault(j, mq[j])
                        qdraw[j] = 0.0
                active = {j for j, _ in faults}
                for j in list(frozen_val):
                    if j not in active:
                        del frozen_val[j]
            elif frozen_val:
                frozen_val.clear()
        qv, qdv = sup.check_l(t, qraw, qdraw, mtau, mth, mthd)
        t1 = perf() if timing else 0.0
        te = obs_l(qv, qdv, mtau, dt)
        qdc = qdv if vel is None else vel_l(qv, dt)  # the impedance loop's velocity
        t2 = perf() if timing else 0.0
        tg = tm = 0.0
        holding = sup.holding
        if holding:
            if not was_holding:
                hp = sup.hold_pose
                q_d = list(hp) if hp is not None else list(qv)
            qd_d = [0.0] * n
            qdd_d = [0.0] * n
            w = w_hi
            sup.clamp_reference_l(t, q_d, qd_d, qdd_d)
        else:
            if was_holding:  # resume from the hold pose, at rest, with a fresh MPC solve
                qd_d = [0.0] * n
                force_mpc = True
                te_prev = None
                tau_rate = np.zeros(n)  # no rate from before the hold
            if passthrough:  # the ProMP mean itself, at this tick's clock
                kk = min(kr, last)
                q_d, qd_d, qdd_d = list(tq[kk]), list(tqd[kk]), list(tqdd[kk])
                sup.clamp_reference_l(t, q_d, qd_d, qdd_d)
            if force_mpc or kr % mpc_every == 0:
                force_mpc = False
                ta = perf()
                s, ds_dq, _ds_dqd, ds_dtau = ev(qv, qdv, te)
                w = l1 * math.tanh(-s / m_w + h_w) + l2  # eq. 19
                if te_prev is not None:  # low-passed rate of tau_e_hat for eq. 9's drift
                    tau_rate = 0.7 * tau_rate + 0.3 * (np.asarray(te) - te_prev) / (
                        (k - k_prev) * dt)  # mpc_every ticks, fewer right after a hold
                te_prev, k_prev = np.asarray(te), k
                # the MPC's score: low-passed (the per-sample score and its gradient are
                # noisy: unfiltered they made the adjustment chatter at ~2 Hz, measured)
                # and log-compressed (s_hat, see run_session's doc)
                gt = (w * torque_coupling) * np.asarray(ds_dtau)
                g_raw = np.asarray(ds_dq) - kd * gt
                h_raw = -cd * gt
                if s_f is None:
                    s_f, g_f, h_f = s, g_raw, h_raw
                else:
                    s_f += a_f * (s - s_f)
                    g_f = g_f + a_f * (g_raw - g_f)
                    h_f = h_f + a_f * (h_raw - h_f)
                s_hat, comp = _compressed_score(s_f, s_mpc_max)
                g_ref, h_ref = g_f * comp, h_f * comp
                tb = perf()
                idx = np.minimum(kr + steps, last)
                x0 = np.array([s_hat, *q_d, *qd_d])
                xr = np.empty((horizon, 2 * n + 1))  # the MPC reference [0, q, q'] (eq. 11)
                xr[:, 0] = s_ref
                xr[:, 1:1 + n] = tq_a[idx]
                xr[:, 1 + n:] = tqd_a[idx]
                c = score_drift(np.asarray(ds_dtau) * comp, tau_rate, mpc_every * dt)
                res = adjuster.step(x0, xr, tlo[idx], thi[idx], g_ref, c=c,
                                    **({"dfdqd": h_ref} if torque_coupling else {}))
                if passthrough:
                    res.status = "passthrough"

                # quantised to 1e-6 rad/s^2 (far below the solver's accuracy): with the
                # active-set polish, a seeded session is reproducible (mpc_warm_start doc)
                u_a = (np.round(np.asarray(res.u0, dtype=float) * 1e6) / 1e6).tolist()
                lo_k, hi_k = tlo_l[kr], thi_l[kr]
                exc = max(max(lo_k[i] - q_d[i], q_d[i] - hi_k[i]) for i in range(n))
                # q_d outside the band at an MPC tick (a hold released outside it, or the
                # velocity cap below leaving a faster edge): back to the ProMP reference
                # until inside (the MPC's soft band rows gave way to the score there and kept
                # q_d outside for 0.5 s after a hold, measured); one event per episode
                if not passthrough:
                    if exc > band_tol and not returning:
                        returning, return_t = True, t
                        mpc_events.append({
                            "t": round(t, 6), "kind": "band_return", "joint": None,
                            "detail": f"adjusted reference {1e3 * exc:.1f} mrad outside the "
                                      "band" + (" after the hold" if was_holding else "")
                                      + ": back to the ProMP reference (critically damped, "
                                      "|q_d''| <= a_max)"})
                    elif returning and exc <= band_tol:
                        returning = False
                        mpc_events.append({
                            "t": round(t, 6), "kind": "band_return_end", "joint": None,
                            "detail": f"adjusted reference inside the band again after "
                                      f"{t - return_t:.2f} s"})
                # a failed solve (its own u0 = 0 would coast on) or the return: towards the
                # ProMP reference of this tick's clock (the state's)
                if res.status == "fallback" or returning:
                    u_a = _return_to(q_d, qd_d, tq[kr], tqd[kr], tqdd[kr], barrier_a)
                tc = perf()
                tg, tm = tb - ta, tc - tb
                mpc_t.append(t)
                mpc_status.append(res.status)
                mpc_us.append(float(res.solve_time_us))
                mpc_build.append(float(getattr(res, "build_time_us", 0.0)))
                mpc_inb.append(exc <= band_tol)
                mpc_exc.append(max(exc, 0.0))
                mpc_s.append(s)
                mpc_qs.append(float(getattr(res, "q_slack", 0.0)))
                if res.status == "fallback":
                    mpc_events.append({"t": round(t, 6), "kind": "mpc_fallback",
                                       "joint": None,
                                       "detail": str(getattr(res, "message", ""))})
            # The controller of this tick gets the reference at the clock kr (the time of
            # this tick's measurement) and the acceleration that carries it to kr + 1; the
            # state at kr + 1 is computed here and taken on after the plant step.
            if not passthrough:  # q_d'' = u_a between MPC ticks (semi-implicit Euler at 1 kHz)
                kb = min(kr + 1, last)
                blo, bhi, blo0, bhi0 = tlo_l[kb], thi_l[kb], tlo_l[kr], thi_l[kr]
                for i in range(n):
                    a = u_a[i]
                    v = qd_d[i] + a * dt
                    if band_clamp:  # the band barrier (see run_session's doc)
                        vb = band_barrier(v, q_d[i], blo0[i], bhi0[i], blo[i], bhi[i], dt,
                                          barrier_a[i], barrier_s)
                        if vb != v:
                            v = vb
                            a = (v - qd_d[i]) / dt
                    if v > vcap[i] or v < -vcap[i]:  # the MPC's velocity bound, every tick
                        v = vcap[i] if v > 0.0 else -vcap[i]
                        a = (v - qd_d[i]) / dt
                    q_n[i] = q_d[i] + v * dt
                    qd_n[i] = v
                    qdd_d[i] = a
                # the range clamp acts on the state the step reaches and zeroes the
                # acceleration of this step where it points further out
                sup.clamp_reference_l(t, q_n, qd_n, qdd_d)
        was_holding = holding
        t3 = perf() if timing else 0.0
        u = ctrl_l(qv, qdc, mtau, mthd, q_d, qd_d, qdd_d, te, w,
                   qd_ff=None if vel is None else qdv)
        u = sup.limit_command_l(t, u)
        t4 = perf() if timing else 0.0
        tau_h = torque_l(t, plant._q, plant._qd)
        t5 = perf() if timing else 0.0
        if k % log_every == 0:
            tr = plant.truth()
            kk = min(kr, last)
            t_log[row] = t
            tr_log[row] = kk * dt
            for name, val in (("q", qv), ("qd", qdv), ("qd_ctrl", qdc), ("q_raw", qraw),
                              ("q_true", tr.q),
                              ("qd_true", tr.qd), ("tau_sea", mtau), ("tau_e_hat", te),
                              ("tau_e_true", tr.tau_e), ("u", u), ("q_ref", tq[kk]),
                              ("qd_ref", tqd[kk]), ("q_d", q_d), ("qd_d", qd_d),
                              ("band_lo", tlo_l[kk]), ("band_hi", thi_l[kk])):
                buf[name][row] = val
            sat_log[row] = sup.limited
            hold_log[row] = holding
            s_log[row] = s
            w_log[row] = w
            row += 1
        step_l(u, tau_h)
        t6 = perf() if timing else 0.0
        if not holding:  # the reference clock advances (frozen during a hold)
            if not passthrough:
                q_d, q_n = q_n, q_d
                qd_d, qd_n = qd_n, qd_d
            kr += 1
        # truth limits at every tick
        pq, pqd = plant._q, plant._qd
        for i in range(n):
            e = max(lo_t[i] - pq[i], pq[i] - hi_t[i])
            if e > worst_range:
                worst_range = e
            r = abs(pqd[i]) / vl_t[i]
            if r > worst_v:
                worst_v = r
            a = abs(u[i])
            if a > max_u:
                max_u = a
        if any(plant._sat):
            plant_sat = True
        if timing:
            tim["physics"].append(t6 - t5)
            tim["observer"].append(t2 - t1)
            tim["supervisor"].append(t1 - t0)
            tim["grader"].append(tg)
            tim["mpc"].append(tm)
            tim["controller"].append(t4 - t3)
            tim["patient"].append(t5 - t4)
            tim["tick"].append(t6 - t0)
        if kr >= n_ref and not holding:
            break
    patient.attach(None)
    m = row
    sat_arr = sat_log[:m]
    arrays = {k_: v[:m] for k_, v in buf.items()}
    w_arr = w_log[:m]
    arrays["impedance_error"] = impedance_error(
        arrays["q"], arrays["qd_ctrl"], arrays["q_d"], arrays["qd_d"], arrays["tau_e_hat"], w_arr,
        ImpedanceParams(damping=tuple(cd), stiffness=tuple(kd)))
    ie_true = impedance_error(
        arrays["q_true"], arrays["qd_true"], arrays["q_d"], arrays["qd_d"],
        arrays["tau_e_true"], w_arr, ImpedanceParams(damping=tuple(cd), stiffness=tuple(kd)))
    mpc_events += score_episodes(mpc_t, mpc_s, score_threshold)
    events = sorted(sup.events + mpc_events, key=lambda e: e["t"])
    return RepetitionLog(
        t=t_log[:m], t_ref=tr_log[:m], saturated=sat_arr, s=s_log[:m], w=w_arr,
        hold=hold_log[:m], mpc_t=np.array(mpc_t), mpc_status=mpc_status,
        mpc_time_us=np.array(mpc_us), mpc_build_us=np.array(mpc_build),
        mpc_in_band=np.array(mpc_inb, dtype=bool), mpc_band_excess=np.array(mpc_exc),
        mpc_s=np.array(mpc_s), mpc_q_slack=np.array(mpc_qs), events=events,
        joint_names=names, repetition=rep,
        truth_max={"range_excess_rad": float(worst_range), "velocity_ratio": float(worst_v),
                   "max_abs_u_nm": float(max_u), "plant_saturated": bool(plant_sat),
                   "ticks": int(k + 1)},
        timing=None if tim is None else {k_: np.array(v) * 1e6 for k_, v in tim.items()},
        impedance_error_true=ie_true, **arrays)
