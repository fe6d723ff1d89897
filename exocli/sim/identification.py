"""Disturbance learning on the simulated plant (paper section IV, eq. 15; Table II, Figs. 5-6).

The robot, with NO wearer (``tau_e = 0``), tracks a repeated persistently exciting
reference ``q_f(t)`` with :class:`~exocli.control.TrackingController` while a friction law
(default :class:`~exocli.friction.PredictionErrorFrictionLaw`; the paper's eq. 15 is
:class:`~exocli.friction.AdaptiveFrictionLaw`) learns ``psi_hat``; the controller
compensates the current estimate ``F_hat = Y psi_hat`` at every tick. Then the same
reference is run once more with the learned compensation and once without any friction
compensation (Figs. 5-6: 0.034 vs 0.068 rad).

The identification never reads the plant's true friction: comparisons with the truth
belong to tests and benchmarks.

Convergence test (on the friction CURVE, not on single parameters; docs/design.md,
section 'Disturbance learning'):
at the end of every ``check_every_periods``-th period the estimated curve ``F_hat_i(v)`` is
evaluated on ``n_grid`` velocities spanning the range the reference visits on joint i;
the change since the previous check is
``d_i = rms(F_hat_i - F_hat_i,prev) / max(rms(F_hat_i), floor_nm)``. The estimate has
settled when ``max_i d_i < tol`` at ``settle_checks`` consecutive checks (3). Checks are
taken at the same phase of the reference, so the in-period ripple of the estimate does not
count. A slow law changes little per period even far from convergence: ``tol`` must be
small compared with the law's per-period progress. Default ``tol`` = 5e-2 suits the default
:class:`~exocli.friction.PredictionErrorFrictionLaw`: it reaches its final curve within one
period, so the test fires at its earliest checks (``python benchmarks/bench_identify.py``
prints the convergence time on the default plant and reference).
For the gradient law (eq. 15) use ``tol`` ~1e-3 or run a fixed duration (``tol`` tiny).

``converged`` also needs the check run to work: a settled curve is reported converged only
when the tracking run with the learned compensation succeeded (``tracking_ok``): every
error finite, every joint's mean absolute error below :data:`TRACKING_FAIL_RAD` (0.15 rad,
8.6 deg: several times the error of a compensated plant that can follow the reference,
which ``python benchmarks/bench_identify.py`` prints, well below that of a plant whose
torque limit it exceeds), and the overall mean no larger than
:data:`TRACKING_WORSE_RATIO` (1.1)
times that of the uncompensated run plus 1 mrad (the learned compensation does not make
tracking worse). A settled curve that
fails this (a law that settled on a wrong curve, a reference the plant cannot follow) is
``converged = False`` with ``curve_settled = True``.

Default law and compensation: :class:`~exocli.friction.PredictionErrorFrictionLaw` (torque
residual ``tau_sea - ID``, see its doc for why) and ``friction_velocity="hybrid"`` (the
compensation ``F_hat`` at ``sgn(q_f') |q'|``, which cancels the falling part of the curve
instead of adding negative damping; see :class:`~exocli.control.TrackingController`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from exocli.control import SeaTorqueController, TrackingController
from exocli.errors import DataError, ParameterError
from exocli.friction import FrictionModel, PredictionErrorFrictionLaw
from exocli.sim.loop import SimulatedRobot
from exocli.sim.params import PlantParams
from exocli.sim.plant import ExoPlant, RobotModel

#: Largest per-joint mean absolute error (rad) of the compensated check run that still
#: counts as tracking (``IdentificationResult.tracking_ok``).
TRACKING_FAIL_RAD = 0.15
#: The compensated run's mean error may be at most this times the uncompensated one's
#: (plus 1 mrad) for ``tracking_ok``.
TRACKING_WORSE_RATIO = 1.1

#: Default tracking gain K_s (Nm s/rad): 5 per joint, the gain of the compensated tracking
#: run of ``identify_friction`` (``tests/test_friction_identification.py``
#: ``test_tracking_with_compensation_halves_error`` runs the default plant with it).
DEFAULT_K_S = 5.0


@dataclass
class IdentificationResult:
    """Outcome of :func:`identify_friction` (n joints, H log samples, m tracking samples).

    Attributes
    ----------
    joint_names : tuple of str, length n
    psi : ndarray, shape (n, 3)
        Final estimate ``(a, b, c)`` per joint (Nm, Nm s/rad, Nm s^2/rad^2), for
        ``tau_f_hat = -Y psi`` (eq. 14).
    eps : float, rad/s
        Smooth-sign width of the law's regressor (use it with ``psi``).
    converged : bool
        The curve test passed before ``duration_s`` ended (``curve_settled``) and the
        compensated check run tracked (``tracking_ok``; module doc).
    converged_at_s : float or None
        Simulated time (s) at which it passed.
    sim_time_s : float
        Simulated learning time, s.
    wall_time_s : float
        Wall-clock time of the whole call, s.
    periods : int
        Reference periods run while learning.
    history_t : ndarray, shape (H,), s
    history_psi : ndarray, shape (H, n, 3)
        Estimate at ``log_rate_hz``.
    check_t : ndarray, shape (C,), s
        Times of the convergence checks.
    curve_change : ndarray, shape (C, n)
        Relative RMS curve change per joint at each check (first row: change from zero).
    velocity_range : ndarray, shape (n, 2), rad/s
        Min and max of ``q_f'`` per joint (the velocities the reference visits).
    track_t : ndarray, shape (m,), s
    track_q_f : ndarray, shape (m, n), rad
        Reference of the two tracking runs.
    track_q_with, track_q_without : ndarray, shape (m, n), rad
        True joint angles with the learned compensation / without friction compensation.
    mae_with, mae_without : ndarray, shape (n,), rad
        Mean absolute tracking error per joint.
    mae_with_overall, mae_without_overall : float, rad
        Mean over joints and time.
    settings : dict
        Law, gains and test settings (JSON-able).
    curve_settled : bool
        The curve test passed before ``duration_s`` ended.
    tracking_ok : bool
        The compensated check run tracked (module doc).
    tracking_max_error_rad : float, rad
        Largest per-joint mean absolute error of the compensated check run (inf if not
        finite).
    """

    joint_names: tuple[str, ...]
    psi: np.ndarray
    eps: float
    converged: bool
    converged_at_s: float | None
    sim_time_s: float
    wall_time_s: float
    periods: int
    history_t: np.ndarray
    history_psi: np.ndarray
    check_t: np.ndarray
    curve_change: np.ndarray
    velocity_range: np.ndarray
    track_t: np.ndarray
    track_q_f: np.ndarray
    track_q_with: np.ndarray
    track_q_without: np.ndarray
    mae_with: np.ndarray
    mae_without: np.ndarray
    mae_with_overall: float
    mae_without_overall: float
    settings: dict[str, Any] = field(default_factory=dict)
    curve_settled: bool = False
    tracking_ok: bool = True
    tracking_max_error_rad: float = 0.0

    def friction_model(self) -> FrictionModel:
        """The identified friction as a :class:`FrictionModel`."""
        return FrictionModel(self.joint_names, self.psi, self.eps)

    def velocity_grid(self, n_grid: int = 101) -> np.ndarray:
        """Velocities spanning the visited range per joint, shape (n_grid, n), rad/s."""
        lo, hi = self.velocity_range[:, 0], self.velocity_range[:, 1]
        return lo[None, :] + np.linspace(0.0, 1.0, n_grid)[:, None] * (hi - lo)[None, :]


def _check_reference(params: PlantParams, q_f: np.ndarray, qd_f: np.ndarray,
                     qdd_f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = params.n_active
    arrs = []
    for name, x in (("q_f", q_f), ("qd_f", qd_f), ("qdd_f", qdd_f)):
        a = np.asarray(x, dtype=float)
        if a.ndim != 2 or a.shape[1] != n or a.shape[0] < 2:
            raise DataError(f"{name} must have shape (T, {n}) with T >= 2, got {a.shape}; "
                            "sample one period of the reference at the plant dt")
        if not np.all(np.isfinite(a)):
            raise DataError(f"{name} contains NaN or inf; fix the reference")
        arrs.append(a)
    if not (arrs[0].shape == arrs[1].shape == arrs[2].shape):
        raise DataError("q_f, qd_f and qdd_f must have the same shape")
    jump = np.abs(arrs[0][-1] - arrs[0][0]).max()
    if jump > 0.05:
        raise DataError(f"the reference is repeated but its end is {jump:.3f} rad from its "
                        "start; use one closed period (out and back)")
    lo, hi = params.lower, params.upper
    if np.any(arrs[0] < lo) or np.any(arrs[0] > hi):
        raise DataError("the reference leaves the joint range; keep q_f inside "
                        "[lower, upper] of the plant file")
    return arrs[0], arrs[1], arrs[2]


def _curves(law: Any, grid: np.ndarray) -> np.ndarray:
    """Estimated curve on the grid, shape (n_grid, n)."""
    return np.asarray(law.curve(grid), dtype=float)


def _track(plant: ExoPlant, ctl: TrackingController, qf: list, qdf: list, qddf: list,
           q0: np.ndarray, g0: np.ndarray, seed: int, every: int) -> np.ndarray:
    """Run one period of the reference; true q at every ``every``-th tick, (m, n)."""
    robot = SimulatedRobot(plant)
    robot.start(q0, qd0=np.array(qdf[0]), seed=seed, sea_torque=g0)
    rows = []
    upd = ctl.update_l
    for k in range(len(qf)):
        if k % every == 0:
            rows.append(list(plant.state_l()[0]))
        m = robot.read(k * plant.dt)
        robot.write(upd(m.q, m.qd, m.tau_sea, m.thetad, qf[k], qdf[k], qddf[k]), None,
                    check=False)
    return np.array(rows)


def identify_friction(params: PlantParams, q_f: np.ndarray, qd_f: np.ndarray,
                      qdd_f: np.ndarray, *, duration_s: float = 600.0, law: Any = None,
                      seed: int = 0, check_every_periods: int = 1, tol: float = 5e-2,
                      settle_checks: int = 3, floor_nm: float = 0.1, n_grid: int = 101,
                      k_s: float | np.ndarray = DEFAULT_K_S, sea_bandwidth_hz: float = 20.0,
                      log_rate_hz: float = 10.0, friction_velocity: str = "hybrid",
                      track_rate_hz: float = 100.0,
                      progress: Callable[[float], None] | None = None
                      ) -> IdentificationResult:
    """Learn the cable-drive friction (eq. 15) on the plant without a wearer.

    Parameters
    ----------
    params : PlantParams
        The plant (its true friction is simulated, never read).
    q_f, qd_f, qdd_f : ndarray, shape (T, n), rad, rad/s, rad/s^2
        One period of a persistently exciting reference sampled at ``params.dt``; it is
        repeated, so its end must meet its start.
    duration_s : float, s
        Longest learning time (simulated).
    law : PredictionErrorFrictionLaw, AdaptiveFrictionLaw or RecursiveLeastSquaresFrictionLaw
        Default ``PredictionErrorFrictionLaw(names)``; ``AdaptiveFrictionLaw`` (eq. 15) and
        ``RecursiveLeastSquaresFrictionLaw`` are accepted. It is reset before use and holds
        the final estimate afterwards.
    seed : int
        Sensor-noise seed (the tracking runs use ``seed + 1``).
    check_every_periods : int
        Convergence check every this many periods.
    tol : float
        Relative RMS curve change per check below which a check passes (module doc).
    settle_checks : int
        Consecutive passing checks needed (3).
    floor_nm : float, Nm
        Lower bound of the curve RMS in the relative change (a frictionless joint).
    n_grid : int
        Velocities per joint of the curve test.
    k_s : float or ndarray (n,), Nm s/rad
        Tracking feedback gain on ``s``. 20 suits a 1-DoF model of inertia 0.3 kg m^2
        with an ideal torque source (docs/design.md, section 'Disturbance learning'); on
        this plant (link inertias 0.02-0.24 kg m^2 behind a 20 Hz SEA torque loop) 20
        makes the SEA loop chatter (torque error > 10 Nm RMS), so the default is
        :data:`DEFAULT_K_S`.
    sea_bandwidth_hz : float, Hz
        Bandwidth of the SEA torque loop (:class:`SeaTorqueController`).
    log_rate_hz : float, Hz
        Rate of ``history_psi``.
    track_rate_hz : float, Hz
        Rate of the tracking-run logs.
    friction_velocity : {"hybrid", "desired", "measured"}
        Where the controller evaluates ``F_hat`` (:class:`TrackingController`), while
        learning and in the compensated tracking run. Default "hybrid".
    progress : callable(float), optional
        Called with the fraction of ``duration_s`` done, once per period.

    Returns
    -------
    IdentificationResult

    Raises
    ------
    DataError
        Bad reference (shape, NaN, not closed, outside the joint range).
    ParameterError
        Bad settings or a law for other joints.
    """
    wall0 = time.perf_counter()
    qf_a, qdf_a, qddf_a = _check_reference(params, q_f, qd_f, qdd_f)
    names = params.active_names
    n, dt = params.n_active, params.dt
    if law is None:
        law = PredictionErrorFrictionLaw(names)
    if tuple(getattr(law, "names", ())) != names:
        raise ParameterError(f"the friction law is for joints {getattr(law, 'names', None)}, "
                             f"the plant has {names}; build the law with the plant's names")
    for key, v in (("duration_s", duration_s), ("tol", tol), ("log_rate_hz", log_rate_hz),
                   ("track_rate_hz", track_rate_hz), ("floor_nm", floor_nm)):
        if not (v > 0 and np.isfinite(v)):
            raise ParameterError(f"{key} must be a positive number, got {v!r}")
    if check_every_periods < 1 or settle_checks < 1 or n_grid < 2:
        raise ParameterError("check_every_periods and settle_checks must be >= 1, n_grid >= 2")
    law.reset()
    T = qf_a.shape[0]
    qf, qdf, qddf = qf_a.tolist(), qdf_a.tolist(), qddf_a.tolist()
    vrange = np.stack([qdf_a.min(axis=0), qdf_a.max(axis=0)], axis=1)
    grid = vrange[:, 0][None, :] + np.linspace(0.0, 1.0, n_grid)[:, None] * (
        vrange[:, 1] - vrange[:, 0])[None, :]

    plant = ExoPlant(params, seed=seed)
    model = RobotModel(params)
    try:
        sea = SeaTorqueController.from_params(params, bandwidth_hz=sea_bandwidth_hz)
        ctl = TrackingController(model, sea, None, alpha=float(law.alpha), k_s=k_s,
                                 friction_velocity=friction_velocity)
        q0 = qf_a[0]
        g0 = model.gravity(q0)
        robot = SimulatedRobot(plant)
        robot.start(q0, qd0=qdf_a[0], seed=seed, sea_torque=g0)
        log_every = max(1, int(round(1.0 / (log_rate_hz * dt))))
        n_ticks = int(round(duration_s / dt))
        hist_t: list[float] = []
        hist_psi: list[np.ndarray] = []
        check_t: list[float] = []
        changes: list[np.ndarray] = []
        prev = np.zeros((n_grid, n))
        passed = 0
        converged_at: float | None = None
        torque_law = bool(getattr(law, "uses_torque", False))
        if torque_law:
            law.bind(model)
        upd_law = law.update_torque_l if torque_law else law.update_l
        curve_l, upd_ctl, fvel = law.curve_l, ctl.update_l, ctl.friction_velocity_l
        k = 0
        periods = 0
        while k < n_ticks:
            for j in range(min(T, n_ticks - k)):
                if (k + j) % log_every == 0:
                    hist_t.append((k + j) * dt)
                    hist_psi.append(np.array(law._psi))
                m = robot.read((k + j) * dt)
                mq, mqd, mtau, mthd = m.q, m.qd, m.tau_sea, m.thetad
                a, v, acc = qf[j], qdf[j], qddf[j]
                if torque_law:
                    upd_law(mq, mqd, mtau, dt)  # torque prediction error
                else:
                    upd_law(mq, mqd, a, v, dt)  # eq. 15
                robot.write(upd_ctl(mq, mqd, mtau, mthd, a, v, acc, curve_l(fvel(mqd, v))),
                            None, check=False)
            k += min(T, n_ticks - k)
            if k % T:
                break  # duration ended inside a period
            periods += 1
            if progress is not None:
                progress(min(1.0, k / n_ticks))
            if periods % check_every_periods == 0:
                cur = _curves(law, grid)
                rms = np.sqrt(np.mean(cur ** 2, axis=0))
                d = np.sqrt(np.mean((cur - prev) ** 2, axis=0)) / np.maximum(rms, floor_nm)
                check_t.append(k * dt)
                changes.append(d)
                prev = cur
                passed = passed + 1 if float(d.max()) < tol else 0
                if passed >= settle_checks:
                    converged_at = k * dt
                    break
        sim_time = k * dt
        psi = np.array(law.psi)
        hist_t.append(sim_time)
        hist_psi.append(psi.copy())

        every = max(1, int(round(1.0 / (track_rate_hz * dt))))
        learned = FrictionModel(names, psi, float(law.eps))
        ctl_with = TrackingController(model, sea, learned, alpha=float(law.alpha), k_s=k_s,
                                      friction_velocity=friction_velocity)
        ctl_without = TrackingController(model, sea, None, alpha=float(law.alpha), k_s=k_s)
        q_with = _track(plant, ctl_with, qf, qdf, qddf, q0, g0, seed + 1, every)
        q_without = _track(plant, ctl_without, qf, qdf, qddf, q0, g0, seed + 1, every)
    finally:
        plant.close()
        model.close()
    ref = qf_a[::every][: q_with.shape[0]]
    err_w, err_wo = np.abs(q_with - ref), np.abs(q_without - ref)
    finite = bool(np.isfinite(err_w).all() and np.isfinite(err_wo).all())
    max_err = float(err_w.mean(axis=0).max()) if finite else float("inf")
    tracking_ok = finite and max_err < TRACKING_FAIL_RAD and float(err_w.mean()) <= (
        TRACKING_WORSE_RATIO * float(err_wo.mean()) + 1e-3)
    settings = {
        "law": type(law).__name__,
        "alpha": float(law.alpha),
        "eps": float(law.eps),
        "k_s": np.broadcast_to(np.asarray(k_s, dtype=float), (n,)).tolist(),
        "tol": float(tol),
        "friction_velocity": friction_velocity,
        "settle_checks": int(settle_checks),
        "check_every_periods": int(check_every_periods),
        "floor_nm": float(floor_nm),
        "duration_s": float(duration_s),
        "seed": int(seed),
        "period_s": T * dt,
    }
    for key in ("gamma", "gain_scale", "forgetting", "kappa", "p0", "p_max", "half_window_s",
                "forget_s", "v_min", "decimate", "residual_ratio", "floor_windows",
                "floor_min_rad", "block_s"):
        if hasattr(law, key):
            val = getattr(law, key)
            settings[key] = list(val) if isinstance(val, tuple) else float(val)
    return IdentificationResult(
        joint_names=names, psi=psi, eps=float(law.eps),
        converged=converged_at is not None and tracking_ok,
        converged_at_s=converged_at, sim_time_s=sim_time,
        wall_time_s=time.perf_counter() - wall0, periods=periods,
        history_t=np.array(hist_t), history_psi=np.array(hist_psi),
        check_t=np.array(check_t), curve_change=np.array(changes).reshape(-1, n),
        velocity_range=vrange, track_t=np.arange(q_with.shape[0]) * every * dt,
        track_q_f=ref, track_q_with=q_with, track_q_without=q_without,
        mae_with=err_w.mean(axis=0), mae_without=err_wo.mean(axis=0),
        mae_with_overall=float(err_w.mean()), mae_without_overall=float(err_wo.mean()),
        settings=settings, curve_settled=converged_at is not None, tracking_ok=tracking_ok,
        tracking_max_error_rad=max_err,
    )


def min_jerk_out_and_back(q_start: np.ndarray, q_goal: np.ndarray, half_period_s: float,
                          dt: float, hold_s: float = 0.0) -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray]:
    """A closed persistently exciting reference: min-jerk out, (hold), min-jerk back, (hold).

    Parameters
    ----------
    q_start, q_goal : ndarray, shape (n,), rad
    half_period_s : float, s
        Duration of each min-jerk stroke.
    dt : float, s
    hold_s : float, s
        Rest at each end.

    Returns
    -------
    q_f, qd_f, qdd_f : ndarray, shape (T, n)
        One period, ``T = round((2 half_period_s + 2 hold_s) / dt)``.
    """
    q0 = np.asarray(q_start, dtype=float)
    q1 = np.asarray(q_goal, dtype=float)
    if not (half_period_s > 0 and dt > 0 and hold_s >= 0):
        raise ParameterError("half_period_s and dt must be > 0, hold_s >= 0")
    m = int(round(half_period_s / dt))
    h = int(round(hold_s / dt))
    z = np.arange(m) / m
    s = 10 * z**3 - 15 * z**4 + 6 * z**5
    sd = (30 * z**2 - 60 * z**3 + 30 * z**4) / half_period_s
    sdd = (60 * z - 180 * z**2 + 120 * z**3) / half_period_s**2
    d = q1 - q0
    out = (q0 + s[:, None] * d, sd[:, None] * d, sdd[:, None] * d)
    back = (q1 - s[:, None] * d, -sd[:, None] * d, -sdd[:, None] * d)
    rest0 = (np.repeat(q1[None], h, 0), np.zeros((h, d.size)), np.zeros((h, d.size)))
    rest1 = (np.repeat(q0[None], h, 0), np.zeros((h, d.size)), np.zeros((h, d.size)))
    return tuple(np.concatenate([a, b, c, e]) for a, b, c, e in  # type: ignore[return-value]
                 zip(out, rest0, back, rest1, strict=True))
