"""A closed-loop therapy session with a simulated wearer (paper sections III-IV).

:func:`run_session` builds the online method of :mod:`exocli.runtime` (a
:class:`~exocli.runtime.Planner` at the MPC rate and a :class:`~exocli.runtime.Controller`
at 1 kHz) and runs it on the simulated robot of :mod:`exocli.sim.loop`, one repetition per
wearer trial; the planner can also be a remote one (``exo serve``, :mod:`exocli.runtime.
service`). The results are a :class:`SessionLog` of :class:`RepetitionLog` samples.

Until the first hold the reference clock of every logged sample equals its physical time
(a hold freezes the clock: after it ``t_ref`` lags ``t`` by the hold's length). Logs are
sampled every ``1000 / log_rate_hz`` ticks; the planner is logged at every planner tick.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from exocli.errors import ParameterError
from exocli.friction import FrictionModel
from exocli.promp import planned_samples
from exocli.runtime import (
    Controller,
    Planner,
    PlanSource,
    Robot,
    RuntimeConfig,
    reference_tables,
    session_mpc_config,
)
from exocli.runtime.reference import SETTLE_S
from exocli.safety import SafetyLimits
from exocli.sim.loop import run_repetition
from exocli.sim.plant import ExoPlant, RobotModel

__all__ = ["SETTLE_S", "RepetitionLog", "SessionLog", "quick_models", "run_session",
           "score_episodes", "session_mpc_config", "session_config"]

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
        ``C_d (q' - q_d') + K_d (q - q_d) - tau_e_hat / w`` (eq. 16, Fig. 7), from the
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
        K_d (q_true - q_d) - tau_e_true / w`` (what eq. 16 means physically; the measured
        one above also contains the velocity-filter lag/noise and the observer error).
    qd_ctrl : ndarray, shape (m, n), rad/s, or None
        The link velocity the impedance controller used: the
        :class:`~exocli.observer.VelocityFilter` of ``ImpedanceParams.velocity_filter_hz``
        (``qd`` itself when that is None).
    score_forecast : ndarray, shape (k, 5), or None
        Per solved MPC tick: time, reference clock, lead (s), the MPC's compressed score
        ``s_hat`` and its prediction of ``s_hat`` one lead later
        (``Planner.score_forecast``; None with a remote planner).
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
    score_forecast: np.ndarray | None = None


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
    score above ``threshold`` (and w raised, eq. 17). Each episode (score samples above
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


def session_config(params: Any, **settings: Any) -> RuntimeConfig:
    """The runtime settings of a simulated session on the plant ``params``.

    Parameters
    ----------
    params : PlantParams -- the simulated robot (its limits, control period)
    **settings
        :class:`~exocli.runtime.RuntimeConfig` fields to change (``adjust``, ``band_k``,
        ``mpc``, ``mpc_solver``, ``impedance``, ``weighting``, ``observer``, ...).
    """
    limits = settings.pop("limits", None) or SafetyLimits.from_params(params)
    return RuntimeConfig(limits=limits, dt=float(params.dt)).with_overrides(**settings)


def run_session(params: Any, promp: Any, grader: Any, friction_model: FrictionModel | None,
                patient: Any, *, repetitions: int = 1, seed: int = 0,
                config: RuntimeConfig | None = None, log_rate_hz: float = 100.0,
                progress: Callable[[int, int], object] | None = None, timing: bool = False,
                planner: PlanSource | None = None,
                on_sample: Callable[[dict[str, Any]], None] | None = None,
                **settings: Any) -> SessionLog:
    """Run a closed-loop session on the simulated robot and return its log.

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
    config : RuntimeConfig, optional
        The online method's settings; default :func:`session_config` of ``params``.
    log_rate_hz : float, Hz
        Logged samples per second (must divide the control rate).
    progress : callable(done, total), optional
        Called after each repetition.
    timing : bool
        Record per-tick wall times (us) of the controller, grader, MPC, wearer and physics
        (``RepetitionLog.timing``).
    planner : PlanSource, optional
        Where the controller's plans come from; default a :class:`~exocli.runtime.Planner`
        in this process (a :class:`~exocli.runtime.service.RemotePlanner` talks to ``exo
        serve``).
    on_sample : callable(dict), optional
        Called with each logged row's values (:func:`~exocli.sim.loop.run_repetition`).
    **settings
        RuntimeConfig fields changed from ``config`` (e.g. ``adjust=False``: the ProMP
        mean itself, a baseline for comparisons).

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
    cfg = (session_config(params, **settings) if config is None
           else config.with_overrides(**settings))
    log_every = int(round(1.0 / (log_rate_hz * cfg.dt)))
    if log_every < 1 or abs(log_every * log_rate_hz * cfg.dt - 1.0) > 1e-9:
        raise ParameterError(f"log_rate_hz {log_rate_hz} must divide the {1 / cfg.dt:g} Hz "
                             "loop")
    if friction_model is None:
        friction_model = FrictionModel(names, params.model_friction, params.model.friction_eps)
    plant = ExoPlant(params, seed=seed)
    model = RobotModel(params)
    robot = Robot(model=model, friction=friction_model, stiffness=tuple(params.stiffness),
                  motor_inertia=tuple(params.motor_inertia))
    if planner is None:  # in process: the controller checks on the planner's own tables
        local = Planner(promp, grader, cfg)
        controller = Controller(robot, cfg, local.tables, local)
    else:
        controller = Controller(robot, cfg, reference_tables(promp, cfg), planner)
    threshold = float(getattr(grader, "threshold", math.inf))
    logs: list[RepetitionLog] = []
    try:
        for rep in range(repetitions):
            person = patient(rep) if callable(patient) and not hasattr(patient, "torque_l") \
                else patient
            fields_ = run_repetition(plant, controller, person, repetition=rep,
                                     seed=seed + rep, log_every=log_every, timing=timing,
                                     on_sample=on_sample)
            fc = getattr(controller.planner, "score_forecast", None)
            fields_["score_forecast"] = None if fc is None else np.array(fc, dtype=float)
            fields_["events"] = sorted(fields_["events"] + score_episodes(
                fields_["mpc_t"], fields_["mpc_s"], threshold), key=lambda e: e["t"])
            logs.append(RepetitionLog(joint_names=names, **fields_))
            if progress is not None:
                progress(rep + 1, repetitions)
    finally:
        plant.close()
        model.close()
    w = cfg.weighting
    info = {
        "patient": getattr(getattr(patient, "profile", None), "name", type(patient).__name__),
        "repetitions": repetitions, "seed": seed, "band_k": cfg.band_k,
        "mpc": ("remote" if planner is not None else
                "exocli.mpc.TrajectoryAdjuster" if cfg.adjust else "passthrough"),
        "mpc_solver": cfg.mpc_solver, "mpc_rate_hz": cfg.mpc_rate_hz,
        "log_rate_hz": log_rate_hz, "law": "cascade",
        "duration_mean_s": float(promp.duration_mean), "band_tol": cfg.band_tol,
        "score_threshold": threshold, "band_clamp": cfg.band_clamp,
        "band_barrier_s": cfg.band_barrier_s, "settle_s": cfg.settle_s,
        "weighting": {"l1": w.l1, "m": w.m, "h": w.h, "l2": w.l2},
    }
    return SessionLog(repetitions=logs, joint_names=names, info=info)
