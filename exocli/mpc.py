"""Online trajectory adjustment by model predictive control (paper eqs. 9-13).

The adjuster reshapes the ProMP reference ``y_i = [q, q']`` so that the safety
grader's score ``s = f(q, tau)`` stays under a bound while the adjusted reference
stays inside the ProMP safe band (docs/design.md, section 'MPC').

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

Constraints and slack handling (docs/design.md, section 'MPC')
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
:class:`TrajectoryAdjuster` solves the problem on a fixed scaling (inputs by ``a_max``,
rows and cost normalised once per configuration). Everything that depends only on the
configuration -- the condensed prediction matrices of eq. 10, the cost and constraint
maps of eqs. 11-13, the scaling -- is computed once (:func:`_consts`); per tick only a few
small products with ``[x0, c, df/dq, dfdqd]``, the reference and the band remain.

By default (``solver="daqp"``) each tick is solved by DAQP (``daqp.solve``, a dual
active-set method in C, exact on its final active set) on the
scaled problem, hot-started from the previous tick's active set: its multipliers are
passed as ``dual_start`` (DAQP marks the rows with a nonzero multiplier active, the sign
giving the side). A hot-started solve that fails is repeated cold in the same tick. DAQP
is the default because ``benchmarks/bench_solver.py`` measured its session p99 within
1.2x of the proxsuite path's, below 1 ms and bit-reproducible across processes
(docs/decisions.md, "QP solver: DAQP against the active-set path").

``solver="proxsuite"`` solves each tick by one persistent proxsuite problem
(``proxsuite.proxqp.dense.QP``, ``dense_backend`` PrimalDualLDLT, ``check_duality_gap``
on), created and ``init`` once, then ``update`` + ``solve`` warm-started from the previous
tick's solution (primal only: proxsuite's warm start takes no box multipliers, and the
inequality ones alone made it crawl), capped at ``warm_max_iter``. Not converged within
that: solved again cold on a fresh problem in the same tick (a NO_INITIAL_GUESS solve of
the old object kept its stiff ALM parameters and stalled). Warm and cold give the same
optimum to the solver's tolerance (tests compare them); being iterative, proxsuite's last
bits are not guaranteed to be the same across processes (docs/decisions.md, "QP solver:
DAQP against the active-set path"), DAQP's are.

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
_DAQP_INF = 1e30  # DAQP's "unbounded" (its DAQP_INF)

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


def _approach_speed(g: float, a_max: float, tau: float) -> float:
    """Largest speed (rad/s) towards an edge at the gap ``g >= 0`` (rad) of
    :func:`band_barrier`."""
    return min(g / tau, math.sqrt(2.0 * a_max * g))


def band_barrier(v: float, q: float, lo0: float, hi0: float, lo1: float, hi1: float,
                 dt: float, a_max: float, tau: float) -> float:
    """The velocity of the adjusted reference kept inside a moving band (one joint, one tick).

    Between the MPC's constrained steps the reference ``q_d`` integrates the held input
    and can cross a band edge; this barrier bounds its velocity towards an edge, relative
    to the edge's own velocity ``(hi1 - hi0) / dt``, by ``min(sqrt(2 a_max g), g / tau)``
    at the gap ``g``: ``q_d`` brakes at most at ``a_max`` onto the edge (the largest
    relative speed from which it can still stop at the edge), then closes the last
    ``2 a_max tau^2`` exponentially with time constant ``tau``. Inside the band the new
    gap is at least ``(1 - dt / tau)`` times the old one, so ``q_d`` never crosses an edge.
    An edge that ``q_d`` is already outside of (a safe hold released outside the band)
    bounds nothing: the barrier never asks for a velocity step; the caller brings ``q_d``
    back (the session: a critically damped return to the ProMP reference within
    ``a_max``). (It closed the gap with ``tau``: a 3.2 rad/s reference velocity from rest
    after a hold 31 mrad outside the band, above the velocity limit, measured.)

    Parameters
    ----------
    v : float, rad/s
        The velocity the MPC's input gives for this tick.
    q : float, rad
        ``q_d`` now.
    lo0, hi0, lo1, hi1 : float, rad
        The band now and at the next tick.
    dt : float, s
    a_max : float, rad/s^2
        Braking acceleration (the MPC's input bound).
    tau : float, s
        Time constant at the edge (``> dt``).

    Returns
    -------
    float, rad/s
        ``v``, or the bound it exceeded (the next ``q_d`` is ``q + v dt``).
    """
    g_hi, g_lo = hi0 - q, q - lo0
    if g_hi >= 0.0:
        v_hi = (hi1 - hi0) / dt + _approach_speed(g_hi, a_max, tau)
        if v > v_hi:
            v = v_hi
    if g_lo >= 0.0:
        v_lo = (lo1 - lo0) / dt - _approach_speed(g_lo, a_max, tau)
        if v < v_lo:  # the lower bound wins if a shrinking band leaves no room
            v = v_lo
    return v


# ---------------------------------------------------------------------- condensed QP


@dataclass(frozen=True)
class _Template:
    """Tick-independent parts of the condensed QP (see :func:`_template`)."""

    E: FloatArray  # (N_p, n_b): u_i = sum_b E[i, b] w_b (move blocking)
    Lq: FloatArray  # (N_p, n_b): q_{i+1} gets sum_b Lq[i, b] w_b
    Lv: FloatArray  # (N_p, n_b): q'_{i+1} gets sum_b Lv[i, b] w_b
    P0: FloatArray  # (nz, nz) Hessian without the score term
    G0: FloatArray  # (m, nz) constraint matrix without the score rows' u block
    lb: FloatArray
    ub: FloatArray
    cons: NDArray[np.intp]  # 0-based indices (into x_1..x_Np) of the constrained steps
    LqS: FloatArray  # Lq[cons]
    var_scale: FloatArray  # (nz,) solver variable scaling d (z = d w)
    cost_scale: float
    row_scale: FloatArray  # (m,)
    P_scale: FloatArray  # (nz, nz) = cost_scale d d^T
    G_scale: FloatArray  # (m, nz) = row_scale d^T
    LqT2: FloatArray  # (n_b, N_p) = 2 q_pos Lq^T (position part of the cost gradient)
    LvT2: FloatArray  # (n_b, N_p) = 2 q_vel Lv^T
    LvS: FloatArray  # Lv[cons]
    neg_reach: FloatArray  # (4 n_s, n): -reach of the q_hi, q_lo, v_hi, v_lo rows (rad, rad/s)
    reach_s_q: FloatArray  # (n_s,): score reach per unit |df/dq|^T a_max
    reach_s_v: FloatArray  # (n_s,): score reach per unit |df/dq_d'|^T a_max
    q_scale: FloatArray  # (nz,) = cost_scale d: scaled gradient = q_scale * q
    Ps0: FloatArray  # (nz, nz) scaled Hessian without the score term
    Cs0: FloatArray  # (m + 2 nz, nz) scaled [G0; I; -I] (score rows' u block = 0)
    hbox: FloatArray  # (2 nz,) scaled [ub; -lb]
    Gs_scale: FloatArray  # (n_s, n_b n): scaling of the score rows' u block


@lru_cache(maxsize=16)
def _template(N: int, n: int, dt: float, q_pos: float, q_vel: float, r: float,
              w_quad: float, a_max: tuple[float, ...], w_band_quad: float,
              blocks: tuple[int, ...], steps: tuple[int, ...],
              slack_scale: float, reach_fraction: float = 1.0) -> _Template:
    """Everything of the condensed QP that depends on the configuration only (cached).

    The prediction matrices ``Lq``, ``Lv`` (eq. 10 in closed form with ``U = E W``), the
    Hessian of eq. 11 without the score term, the constraint matrix without the score
    rows, the reachability bounds and the solver scaling. Per tick only ``x0``, the
    reference, the band and the score gradients change (:func:`_tick_terms`).
    """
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
    reach_q = Lq[cons].sum(axis=1, keepdims=True)  # (n_s, 1)
    reach_v = Lv[cons].sum(axis=1, keepdims=True)
    rq, rv = reach_q * a * reach_fraction, reach_v * a * reach_fraction  # (n_s, n)
    P_scale = cost_scale * np.outer(d, d)
    G_scale = row_scale[:, None] * d[None, :]
    Cs0 = np.vstack([G0 * G_scale, np.eye(nz), -np.eye(nz)])
    out = _Template(E, Lq, Lv, P0, G0, lb, ub, cons, Lq[cons], d, cost_scale, row_scale,
                    P_scale, G_scale, 2.0 * q_pos * Lq.T, 2.0 * q_vel * Lv.T, Lv[cons],
                    -np.concatenate([rq, rq, rv, rv]), reach_q[:, 0] * reach_fraction,
                    reach_v[:, 0] * reach_fraction, cost_scale * d, P0 * P_scale, Cs0,
                    np.concatenate([ub / d, -lb / d]), G_scale[4 * m_q:, :nu])
    for arr in (E, Lq, Lv, P0, G0, lb, ub, cons, out.LqS, d, row_scale, out.P_scale,
                out.G_scale, out.LqT2, out.LvT2, out.LvS, out.neg_reach, out.reach_s_q,
                out.reach_s_v, out.q_scale, out.Ps0, out.Cs0, out.hbox, out.Gs_scale):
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
        printed; the closed loop passes the impedance path (eq. 16: a reference velocity
        change ``dq_d'`` moves ``tau_e`` by ``-w C_d dq_d'``; see
        :func:`exocli.sim.session.run_session`).

    Returns
    -------
    QPProblem
    """
    x0, x_ref, band_lo, band_hi, g, gv, cc, vb = _validated(x0, x_ref, band_lo, band_hi,
                                                            dfdq, config, c, v_band, dfdqd)
    K = _consts(config, g.size)
    return _assemble(K.T, _tick_terms(K, config, x0, x_ref, band_lo, band_hi, g, gv, cc, vb),
                     g, gv)


def _assemble(T: _Template, tk: _TickTerms, g: FloatArray, gv: FloatArray) -> QPProblem:
    """The full :class:`QPProblem` of a tick from the template and the tick's terms."""
    n = g.size
    nu = T.E.shape[1] * n
    S = T.cons
    P = T.P0.copy()
    if tk.H_u is not None:
        P[:nu, :nu] += tk.H_u
    G = T.G0.copy()
    m_q = S.size * n
    G[4 * m_q:, :nu] = tk.Gs_S  # s_i - xi <= s_max
    rows = {"q_hi": slice(0, m_q), "q_lo": slice(m_q, 2 * m_q),
            "v_hi": slice(2 * m_q, 3 * m_q), "v_lo": slice(3 * m_q, 4 * m_q),
            "s": slice(4 * m_q, 4 * m_q + S.size)}
    return QPProblem(P=P, q=tk.qv, G=G, h=tk.h, lb=T.lb, ub=T.ub, idx_u=slice(0, nu),
                     idx_xi=slice(nu, nu + 1), idx_eta_q=nu + 1, idx_eta_v=nu + 2,
                     rows=rows, x_free=tk.x_free, Lq=T.Lq, Lv=T.Lv, dfdq=g, dfdqd=gv, E=T.E,
                     steps=S + 1, var_scale=T.var_scale, cost_scale=T.cost_scale,
                     row_scale=T.row_scale, _template=T)


def _validated(x0: ArrayLike, x_ref: ArrayLike, band_lo: ArrayLike, band_hi: ArrayLike,
               dfdq: ArrayLike, config: MPCConfig, c: ArrayLike | None,
               v_band: tuple[ArrayLike, ArrayLike] | None, dfdqd: ArrayLike | None
               ) -> tuple[Any, ...]:
    """The inputs of :func:`build_qp` as float arrays of checked shapes.

    Returns ``(x0, x_ref, band_lo, band_hi, dfdq, dfdqd, c, v_band)``; ``dfdqd`` is zeros
    when None; ``c`` and ``v_band`` stay None when not given.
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
    cc = None
    if c is not None:
        cc = np.asarray(c, dtype=float)
        _check_shape("c", cc, (nx,))
    vb = None
    if v_band is not None:
        vb = (np.asarray(v_band[0], dtype=float), np.asarray(v_band[1], dtype=float))
        _check_shape("v_band[0]", vb[0], (N, n))
        _check_shape("v_band[1]", vb[1], (N, n))
    return x0, x_ref, band_lo, band_hi, g, gv, cc, vb


@dataclass(frozen=True)
class _Consts:
    """Per-(configuration, joint count) constants of the per-tick terms (:func:`_consts`).

    With ``xin = [x0, c, g^T q0', g^T c_v, g, gv]`` (2 (2n+1) + 2 + 2n) the condensed
    prediction is linear (eq. 10 with ``A^k = I + k N_A``, eq. 12): ``vec(x_free) = Mx @
    xin``; the cost gradient is ``Mq @ vec(x_free - x_ref)`` (eq. 11); the free part of
    the constraint rows is ``MF @ xin`` (rows ``-q_i, q_i, -q_i', q_i', -s_i`` at the
    constrained steps); the score rows' input block is ``MG @ xin`` and the reach of the
    score rows ``R_s @ |[g, gv]|``.
    """

    T: _Template
    n: int
    Mx: FloatArray  # (N_p (2n+1), 2 (2n+1) + 2)
    Mq: FloatArray  # (n_b n, N_p (2n+1))
    MF: FloatArray  # (4 n_s n + n_s, 2 (2n+1) + 2)
    sgn: FloatArray  # (4 n_s n,): +1 (upper bound) / -1 (lower bound) of the band rows
    lim: FloatArray  # (4 n_s n,): joint range and v_max rows' bounds (+inf if none)
    neg_reach: FloatArray  # (4 n_s n,) = T.neg_reach.ravel()
    v_tile: FloatArray  # (N_p, n) = v_max (the velocity band when none is given)
    a_max: FloatArray  # (n,)
    zeros_nx: FloatArray  # (2n+1,)
    MG: FloatArray  # (n_s n_b n, len(xin))
    R_s: FloatArray  # (n_s, 2n): minus the score rows' reach per |g_j|, |gv_j|
    band_idx: NDArray[np.intp]  # (4 n_s n,) into [band_hi, band_lo, v_hi, v_lo] (ravelled)
    v_band_flat: FloatArray  # (2 N_p n,) = [v_max, -v_max] tiles (no velocity band given)
    q_slack: FloatArray  # (3,) linear slack penalties [xi, eta_q, eta_v]
    Gam: FloatArray  # (N_p (2n+1), n_b n): vec([0, dq_i, dv_i]) = Gam @ W (eq. 10, U = E W)


@lru_cache(maxsize=32)
def _consts(config: MPCConfig, n: int) -> _Consts:
    """The :class:`_Consts` of ``config`` for ``n`` joints (cached)."""
    q_min, q_max, v_max, a_max = config.limits(n)
    T = _template(config.horizon, n, float(config.dt), float(config.q_pos),
                  float(config.q_vel), float(config.r), float(config.slack_quadratic),
                  tuple(a_max.tolist()), float(config.band_slack_quadratic),
                  config.blocks(), config.steps(), float(config.slack_scale),
                  float(config.reach_fraction))
    N, nx, dt = config.horizon, 2 * n + 1, float(config.dt)
    k = np.arange(1.0, N + 1)
    kk = 0.5 * k * (k - 1)
    nin = 2 * nx + 2 + 2 * n  # len(xin)
    Mx = np.zeros((N, nx, nin))
    eye = np.eye(nx)
    Mx[:, :, :nx] = eye  # x0
    Mx[:, :, nx:2 * nx] = k[:, None, None] * eye  # k c
    for i in range(n):  # q_k += k dt q0' + k(k-1)/2 dt c_v
        Mx[:, 1 + i, 1 + n + i] += k * dt
        Mx[:, 1 + i, nx + 1 + n + i] += kk * dt
    Mx[:, 0, 2 * nx] = k * dt  # s_k += k dt g^T q0'
    Mx[:, 0, 2 * nx + 1] = kk * dt  # s_k += k(k-1)/2 dt g^T c_v
    Mx = Mx.reshape(N * nx, nin)
    Mq = np.zeros((T.E.shape[1], n, N, nx))
    for i in range(n):
        Mq[:, i, :, 1 + i] = T.LqT2
        Mq[:, i, :, 1 + n + i] = T.LvT2
    Mq = Mq.reshape(-1, N * nx)
    S = T.cons
    ns = S.size
    Mxs = Mx.reshape(N, nx, -1)[S]  # (n_s, nx, 2nx+2)
    qf, vf = Mxs[:, 1:1 + n].reshape(ns * n, -1), Mxs[:, 1 + n:].reshape(ns * n, -1)
    MF = np.concatenate([-qf, qf, -vf, vf, -Mxs[:, 0]])
    one = np.ones(ns * n)
    sgn = np.concatenate([one, -one, one, -one])
    lim = np.concatenate([np.tile(q_max, ns), np.tile(-q_min, ns), np.tile(v_max, ns),
                          np.tile(v_max, ns)])
    nb = T.E.shape[1]
    MG = np.zeros((ns, nb, n, nin))
    for j in range(n):
        MG[:, :, j, 2 * nx + 2 + j] = T.LqS
        MG[:, :, j, 2 * nx + 2 + n + j] = T.LvS
    R_s = -np.concatenate([np.outer(T.reach_s_q, a_max), np.outer(T.reach_s_v, a_max)],
                          axis=1)
    # band rows: (block, step, joint) -> index into the ravelled [band_hi, band_lo, v_hi,
    # v_lo] (each N_p x n)
    band_idx = (np.arange(4)[:, None, None] * (N * n) + S[None, :, None] * n
                + np.arange(n)[None, None, :]).ravel()
    v_tile = np.tile(v_max, (N, 1))
    Gam = np.zeros((N, nx, nb, n))
    for j in range(n):
        Gam[:, 1 + j, :, j] = T.Lq
        Gam[:, 1 + n + j, :, j] = T.Lv
    out = _Consts(T, n, Mx, Mq, MF, sgn, lim, T.neg_reach.ravel(), v_tile,
                  a_max, np.zeros(nx), MG.reshape(ns * nb * n, nin), R_s, band_idx,
                  np.concatenate([v_tile.ravel(), -v_tile.ravel()]),
                  np.array([config.slack_linear, config.band_slack_linear,
                            config.band_slack_linear], dtype=float),
                  Gam.reshape(N * nx, nb * n))
    for arr in (out.Gam, Mx, Mq, MF, sgn, lim, out.v_tile, out.zeros_nx, out.MG, R_s, band_idx,
                out.v_band_flat, out.q_slack):
        arr.setflags(write=False)
    return out


@dataclass
class _TickTerms:
    """The tick-dependent parts of the QP (unscaled; see :func:`_tick_terms`)."""

    x_free: FloatArray  # (N_p, 2n+1) predicted x_1..x_Np for u = 0
    qv: FloatArray  # (nz,) linear cost term
    h: FloatArray  # (m,) right-hand side of G z <= h
    Gs_S: FloatArray  # (n_s, n_b n) u block of the score rows
    H_u: FloatArray | None  # (n_b n, n_b n) score term of the Hessian (None if q_s g = 0)
    xin: FloatArray  # the inputs of the linear maps of _Consts


def _tick_terms(K: _Consts, config: MPCConfig, x0: FloatArray, x_ref: FloatArray,
                band_lo: FloatArray, band_hi: FloatArray, g: FloatArray, gv: FloatArray,
                c: FloatArray | None, v_band: tuple[FloatArray, FloatArray] | None
                ) -> _TickTerms:
    """What changes from tick to tick: free response, cost gradient, bounds, score rows.

    Parameters are those of :func:`build_qp` (validated, ``gv`` = ``dfdqd`` or zeros).
    A few small array operations: everything that depends only on the configuration is
    in ``K`` (:class:`_Consts`).
    """
    T = K.T
    n = K.n
    nx = 2 * n + 1
    N, nb = T.E.shape
    nu = nb * n
    S = T.cons
    # free response (u = 0), eq. 10 with A = I + N_A, N_A^2 = 0 (eq. 12):
    # x_k = x0 + k (N_A x0 + c) + k (k - 1) / 2 N_A c,  N_A x = [dt g^T v, dt v, 0]
    gq = float(g @ x0[1 + n:])
    if c is None:
        xin = np.concatenate((x0, K.zeros_nx, (gq, 0.0), g, gv))
    else:
        xin = np.concatenate((x0, c, (gq, float(g @ c[1 + n:])), g, gv))
    x_free = (K.Mx @ xin).reshape(N, nx)

    # cost eq. 11 as 1/2 z^T P z + q^T z; score sensitivity kron(Lq, g^T) (eqs. 9, 12)
    e = x_free - x_ref
    qv = np.concatenate((K.Mq @ e.ravel(), K.q_slack))
    H_u = None
    if config.q_s and (g.any() or gv.any()):
        vel_path = bool(gv.any())
        Gs = (T.Lq[:, :, None] * g).reshape(N, nu)  # score sensitivity (N_p, n_b n)
        if vel_path:
            Gs += (T.Lv[:, :, None] * gv).reshape(N, nu)
        qv[:nu] += (2.0 * config.q_s) * (e[:, 0] @ Gs)
        H_u = (2.0 * config.q_s) * (Gs.T @ Gs)
        Gs_S = Gs[S]
    else:  # the score rows' u block, kron(Lq, g^T) + kron(Lv, gv^T) at the steps S
        Gs_S = (K.MG @ xin).reshape(S.size, nu)

    # bounds at the constrained steps: ProMP band ∩ joint range; v_max ∩ velocity band.
    # Reachability: with |u| <= a_max, x_i can move at most reach_i from its free value.
    # A bound outside that range (q_1 = q_0 + q_0' dt and s_1 cannot move at all; q_2
    # only by dt^2 a_max) is the current state's violation, not the plan's: it is moved
    # to the reachable extreme (full braking towards it) instead of forcing a slack,
    # which would relax the bound at every step (K.neg_reach).
    if v_band is None:
        flat = np.concatenate((band_hi.ravel(), band_lo.ravel(), K.v_band_flat))
    else:
        flat = np.concatenate((band_hi.ravel(), band_lo.ravel(), v_band[1].ravel(),
                               v_band[0].ravel()))
    F = K.MF @ xin  # free part of the rows: -q_i, q_i, -q_i', q_i', -s_i (constrained i)
    m4 = K.lim.size
    h = np.empty(m4 + S.size)
    np.maximum(np.minimum(flat[K.band_idx] * K.sgn, K.lim) + F[:m4], K.neg_reach,
               out=h[:m4])
    # score rows: s_i <= s_max, reachable by at most reach_i |g|^T a_max (+ |gv|^T a_max)
    np.maximum(F[m4:] + config.s_max, K.R_s @ np.abs(xin[-2 * n:]), out=h[m4:])
    return _TickTerms(x_free, qv, h, Gs_S, H_u, xin)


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
        Wall time of the solve (DAQP; proxsuite update + solve; or the one-shot
        backend), microseconds.
    slack : float
        Largest score slack ``max_i xi_i`` (score units); NaN on fallback.
    score_slack : ndarray, shape (N_p,)
    q_slack, v_slack : float
        Position (rad) and velocity (rad/s) band slacks.
    build_time_us : float
        Wall time of :func:`build_qp`, microseconds.
    iterations : int
        Solver iterations, hot and cold attempts added up (-1 if unknown).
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
        ``"daqp"`` (default): DAQP's own ``daqp.solve`` on the scaled problem, hot-started
        from the previous tick's active set (:meth:`_daqp_solve`; chosen by
        ``benchmarks/bench_solver.py``, docs/decisions.md "QP solver: DAQP against the
        active-set path").
        ``"proxsuite"``: one persistent ``proxsuite.proxqp.dense.QP`` (created and
        initialised once, then ``update`` + ``solve`` warm-started from the previous
        tick's primal solution, with ``check_duality_gap`` on), and when that does not
        converge within ``config.warm_max_iter``, cold on a fresh problem
        (:meth:`_proxsuite_fast`). Any other name in ``qpsolvers.available_solvers`` is
        solved one-shot with ``qpsolvers.solve_qp`` (initvals = previous solution).
    warm_start : bool
        proxsuite and daqp; False cold-starts every tick: proxsuite with
        ``NO_INITIAL_GUESS`` on a fresh problem, daqp without ``dual_start``.

    Attributes
    ----------
    n_fallbacks : int
        Ticks that fell back to the ProMP reference.
    n_warm, n_cold : int
        Ticks solved by a warm-started solve, by a cold one (``"proxsuite"``: the
        persistent problem warm, a fresh problem cold; ``"daqp"``: hot-started DAQP
        solves, cold ones).
    """

    def __init__(self, config: MPCConfig, n_joints: int, solver: str = "daqp", *,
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
        self._K = _consts(config, self.n)
        T = self._K.T
        self._T = T
        nz = T.P0.shape[0]
        m = T.G0.shape[0]
        # scaled constraints [G; I; -I] z <= [h; ub; -lb] (only the score rows' input
        # block and h change per tick) and the solver's view of G (its first m rows)
        self._C = np.array(T.Cs0)
        self._hC = np.concatenate([np.zeros(m), T.hbox])
        self._G = self._C[:m]
        self._h = self._hC[:m]
        self._srows = slice(m - T.cons.size, m)  # the score rows
        self._nu = nz - 3
        self._viol_scale = np.concatenate([1.0 / T.row_scale, T.var_scale, T.var_scale])
        self._qp = None  # persistent proxsuite problem
        self._z_prev: FloatArray | None = None  # previous solution (unscaled)
        self._ws_prev: FloatArray | None = None  # the same, scaled (proxsuite's x)
        self._cold_next = False
        self._proxqp = None
        if solver == "proxsuite":  # imported now, not in the first tick that needs it
            from proxsuite import proxqp
            self._proxqp = proxqp
        self._ninf = np.full(m, -np.inf)
        # DAQP's form: bupper / blower of [z (box, first nz entries); G z] (DAQP takes
        # +-1e30 as unbounded); its multipliers of the previous tick (hot start)
        self._daqp = None
        self._daqp_lam: FloatArray | None = None
        if solver == "daqp":
            import daqp
            self._daqp = daqp
            box_hi, box_lo = T.hbox[:nz], -T.hbox[nz:]
            self._daqp_bu = np.concatenate([np.minimum(box_hi, _DAQP_INF), np.zeros(m)])
            self._daqp_bl = np.concatenate([np.maximum(box_lo, -_DAQP_INF),
                                            np.full(m, -_DAQP_INF)])
            self._daqp_sense = np.zeros(nz + m, dtype=np.intc)
            self._daqp_P0 = np.array(T.Ps0)
        self.n_fallbacks = 0
        self.n_warm = 0
        self.n_cold = 0

    def reset(self) -> None:
        """Drop the persistent problem and the warm start (e.g. a new session)."""
        self._qp = None
        self._daqp_lam = None
        self._z_prev = None
        self._ws_prev = None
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
        s.initial_guess = (proxqp.InitialGuess.WARM_START if self.warm_start
                           else proxqp.InitialGuess.NO_INITIAL_GUESS)
        return qp

    def _proxsuite_fast(self, P: FloatArray, q: FloatArray, P_changed: bool
                        ) -> tuple[FloatArray | None, int, str]:
        """Solve the tick's scaled problem (held in ``self._C``, ``self._hC``).

        Order: the persistent problem warm-started from the previous tick's solution
        (at most ``config.warm_max_iter`` iterations), then cold on a fresh problem.

        Parameters
        ----------
        P : ndarray, shape (nz, nz)
            The scaled Hessian.
        q : ndarray, shape (nz,)
            The scaled linear cost.
        P_changed : bool
            The Hessian differs from the template's (a score term, ``q_s > 0``).

        Returns
        -------
        (z, iterations, message)
            The scaled solution (None on failure), proxsuite's iterations (warm and cold
            attempts added up) and why it failed ("" when solved).
        """
        cfg = self.config
        T = self._T
        proxqp = self._proxqp
        if proxqp is None:
            from proxsuite import proxqp
            self._proxqp = proxqp
        G, h = self._G, self._h
        lb, ub = T.lb / T.var_scale, T.ub / T.var_scale
        qp = self._qp
        iters = 0
        if qp is not None:
            # fixed scaling: only the data change (preconditioner of the first tick kept)
            qp.update(H=P if P_changed else None, g=q, C=G, u=h,
                      update_preconditioner=False)
        if qp is not None and self.warm_start and not self._cold_next \
                and self._ws_prev is not None:
            qp.settings.max_iter = min(int(cfg.warm_max_iter), int(cfg.max_iter))
            # primal warm start only: proxsuite's warm start takes no box multipliers, and
            # the inequality ones without them made it crawl (2604 inner iterations where
            # the primal alone needs 5, measured)
            qp.solve(self._ws_prev, None, None)
            qp.settings.max_iter = int(cfg.max_iter)
            iters = int(qp.results.info.iter)
            if qp.results.info.status == proxqp.QPSolverOutput.PROXQP_SOLVED:
                self._ws_prev = np.array(qp.results.x)
                self.n_warm += 1
                return self._ws_prev, iters, ""
        if self.warm_start or qp is None:
            # Not converged within warm_max_iter, or the previous tick failed: solve
            # cold on a fresh problem. Re-init in place or a NO_INITIAL_GUESS solve
            # keep the stiff ALM parameters of the warm solves and can stall (seen:
            # 1000 iterations where a fresh problem needs 17); for this problem size
            # creating + init costs about one cold solve (~0.5 ms).
            qp = self._new_qp(P.shape[0], G.shape[0])
            qp.init(P, q, None, None, G, self._ninf, h, lb, ub)
            self._qp = qp
            qp.settings.initial_guess = proxqp.InitialGuess.NO_INITIAL_GUESS
            qp.solve()
            if self.warm_start:
                qp.settings.initial_guess = proxqp.InitialGuess.WARM_START
        else:
            qp.solve()
        res = qp.results
        status = res.info.status
        iters += int(res.info.iter)
        if status != proxqp.QPSolverOutput.PROXQP_SOLVED:
            self._cold_next = True
            return None, iters, f"proxsuite status {status.name}"
        self._cold_next = False
        self.n_cold += 1
        self._ws_prev = np.array(res.x)
        return self._ws_prev, iters, ""

    def _daqp_solve(self, P: FloatArray, q: FloatArray) -> tuple[FloatArray | None, int, str]:
        """Solve the tick's scaled problem (``self._G``, ``self._h``) with DAQP.

        ``daqp.solve`` with the box as DAQP's simple bounds and ``G z <= h`` as its
        general rows, hot-started from the previous tick's multipliers (``dual_start``:
        the rows with a nonzero multiplier start active, on the side of its sign). A
        hot-started solve that does not end optimal is repeated cold (same tick).

        Parameters
        ----------
        P : ndarray, shape (nz, nz)
            The scaled Hessian.
        q : ndarray, shape (nz,)
            The scaled linear cost.

        Returns
        -------
        (z, iterations, message)
            The scaled solution (None on failure), DAQP's iterations (hot and cold
            attempts added up) and why it failed ("" when solved).
        """
        daqp = self._daqp
        nz = P.shape[0]
        if not P.flags.writeable:  # the template's (read-only) Hessian: daqp.solve takes
            P = self._daqp_P0  # writable buffers only (its copy, made once)
        bu = self._daqp_bu
        bu[nz:] = self._h
        lam = self._daqp_lam if self.warm_start else None
        iters = 0
        flag = 0
        for start in ((lam, None) if lam is not None else (None,)):
            x, _, flag, info = daqp.solve(P, q, self._G, bu, self._daqp_bl,
                                          self._daqp_sense, dual_start=start)
            iters += int(info["iterations"])
            if flag > 0:
                self._daqp_lam = np.array(info["lam"])
                if start is None:
                    self.n_cold += 1
                else:
                    self.n_warm += 1
                return np.asarray(x, dtype=float), iters, ""
        self._daqp_lam = None
        return None, iters, f"daqp exit flag {flag}"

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
        T = self._T
        x0a = np.asarray(x0, dtype=float)
        xr = np.asarray(x_ref, dtype=float)
        _check_shape("x0", x0a, (2 * n + 1,))
        _check_shape("x_ref", xr, (N, 2 * n + 1))
        t0 = time.perf_counter()
        x0a, xr, lo, hi, g, gv, cc, vb = _validated(x0a, xr, band_lo, band_hi, dfdq, cfg, c,
                                                    v_band, dfdqd)
        _check_shape("dfdq", g, (n,))
        tk = _tick_terms(self._K, cfg, x0a, xr, lo, hi, g, gv, cc, vb)
        t1 = time.perf_counter()
        build_us = (t1 - t0) * 1e6
        if not (math.isfinite(float(tk.qv.sum())) and math.isfinite(float(g.sum() + gv.sum()))
                and not math.isnan(float(tk.h.sum()))):
            return self._fallback(x0a, xr, "non-finite input", 0.0, build_us)
        try:
            if self.solver in ("proxsuite", "daqp"):
                # the scaled problem (fixed scaling, see _template): only q, h, the score
                # rows' input block and (q_s > 0) the Hessian's input block change
                q = T.q_scale * tk.qv
                np.multiply(tk.h, T.row_scale, out=self._h)
                self._C[self._srows, :self._nu] = tk.Gs_S * T.Gs_scale
                P = T.Ps0
                if tk.H_u is not None:
                    P = P.copy()
                    P[:self._nu, :self._nu] += tk.H_u * T.P_scale[:self._nu, :self._nu]
                if self.solver == "daqp":
                    zs, iters, msg = self._daqp_solve(P, q)
                else:
                    zs, iters, msg = self._proxsuite_fast(P, q, tk.H_u is not None)
                z = None if zs is None else zs * T.var_scale
                viol = math.inf
                if zs is not None and math.isfinite(float(zs.sum())):
                    r = self._C @ zs - self._hC
                    viol = max(float((r * self._viol_scale).max()), 0.0)
            else:
                prob = _assemble(T, tk, g, gv)
                z, iters, msg = self._qpsolvers(prob)
                viol = math.inf if z is None else prob.max_violation(z)
        except Exception as exc:  # a solver failure must not stop a session
            self._qp = None
            z, iters, msg = None, -1, f"{self.solver} raised {type(exc).__name__}: {exc}"
        solve_us = (time.perf_counter() - t1) * 1e6
        if z is None:
            return self._fallback(x0a, xr, msg, solve_us, build_us, iters)
        if not math.isfinite(float(z.sum())):
            self._cold_next = True
            return self._fallback(x0a, xr, "solution has NaN/inf", solve_us, build_us, iters)
        if viol > cfg.feas_tol:
            self._cold_next = True
            return self._fallback(x0a, xr, f"solution violates constraints by {viol:.3g}",
                                  solve_us, build_us, iters)
        self._z_prev = z
        nu = self._nu
        # x_i = x_free_i + [g^T dq_i + gv^T dv_i, dq_i, dv_i] (eq. 10 condensed, U = E W)
        D = (self._K.Gam @ z[:nu]).reshape(N, 2 * n + 1)  # [0, dq_i, dv_i]
        D[:, 0] = D[:, 1:] @ tk.xin[-2 * n:]
        xs = np.empty((N + 1, 2 * n + 1))
        xs[0] = x0a
        np.add(tk.x_free, D, out=xs[1:])
        u0 = z[:n]  # u_0 = first block's acceleration
        # score slack = the predicted excess over s_max at every step (s_1 is forced,
        # see build_qp; steps between constrained ones may exceed it slightly)
        xi = np.maximum(xs[1:, 0] - cfg.s_max, 0.0)
        return MPCResult(u0=u0.copy(), x_pred=xs, q_d=xs[1, 1:1 + n].copy(),
                         qd_d=xs[1, 1 + n:].copy(), status="solved", solve_time_us=solve_us,
                         slack=float(xi.max()), score_slack=xi,
                         q_slack=max(float(z[nu + 1]), 0.0) + 0.0,  # + 0.0: no -0.0
                         v_slack=max(float(z[nu + 2]), 0.0) + 0.0,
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
        self._ws_prev = None
        self._daqp_lam = None
        self.n_fallbacks += 1
        N = self.config.horizon
        return MPCResult(u0=np.zeros(n), x_pred=x_pred, q_d=q_d, qd_d=qd_d, status="fallback",
                         solve_time_us=solve_us, slack=math.nan,
                         score_slack=np.full(N, np.nan), q_slack=math.nan, v_slack=math.nan,
                         build_time_us=build_us, iterations=iters, message=message)
