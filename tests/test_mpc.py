"""Tests of exocli.mpc: the trajectory adjuster of eqs. 9-13."""

from __future__ import annotations

import numpy as np
import pytest

from exocli.errors import DataError, ParameterError
from exocli.mpc import (
    MPCConfig,
    TrajectoryAdjuster,
    available_solvers,
    band_barrier,
    bands_from_promp,
    build_qp,
    dynamics_matrices,
    predict,
    reference_from_promp,
    score_drift,
)

N_J = 3
WIDE = dict(v_max=100.0, a_max=1e4, s_max=1e6)  # nothing active


def _scenario(cfg: MPCConfig, seed: int = 0, t0: float = 0.0, half_width: float = 0.1):
    """A moving sinusoidal reference, a band around it and a nonzero score gradient."""
    rng = np.random.default_rng(seed)
    N = cfg.horizon
    t = t0 + np.arange(1, N + 1) * cfg.dt
    phase = np.arange(N_J)
    q_ref = 0.5 * np.sin(t[:, None] + phase)
    v_ref = 0.5 * np.cos(t[:, None] + phase)
    x_ref = np.concatenate([np.zeros((N, 1)), q_ref, v_ref], axis=1)
    x0 = np.concatenate([[2.0], q_ref[0] + 0.01 * rng.standard_normal(N_J), v_ref[0]])
    dfdq = rng.normal(size=N_J)
    return x0, x_ref, q_ref - half_width, q_ref + half_width, dfdq


def _riccati(A, B, Q, R, x0, x_ref, c):
    """Finite-horizon LQ tracking by a backward Riccati recursion (independent of the QP).

    V_i(x) = x^T P_i x - 2 p_i^T x + const; stage cost on x_1..x_N, input cost on u_0..u_{N-1}.
    """
    N = x_ref.shape[0]
    P, p = Q.copy(), Q @ x_ref[N - 1]
    gains = []
    for i in range(N - 1, -1, -1):
        M = R + B.T @ P @ B
        K = np.linalg.solve(M, B.T @ P @ A)
        kff = -np.linalg.solve(M, B.T @ (P @ c - p))
        Acl = A - B @ K
        d = B @ kff + c
        P_new = K.T @ R @ K + Acl.T @ P @ Acl
        p_new = K.T @ R @ kff - Acl.T @ P @ d + Acl.T @ p
        gains.append((K, kff))
        if i >= 1:
            P, p = P_new + Q, p_new + Q @ x_ref[i - 1]
    gains.reverse()
    x = x0.copy()
    xs, us = [x0], []
    for K, kff in gains:
        u = -K @ x + kff
        x = A @ x + B @ u + c
        us.append(u)
        xs.append(x)
    return np.array(xs), np.array(us)


def _hard_violation(res, cfg, band_lo, band_hi, n=N_J):
    """Largest violation of band, range, velocity (at the constrained steps) and a_max."""
    q_min, q_max, v_max, a_max = cfg.limits(n)
    S = np.asarray(cfg.steps()) - 1
    X = res.x_pred[1:][S]
    u = np.diff(res.x_pred[:, 1 + n:], axis=0) / cfg.dt
    lo, hi = np.maximum(band_lo[S], q_min), np.minimum(band_hi[S], q_max)
    return max(np.max(lo - X[:, 1:1 + n]), np.max(X[:, 1:1 + n] - hi),
               np.max(np.abs(X[:, 1 + n:]) - v_max), np.max(np.abs(u) - a_max), 0.0)


def _blocked_lq(cfg, x0, x_ref, g):
    """Unconstrained minimiser of eq. 11 over the blocked inputs, from rollouts only."""
    N, n = cfg.horizon, g.size
    blocks = cfg.blocks()
    nb = len(blocks)
    E = np.zeros((N, nb))
    E[np.arange(N), np.repeat(np.arange(nb), blocks)] = 1.0
    w = np.sqrt(np.r_[cfg.q_s, [cfg.q_pos] * n, [cfg.q_vel] * n])
    free = predict(x0, np.zeros((N, n)), g, cfg.dt)[1:]
    cols = []
    for k in range(nb * n):
        W = np.zeros(nb * n)
        W[k] = 1.0
        cols.append((predict(x0, E @ W.reshape(nb, n), g, cfg.dt)[1:] - free).ravel())
    M = np.array(cols).T * np.tile(w, N)[:, None]  # weighted state sensitivity
    Ru = np.sqrt(cfg.r) * np.kron(E, np.eye(n))  # ||U||_R over all N steps
    A = np.vstack([M, Ru])
    b = np.concatenate([((x_ref - free) * w).ravel(), np.zeros(N * n)])
    W = np.linalg.lstsq(A, b, rcond=None)[0].reshape(nb, n)
    U = E @ W
    return predict(x0, U, g, cfg.dt), U


# ---------------------------------------------------------------------- model


def test_dynamics_matrices_match_eqs_12_13():
    g = np.array([0.3, -1.2, 2.0])
    dt = 0.01
    A, B = dynamics_matrices(g, dt)
    I3, Z3 = np.eye(3), np.zeros((3, 3))
    A_ref = np.block([[np.ones((1, 1)), np.zeros((1, 3)), g[None, :] * dt],
                      [np.zeros((3, 1)), I3, I3 * dt],
                      [np.zeros((3, 1)), Z3, I3]])
    B_ref = np.vstack([np.zeros((1, 3)), Z3, I3 * dt])
    np.testing.assert_array_equal(A, A_ref)
    np.testing.assert_array_equal(B, B_ref)


@pytest.mark.parametrize("n_blocks", [None, 5, 3])
def test_condensed_prediction_and_cost_match_rollout(n_blocks):
    cfg = MPCConfig(n_blocks=n_blocks)
    x0, x_ref, lo, hi, g = _scenario(cfg, seed=1)
    c = np.r_[0.02, 0.001 * np.ones(N_J), -0.003 * np.ones(N_J)]  # general affine term
    prob = build_qp(x0, x_ref, lo, hi, g, cfg, c=c)
    nb = len(cfg.blocks())
    assert nb == (cfg.horizon if n_blocks is None else n_blocks)
    W = np.random.default_rng(2).normal(size=(nb, N_J))
    z = np.zeros(prob.n_vars)
    z[prob.idx_u] = W.ravel()
    U = prob.inputs(z)  # piecewise constant over the blocks
    assert U.shape == (cfg.horizon, N_J)
    np.testing.assert_array_equal(np.unique(U[:, 0]).size, nb)
    X = predict(x0, U, g, cfg.dt, c)  # exact prediction (no blocking in the model)
    np.testing.assert_allclose(prob.predicted_states(z), X[1:], atol=1e-13)
    np.testing.assert_allclose(prob.x_free + prob.gamma @ W.ravel(), X[1:], atol=1e-13)
    w = np.r_[cfg.q_s, [cfg.q_pos] * N_J, [cfg.q_vel] * N_J]
    J = np.sum(w * (X[1:] - x_ref) ** 2) + cfg.r * np.sum(U**2)  # eq. 11
    J0 = np.sum(w * (prob.x_free - x_ref) ** 2)
    zs = z.copy()
    zs[prob.idx_xi], zs[prob.idx_eta_q], zs[prob.idx_eta_v] = 0.3, 0.02, 0.1
    pen = (cfg.slack_linear * 0.3 + cfg.slack_quadratic * 0.09
           + cfg.band_slack_linear * 0.12 + cfg.band_slack_quadratic * (0.02**2 + 0.1**2))
    assert 0.5 * z @ prob.P @ z + prob.q @ z + J0 == pytest.approx(J, rel=1e-12)
    assert 0.5 * zs @ prob.P @ zs + prob.q @ zs + J0 == pytest.approx(J + pen, rel=1e-12)
    assert prob.A is None and prob.b is None
    assert prob.n_vars == nb * N_J + 3


def test_blocks_and_constrained_steps():
    cfg = MPCConfig()
    assert cfg.blocks() == (4, 4, 4, 4, 4)
    assert cfg.steps() == (2, 4, 8, 12, 16, 20)
    assert MPCConfig(horizon=10, n_blocks=3).blocks() == (4, 3, 3)
    assert MPCConfig(horizon=3, n_blocks=5).blocks() == (1, 1, 1)  # clipped to horizon
    assert MPCConfig(n_blocks=None).blocks() == (1,) * 20
    assert MPCConfig(constraint_steps="all").steps() == tuple(range(1, 21))
    assert MPCConfig(constraint_steps=[20, 3, 3]).steps() == (3, 20)
    assert MPCConfig(horizon=1).steps() == (1,)
    x0, x_ref, lo, hi, g = _scenario(cfg)
    prob = build_qp(x0, x_ref, lo, hi, g, cfg)
    np.testing.assert_array_equal(prob.steps, cfg.steps())
    assert prob.G.shape == (4 * 6 * N_J + 6, 5 * N_J + 3)
    for bad in (0, 2.5, -1):
        with pytest.raises(ParameterError):
            MPCConfig(n_blocks=bad)
    for bad in ((0, 3), (21,), (), "some"):
        with pytest.raises(ParameterError):
            MPCConfig(constraint_steps=bad)
    with pytest.raises(ParameterError):
        MPCConfig(dense_backend="Sparse")


def test_score_drift_is_dfdtau_dot_tau_rate_dt_and_checks_sizes():
    c = score_drift([1.0, 2.0, 0.0], [0.5, -1.0, 3.0], 0.01)
    np.testing.assert_allclose(c, np.r_[-0.015, np.zeros(6)])
    with pytest.raises(DataError):
        score_drift([1.0, 2.0], [0.5, -1.0, 3.0], 0.01)


def test_promp_layout_helpers():
    y = np.arange(12.0).reshape(2, 6)  # [q1, q1', q2, q2', q3, q3']
    xr = reference_from_promp(y)
    np.testing.assert_array_equal(xr[0], [0, 0, 2, 4, 1, 3, 5])
    lo, hi, (vlo, vhi) = bands_from_promp(y - 1, y + 1)
    np.testing.assert_array_equal(lo[1], [5, 7, 9])
    np.testing.assert_array_equal(vhi[0], [2, 4, 6])


# ---------------------------------------------------------------------- constraint rows


def test_constraint_rows_reproduce_bounds_at_constrained_steps():
    """With blocking, the rows are the band / limits at the constrained steps only."""
    rng = np.random.default_rng(13)
    base = MPCConfig()
    x0, x_ref, _, _, g = _scenario(base, seed=13)
    N, n = base.horizon, N_J
    S = np.asarray(base.steps()) - 1
    nb = len(base.blocks())
    W = rng.uniform(-5, 5, size=(nb, n))
    prob0 = build_qp(x0, x_ref, x_ref[:, 1:4] - 1, x_ref[:, 1:4] + 1, g, base)
    z = np.zeros(prob0.n_vars)
    z[prob0.idx_u] = W.ravel()
    X = predict(x0, prob0.inputs(z), g, base.dt)[1:]
    qX, vX, sX = X[:, 1:1 + n], X[:, 1 + n:], X[:, 0]
    cfg = MPCConfig(a_max=10.0, v_max=float(np.abs(vX[S]).max()), s_max=float(sX[S].max()))
    # the band is the trajectory at every step; only the constrained steps give rows
    prob = build_qp(x0, x_ref, qX, qX + 0.5, g, cfg, v_band=(vX - 1.0, vX))
    r = prob.G @ z - prob.h
    assert np.all(r <= 1e-12)
    assert prob.G.shape[0] == 4 * S.size * n + S.size
    np.testing.assert_allclose(r[prob.rows["q_lo"]], 0.0, atol=1e-12)
    np.testing.assert_allclose(r[prob.rows["v_hi"]], 0.0, atol=1e-12)
    np.testing.assert_allclose(r[prob.rows["q_hi"]], -0.5, atol=1e-12)
    r_s = r[prob.rows["s"]]
    assert abs(r_s.max()) < 1e-12 and np.argmax(r_s) == np.argmax(sX[S])
    # rows are step-major, joint-minor, in the order of prob.steps
    np.testing.assert_allclose((prob.G[prob.rows["q_lo"]] @ z).reshape(S.size, n),
                               -(qX[S] - prob.x_free[S, 1:1 + n]), atol=1e-12)
    # a band violated only between constrained steps does not enter the QP
    lo2 = qX.copy()
    off = [i for i in range(N) if i not in S][0]
    lo2[off] += 1.0
    prob2 = build_qp(x0, x_ref, lo2, qX + 0.5, g, cfg, v_band=(vX - 1.0, vX))
    np.testing.assert_array_equal(prob2.h, prob.h)


def test_constraint_rows_reproduce_bounds():
    """A u whose trajectory sits exactly on every bound makes those rows active (= 0)."""
    rng = np.random.default_rng(3)
    full = dict(n_blocks=None, constraint_steps="all")  # the unblocked problem
    base = MPCConfig(**full)
    x0, x_ref, _, _, g = _scenario(base, seed=3)
    N, n = base.horizon, N_J
    U = rng.uniform(-5, 5, size=(N, n))
    U[4, 1] = 10.0  # on the acceleration limit
    X = predict(x0, U, g, base.dt)[1:]
    qX, vX, sX = X[:, 1:1 + n], X[:, 1 + n:], X[:, 0]
    cfg = MPCConfig(a_max=10.0, v_max=float(np.abs(vX).max()), s_max=float(sX.max()),
                    q_max=tuple(qX.max(axis=0) + [0.0, 1.0, 1.0]), q_min=-10.0, **full)
    # band touches the trajectory everywhere; joint 0's joint-range bound equals its max
    band_lo, band_hi = qX.copy(), qX.copy()
    band_hi[:, 0] += 0.5
    prob = build_qp(x0, x_ref, band_lo, band_hi, g, cfg, v_band=(vX, vX + 1.0))
    z = np.zeros(prob.n_vars)
    z[prob.idx_u] = U.ravel()
    r = prob.G @ z - prob.h
    assert np.all(r <= 1e-12)
    np.testing.assert_allclose(r[prob.rows["q_lo"]], 0.0, atol=1e-12)  # band_lo
    r_hi = r[prob.rows["q_hi"]].reshape(N, n)
    np.testing.assert_allclose(r_hi[:, 1:], 0.0, atol=1e-12)  # band_hi
    i_max = int(np.argmax(qX[:, 0]))
    assert abs(r_hi[i_max, 0]) < 1e-12  # joint range q_max
    assert np.all(r_hi[np.arange(N) != i_max, 0] < 0)
    np.testing.assert_allclose(r[prob.rows["v_lo"]], 0.0, atol=1e-12)  # velocity band
    r_vhi = r[prob.rows["v_hi"]]
    assert abs(r_vhi.max()) < 1e-12  # v_max at the fastest sample
    r_s = r[prob.rows["s"]]
    assert abs(r_s.max()) < 1e-12 and np.argmax(r_s) == np.argmax(sX)  # score bound
    assert z[prob.idx_u][4 * n + 1] == prob.ub[prob.idx_u][4 * n + 1] == 10.0  # a_max
    # one step past any bound makes exactly that row positive
    z2 = z.copy()
    z2[prob.idx_u.start + (N - 2) * n + 2] += 1.0  # u_{N-2}, joint 2: moves q_N, v_{N-1}
    r2 = (prob.G @ z2 - prob.h)[prob.rows["q_hi"]].reshape(N, n)
    assert r2[N - 1, 2] == pytest.approx(cfg.dt**2) and np.all(r2[: N - 1, 2] <= 1e-12)
    # slacks relax their rows by exactly their value
    z3 = z2.copy()
    z3[prob.idx_eta_q] = cfg.dt**2
    assert (prob.G @ z3 - prob.h)[prob.rows["q_hi"]].max() <= 1e-12


# ---------------------------------------------------------------------- solutions


@pytest.mark.parametrize("n_blocks", [5, 4, 1])
def test_unconstrained_solution_equals_blocked_lq(n_blocks):
    """Zero score gradient, nothing active: the LQ optimum over the blocked inputs."""
    cfg = MPCConfig(n_blocks=n_blocks, **WIDE)
    x0, x_ref, lo, hi, _ = _scenario(cfg, seed=4, half_width=10.0)
    g = np.zeros(N_J)
    res = TrajectoryAdjuster(cfg, N_J).step(x0, x_ref, lo, hi, g)
    assert res.status == "solved"
    xs, us = _blocked_lq(cfg, x0, x_ref, g)
    np.testing.assert_allclose(res.u0, us[0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(res.x_pred, xs, atol=1e-8)
    assert max(res.slack, res.q_slack, res.v_slack) < 2e-6


def test_unconstrained_solution_equals_riccati_lq():
    cfg = MPCConfig(n_blocks=None, **WIDE)  # no blocking: the paper's full problem
    x0, x_ref, lo, hi, _ = _scenario(cfg, seed=4, half_width=10.0)
    g = np.zeros(N_J)  # zero score gradient
    res = TrajectoryAdjuster(cfg, N_J).step(x0, x_ref, lo, hi, g)
    assert res.status == "solved"
    A, B = dynamics_matrices(g, cfg.dt)
    Q = np.diag(np.r_[cfg.q_s, [cfg.q_pos] * N_J, [cfg.q_vel] * N_J])
    xs, us = _riccati(A, B, Q, cfg.r * np.eye(N_J), x0, x_ref, np.zeros(2 * N_J + 1))
    np.testing.assert_allclose(res.u0, us[0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(res.x_pred, xs, atol=1e-8)
    assert max(res.slack, res.q_slack, res.v_slack) < 2e-6  # ~ eps_abs (1e-6)


def test_warm_and_cold_solves_agree():
    cfg = MPCConfig(v_max=0.6, a_max=6.0)
    warm = TrajectoryAdjuster(cfg, N_J, solver="proxsuite")
    cold = TrajectoryAdjuster(cfg, N_J, solver="proxsuite", warm_start=False)
    for k in range(15):
        x0, x_ref, lo, hi, g = _scenario(cfg, seed=5, t0=k * cfg.dt, half_width=0.05)
        x0[0] = 4.0 + 0.1 * k
        rw = warm.step(x0, x_ref, lo, hi, g)
        rc = cold.step(x0, x_ref, lo, hi, g)
        fresh = TrajectoryAdjuster(cfg, N_J, solver="proxsuite").step(x0, x_ref, lo, hi, g)
        assert rw.status == rc.status == fresh.status == "solved"
        np.testing.assert_allclose(rw.x_pred, rc.x_pred, atol=1e-6)
        np.testing.assert_allclose(rw.x_pred, fresh.x_pred, atol=1e-6)
        np.testing.assert_allclose(rw.u0, rc.u0, atol=1e-6)
    assert warm.n_warm >= 10  # the persistent problem, warm-started, solved most ticks
    assert cold.n_warm == 0 and cold.n_cold == 15


def test_persistent_proxsuite_equals_daqp_on_binding_ticks():
    """The proxsuite path (one persistent problem, warm-started; cold only when the warm
    solve does not converge) and the default DAQP path give the same plans on ticks where
    the score bound and the band bind now and then."""
    cfg = MPCConfig(v_max=0.6, a_max=6.0)
    prox = TrajectoryAdjuster(cfg, N_J, solver="proxsuite")
    daqp_adj = TrajectoryAdjuster(cfg, N_J)
    qp_objects = set()
    for k in range(40):
        x0, x_ref, lo, hi, g = _scenario(cfg, seed=15, t0=k * cfg.dt, half_width=0.04)
        x0[0] = 4.0 + 2.0 * np.sin(k / 6.0)  # the score crosses s_max = 5 and back
        x_ref[:, 1:1 + N_J] += 0.06 * np.sin(k / 5.0)  # the band binds now and then
        rp = prox.step(x0, x_ref, lo, hi, g)
        rd = daqp_adj.step(x0, x_ref, lo, hi, g)
        assert rp.status == rd.status == "solved"
        np.testing.assert_allclose(rp.x_pred, rd.x_pred, atol=1e-6)
        qp_objects.add(id(prox._qp))
    assert prox.n_warm >= 30 and prox.n_warm + prox.n_cold == 40
    assert len(qp_objects) <= prox.n_cold  # one persistent problem (new only if cold)


def test_solution_satisfies_hard_constraints_when_active():
    cfg = MPCConfig(v_max=0.55, a_max=4.0, q_min=-0.45, q_max=0.47, s_max=1e6)
    x0, x_ref, lo, hi, g = _scenario(cfg, seed=6, half_width=0.03)
    x_ref[:, 1:1 + N_J] += 0.2  # the reference leaves the band: the band must bind
    res = TrajectoryAdjuster(cfg, N_J).step(x0, x_ref, lo, hi, g)
    assert res.status == "solved"
    assert res.q_slack < 1e-7 and res.v_slack < 1e-7
    assert _hard_violation(res, cfg, lo, hi) < 1e-6
    # the band is active somewhere
    assert np.min(np.abs(res.x_pred[1:, 1:1 + N_J] - np.minimum(hi, 0.47))) < 1e-6


@pytest.mark.parametrize("n_blocks", [5, None])
def test_solution_respects_band_at_constrained_steps(n_blocks):
    """Feasible case: the plan stays in the band at every constrained step, no slack."""
    cfg = MPCConfig(n_blocks=n_blocks)
    S = np.asarray(cfg.steps()) - 1
    x0, x_ref, lo, hi, g = _scenario(cfg, seed=14, half_width=0.02)
    x0[1:1 + N_J] = x_ref[0, 1:1 + N_J]  # start on the reference, inside the band
    x_ref[:, 1:1 + N_J] += np.linspace(0.0, 0.3, cfg.horizon)[:, None]  # drifts out
    res = TrajectoryAdjuster(cfg, N_J).step(x0, x_ref, lo, hi, g)
    assert res.status == "solved"
    q = res.x_pred[1:, 1:1 + N_J]
    assert np.all(q[S] <= hi[S] + 1e-6) and np.all(q[S] >= lo[S] - 1e-6)
    assert np.max(q[S] - hi[S]) > -1e-6  # and it is pushed against the upper bound
    assert res.q_slack < 1e-7 and res.v_slack < 1e-7


def test_score_slack_zero_when_bound_inactive_positive_when_forced():
    cfg = MPCConfig(s_max=10.0)
    x0, x_ref, lo, hi, g = _scenario(cfg, seed=7)
    x0[0] = 2.0
    res = TrajectoryAdjuster(cfg, N_J).step(x0, x_ref, lo, hi, g)
    assert res.status == "solved" and res.slack == pytest.approx(0.0, abs=1e-9)
    # s_1 = s_0 + dt g^T q_0' does not depend on u: above s_max it must be violated
    x0[0] = 12.0
    res = TrajectoryAdjuster(cfg, N_J).step(x0, x_ref, lo, hi, g)
    s1 = 12.0 + cfg.dt * g @ x0[1 + N_J:]
    assert res.status == "solved"
    assert res.score_slack[0] == pytest.approx(s1 - 10.0, abs=1e-6) and res.slack > 0
    assert np.all(res.x_pred[1:, 0] <= 10.0 + res.score_slack + 1e-6)
    # the score bound pushes the score down faster than the unbounded problem
    free = TrajectoryAdjuster(MPCConfig(s_max=1e6), N_J).step(x0, x_ref, lo, hi, g)
    assert res.x_pred[-1, 0] < free.x_pred[-1, 0]


def test_state_outside_band_is_still_feasible():
    cfg = MPCConfig(v_max=1.0, a_max=5.0, q_min=-1.0, q_max=1.0)
    x0, x_ref, lo, hi, g = _scenario(cfg, seed=8, half_width=0.05)
    x0[1:1 + N_J] = [1.3, -0.2, 0.9]  # outside the band and (joint 0) the joint range
    x0[1 + N_J:] = [2.0, 0.0, 0.0]  # too fast to brake within a_max
    res = TrajectoryAdjuster(cfg, N_J).step(x0, x_ref, lo, hi, g)
    assert res.status == "solved"
    # bounds the input box cannot reach are moved to the reachable extreme (full
    # braking), so they need no slack
    assert np.isfinite(res.q_slack) and np.isfinite(res.v_slack)
    assert np.all(np.diff(res.x_pred[:, 1 + N_J]) < 0)  # joint 0 brakes all horizon
    u = np.diff(res.x_pred[:, 1 + N_J:], axis=0) / cfg.dt
    assert np.all(np.abs(u) <= 5.0 + 1e-7)  # the input box stays hard
    assert u[0, 0] == pytest.approx(-5.0, abs=1e-6)  # braking as hard as allowed


def test_torque_drift_raises_predicted_score():
    cfg = MPCConfig()
    x0, x_ref, lo, hi, g = _scenario(cfg, seed=9)
    c = score_drift(np.ones(N_J), np.full(N_J, 50.0), cfg.dt)
    a = TrajectoryAdjuster(cfg, N_J).step(x0, x_ref, lo, hi, g)
    b = TrajectoryAdjuster(cfg, N_J).step(x0, x_ref, lo, hi, g, c=c)
    assert b.x_pred[1, 0] == pytest.approx(a.x_pred[1, 0] + c[0])


# ---------------------------------------------------------------------- fallback


def test_fallback_on_nan_input_then_recovers():
    cfg = MPCConfig()
    adj = TrajectoryAdjuster(cfg, N_J)
    x0, x_ref, lo, hi, g = _scenario(cfg, seed=10)
    assert adj.step(x0, x_ref, lo, hi, g).status == "solved"
    bad = g.copy()
    bad[1] = np.nan
    res = adj.step(x0, x_ref, lo, hi, bad)
    assert res.status == "fallback" and res.message
    np.testing.assert_array_equal(res.q_d, x_ref[0, 1:1 + N_J])
    np.testing.assert_array_equal(res.qd_d, x_ref[0, 1 + N_J:])
    np.testing.assert_array_equal(res.u0, np.zeros(N_J))
    assert adj.step(x0, x_ref, lo, hi, g).status == "solved"
    assert adj.n_fallbacks == 1


def test_fallback_on_iteration_limit():
    cfg = MPCConfig(max_iter=1, eps_abs=1e-15, v_max=0.6, a_max=6.0)
    x0, x_ref, lo, hi, g = _scenario(cfg, seed=11, half_width=0.02)
    x_ref[:, 1:1 + N_J] += 0.2
    res = TrajectoryAdjuster(cfg, N_J, solver="proxsuite").step(x0, x_ref, lo, hi, g)
    assert res.status == "fallback"
    assert "MAX_ITER" in res.message
    np.testing.assert_allclose(res.q_d, x_ref[0, 1:1 + N_J])
    assert np.isnan(res.slack)


def test_bad_shapes_and_parameters_raise():
    with pytest.raises(ParameterError):
        MPCConfig(horizon=0)
    with pytest.raises(ParameterError):
        MPCConfig(dt=-0.01)
    with pytest.raises(ParameterError):
        MPCConfig(r=0.0)
    with pytest.raises(ParameterError):
        MPCConfig(a_max=(1.0, -1.0, 1.0))
    with pytest.raises(ParameterError):
        TrajectoryAdjuster(MPCConfig(), N_J, solver="no-such-solver")
    with pytest.raises(ParameterError):
        TrajectoryAdjuster(MPCConfig(v_max=(1.0, 2.0)), N_J)
    cfg = MPCConfig()
    x0, x_ref, lo, hi, g = _scenario(cfg)
    with pytest.raises(DataError):
        TrajectoryAdjuster(cfg, N_J).step(x0, x_ref[:-1], lo, hi, g)


# ---------------------------------------------------------------------- other backends


@pytest.mark.parametrize("solver", [s for s in available_solvers() if s != "daqp"])
@pytest.mark.parametrize("slack_active", [False, True])
def test_other_backend_gives_same_solution(solver, slack_active):
    cfg = MPCConfig(v_max=0.6, a_max=6.0)
    x0, x_ref, lo, hi, g = _scenario(cfg, seed=12, half_width=0.05)
    x_ref[:, 1:1 + N_J] += 0.1  # band active
    x0[0] = 2.0
    if slack_active:  # score above s_max and the state outside the band
        x0[0] = 5.5
        x0[1:1 + N_J] += np.array([0.15, -0.1, 0.0])
    ref = TrajectoryAdjuster(cfg, N_J).step(x0, x_ref, lo, hi, g)
    other = TrajectoryAdjuster(cfg, N_J, solver=solver).step(x0, x_ref, lo, hi, g)
    assert ref.status == other.status == "solved", other.message
    if slack_active:
        assert ref.slack > 0
    np.testing.assert_allclose(other.x_pred, ref.x_pred, atol=1e-5)


def test_velocity_path_of_the_score_matches_a_rollout():
    """``dfdqd`` (score row of B): the condensed prediction equals the step-by-step rollout,
    and the solver uses it (a large velocity sensitivity changes the plan)."""
    cfg = MPCConfig()
    n = 3
    rng = np.random.default_rng(7)
    x0 = np.concatenate([[4.0], rng.normal(0, 0.3, n), rng.normal(0, 0.5, n)])
    x_ref = np.zeros((cfg.horizon, 2 * n + 1))
    x_ref[:, 1:] = x0[1:]
    lo, hi = np.full((cfg.horizon, n), -2.0), np.full((cfg.horizon, n), 2.0)
    g, h = rng.normal(0, 1, n), rng.normal(0, 2, n)
    prob = build_qp(x0, x_ref, lo, hi, g, cfg, dfdqd=h)
    z = rng.uniform(-1, 1, prob.n_vars) * np.concatenate([np.full(prob.n_vars - 3, 5.0),
                                                           np.zeros(3)])
    roll = predict(x0, prob.inputs(z), g, cfg.dt, dfdqd=h)
    np.testing.assert_allclose(prob.predicted_states(z), roll[1:], atol=1e-12)
    plain = TrajectoryAdjuster(cfg, n).step(x0, x_ref, lo, hi, g)
    coupled = TrajectoryAdjuster(cfg, n).step(x0, x_ref, lo, hi, g, dfdqd=h)
    assert plain.status == coupled.status == "solved"
    assert not np.allclose(plain.u0, coupled.u0, atol=1e-3)


def _barrier_run(q, v, lo, hi, u=0.0, ticks=3000, dt=1e-3, a_max=10.0, tau=0.01):
    """Integrate q_d with a held input u through the barrier (as the session loop does)."""
    qs, vs = [q], [v]
    for k in range(ticks):
        v = band_barrier(v + u * dt, q, lo(k), hi(k), lo(k + 1), hi(k + 1), dt, a_max, tau)
        q += v * dt
        qs.append(q)
        vs.append(v)
    return np.array(qs), np.array(vs)


def test_band_barrier_leaves_the_inside_alone():
    assert band_barrier(0.3, 0.0, -0.5, 0.5, -0.5, 0.5, 1e-3, 10.0, 0.01) == 0.3
    # far from a moving edge: the edge's velocity does not matter either
    assert band_barrier(-0.2, 0.0, -0.5, 0.5, -0.4995, 0.5005, 1e-3, 10.0, 0.01) == -0.2


def test_band_barrier_brakes_onto_a_static_edge_within_a_max():
    """Approaching at 0.5 rad/s with no input: q_d stops at the edge (never beyond), the
    velocity changes by at most 2 a_max dt per tick (a_max down to the last 2 a_max tau^2,
    then exponentially), and the stop begins where a constant a_max would need it."""
    dt, a_max, tau = 1e-3, 10.0, 0.01
    qs, vs = _barrier_run(0.0, 0.5, lambda k: -1.0, lambda k: 0.1, dt=dt, a_max=a_max,
                          tau=tau)
    assert qs.max() < 0.1 and qs[-1] > 0.1 - 1e-6
    assert np.abs(np.diff(vs)).max() <= 2 * a_max * dt + 1e-12
    k0 = int(np.argmax(vs < 0.5))  # braking starts at the gap v^2 / (2 a_max) = 12.5 mrad
    assert 0.1 - qs[k0 - 1] == pytest.approx(0.5 ** 2 / (2 * a_max), abs=0.5 * dt)
    # an input pushing outwards is held at the edge too
    qs, vs = _barrier_run(0.0, 0.0, lambda k: -1.0, lambda k: 0.1, u=8.0)
    assert qs.max() < 0.1 and abs(vs[-1]) < 1e-6


def test_band_barrier_follows_a_moving_edge_and_leaves_an_edge_it_is_outside_of():
    dt, tau = 1e-3, 0.01
    # the upper edge comes down at 0.2 rad/s onto q_d at rest: q_d is carried along inside
    qs, vs = _barrier_run(0.0, 0.0, lambda k: -1.0, lambda k: 0.05 - 0.2 * k * dt,
                          ticks=1000)
    hi = 0.05 - 0.2 * np.arange(1001) * dt
    assert np.all(qs < hi) and vs[-1] == pytest.approx(-0.2, abs=1e-6)
    # outside the band by 31 mrad (a hold released outside it): the barrier asks for no
    # velocity step, whatever the edge does (it closed the gap with tau: 3.1 rad/s from
    # rest); the session brings q_d back (a return to the ProMP reference, test_session).
    # Inside the band the other edge still bounds.
    for hi_v in (0.0, -1.2):
        assert band_barrier(0.0, 0.131, -1.0, 0.1, -1.0, 0.1 + hi_v * dt, dt, 10.0,
                            tau) == 0.0
        assert band_barrier(-0.5, 0.131, -1.0, 0.1, -1.0, 0.1 + hi_v * dt, dt, 10.0,
                            tau) == -0.5
    assert band_barrier(-5.0, -0.99, -1.0, 0.1, -1.0, 0.1, dt, 10.0, tau) > -5.0
    # a band shrinking faster than both edges allow: the lower edge wins
    assert band_barrier(0.0, 0.0, -1e-4, 1e-4, 2e-4, 3e-4, dt, 10.0, tau) >= (
        2e-4 - -1e-4) / dt - 1e-4 / tau - 1e-9
