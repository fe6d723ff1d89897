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

Move blocking and constrained steps (deviation from the paper)
--------------------------------------------------------------
The paper optimises one acceleration per step (N_p n variables) and imposes the
constraints at every step. Here, for speed (the QP must solve well within a 100 Hz
tick; the full problem took ~1.6 ms median and ~57 ms p99 with proxsuite):

* the input is piecewise constant over ``n_blocks`` blocks (:meth:`MPCConfig.blocks`,
  default 5 blocks of 4 steps): ``U = E W`` with ``W`` the block accelerations;
* band, joint range, velocity and score are imposed only at the steps
  :meth:`MPCConfig.steps` (default: the block ends plus step 2, the first position the
  input can move; step 1 cannot be changed by u at all).

The state prediction stays exact (the condensed closed form of eq. 10 with ``U = E W``)
and the cost (eq. 11) still sums over every step. Within a block the velocity is linear
in the step, so velocity bounds constant over a block hold at every step; positions and
the score are quadratic within a block and may slightly cross a bound between
constrained steps (the session's band projection is the safety net).
``n_blocks=None, constraint_steps="all"`` gives the paper's full problem.

Constraints and slack handling (DESIGN.md section 5)
----------------------------------------------------
Decision vector ``z = [w_1, ..., w_nb (n_b n), xi, eta_q, eta_v]``; at every
constrained step i:

* ``|w_b| <= a_max`` -- hard box (always feasible); it bounds every u_i.
* ``max(band_lo_i, q_min) - eta_q <= q_i <= min(band_hi_i, q_max) + eta_q``:
  ProMP safe band intersected with the joint range.
* ``max(-v_max, v_band_lo_i) - eta_v <= q_i' <= min(v_max, v_band_hi_i) + eta_v``.
* ``s_i <= s_max + xi`` -- the score bound, one (L-infinity) slack for all steps.
* ``xi, eta >= 0``, penalised by ``w1 e + w2 e^2`` (``slack_*``, ``band_slack_*``).

The state constraints must be soft too: a current state outside the band (or too fast
to brake within ``a_max``) would make a hard-constrained QP infeasible. A bound the
input box cannot reach at step i (``q_1``, ``s_1`` cannot move at all, ``q_2`` only by
``dt^2 a_max``) is moved to the reachable extreme (full braking towards it), so such a
violation, the current state's and not the plan's, does not force a slack (which would
relax the bound at every step). The linear penalty is an exact penalty: when the
(reachability-adjusted) hard problem is feasible and the weights exceed the constraint
multipliers, the slacks are exactly 0; the QP is always feasible. ``eta_q``, ``eta_v``
and ``xi`` are single (L-infinity) slacks over the horizon and joints.

Solvers
-------
:class:`TrajectoryAdjuster` keeps one persistent ``proxsuite.proxqp.dense.QP``
(``dense_backend`` PrimalDualLDLT; created and ``init`` once, then ``update`` +
warm-started ``solve`` every tick) on a fixed scaling of the problem (inputs by
``a_max``, rows and cost normalised once per configuration, so warm-started multipliers
keep their meaning). A warm solve not converged within ``warm_max_iter`` is re-solved
cold on a fresh problem in the same tick (for this size init + solve is ~0.5 ms; a
NO_INITIAL_GUESS solve of the old object kept its stiff ALM parameters and stalled).
Any other backend in ``qpsolvers.available_solvers`` can be chosen by name and is called
one-shot through qpsolvers; for ``"proxqp"`` a false PROXQP_PRIMAL_INFEASIBLE (its
``eps_primal_inf`` cannot be set through ``proxqp.dense.solve``) is retried with
``primal_infeasibility_solving=True``, whose answer on a feasible QP is the QP's own
solution. A failed solve never raises: the result falls back to the ProMP reference
with status ``"fallback"``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from exocli.errors import DataError, ParameterError
from exocli.promp import split_y

FloatArray = NDArray[np.float64]

__all__ = [
    "polish_active_set",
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
        Penalty ``w1 xi + w2 xi^2`` of the score slack (1/score, 1/score^2). Defaults
        1e3, 1e2.
    band_slack_linear, band_slack_quadratic : float
        Penalty of the position (1/rad) and velocity (s/rad) band slacks. Defaults 1e4,
        1e2: ``w1`` above the band multipliers of the default weights (exact penalty) and
        above the score's, so a score / band conflict is resolved by the score slack;
        the former 1e6 made proxsuite crawl (hundreds of iterations).
    n_blocks : int or None
        Move blocking: the acceleration is piecewise constant over ``n_blocks`` blocks
        of (nearly) equal length (:meth:`blocks`). Default 5 (5 blocks of 4 steps at
        N_p = 20); None (or ``horizon``) is the paper's full problem.
    constraint_steps : tuple of int, "all" or None
        Steps (1-based, x_i) at which band, joint range, velocity and score are
        imposed (:meth:`steps`). None (default): the block ends plus step 2.
    dense_backend : str
        proxsuite dense backend, ``"PrimalDualLDLT"`` (default; ~2x fewer warm
        iterations and ~1.5x faster than ``"PrimalLDLT"``/``"Automatic"`` here).
    reach_fraction : float
        A state bound the input box cannot reach at a constrained step is moved to
        ``reach_fraction`` of the reachable extreme (1 = full braking). Default 1.
    slack_scale : float
        Solver scaling of the slack variables (``z = slack_scale w``). Default 0.1.
    warm_max_iter : int
        Iteration cap of a warm-started solve; if it is not solved within it, the tick
        is re-solved cold on a fresh proxsuite problem (same tick). Default 40.
    eps_abs, eps_rel : float
        proxsuite primal/dual residual tolerances (absolute, relative). Defaults
        1e-8, 0 (with 1e-6 warm solves stopped after 1-2 iterations up to 0.08 rad
        away from the optimum on 13 of 400 benchmark ticks; 1e-8 costs ~no p99).
    eps_duality_gap_abs, eps_duality_gap_rel : float
        proxsuite duality-gap tolerances (``check_duality_gap`` is on). Defaults
        1e-8, 0.
    max_iter : int
        proxsuite iteration limit (outer ALM iterations). Default 1000.
    feas_tol : float
        A solution violating ``G z <= h`` or the box by more than this is rejected
        (fallback). Default 1e-5.
    polish : bool
        Re-solve the equality-constrained problem of the active set proxsuite found
        (constraints with a positive multiplier, bounds with a nonzero one) with numpy and
        keep that solution when it is feasible with non-negative multipliers
        (:func:`polish_active_set`). The answer then depends on the active set only, not
        on the last bits of the iterative solve, which differ from run to run (the dense
        AVX2 build's sums depend on memory alignment) and which the closed loop amplifies.
        Default True.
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
    band_slack_linear: float = 1e4
    band_slack_quadratic: float = 1e2
    n_blocks: int | None = 5
    constraint_steps: tuple[int, ...] | str | None = None
    dense_backend: str = "PrimalDualLDLT"
    reach_fraction: float = 1.0
    slack_scale: float = 0.1
    warm_max_iter: int = 40
    eps_abs: float = 1e-8
    eps_rel: float = 0.0
    eps_duality_gap_abs: float = 1e-8
    eps_duality_gap_rel: float = 0.0
    max_iter: int = 1000
    feas_tol: float = 1e-5
    polish: bool = True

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
        if self.n_blocks is not None and not (
                isinstance(self.n_blocks, int | np.integer) and self.n_blocks >= 1):
            raise ParameterError(f"MPC n_blocks must be an integer >= 1 or None, "
                                 f"got {self.n_blocks}")
        cs = self.constraint_steps
        if isinstance(cs, str):
            if cs != "all":
                raise ParameterError(f"MPC constraint_steps must be None, 'all' or a tuple "
                                     f"of steps in 1..{self.horizon}, got {cs!r}")
        elif cs is not None:
            steps = tuple(sorted({int(i) for i in np.ravel(cs)}))
            if not steps or steps[0] < 1 or steps[-1] > self.horizon:
                raise ParameterError(f"MPC constraint_steps must be steps in "
                                     f"1..{self.horizon}, got {cs}")
            object.__setattr__(self, "constraint_steps", steps)
        if self.dense_backend not in ("PrimalDualLDLT", "PrimalLDLT", "Automatic"):
            raise ParameterError(f"MPC dense_backend must be 'PrimalDualLDLT', 'PrimalLDLT' "
                                 f"or 'Automatic', got {self.dense_backend!r}")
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

    def blocks(self) -> tuple[int, ...]:
        """Lengths of the move-blocking blocks (steps), summing to ``horizon``.

        ``min(n_blocks, horizon)`` blocks (``n_blocks=None``: one per step), as equal
        as possible, the longer ones first: N_p = 20, n_blocks = 5 gives (4, 4, 4, 4, 4).
        """
        N = int(self.horizon)
        nb = N if self.n_blocks is None else min(int(self.n_blocks), N)
        base, extra = divmod(N, nb)
        return tuple(base + 1 if b < extra else base for b in range(nb))

    def steps(self) -> tuple[int, ...]:
        """Constrained steps (1-based; step i is the predicted state x_i).

        Default (``constraint_steps=None``): the block ends plus step 2, the first
        position the input can change; step 1 (``q_1 = q_0 + q_0' dt``, ``s_1``) is
        not influenced by u and is left out. ``"all"``: every step 1..N_p.
        """
        N = int(self.horizon)
        cs = self.constraint_steps
        if cs == "all":
            return tuple(range(1, N + 1))
        if cs is not None:
            return tuple(cs)  # type: ignore[arg-type]
        ends = set(np.cumsum(self.blocks()).tolist())
        if N >= 2:
            ends.add(2)
        return tuple(sorted(ends))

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
            c: ArrayLike | None = None, dfdqd: ArrayLike | None = None) -> FloatArray:
    """Roll eq. 10 forward.

    Parameters
    ----------
    x0 : array_like, shape (2n+1,)
    u : array_like, shape (N, n), rad/s^2
    dfdq : array_like, shape (n,)
    dt : float, s
    c : array_like, shape (2n+1,), optional
    dfdqd : array_like, shape (n,), optional
        Score row of ``B`` (see :func:`build_qp`): ``s^{k+1} += dfdqd^T u^k dt``.

    Returns
    -------
    x : ndarray, shape (N+1, 2n+1), ``x[0] = x0``
    """
    A, B = dynamics_matrices(dfdq, dt)
    if dfdqd is not None:
        B[0] = np.asarray(dfdqd, dtype=float).reshape(-1) * dt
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
    """Tick-independent parts of the condensed QP (see :func:`_template`)."""

    E: FloatArray  # (N_p, n_b): u_i = sum_b E[i, b] w_b (move blocking)
    Lq: FloatArray  # (N_p, n_b): q_{i+1} gets sum_b Lq[i, b] w_b
    Lv: FloatArray  # (N_p, n_b): q'_{i+1} gets sum_b Lv[i, b] w_b
    LqtLq: FloatArray  # Lq^T Lq
    P0: FloatArray  # (nz, nz) Hessian without the score term
    G0: FloatArray  # (m, nz) constraint matrix without the score rows' u block
    lb: FloatArray
    ub: FloatArray
    steps: FloatArray  # (N_p, 1) = 1..N_p
    cons: NDArray[np.intp]  # 0-based indices (into x_1..x_Np) of the constrained steps
    LqS: FloatArray  # Lq[cons]
    reach_q: FloatArray  # (n_s, 1): sum_b Lq[cons, b] (position reach per unit a_max)
    reach_v: FloatArray  # (n_s, 1): sum_b Lv[cons, b]
    var_scale: FloatArray  # (nz,) solver variable scaling d (z = d w)
    cost_scale: float
    row_scale: FloatArray  # (m,)
    P_scale: FloatArray  # (nz, nz) = cost_scale d d^T
    G_scale: FloatArray  # (m, nz) = row_scale d^T


@lru_cache(maxsize=16)
def _template(N: int, n: int, dt: float, q_pos: float, q_vel: float, r: float,
              w_quad: float, a_max: tuple[float, ...], w_band_quad: float,
              blocks: tuple[int, ...], steps: tuple[int, ...],
              slack_scale: float) -> _Template:
    nb = len(blocks)
    i = np.arange(N)[:, None]
    j = np.arange(N)[None, :]
    Lq_full = np.where(j <= i, (i - j) * dt * dt, 0.0)
    Lv_full = np.where(j <= i, dt, 0.0)
    E = np.zeros((N, nb))
    E[np.arange(N), np.repeat(np.arange(nb), blocks)] = 1.0
    Lq, Lv = Lq_full @ E, Lv_full @ E
    eye = np.eye(n)
    Gq, Gv = np.kron(Lq, eye), np.kron(Lv, eye)
    nu = nb * n
    nz = nu + 3
    cons = np.asarray(steps, dtype=np.intp) - 1
    ns = cons.size
    P0 = np.zeros((nz, nz))
    P0[:nu, :nu] = 2.0 * (q_pos * Gq.T @ Gq + q_vel * Gv.T @ Gv
                          + r * np.kron(np.diag(np.asarray(blocks, dtype=float)), eye))
    P0[nu, nu] = 2.0 * w_quad
    P0[nu + 1, nu + 1] = P0[nu + 2, nu + 2] = 2.0 * w_band_quad
    GqS = np.kron(Lq[cons], eye)
    GvS = np.kron(Lv[cons], eye)
    m_q = ns * n
    G0 = np.zeros((4 * m_q + ns, nz))
    ixi, ieq, iev = nu, nu + 1, nu + 2
    G0[0:m_q, :nu], G0[0:m_q, ieq] = GqS, -1.0  # q_i - eta_q <= q_hi
    G0[m_q:2 * m_q, :nu], G0[m_q:2 * m_q, ieq] = -GqS, -1.0  # -q_i - eta_q <= -q_lo
    G0[2 * m_q:3 * m_q, :nu], G0[2 * m_q:3 * m_q, iev] = GvS, -1.0
    G0[3 * m_q:4 * m_q, :nu], G0[3 * m_q:4 * m_q, iev] = -GvS, -1.0
    G0[4 * m_q:, ixi] = -1.0  # s_i - xi <= s_max
    a = np.asarray(a_max)
    lb = np.concatenate([np.tile(-a, nb), np.zeros(3)])
    ub = np.concatenate([np.tile(a, nb), np.full(3, np.inf)])
    # Fixed (tick-independent) scaling for the solver, so that warm-started multipliers
    # keep their meaning from tick to tick: w = z / d with d = a_max on the inputs and
    # slack_scale on the slacks; cost times cost_scale = 1 / max diag of the scaled P0;
    # each row divided by the largest |coefficient| of its input part (score rows: per
    # unit |df/dq|, i.e. the position rows' factor).
    d = np.concatenate([np.tile(a, nb), np.full(3, slack_scale)])
    P0d = P0 * np.outer(d, d)
    cost_scale = 1.0 / float(np.max(np.diag(P0d)[:nu]))
    row_u = np.max(np.abs(G0[:4 * m_q, :nu] * d[:nu]), axis=1)
    row_s = np.max(np.abs(Lq[cons]), axis=1) * float(np.max(a))
    row_scale = 1.0 / np.concatenate([np.where(row_u > 0, row_u, 1.0),
                                      np.where(row_s > 0, row_s, 1.0)])
    out = _Template(E, Lq, Lv, Lq.T @ Lq, P0, G0, lb, ub, np.arange(1.0, N + 1)[:, None],
                    cons, Lq[cons], Lq[cons].sum(axis=1, keepdims=True),
                    Lv[cons].sum(axis=1, keepdims=True), d, cost_scale, row_scale,
                    cost_scale * np.outer(d, d), row_scale[:, None] * d[None, :])
    for arr in (E, Lq, Lv, out.LqtLq, P0, G0, lb, ub, cons, out.LqS, out.reach_q,
                out.reach_v, d, row_scale, out.P_scale, out.G_scale):
        arr.setflags(write=False)
    return out


@dataclass
class QPProblem:
    """``min 1/2 z^T P z + q^T z  s.t.  G z <= h,  lb <= z <= ub`` (qpsolvers form).

    Decision vector ``z = [w_1..w_nb (n_b n), xi, eta_q, eta_v]``: the block
    accelerations (``u_i = w_b`` for every step i of block b, see :attr:`E`), the
    score slack and the position / velocity band slacks.

    Attributes
    ----------
    P : ndarray, shape (nz, nz), nz = n_b n + 3
    q : ndarray, shape (nz,)
    G : ndarray, shape (m, nz), m = 4 n_s n + n_s (n_s constrained steps)
    h : ndarray, shape (m,) (+inf for an unbounded side)
    lb, ub : ndarray, shape (nz,)
        ``+-a_max`` on the accelerations, ``[0, inf)`` on the slacks.
    idx_u : slice
        ``z[idx_u].reshape(n_b, n)`` are the block accelerations (rad/s^2).
    idx_xi : slice
        The score slack (one, L-infinity over the constrained steps; score units).
    idx_eta_q, idx_eta_v : int
        Position (rad) and velocity (rad/s) band slacks.
    rows : dict of str -> slice
        Row blocks of G: ``"q_hi"``, ``"q_lo"``, ``"v_hi"``, ``"v_lo"`` (n_s n rows each,
        step-major, joint-minor) and ``"s"`` (n_s rows), in the order of :attr:`steps`.
    steps : ndarray of int, shape (n_s,)
        The constrained steps (1-based: step i is x_i).
    x_free : ndarray, shape (N_p, 2n+1)
        Predicted states x_1..x_Np for u = 0.
    Lq, Lv : ndarray, shape (N_p, n_b)
        Position / velocity sensitivities of x_1..x_Np to the block inputs.
    E : ndarray, shape (N_p, n_b)
        Block expansion: ``U = E @ W`` (W = block accelerations, shape (n_b, n)).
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
    E: FloatArray
    steps: NDArray[np.intp]
    dfdqd: FloatArray | None = None
    var_scale: FloatArray | None = None
    cost_scale: float = 1.0
    row_scale: FloatArray | None = None
    A: FloatArray | None = None
    b: FloatArray | None = None
    _template: _Template | None = field(default=None, repr=False)

    @property
    def n_vars(self) -> int:
        """Number of decision variables ``n_b n + 3``."""
        return self.P.shape[0]

    @property
    def gamma(self) -> FloatArray:
        """Sensitivity, shape (N_p, 2n+1, n_b n): ``x_i = x_free[i-1] + gamma[i-1] @ W``."""
        N, nb = self.Lq.shape
        n = self.dfdq.size
        out = np.zeros((N, 2 * n + 1, nb * n))
        out[:, 0, :] = np.kron(self.Lq, self.dfdq[None, :])
        if self.dfdqd is not None:
            out[:, 0, :] += np.kron(self.Lv, self.dfdqd[None, :])
        out[:, 1:1 + n, :] = np.kron(self.Lq, np.eye(n)).reshape(N, n, nb * n)
        out[:, 1 + n:, :] = np.kron(self.Lv, np.eye(n)).reshape(N, n, nb * n)
        return out

    def inputs(self, z: ArrayLike) -> FloatArray:
        """Accelerations u_0..u_{N_p-1}, shape (N_p, n), of decision vector ``z``."""
        return self.E @ np.asarray(z)[self.idx_u].reshape(self.E.shape[1], -1)

    def predicted_states(self, z: ArrayLike) -> FloatArray:
        """States x_1..x_Np, shape (N_p, 2n+1), for decision vector ``z``."""
        n = self.dfdq.size
        W = np.asarray(z)[self.idx_u].reshape(self.Lq.shape[1], n)
        dq = self.Lq @ W
        dv = self.Lv @ W
        out = self.x_free.copy()
        out[:, 0] += dq @ self.dfdq
        if self.dfdqd is not None:
            out[:, 0] += dv @ self.dfdqd
        out[:, 1:1 + n] += dq
        out[:, 1 + n:] += dv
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
             v_band: tuple[ArrayLike, ArrayLike] | None = None,
             dfdqd: ArrayLike | None = None) -> QPProblem:
    """Condensed, move-blocked QP of eqs. 10-13 for one MPC tick.

    Parameters
    ----------
    x0 : array_like, shape (2n+1,)
        Current state ``[s, q_d, q_d']`` (score, rad, rad/s).
    x_ref : array_like, shape (N_p, 2n+1)
        Reference ``x_r = [0, q, q']`` for x_1..x_Np (row i is time t + (i+1) dt);
        see :func:`reference_from_promp`.
    band_lo, band_hi : array_like, shape (N_p, n)
        ProMP safe position band for q_1..q_Np (rad); only the rows of the
        constrained steps (:meth:`MPCConfig.steps`) enter the QP.
    dfdq : array_like, shape (n,)
        Score gradient ``df/dq`` (1/rad), held over the horizon.
    config : MPCConfig
    c : array_like, shape (2n+1,), optional
        Known affine term of eq. 10 (:func:`score_drift`), held over the horizon.
    v_band : tuple of array_like, shape (N_p, n) each, optional
        ProMP velocity band (rad/s), intersected with ``+-v_max``.
    dfdqd : array_like, shape (n,), optional
        Score sensitivity to the reference *velocity* (s/rad): the score row of ``B``,
        ``s^{k+1} = s^k + (df/dq)^T q_d'^k dt + (df/dq_d')^T u^k dt``, i.e.
        ``s_i = s_free_i + (df/dq)^T dq_i + (df/dq_d')^T dq'_i``. Zero in eq. 13 as
        printed; the closed loop passes the impedance path (eq. 18: a reference velocity
        change ``dq_d'`` moves ``tau_e`` by ``-w C_d dq_d'``; see
        :func:`exocli.sim.session.run_session`).

    Returns
    -------
    QPProblem
    """
    N = config.horizon
    g = np.asarray(dfdq, dtype=float).reshape(-1)
    n = g.size
    gv = np.zeros(n) if dfdqd is None else np.asarray(dfdqd, dtype=float).reshape(-1)
    _check_shape("dfdqd", gv, (n,))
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
                  float(config.band_slack_quadratic), config.blocks(), config.steps(),
                  float(config.slack_scale))
    nb = T.E.shape[1]
    nu = nb * n
    k = T.steps
    S = T.cons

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

    # cost eq. 11 as 1/2 z^T P z + q^T z; score sensitivity kron(Lq, g^T) (eqs. 9, 12)
    P = T.P0.copy()
    vel_path = bool(np.any(gv))
    Gs = (T.Lq[:, :, None] * g).reshape(N, nu)  # score sensitivity (N_p, n_b n)
    if vel_path:
        Gs += (T.Lv[:, :, None] * gv).reshape(N, nu)
    if config.q_s:
        if vel_path:
            P[:nu, :nu] += (2.0 * config.q_s) * (Gs.T @ Gs)
        else:
            P[:nu, :nu] += (2.0 * config.q_s) * (
                T.LqtLq[:, None, :, None] * np.outer(g, g)[None, :, None, :]).reshape(nu, nu)
    e = x_free - x_ref
    qv = np.empty(nu + 3)
    qv[:nu] = 2.0 * (config.q_s * (Gs.T @ e[:, 0])
                     + config.q_pos * (T.Lq.T @ e[:, 1:1 + n]).ravel()
                     + config.q_vel * (T.Lv.T @ e[:, 1 + n:]).ravel())
    qv[nu] = config.slack_linear
    qv[nu + 1:] = config.band_slack_linear

    # bounds at the constrained steps: ProMP band ∩ joint range; v_max ∩ velocity band
    q_lo = np.maximum(band_lo[S], q_min)
    q_hi = np.minimum(band_hi[S], q_max)
    v_lo, v_hi = -v_max, v_max
    if v_band is not None:
        vb_lo = np.asarray(v_band[0], dtype=float)
        vb_hi = np.asarray(v_band[1], dtype=float)
        _check_shape("v_band[0]", vb_lo, (N, n))
        _check_shape("v_band[1]", vb_hi, (N, n))
        v_lo, v_hi = np.maximum(v_lo, vb_lo[S]), np.minimum(v_hi, vb_hi[S])

    G = T.G0.copy()
    m_q = S.size * n
    G[4 * m_q:, :nu] = Gs[S]  # s_i - xi <= s_max
    qf = x_free[S, 1:1 + n]
    vf = x_free[S, 1 + n:]
    h_qhi, h_qlo = q_hi - qf, qf - q_lo
    h_s = config.s_max - x_free[S, 0]
    # Reachability: with |u| <= a_max, x_i can move at most reach_i from its free value.
    # A bound outside that range (q_1 = q_0 + q_0' dt and s_1 cannot move at all; q_2
    # only by dt^2 a_max) is the current state's violation, not the plan's: it is moved
    # to the reachable extreme (full braking towards it) instead of forcing a slack,
    # which would relax the bound at every step.
    rq = T.reach_q * a_max
    rv = T.reach_v * a_max
    h_qhi = np.maximum(h_qhi, -rq * config.reach_fraction)
    h_qlo = np.maximum(h_qlo, -rq * config.reach_fraction)
    h_vhi = np.maximum(v_hi - vf, -rv * config.reach_fraction)
    h_vlo = np.maximum(vf - v_lo, -rv * config.reach_fraction)
    h_s = np.maximum(h_s, -(T.reach_q[:, 0] * float(np.abs(g) @ a_max)
                            + T.reach_v[:, 0] * float(np.abs(gv) @ a_max))
                     * config.reach_fraction)
    h = np.concatenate([h_qhi.ravel(), h_qlo.ravel(), h_vhi.ravel(), h_vlo.ravel(), h_s])
    rows = {"q_hi": slice(0, m_q), "q_lo": slice(m_q, 2 * m_q),
            "v_hi": slice(2 * m_q, 3 * m_q), "v_lo": slice(3 * m_q, 4 * m_q),
            "s": slice(4 * m_q, 4 * m_q + S.size)}
    return QPProblem(P=P, q=qv, G=G, h=h, lb=T.lb, ub=T.ub, idx_u=slice(0, nu),
                     idx_xi=slice(nu, nu + 1), idx_eta_q=nu + 1, idx_eta_v=nu + 2,
                     rows=rows, x_free=x_free, Lq=T.Lq, Lv=T.Lv, dfdq=g, dfdqd=gv, E=T.E,
                     steps=S + 1, var_scale=T.var_scale, cost_scale=T.cost_scale,
                     row_scale=T.row_scale, _template=T)


def polish_active_set(P: FloatArray, q: FloatArray, G: FloatArray, h: FloatArray,
                      lb: FloatArray, ub: FloatArray, x: FloatArray, z_in: FloatArray,
                      z_box: FloatArray, tol: float = 1e-9) -> FloatArray | None:
    """Exact solution of ``min 1/2 x'Px + q'x, G x <= h, lb <= x <= ub`` on an active set.

    The active set is read off an approximate primal-dual solution: rows with
    ``z_in > tol * max(1, max|z|)`` and bounds with ``|z_box|`` above the same level (sign:
    upper bound for ``z > 0``, lower for ``z < 0``). The KKT system of that equality
    problem is solved with numpy (least squares if the active rows are dependent).

    Parameters
    ----------
    P : ndarray, shape (nv, nv)
    q : ndarray, shape (nv,)
    G : ndarray, shape (m, nv)
    h : ndarray, shape (m,)
    lb, ub : ndarray, shape (nv,)
    x : ndarray, shape (nv,) -- approximate solution (unused except for the sizes)
    z_in : ndarray, shape (m,) -- inequality multipliers (>= 0)
    z_box : ndarray, shape (nv,) -- bound multipliers (signed)
    tol : float

    Returns
    -------
    ndarray, shape (nv,), or None
        None when the polished point is infeasible (by more than ``1e-7`` relative) or a
        multiplier has the wrong sign: keep the approximate solution then.
    """
    nv = x.size
    scale = max(1.0, float(np.max(np.abs(z_in), initial=0.0)),
                float(np.max(np.abs(z_box), initial=0.0)))
    act = np.flatnonzero(z_in > tol * scale)
    up = np.flatnonzero(z_box > tol * scale)
    lo = np.flatnonzero(z_box < -tol * scale)
    k = act.size + up.size + lo.size
    A = np.zeros((k, nv))
    b = np.empty(k)
    A[:act.size] = G[act]
    b[:act.size] = h[act]
    r = act.size
    A[r + np.arange(up.size), up] = 1.0
    b[r:r + up.size] = ub[up]
    r += up.size
    A[r + np.arange(lo.size), lo] = 1.0
    b[r:] = lb[lo]
    K = np.zeros((nv + k, nv + k))
    K[:nv, :nv] = P
    K[:nv, nv:] = A.T
    K[nv:, :nv] = A
    rhs = np.concatenate([-q, b])
    try:
        sol = np.linalg.solve(K, rhs)
    except np.linalg.LinAlgError:
        sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
    if not np.all(np.isfinite(sol)):
        return None
    xp, lam = sol[:nv], sol[nv:]
    lam_in, lam_up, lam_lo = lam[:act.size], lam[act.size:act.size + up.size], \
        lam[act.size + up.size:]
    feas = 1e-7 * max(1.0, float(np.max(np.abs(h), initial=0.0)))
    with np.errstate(invalid="ignore"):
        ok = (float(np.max(G @ xp - h, initial=0.0)) <= feas
              and float(np.max(lb - xp, initial=0.0)) <= feas
              and float(np.max(xp - ub, initial=0.0)) <= feas
              and np.all(lam_in >= -tol * scale) and np.all(lam_up >= -tol * scale)
              and np.all(lam_lo <= tol * scale))
    return xp if ok else None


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
        self._cold_next = False
        self._proxqp = None
        self._ninf: FloatArray | None = None
        self.n_fallbacks = 0
        self.n_unpolished = 0  # solved ticks whose active-set polish was rejected

    def reset(self) -> None:
        """Drop the persistent problem and the warm start (e.g. a new session)."""
        self._qp = None
        self._z_prev = None
        self._cold_next = False

    # -------------------------------------------------------------- solvers
    def _scaled(self, prob: QPProblem) -> tuple[FloatArray, ...]:
        """Problem in the solver's scaled variables ``w = z / d`` (see :func:`_template`).

        The scaling (``prob.var_scale``, ``prob.cost_scale``, ``prob.row_scale``) is fixed
        for a configuration, so the multipliers a warm start reuses keep their meaning.
        Returns ``(P, q, G, h, lb, ub, d, row_scale)``.
        """
        d = prob.var_scale
        rs = prob.row_scale
        T = prob._template
        if T is not None and T.var_scale is d:
            P, G = prob.P * T.P_scale, prob.G * T.G_scale
        else:
            P = prob.P * (prob.cost_scale * np.outer(d, d))
            G = prob.G * (rs[:, None] * d[None, :])
        q = (prob.cost_scale * d) * prob.q
        return P, q, G, prob.h * rs, prob.lb / d, prob.ub / d, d, rs

    def _new_qp(self, n_vars: int, n_in: int):
        """Create and configure the persistent proxsuite problem (not yet initialised)."""
        from proxsuite import proxqp

        cfg = self.config
        backend = getattr(proxqp.dense.DenseBackend, cfg.dense_backend)
        qp = proxqp.dense.QP(n_vars, 0, n_in, True, dense_backend=backend)
        s = qp.settings
        s.eps_abs = cfg.eps_abs
        s.eps_rel = cfg.eps_rel
        s.check_duality_gap = True
        s.eps_duality_gap_abs = cfg.eps_duality_gap_abs
        s.eps_duality_gap_rel = cfg.eps_duality_gap_rel
        s.max_iter = int(cfg.max_iter)
        s.verbose = False
        # The QP is feasible by construction (slacks): an infeasibility certificate is
        # always false (it fired on warm starts with active slacks), so it is disabled.
        s.eps_primal_inf = 1e-14
        s.eps_dual_inf = 1e-14
        s.initial_guess = (proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
                           if self.warm_start else proxqp.InitialGuess.NO_INITIAL_GUESS)
        return qp

    def _proxsuite(self, prob: QPProblem) -> tuple[FloatArray | None, int, str]:
        proxqp = self._proxqp
        if proxqp is None:
            from proxsuite import proxqp
            self._proxqp = proxqp
        cfg = self.config
        P, q, G, h, lb, ub, d, _ = self._scaled(prob)
        qp = self._qp
        iters = 0
        if qp is None:
            self._ninf = np.full(h.shape, -np.inf)
            qp = self._new_qp(prob.n_vars, G.shape[0])
            qp.init(P, q, None, None, G, self._ninf, h, lb, ub)
            self._qp = qp
            qp.solve()
        else:
            # fixed scaling: only the data change (preconditioner of the first tick kept)
            qp.update(H=P, g=q, C=G, l=self._ninf, u=h, l_box=lb, u_box=ub,
                      update_preconditioner=False)
            if self.warm_start and not self._cold_next:
                qp.settings.max_iter = min(int(cfg.warm_max_iter), int(cfg.max_iter))
                qp.solve()
                qp.settings.max_iter = int(cfg.max_iter)
                iters = int(qp.results.info.iter)
                if qp.results.info.status == proxqp.QPSolverOutput.PROXQP_SOLVED:
                    x = self._result(qp.results, P, q, G, h, lb, ub, strict=True)
                    if x is not None:
                        self._cold_next = False
                        return x * d, iters, ""
                    # the warm solve's active set does not satisfy the KKT conditions
                    # (measured: warm solves that stop early, up to 0.12 rad off): cold
            if self.warm_start:
                # Not converged within warm_max_iter, or the previous tick failed: solve
                # cold on a fresh problem. Re-init in place or a NO_INITIAL_GUESS solve
                # keep the stiff ALM parameters of the warm solves and can stall (seen:
                # 1000 iterations where a fresh problem needs 17); for this problem size
                # creating + init costs about one cold solve (~0.5 ms).
                qp = self._new_qp(prob.n_vars, G.shape[0])
                qp.init(P, q, None, None, G, self._ninf, h, lb, ub)
                self._qp = qp
            qp.solve()
        res = qp.results
        status = res.info.status
        iters += int(res.info.iter)
        if status != proxqp.QPSolverOutput.PROXQP_SOLVED:
            self._cold_next = True
            return None, iters, f"proxsuite status {status.name}"
        self._cold_next = False
        return self._result(res, P, q, G, h, lb, ub) * d, iters, ""

    def _result(self, res: Any, P: FloatArray, q: FloatArray, G: FloatArray, h: FloatArray,
                lb: FloatArray, ub: FloatArray, strict: bool = False) -> FloatArray | None:
        """proxsuite's solution, polished on its active set when ``config.polish``.

        A rejected polish returns proxsuite's own solution, or None when ``strict`` (the
        caller then solves again, cold).
        """
        x = np.array(res.x)
        if not self.config.polish:
            return x
        z = np.asarray(res.z)
        m = G.shape[0]
        xp = polish_active_set(P, q, G, h, lb, ub, x, z[:m], z[m:])
        if xp is None:
            if strict:
                return None
            self.n_unpolished += 1
            return x
        return xp

    def _qpsolvers(self, prob: QPProblem) -> tuple[FloatArray | None, int, str]:
        import qpsolvers

        cfg = self.config
        kw: dict[str, object] = {}
        if self.solver == "proxqp":  # same tolerances as the persistent problem
            kw = dict(eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, check_duality_gap=True,
                      eps_duality_gap_abs=cfg.eps_duality_gap_abs,
                      eps_duality_gap_rel=cfg.eps_duality_gap_rel, max_iter=int(cfg.max_iter))
        # the same scaled problem as the persistent proxsuite one
        P, q, G, h, lb, ub, d, _ = self._scaled(prob)
        w0 = None if self._z_prev is None else self._z_prev / d
        problem = qpsolvers.Problem(P, q, G, h, lb=lb, ub=ub)
        sol = qpsolvers.solve_problem(problem, solver=self.solver, initvals=w0, **kw)
        info = sol.extras.get("info") if isinstance(sol.extras, dict) else None
        iters = int(getattr(info, "iter", -1)) if info is not None else -1
        if (self.solver == "proxqp" and not sol.found and info is not None
                and info.status.name == "PROXQP_PRIMAL_INFEASIBLE"):
            # The QP is feasible by construction (slacks), so this certificate is false;
            # proxsuite's eps_primal_inf cannot be set through proxqp.dense.solve. Retry
            # with primal_infeasibility_solving: on a feasible QP the closest feasible
            # problem is the QP itself. Its solution is accepted below (and then checked
            # by step() against feas_tol).
            sol = qpsolvers.solve_problem(problem, solver=self.solver, initvals=w0,
                                          primal_infeasibility_solving=True, **kw)
            info = sol.extras.get("info")
            iters += int(info.iter)
            if info.status.name == "PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE":
                sol.found = sol.x is not None
        if not sol.found or sol.x is None:
            why = f" ({info.status.name})" if info is not None else ""
            return None, iters, f"{self.solver} found no solution{why}"
        return np.asarray(sol.x, dtype=float) * d, iters, ""

    # -------------------------------------------------------------- one tick
    def step(self, x0: ArrayLike, x_ref: ArrayLike, band_lo: ArrayLike, band_hi: ArrayLike,
             dfdq: ArrayLike, *, c: ArrayLike | None = None,
             v_band: tuple[ArrayLike, ArrayLike] | None = None,
             dfdqd: ArrayLike | None = None) -> MPCResult:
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
        prob = build_qp(x0a, xr, band_lo, band_hi, dfdq, cfg, c=c, v_band=v_band,
                        dfdqd=dfdqd)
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
            self._cold_next = True
            return self._fallback(x0a, xr, "solution has NaN/inf", solve_us, build_us, iters)
        viol = prob.max_violation(z)
        if viol > cfg.feas_tol:
            self._cold_next = True
            return self._fallback(x0a, xr, f"solution violates constraints by {viol:.3g}",
                                  solve_us, build_us, iters)
        self._z_prev = z
        xs = np.vstack([x0a, prob.predicted_states(z)])
        u0 = z[prob.idx_u][:n]  # u_0 = first block's acceleration
        # score slack = the predicted excess over s_max at every step (s_1 is forced,
        # see build_qp; steps between constrained ones may exceed it slightly)
        xi = np.maximum(xs[1:, 0] - cfg.s_max, 0.0)
        return MPCResult(u0=u0.copy(), x_pred=xs, q_d=xs[1, 1:1 + n].copy(),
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
