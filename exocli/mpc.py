"""Online trajectory adjustment by model predictive control (paper eqs. 9-13).

The adjuster reshapes the ProMP reference ``y_i = [q, q']`` so that the safety
grader's score ``s = f(q, tau)`` stays under a bound while the adjusted reference
stays inside the ProMP safe band (DESIGN.md section 5).

Model (eqs. 9-10, 12-13)
------------------------
State ``x = [s, q_d (n), q_d' (n)]`` (2n+1; score, rad, rad/s), input
``u_a`` (n joint accelerations, rad/s^2), sample time ``dt`` (s)::

    x^{k+1} = A x^k + B u_a^k + c                                   (eq. 10)
    A = [[1, 0, (df/dq)^T dt], [0, I, I dt], [0, 0, I]]             (eq. 12)
    B = [[0], [0], [I dt]]                                          (eq. 13)

The paper prints ``B`` with a vector of ones ``1 dt``; with ``n`` independent
joint accelerations the input matrix is ``I dt`` (n x n), which is what is used.
``c = [(df/dtau)^T tau_dot dt, 0, 0]`` is eq. 9's torque term: ``tau_dot`` is an
estimate of the interaction-torque rate (e.g. a filtered finite difference) held
constant over the horizon, as is ``df/dq`` (the grader's gradient at the current
sample). See :func:`score_drift`.

Because ``A = I + N`` with ``N^2 = 0``, ``A^k = I + k N`` and the prediction is
written in closed form (condensed formulation): ``X = x_free + Gamma U``.

Cost (eq. 11)
-------------
``sum_{i=1..N_p} ||x_i - x_ri||_Q^2 + sum_{i=0..N_p-1} ||u_i||_R^2`` with
``x_ri = [0, y_i]`` (score reference 0), ``Q = diag(q_s, q_pos I, q_vel I)``,
``R = r I``.

Constraints and slack handling (DESIGN.md section 5)
----------------------------------------------------
Decision vector ``z = [u_0, ..., u_{N_p-1} (N_p n), xi_1..xi_Np (N_p), eta_q, eta_v]``.

* ``|u_i| <= a_max`` -- hard box (always feasible).
* ``max(band_lo_i, q_min) - eta_q <= q_i <= min(band_hi_i, q_max) + eta_q``
  for i = 1..N_p: ProMP safe band intersected with the joint range.
* ``max(-v_max, v_band_lo_i) - eta_v <= q_i' <= min(v_max, v_band_hi_i) + eta_v``.
* ``s_i <= s_max + xi_i`` -- the score bound, one slack per step.
* ``xi, eta >= 0``, each penalised by ``slack_linear * e + slack_quadratic * e^2``.

The state constraints must be soft too: ``q_1 = q_0 + q_0' dt`` does not depend
on ``u`` at all, so a current state outside the band (or above the joint range, or
too fast to brake within ``a_max``) would make a hard-constrained QP infeasible.
The linear penalty is an exact penalty: when the hard problem is feasible and
``slack_linear`` exceeds the constraint multipliers, the slacks are exactly 0;
the QP is always feasible. ``eta_q``, ``eta_v`` are single (L-infinity) slacks
over the horizon and joints: a forced violation relaxes the band by the same
amount at every step, and the tracking cost still pulls ``q_d`` back inside.

Solvers
-------
:class:`TrajectoryAdjuster` keeps one persistent ``proxsuite.proxqp.dense.QP``
(created and ``init`` once, then ``update`` + warm-started ``solve`` every tick);
any other backend in ``qpsolvers.available_solvers`` can be chosen by name and is
called one-shot through ``qpsolvers.solve_qp``. A failed solve never raises: the
result falls back to the ProMP reference with status ``"fallback"``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from exocli.errors import DataError, ParameterError
from exocli.promp import split_y

FloatArray = NDArray[np.float64]

__all__ = [
    "MPCConfig",
    "MPCResult",
    "QPProblem",
    "TrajectoryAdjuster",
    "available_solvers",
    "bands_from_promp",
    "build_qp",
    "dynamics_matrices",
    "predict",
    "reference_from_promp",
    "score_drift",
]


# ---------------------------------------------------------------------- configuration


def _as_joint_vector(value: float | tuple[float, ...] | None, n: int, name: str,
                     default: float) -> FloatArray:
    """Broadcast a scalar / per-joint tuple / None to shape (n,)."""
    arr = np.full(n, default) if value is None else np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ParameterError(f"{name} must be a scalar or {n} values (one per joint), "
                             f"got shape {arr.shape}")
    return arr


@dataclass(frozen=True)
class MPCConfig:
    """Parameters of the trajectory adjuster (eqs. 10-13).

    Parameters
    ----------
    horizon : int
        Prediction horizon ``N_p`` (steps). Default 20 (0.2 s at 100 Hz).
    dt : float
        MPC sample time (s). Default 0.01 s: a 100 Hz MPC under the 1 kHz inner loop.
    q_s : float
        Weight on the score (1/score^2), pulls ``s`` towards its reference 0. Default 1.
    q_pos : float
        Weight on position tracking ``q_d - q_ref`` (1/rad^2). Default 100.
    q_vel : float
        Weight on velocity tracking ``q_d' - q_ref'`` (s^2/rad^2). Default 1.
    r : float
        Weight on the acceleration input (s^4/rad^2). Default 1e-3.
    s_max : float
        Score bound (soft). Default 5, the top of the paper's Fig. 4 transition zone
        (3 < s < 5).
    v_max : float or tuple of float
        Joint velocity limit (rad/s), scalar or per joint. Default 3.
    a_max : float or tuple of float
        Joint acceleration limit (rad/s^2), scalar or per joint; hard. Default 10.
    q_min, q_max : float, tuple of float or None
        Joint range (rad), intersected with the ProMP band; None = unbounded.
    slack_linear, slack_quadratic : float
        Penalty ``w1 e + w2 e^2`` of every slack (score, position, velocity).
        Defaults 1e3, 1e2: ``w1`` well above the constraint multipliers of the default
        weights (exact penalty); larger values slow proxsuite down (more iterations).
    eps_abs, eps_rel : float
        proxsuite primal/dual residual tolerances (absolute, relative). Defaults
        1e-8, 0.
    eps_duality_gap_abs, eps_duality_gap_rel : float
        proxsuite duality-gap tolerances (``check_duality_gap`` is on). Defaults
        1e-7, 0.
    max_iter : int
        proxsuite iteration limit (outer ALM iterations). Default 1000.
    feas_tol : float
        A solution violating ``G z <= h`` or the box by more than this is rejected
        (fallback). Default 1e-5.
    """

    horizon: int = 20
    dt: float = 0.01
    q_s: float = 1.0
    q_pos: float = 100.0
    q_vel: float = 1.0
    r: float = 1e-3
    s_max: float = 5.0
    v_max: float | tuple[float, ...] = 3.0
    a_max: float | tuple[float, ...] = 10.0
    q_min: float | tuple[float, ...] | None = None
    q_max: float | tuple[float, ...] | None = None
    slack_linear: float = 1e3
    slack_quadratic: float = 1e2
    band_slack_linear: float = 1e6
    band_slack_quadratic: float = 1e2
    eps_abs: float = 1e-6
    eps_rel: float = 0.0
    eps_duality_gap_abs: float = 1e-6
    eps_duality_gap_rel: float = 0.0
    max_iter: int = 1000
    feas_tol: float = 1e-5

    def __post_init__(self) -> None:
        if not (isinstance(self.horizon, int | np.integer) and self.horizon >= 1):
            raise ParameterError(f"MPC horizon must be an integer >= 1, got {self.horizon}")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ParameterError(f"MPC dt must be > 0 s, got {self.dt}")
        for name in ("q_s", "q_pos", "q_vel"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ParameterError(f"MPC weight {name} must be >= 0, got {v}")
        if not (math.isfinite(self.r) and self.r > 0):
            raise ParameterError(f"MPC input weight r must be > 0 (R positive definite), "
                                 f"got {self.r}")
        if math.isnan(self.s_max):
            raise ParameterError("MPC s_max must be a number (use inf for no score bound)")
        for name in ("slack_linear", "slack_quadratic", "band_slack_linear",
                     "band_slack_quadratic"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ParameterError(f"MPC {name} must be > 0, got {v}")
        for name in ("eps_abs", "eps_rel", "eps_duality_gap_abs", "eps_duality_gap_rel"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ParameterError(f"MPC tolerance {name} must be >= 0, got {v}")
        if self.eps_abs == 0 and self.eps_rel == 0:
            raise ParameterError("MPC eps_abs and eps_rel cannot both be 0")
        if not (isinstance(self.max_iter, int | np.integer) and self.max_iter >= 1):
            raise ParameterError(f"MPC max_iter must be an integer >= 1, got {self.max_iter}")
        if not (math.isfinite(self.feas_tol) and self.feas_tol > 0):
            raise ParameterError(f"MPC feas_tol must be > 0, got {self.feas_tol}")
        for name in ("v_max", "a_max", "q_min", "q_max"):  # lists -> tuples (hashable)
            v = getattr(self, name)
            if v is not None and np.ndim(v) > 0:
                object.__setattr__(self, name, tuple(float(a) for a in np.ravel(v)))
        for name in ("v_max", "a_max"):
            arr = np.atleast_1d(np.asarray(getattr(self, name), dtype=float))
            if arr.ndim != 1 or not np.all(arr > 0):
                raise ParameterError(f"MPC {name} must be > 0 (scalar or one per joint), "
                                     f"got {getattr(self, name)}")
        for name in ("q_min", "q_max"):
            v = getattr(self, name)
            if v is not None and np.any(np.isnan(np.asarray(v, dtype=float))):
                raise ParameterError(f"MPC {name} must not be NaN (use None for unbounded)")

    def limits(self, n: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Per-joint limits for ``n`` joints (cached, read-only arrays).

        Returns
        -------
        q_min, q_max : ndarray, shape (n,), rad (+-inf if unbounded)
        v_max : ndarray, shape (n,), rad/s
        a_max : ndarray, shape (n,), rad/s^2
        """
        return _limits(self, int(n))


@lru_cache(maxsize=32)
def _limits(config: MPCConfig, n: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Per-joint limit vectors of ``config`` (see :meth:`MPCConfig.limits`)."""
    q_min = _as_joint_vector(config.q_min, n, "q_min", -np.inf)
    q_max = _as_joint_vector(config.q_max, n, "q_max", np.inf)
    if np.any(q_min >= q_max):
        raise ParameterError("MPC joint range needs q_min < q_max for every joint")
    out = (q_min, q_max, _as_joint_vector(config.v_max, n, "v_max", 0.0),
           _as_joint_vector(config.a_max, n, "a_max", 0.0))
    for arr in out:
        arr.setflags(write=False)
    return out


# ---------------------------------------------------------------------- model (eqs. 9-13)


def dynamics_matrices(dfdq: ArrayLike, dt: float) -> tuple[FloatArray, FloatArray]:
    """``A`` and ``B`` of eqs. 12-13.

    Parameters
    ----------
    dfdq : array_like, shape (n,)
        Score gradient ``df/dq`` (1/rad).
    dt : float
        Sample time (s).

    Returns
    -------
    A : ndarray, shape (2n+1, 2n+1)
    B : ndarray, shape (2n+1, n)
        ``[[0], [0], [I dt]]`` (the paper's ``1 dt`` generalised to n inputs).
    """
    g = np.asarray(dfdq, dtype=float).reshape(-1)
    n = g.size
    A = np.eye(2 * n + 1)
    A[0, 1 + n:] = g * dt  # eq. 9: s^{k+1} = s^k + (df/dq)^T q' dt
    A[1:1 + n, 1 + n:] = np.eye(n) * dt
    B = np.zeros((2 * n + 1, n))
    B[1 + n:, :] = np.eye(n) * dt
    return A, B


def score_drift(dfdtau: ArrayLike, tau_dot: ArrayLike, dt: float) -> FloatArray:
    """Affine term ``c = [(df/dtau)^T tau_dot dt, 0, 0]`` of eq. 9's torque part.

    Parameters
    ----------
    dfdtau : array_like, shape (n,)
        Score gradient w.r.t. the interaction torque (1/Nm).
    tau_dot : array_like, shape (n,)
        Estimated interaction-torque rate (Nm/s), held constant over the horizon.
    dt : float
        Sample time (s).

    Returns
    -------
    c : ndarray, shape (2n+1,)
    """
    dfdtau = np.asarray(dfdtau, dtype=float).reshape(-1)
    tau_dot = np.asarray(tau_dot, dtype=float).reshape(-1)
    if dfdtau.shape != tau_dot.shape:
        raise DataError(f"dfdtau {dfdtau.shape} and tau_dot {tau_dot.shape} must have one "
                        "value per joint")
    c = np.zeros(2 * dfdtau.size + 1)
    c[0] = float(dfdtau @ tau_dot) * dt
    return c


def predict(x0: ArrayLike, u: ArrayLike, dfdq: ArrayLike, dt: float,
            c: ArrayLike | None = None) -> FloatArray:
    """Roll eq. 10 forward.

    Parameters
    ----------
    x0 : array_like, shape (2n+1,)
    u : array_like, shape (N, n), rad/s^2
    dfdq : array_like, shape (n,)
    dt : float, s
    c : array_like, shape (2n+1,), optional

    Returns
    -------
    x : ndarray, shape (N+1, 2n+1), ``x[0] = x0``
    """
    A, B = dynamics_matrices(dfdq, dt)
    u = np.asarray(u, dtype=float)
    cc = np.zeros(A.shape[0]) if c is None else np.asarray(c, dtype=float)
    x = np.empty((u.shape[0] + 1, A.shape[0]))
    x[0] = x0
    for k in range(u.shape[0]):
        x[k + 1] = A @ x[k] + B @ u[k] + cc
    return x


def reference_from_promp(y: ArrayLike) -> FloatArray:
    """ProMP mean ``y`` (y-layout ``[q_1, q_1', ...]``) -> MPC reference ``x_r = [0, q, q']``.

    Parameters
    ----------
    y : array_like, shape (N_p, 2n)

    Returns
    -------
    x_ref : ndarray, shape (N_p, 2n+1)
    """
    q, qd = split_y(np.asarray(y, dtype=float))
    return np.concatenate([np.zeros(q.shape[:-1] + (1,)), q, qd], axis=-1)


def bands_from_promp(lower: ArrayLike, upper: ArrayLike
                     ) -> tuple[FloatArray, FloatArray, tuple[FloatArray, FloatArray]]:
    """Split :meth:`ProMP.band` output into the position band and the velocity band.

    Parameters
    ----------
    lower, upper : array_like, shape (N_p, 2n), y-layout (rad, rad/s)

    Returns
    -------
    band_lo, band_hi : ndarray, shape (N_p, n), rad
    v_band : tuple of ndarray, shape (N_p, n) each, rad/s
    """
    q_lo, v_lo = split_y(np.asarray(lower, dtype=float))
    q_hi, v_hi = split_y(np.asarray(upper, dtype=float))
    return q_lo, q_hi, (v_lo, v_hi)


# ---------------------------------------------------------------------- condensed QP


@dataclass(frozen=True)
class _Template:
    """Tick-independent parts of the condensed QP for one (N_p, n, dt, weights, a_max)."""

    Lq: FloatArray  # (N_p, N_p): q_{i+1} gets dt^2 (i - j) u_j for j <= i
    Lv: FloatArray  # (N_p, N_p): q'_{i+1} gets dt u_j for j <= i
    LqtLq: FloatArray  # Lq^T Lq
    P0: FloatArray  # (nz, nz) Hessian without the score term
    G0: FloatArray  # (m, nz) constraint matrix without the score rows' u block
    lb: FloatArray
    ub: FloatArray
    steps: FloatArray  # (N_p, 1) = 1..N_p


@lru_cache(maxsize=16)
def _template(N: int, n: int, dt: float, q_pos: float, q_vel: float, r: float,
              w_quad: float, a_max: tuple[float, ...], w_band_quad: float) -> _Template:
    i = np.arange(N)[:, None]
    j = np.arange(N)[None, :]
    Lq = np.where(j <= i, (i - j) * dt * dt, 0.0)
    Lv = np.where(j <= i, dt, 0.0)
    eye = np.eye(n)
    Gq, Gv = np.kron(Lq, eye), np.kron(Lv, eye)
    nu = N * n
    nz = nu + N + 2
    P0 = np.zeros((nz, nz))
    P0[:nu, :nu] = 2.0 * (q_pos * Gq.T @ Gq + q_vel * Gv.T @ Gv + r * np.eye(nu))
    isl = np.arange(nu, nu + N)
    P0[isl, isl] = 2.0 * w_quad
    P0[nu + N, nu + N] = P0[nu + N + 1, nu + N + 1] = 2.0 * w_band_quad
    G0 = np.zeros((4 * nu + N, nz))
    ieq, iev = nu + N, nu + N + 1
    G0[0:nu, :nu], G0[0:nu, ieq] = Gq, -1.0  # q_i - eta_q <= q_hi
    G0[nu:2 * nu, :nu], G0[nu:2 * nu, ieq] = -Gq, -1.0  # -q_i - eta_q <= -q_lo
    G0[2 * nu:3 * nu, :nu], G0[2 * nu:3 * nu, iev] = Gv, -1.0
    G0[3 * nu:4 * nu, :nu], G0[3 * nu:4 * nu, iev] = -Gv, -1.0
    G0[4 * nu:, nu:nu + N] = -np.eye(N)  # s_i - xi_i <= s_max
    a = np.asarray(a_max)
    lb = np.concatenate([np.tile(-a, N), np.zeros(N + 2)])
    ub = np.concatenate([np.tile(a, N), np.full(N + 2, np.inf)])
    for arr in (Lq, Lv, P0, G0, lb, ub):
        arr.setflags(write=False)
    return _Template(Lq, Lv, Lq.T @ Lq, P0, G0, lb, ub, np.arange(1.0, N + 1)[:, None])


@dataclass
class QPProblem:
    """``min 1/2 z^T P z + q^T z  s.t.  G z <= h,  lb <= z <= ub`` (qpsolvers form).

    Attributes
    ----------
    P : ndarray, shape (nz, nz), nz = N_p n + N_p + 2
    q : ndarray, shape (nz,)
    G : ndarray, shape (m, nz), m = 4 N_p n + N_p
    h : ndarray, shape (m,) (+inf for an unbounded side)
    lb, ub : ndarray, shape (nz,)
        ``+-a_max`` on the accelerations, ``[0, inf)`` on the slacks.
    idx_u : slice
        ``z[idx_u].reshape(N_p, n)`` are the accelerations u_0..u_{N_p-1} (rad/s^2).
    idx_xi : slice
        Score slacks xi_1..xi_Np (score units).
    idx_eta_q, idx_eta_v : int
        Position (rad) and velocity (rad/s) band slacks.
    rows : dict of str -> slice
        Row blocks of G: ``"q_hi"``, ``"q_lo"``, ``"v_hi"``, ``"v_lo"`` (N_p n rows each,
        step-major, joint-minor) and ``"s"`` (N_p rows).
    x_free : ndarray, shape (N_p, 2n+1)
        Predicted states x_1..x_Np for u = 0.
    Lq, Lv : ndarray, shape (N_p, N_p)
        Position / velocity sensitivities to u (see :attr:`gamma`).
    dfdq : ndarray, shape (n,)
    A, b : None
        No equality constraints (condensed formulation).
    """

    P: FloatArray
    q: FloatArray
    G: FloatArray
    h: FloatArray
    lb: FloatArray
    ub: FloatArray
    idx_u: slice
    idx_xi: slice
    idx_eta_q: int
    idx_eta_v: int
    rows: dict[str, slice]
    x_free: FloatArray
    Lq: FloatArray
    Lv: FloatArray
    dfdq: FloatArray
    A: FloatArray | None = None
    b: FloatArray | None = None

    @property
    def n_vars(self) -> int:
        """Number of decision variables ``N_p n + N_p + 2``."""
        return self.P.shape[0]

    @property
    def gamma(self) -> FloatArray:
        """Sensitivity, shape (N_p, 2n+1, N_p n): ``x_i = x_free[i-1] + gamma[i-1] @ U``."""
        N, n = self.Lq.shape[0], self.dfdq.size
        out = np.zeros((N, 2 * n + 1, N * n))
        out[:, 0, :] = np.kron(self.Lq, self.dfdq[None, :])
        out[:, 1:1 + n, :] = np.kron(self.Lq, np.eye(n)).reshape(N, n, N * n)
        out[:, 1 + n:, :] = np.kron(self.Lv, np.eye(n)).reshape(N, n, N * n)
        return out

    def predicted_states(self, z: ArrayLike) -> FloatArray:
        """States x_1..x_Np, shape (N_p, 2n+1), for decision vector ``z``."""
        N, n = self.Lq.shape[0], self.dfdq.size
        U = np.asarray(z)[self.idx_u].reshape(N, n)
        dq = self.Lq @ U
        out = self.x_free.copy()
        out[:, 0] += dq @ self.dfdq
        out[:, 1:1 + n] += dq
        out[:, 1 + n:] += self.Lv @ U
        return out

    def max_violation(self, z: ArrayLike) -> float:
        """Largest violation of ``G z <= h`` and the box (0 if feasible, inf if NaN)."""
        z = np.asarray(z)
        with np.errstate(invalid="ignore"):
            v = max(float(np.max(self.G @ z - self.h, initial=0.0)),
                    float(np.max(self.lb - z, initial=0.0)),
                    float(np.max(z - self.ub, initial=0.0)))
        return v if math.isfinite(v) and np.all(np.isfinite(z)) else math.inf


def _check_shape(name: str, arr: FloatArray, shape: tuple[int, ...]) -> None:
    if arr.shape != shape:
        raise DataError(f"MPC input {name} must have shape {shape}, got {arr.shape}")


def build_qp(x0: ArrayLike, x_ref: ArrayLike, band_lo: ArrayLike, band_hi: ArrayLike,
             dfdq: ArrayLike, config: MPCConfig, *, c: ArrayLike | None = None,
             v_band: tuple[ArrayLike, ArrayLike] | None = None) -> QPProblem:
    """Condensed QP of eqs. 10-13 for one MPC tick.

    Parameters
    ----------
    x0 : array_like, shape (2n+1,)
        Current state ``[s, q_d, q_d']`` (score, rad, rad/s).
    x_ref : array_like, shape (N_p, 2n+1)
        Reference ``x_r = [0, q, q']`` for x_1..x_Np (row i is time t + (i+1) dt);
        see :func:`reference_from_promp`.
    band_lo, band_hi : array_like, shape (N_p, n)
        ProMP safe position band for q_1..q_Np (rad).
    dfdq : array_like, shape (n,)
        Score gradient ``df/dq`` (1/rad), held over the horizon.
    config : MPCConfig
    c : array_like, shape (2n+1,), optional
        Known affine term of eq. 10 (:func:`score_drift`), held over the horizon.
    v_band : tuple of array_like, shape (N_p, n) each, optional
        ProMP velocity band (rad/s), intersected with ``+-v_max``.

    Returns
    -------
    QPProblem
    """
    N = config.horizon
    g = np.asarray(dfdq, dtype=float).reshape(-1)
    n = g.size
    nx = 2 * n + 1
    x0 = np.asarray(x0, dtype=float)
    x_ref = np.asarray(x_ref, dtype=float)
    band_lo = np.asarray(band_lo, dtype=float)
    band_hi = np.asarray(band_hi, dtype=float)
    _check_shape("x0", x0, (nx,))
    _check_shape("x_ref", x_ref, (N, nx))
    _check_shape("band_lo", band_lo, (N, n))
    _check_shape("band_hi", band_hi, (N, n))
    q_min, q_max, v_max, a_max = config.limits(n)
    dt = float(config.dt)
    T = _template(N, n, dt, float(config.q_pos), float(config.q_vel), float(config.r),
                  float(config.slack_quadratic), tuple(a_max.tolist()),
                  float(config.band_slack_quadratic))
    nu = N * n
    k = T.steps

    # free response (u = 0): x_k = A^k x0 + k c + k(k-1)/2 N c, A^k = I + k N, N^2 = 0
    x_free = np.empty((N, nx))
    x_free[:, 0] = x0[0] + k[:, 0] * (dt * (g @ x0[1 + n:]))
    x_free[:, 1:1 + n] = x0[1:1 + n] + k * (dt * x0[1 + n:])
    x_free[:, 1 + n:] = x0[1 + n:]
    if c is not None:
        cc = np.asarray(c, dtype=float)
        _check_shape("c", cc, (nx,))
        kk = 0.5 * k * (k - 1)
        x_free += k * cc
        x_free[:, 0] += kk[:, 0] * (dt * (g @ cc[1 + n:]))
        x_free[:, 1:1 + n] += kk * (dt * cc[1 + n:])

    # score sensitivity Gs = kron(Lq, g^T) (eqs. 9, 12)
    Gs = (T.Lq[:, :, None] * g).reshape(N, nu)

    # cost eq. 11 as 1/2 z^T P z + q^T z
    P = T.P0.copy()
    if config.q_s:
        P[:nu, :nu] += (2.0 * config.q_s) * (
            T.LqtLq[:, None, :, None] * np.outer(g, g)[None, :, None, :]).reshape(nu, nu)
    e = x_free - x_ref
    qv = np.empty(nu + N + 2)
    qv[:nu] = 2.0 * (config.q_s * (Gs.T @ e[:, 0])
                     + config.q_pos * (T.Lq.T @ e[:, 1:1 + n]).ravel()
                     + config.q_vel * (T.Lv.T @ e[:, 1 + n:]).ravel())
    qv[nu:nu + N] = config.slack_linear
    qv[nu + N:] = config.band_slack_linear

    # bounds: ProMP band ∩ joint range; velocity limit ∩ velocity band
    q_lo = np.maximum(band_lo, q_min)
    q_hi = np.minimum(band_hi, q_max)
    v_lo, v_hi = -v_max, v_max
    if v_band is not None:
        vb_lo = np.asarray(v_band[0], dtype=float)
        vb_hi = np.asarray(v_band[1], dtype=float)
        _check_shape("v_band[0]", vb_lo, (N, n))
        _check_shape("v_band[1]", vb_hi, (N, n))
        v_lo, v_hi = np.maximum(v_lo, vb_lo), np.minimum(v_hi, vb_hi)

    G = T.G0.copy()
    G[4 * nu:, :nu] = Gs  # score bound s_i - xi_i <= s_max (eq. 9 prediction)
    qf = x_free[:, 1:1 + n]
    vf = x_free[:, 1 + n:]
    h_qhi, h_qlo = q_hi - qf, qf - q_lo
    # q_1 = q_0 + q_0' dt does not depend on u: its rows are 0 u - eta_q <= h; a
    # violation there is the current state's, not the plan's, and must not force eta_q
    # (which would relax the band at every step). Rows for steps >= 2 keep the band.
    np.maximum(h_qhi[0], 0.0, out=h_qhi[0])
    np.maximum(h_qlo[0], 0.0, out=h_qlo[0])
    h_s = config.s_max - x_free[:, 0]
    h_s[0] = max(h_s[0], 0.0)  # s_1 does not depend on u either (reported, not slacked)
    h = np.concatenate([h_qhi.ravel(), h_qlo.ravel(),
                        (v_hi - vf).ravel(), (vf - v_lo).ravel(), h_s])
    rows = {"q_hi": slice(0, nu), "q_lo": slice(nu, 2 * nu), "v_hi": slice(2 * nu, 3 * nu),
            "v_lo": slice(3 * nu, 4 * nu), "s": slice(4 * nu, 4 * nu + N)}
    return QPProblem(P=P, q=qv, G=G, h=h, lb=T.lb, ub=T.ub, idx_u=slice(0, nu),
                     idx_xi=slice(nu, nu + N), idx_eta_q=nu + N, idx_eta_v=nu + N + 1,
                     rows=rows, x_free=x_free, Lq=T.Lq, Lv=T.Lv, dfdq=g)


# ---------------------------------------------------------------------- adjuster


def available_solvers() -> list[str]:
    """QP backends usable by :class:`TrajectoryAdjuster`.

    ``"proxsuite"`` (the persistent, warm-started proxsuite problem) followed by
    ``qpsolvers.available_solvers`` (one-shot ``qpsolvers.solve_qp``; qpsolvers names
    proxsuite's solver ``"proxqp"``, so ``solver="proxqp"`` is the one-shot proxsuite).
    """
    import qpsolvers

    return ["proxsuite", *qpsolvers.available_solvers]


@dataclass
class MPCResult:
    """Outcome of one MPC tick.

    Attributes
    ----------
    u0 : ndarray, shape (n,)
        First acceleration to apply (rad/s^2); zeros on fallback.
    x_pred : ndarray, shape (N_p+1, 2n+1)
        Predicted states x_0..x_Np (on fallback: x0 followed by the reference).
    q_d, qd_d : ndarray, shape (n,)
        Adjusted reference for the next tick (rad, rad/s) = ``x_pred[1]`` position/velocity.
    status : str
        ``"solved"`` or ``"fallback"``.
    solve_time_us : float
        Wall time of the solver call (update + solve), microseconds.
    slack : float
        Largest score slack ``max_i xi_i`` (score units); NaN on fallback.
    score_slack : ndarray, shape (N_p,)
    q_slack, v_slack : float
        Position (rad) and velocity (rad/s) band slacks.
    build_time_us : float
        Wall time of :func:`build_qp`, microseconds.
    iterations : int
        Solver iterations (-1 if unknown).
    message : str
        Why the tick fell back ("" when solved).
    """

    u0: FloatArray
    x_pred: FloatArray
    q_d: FloatArray
    qd_d: FloatArray
    status: str
    solve_time_us: float
    slack: float
    score_slack: FloatArray = field(default_factory=lambda: np.zeros(0))
    q_slack: float = 0.0
    v_slack: float = 0.0
    build_time_us: float = 0.0
    iterations: int = -1
    message: str = ""


class TrajectoryAdjuster:
    """Receding-horizon trajectory adjuster (eqs. 10-13) with a persistent QP.

    Parameters
    ----------
    config : MPCConfig
    n_joints : int
    solver : str
        ``"proxsuite"`` (default): one ``proxsuite.proxqp.dense.QP`` created and
        initialised on the first tick, then ``update`` + ``solve`` warm-started from
        the previous solution (``WARM_START_WITH_PREVIOUS_RESULT``), with
        ``check_duality_gap`` on. Any other name in ``qpsolvers.available_solvers``
        is solved one-shot with ``qpsolvers.solve_qp`` (initvals = previous solution).
    warm_start : bool
        proxsuite only; False cold-starts every tick (``NO_INITIAL_GUESS``).
    """

    def __init__(self, config: MPCConfig, n_joints: int, solver: str = "proxsuite", *,
                 warm_start: bool = True) -> None:
        if not isinstance(config, MPCConfig):
            raise ParameterError("TrajectoryAdjuster needs an MPCConfig")
        if not (isinstance(n_joints, int | np.integer) and n_joints >= 1):
            raise ParameterError(f"n_joints must be an integer >= 1, got {n_joints}")
        solvers = available_solvers()
        if solver not in solvers:
            raise ParameterError(f"QP solver '{solver}' is not installed; choose one of "
                                 f"{', '.join(solvers)}")
        config.limits(int(n_joints))  # validate per-joint limits now
        self.config = config
        self.n = int(n_joints)
        self.solver = solver
        self.warm_start = warm_start
        self._qp = None  # persistent proxsuite problem
        self._z_prev: FloatArray | None = None
        self.n_fallbacks = 0

    def reset(self) -> None:
        """Drop the persistent problem and the warm start (e.g. a new session)."""
        self._qp = None
        self._z_prev = None

    # -------------------------------------------------------------- solvers
    def _scaled(self, prob: QPProblem) -> tuple[FloatArray, ...]:
        """Problem in scaled variables ``w = z / d`` with normalised rows and cost.

        ``d`` is ``a_max`` on the accelerations (so ``|w_u| <= 1``) and 1 on the slacks;
        the cost is divided by its largest Hessian diagonal and every row of ``G`` by its
        largest coefficient. Returns ``(P, q, G, h, lb, ub, d, row_scale)``.
        """
        d = np.ones(prob.n_vars)
        d[prob.idx_u] = prob.ub[prob.idx_u]
        P = prob.P * np.outer(d, d)
        cobj = 1.0 / float(np.max(np.diag(P)[prob.idx_u]))
        P *= cobj
        q = (cobj * d) * prob.q
        G = prob.G * d
        rs = 1.0 / np.max(np.abs(G), axis=1)
        G *= rs[:, None]
        return P, q, G, prob.h * rs, prob.lb / d, prob.ub / d, d, rs

    def _proxsuite(self, prob: QPProblem) -> tuple[FloatArray | None, int, str]:
        from proxsuite import proxqp

        cfg = self.config
        P, q, G, h, lb, ub, d, _ = self._scaled(prob)
        ninf = np.full(h.shape, -np.inf)
        if self._qp is None:
            qp = proxqp.dense.QP(prob.n_vars, 0, G.shape[0], True)
            s = qp.settings
            s.eps_abs = cfg.eps_abs
            s.eps_rel = cfg.eps_rel
            s.check_duality_gap = True
            s.eps_duality_gap_abs = cfg.eps_duality_gap_abs
            s.eps_duality_gap_rel = cfg.eps_duality_gap_rel
            s.max_iter = int(cfg.max_iter)
            s.verbose = False
            # The QP is feasible by construction (slacks); proxsuite's infeasibility
            # certificate fired falsely on warm starts with active slacks, so it is disabled.
            s.eps_primal_inf = 1e-14
            s.eps_dual_inf = 1e-14
            s.initial_guess = (proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
                               if self.warm_start else proxqp.InitialGuess.NO_INITIAL_GUESS)
            qp.init(P, q, None, None, G, ninf, h, lb, ub)
            self._qp = qp
        else:
            qp = self._qp
            qp.update(H=P, g=q, C=G, l=ninf, u=h, l_box=lb, u_box=ub,
                      update_preconditioner=False)
        qp.solve()
        res = qp.results
        status = res.info.status
        if status != proxqp.QPSolverOutput.PROXQP_SOLVED:
            # the next tick must not warm start from a failed iterate
            self._qp = None
            return None, int(res.info.iter), f"proxsuite status {status.name}"
        return np.array(res.x) * d, int(res.info.iter), ""

    def _qpsolvers(self, prob: QPProblem) -> tuple[FloatArray | None, int, str]:
        import qpsolvers

        cfg = self.config
        kw: dict[str, object] = {}
        if self.solver == "proxqp":  # same tolerances as the persistent problem
            kw = dict(eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, check_duality_gap=True,
                      eps_duality_gap_abs=cfg.eps_duality_gap_abs,
                      eps_duality_gap_rel=cfg.eps_duality_gap_rel, max_iter=int(cfg.max_iter))
        # the same scaled problem as the persistent proxsuite one (unscaled, proxqp's
        # infeasibility check -- not settable through solve_qp -- fires falsely)
        P, q, G, h, lb, ub, d, _ = self._scaled(prob)
        w0 = None if self._z_prev is None else self._z_prev / d
        w = qpsolvers.solve_qp(P, q, G, h, lb=lb, ub=ub, solver=self.solver, initvals=w0,
                               **kw)
        if w is None:
            return None, -1, f"{self.solver} found no solution"
        return np.asarray(w, dtype=float) * d, -1, ""

    # -------------------------------------------------------------- one tick
    def step(self, x0: ArrayLike, x_ref: ArrayLike, band_lo: ArrayLike, band_hi: ArrayLike,
             dfdq: ArrayLike, *, c: ArrayLike | None = None,
             v_band: tuple[ArrayLike, ArrayLike] | None = None) -> MPCResult:
        """Solve one MPC tick; never raises on bad values or solver failure.

        Parameters are those of :func:`build_qp`. Wrong shapes raise
        :class:`~exocli.errors.DataError` (a wiring bug, seen on the first tick);
        non-finite inputs, a solver status other than solved, a NaN solution or a
        constraint violation beyond ``feas_tol`` return the fallback: the ProMP
        reference ``x_ref[0]`` (clipped to the joint range and velocity limit)
        with status ``"fallback"``.

        Returns
        -------
        MPCResult
        """
        cfg = self.config
        N, n = cfg.horizon, self.n
        x0a = np.asarray(x0, dtype=float)
        xr = np.asarray(x_ref, dtype=float)
        _check_shape("x0", x0a, (2 * n + 1,))
        _check_shape("x_ref", xr, (N, 2 * n + 1))
        t0 = time.perf_counter()
        prob = build_qp(x0a, xr, band_lo, band_hi, dfdq, cfg, c=c, v_band=v_band)
        t1 = time.perf_counter()
        build_us = (t1 - t0) * 1e6
        if not (np.all(np.isfinite(prob.P)) and np.all(np.isfinite(prob.q))
                and np.all(np.isfinite(prob.G)) and not np.any(np.isnan(prob.h))):
            return self._fallback(x0a, xr, "non-finite input", 0.0, build_us)
        try:
            if self.solver == "proxsuite":
                z, iters, msg = self._proxsuite(prob)
            else:
                z, iters, msg = self._qpsolvers(prob)
        except Exception as exc:  # a solver failure must not stop a session
            self._qp = None
            z, iters, msg = None, -1, f"{self.solver} raised {type(exc).__name__}: {exc}"
        solve_us = (time.perf_counter() - t1) * 1e6
        if z is None:
            return self._fallback(x0a, xr, msg, solve_us, build_us, iters)
        if not np.all(np.isfinite(z)):
            self._qp = None
            return self._fallback(x0a, xr, "solution has NaN/inf", solve_us, build_us, iters)
        viol = prob.max_violation(z)
        if viol > cfg.feas_tol:
            self._qp = None
            return self._fallback(x0a, xr, f"solution violates constraints by {viol:.3g}",
                                  solve_us, build_us, iters)
        self._z_prev = z
        xs = np.vstack([x0a, prob.predicted_states(z)])
        u = z[prob.idx_u].reshape(N, n)
        # score slack = the predicted excess over s_max (xi_1 is forced, see build_qp)
        xi = np.maximum(np.maximum(z[prob.idx_xi], xs[1:, 0] - cfg.s_max), 0.0)
        return MPCResult(u0=u[0].copy(), x_pred=xs, q_d=xs[1, 1:1 + n].copy(),
                         qd_d=xs[1, 1 + n:].copy(), status="solved", solve_time_us=solve_us,
                         slack=float(xi.max()), score_slack=xi,
                         q_slack=max(float(z[prob.idx_eta_q]), 0.0),
                         v_slack=max(float(z[prob.idx_eta_v]), 0.0),
                         build_time_us=build_us, iterations=iters)

    def _fallback(self, x0: FloatArray, x_ref: FloatArray, message: str, solve_us: float,
                  build_us: float, iters: int = -1) -> MPCResult:
        """ProMP reference for the next tick, clipped to the joint and velocity limits."""
        n = self.n
        q_min, q_max, v_max, _ = self.config.limits(n)
        q_ref, v_ref = x_ref[0, 1:1 + n], x_ref[0, 1 + n:]
        q_hold = np.where(np.isfinite(x0[1:1 + n]), x0[1:1 + n], 0.0)
        q_d = np.clip(np.where(np.isfinite(q_ref), q_ref, q_hold), q_min, q_max)
        qd_d = np.clip(np.where(np.isfinite(v_ref), v_ref, 0.0), -v_max, v_max)
        x_pred = np.vstack([x0, x_ref])
        x_pred[1, 1:1 + n] = q_d
        x_pred[1, 1 + n:] = qd_d
        self._z_prev = None
        self.n_fallbacks += 1
        N = self.config.horizon
        return MPCResult(u0=np.zeros(n), x_pred=x_pred, q_d=q_d, qd_d=qd_d, status="fallback",
                         solve_time_us=solve_us, slack=math.nan,
                         score_slack=np.full(N, np.nan), q_slack=math.nan, v_slack=math.nan,
                         build_time_us=build_us, iterations=iters, message=message)
