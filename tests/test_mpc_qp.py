"""The MPC's QP container and helpers: row blocks, the violation measure, input shapes, and
the band barrier exactly at an edge (complements ``tests/test_mpc.py``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from exocli.errors import DataError
from exocli.mpc import (
    MPCConfig,
    TrajectoryAdjuster,
    band_barrier,
    build_qp,
    dynamics_matrices,
    score_drift,
)
from tests.test_mpc import N_J, _scenario


@pytest.fixture
def prob_and_z():
    cfg = MPCConfig(v_max=1.0, a_max=5.0, q_min=-1.0, q_max=1.0)
    x0, x_ref, lo, hi, g = _scenario(cfg, seed=3, half_width=0.05)
    res = TrajectoryAdjuster(cfg, N_J).step(x0, x_ref, lo, hi, g)
    prob = build_qp(x0, x_ref, lo, hi, g, cfg)
    dv = res.x_pred[1:, 1 + N_J:] - prob.x_free[:, 1 + N_J:]
    w = np.linalg.lstsq(prob.Lv, dv, rcond=None)[0]
    z = np.zeros(prob.n_vars)
    z[prob.idx_u] = w.ravel()
    z[prob.idx_xi], z[prob.idx_eta_q], z[prob.idx_eta_v] = res.slack, res.q_slack, res.v_slack
    return cfg, prob, z


def test_row_blocks_partition_the_constraint_matrix(prob_and_z):
    cfg, prob, _ = prob_and_z
    n_s = len(cfg.steps())
    m = prob.G.shape[0]
    assert m == 4 * n_s * N_J + n_s
    covered = np.concatenate([np.arange(m)[sl] for sl in prob.rows.values()])
    np.testing.assert_array_equal(np.sort(covered), np.arange(m))  # each row exactly once
    sizes = {k: len(np.arange(m)[sl]) for k, sl in prob.rows.items()}
    assert sizes == {"q_hi": n_s * N_J, "q_lo": n_s * N_J, "v_hi": n_s * N_J,
                     "v_lo": n_s * N_J, "s": n_s}
    assert list(prob.rows) == ["q_hi", "q_lo", "v_hi", "v_lo", "s"]
    assert prob.rows["q_hi"].start == 0 and prob.rows["s"].stop == m
    nz = prob.n_vars
    assert len(np.arange(nz)[prob.idx_xi]) == 1
    assert prob.idx_eta_q == prob.idx_xi.stop and prob.idx_eta_v == prob.idx_eta_q + 1
    assert nz == prob.idx_eta_v + 1 == len(cfg.blocks()) * N_J + 3
    np.testing.assert_array_equal(prob.steps, cfg.steps())


def test_max_violation_measures_rows_and_box_and_is_zero_inside(prob_and_z):
    _cfg, prob, z = prob_and_z
    assert prob.max_violation(z) < 1e-7
    assert prob.max_violation(list(z)) == prob.max_violation(z)
    # a strictly feasible point (every row and bound with room) gives exactly 0
    inner = z.copy()
    inner[prob.idx_eta_q] += 1.0
    inner[prob.idx_eta_v] += 1.0
    inner[prob.idx_xi] = inner[prob.idx_xi] + 1.0
    assert np.all(prob.G @ inner - prob.h < 0) and prob.max_violation(inner) == 0.0
    # below a lower bound (a negative slack): the bound's violation
    lo = inner.copy()
    lo[prob.idx_eta_v] = -0.25
    assert prob.max_violation(lo) == pytest.approx(max(0.25, float(np.max(
        prob.G @ lo - prob.h))))
    # above an upper bound (an acceleration past a_max), rows still satisfied
    up = inner.copy()
    up[0] = prob.ub[0] + 0.5
    viol_rows = float(np.max(prob.G @ up - prob.h))
    assert prob.max_violation(up) == pytest.approx(max(0.5, viol_rows))
    # rows only: full acceleration everywhere (inside the box) leaves the band
    rows_only = z.copy()
    rows_only[prob.idx_eta_q] = rows_only[prob.idx_eta_v] = 0.0
    rows_only[prob.idx_u] = prob.ub[prob.idx_u]
    r = float(np.max(prob.G @ rows_only - prob.h))
    assert r > 0 and prob.max_violation(rows_only) == pytest.approx(r)
    bad = z.copy()
    bad[1] = math.nan
    assert prob.max_violation(bad) == math.inf


def test_inputs_expand_the_blocks(prob_and_z):
    cfg, prob, z = prob_and_z
    u = prob.inputs(list(z))
    assert u.shape == (cfg.horizon, N_J)
    w = z[prob.idx_u].reshape(len(cfg.blocks()), N_J)
    np.testing.assert_array_equal(u, np.repeat(w, cfg.blocks(), axis=0))


def test_dynamics_and_drift_accept_any_vector_shape():
    A, B = dynamics_matrices(np.array([[1.0, 2.0, 3.0]]), 0.01)
    A1, B1 = dynamics_matrices([1.0, 2.0, 3.0], 0.01)
    np.testing.assert_array_equal(A, A1)
    np.testing.assert_array_equal(B, B1)
    assert A.shape == (7, 7) and B.shape == (7, 3)
    np.testing.assert_allclose(A[0, 4:], [0.01, 0.02, 0.03])
    c = score_drift([[0.5, -1.0, 2.0]], [[1.0, 1.0, 1.0]], 0.01)
    np.testing.assert_allclose(c, [0.015, 0, 0, 0, 0, 0, 0])
    with pytest.raises(DataError, match=r"must have one value per joint$"):
        score_drift([0.5, 1.0], [1.0, 1.0, 1.0], 0.01)


@pytest.mark.parametrize("side", ["upper", "lower"])
def test_band_barrier_at_an_edge_allows_no_motion_beyond_it(side):
    dt, a_max, tau = 1e-3, 10.0, 0.01
    if side == "upper":  # exactly at the upper edge, moving out: held at the edge
        assert band_barrier(0.4, 0.1, -1.0, 0.1, -1.0, 0.1, dt, a_max, tau) == 0.0
        # the edge moves up at 0.2 rad/s: q_d may follow it, not more
        assert band_barrier(0.4, 0.1, -1.0, 0.1, -1.0, 0.1 + 0.2 * dt, dt, a_max,
                            tau) == pytest.approx(0.2)
        assert band_barrier(-0.4, 0.1, -1.0, 0.1, -1.0, 0.1, dt, a_max, tau) == -0.4
    else:
        assert band_barrier(-0.4, -1.0, -1.0, 0.1, -1.0, 0.1, dt, a_max, tau) == 0.0
        assert band_barrier(-0.4, -1.0, -1.0, 0.1, -1.0 - 0.2 * dt, 0.1, dt, a_max,
                            tau) == pytest.approx(-0.2)
        assert band_barrier(0.4, -1.0, -1.0, 0.1, -1.0, 0.1, dt, a_max, tau) == 0.4


# ------------------------------------------------------------------ configuration limits


@pytest.mark.parametrize(("kw", "match"), [
    ({"dt": 0.0}, r"^MPC dt must be > 0 s, got 0.0$"),
    ({"q_s": -1e-9}, r"^MPC weight q_s must be >= 0, got -1e-09$"),
    ({"q_pos": math.inf}, r"^MPC weight q_pos must be >= 0, got inf$"),
    ({"q_vel": -1.0}, r"^MPC weight q_vel must be >= 0, got -1.0$"),
    ({"s_max": math.nan}, r"^MPC s_max must be a number \(use inf for no score bound\)$"),
    ({"slack_linear": 0.0}, r"^MPC slack_linear must be > 0, got 0.0$"),
    ({"band_slack_quadratic": -2.0}, r"^MPC band_slack_quadratic must be > 0, got -2.0$"),
    ({"slack_quadratic": math.inf}, r"^MPC slack_quadratic must be > 0, got inf$"),
    ({"eps_rel": -1e-9}, r"^MPC tolerance eps_rel must be >= 0, got -1e-09$"),
    ({"eps_duality_gap_abs": math.inf}, r"^MPC tolerance eps_duality_gap_abs must be >= 0"),
    ({"eps_abs": 0.0, "eps_rel": 0.0}, r"^MPC eps_abs and eps_rel cannot both be 0$"),
    ({"max_iter": 0}, r"^MPC max_iter must be an integer >= 1, got 0$"),
    ({"max_iter": 2.0}, r"^MPC max_iter must be an integer >= 1, got 2.0$"),
    ({"feas_tol": 0.0}, r"^MPC feas_tol must be > 0, got 0.0$"),
    ({"feas_tol": math.inf}, r"^MPC feas_tol must be > 0, got inf$"),
    ({"constraint_steps": (0, 3)}, r"^MPC constraint_steps must be steps in 1..20"),
    ({"constraint_steps": (3, 21)}, r"^MPC constraint_steps must be steps in 1..20"),
    ({"v_max": 0.0}, r"^MPC v_max must be > 0 \(scalar or one per joint\), got 0.0$"),
    ({"a_max": (1.0, 0.0, 2.0)}, r"^MPC a_max must be > 0 \(scalar or one per joint\)"),
    ({"q_min": (0.0, math.nan, 0.0)}, r"^MPC q_min must not be NaN \(use None for unbounded\)$"),
    ({"q_max": math.nan}, r"^MPC q_max must not be NaN \(use None for unbounded\)$"),
])
def test_config_limits_refused_with_their_message(kw, match):
    from exocli.errors import ParameterError

    with pytest.raises(ParameterError, match=match):
        MPCConfig(**kw)


def test_config_values_at_the_limits_accepted_and_sequences_normalised():
    cfg = MPCConfig(dt=1e-9, q_s=0.0, q_pos=0.0, q_vel=0.0, slack_linear=1e-9,
                    slack_quadratic=1e-9, band_slack_linear=1e-9, band_slack_quadratic=1e-9,
                    eps_abs=0.0, eps_rel=1e-9, max_iter=1, feas_tol=1e-12, s_max=math.inf,
                    v_max=[0.5, 0.25, 1e-9], a_max=np.array([1e-9, 2.0, 3.0]),
                    q_min=[-1.0, -2.0, -3.0], q_max=np.array([1.0, 2.0, 3.0]))
    assert cfg.v_max == (0.5, 0.25, 1e-9) and cfg.a_max == (1e-9, 2.0, 3.0)
    assert cfg.q_min == (-1.0, -2.0, -3.0) and cfg.q_max == (1.0, 2.0, 3.0)
    assert all(type(v) is float for v in cfg.v_max + cfg.a_max + cfg.q_min + cfg.q_max)
    assert MPCConfig(eps_abs=1e-9, eps_rel=0.0).eps_abs == 1e-9
    assert MPCConfig(eps_abs=1.0, eps_rel=0.0).eps_rel == 0.0
    assert MPCConfig(eps_abs=0.0, eps_rel=1.0).eps_rel == 1.0
    assert MPCConfig(constraint_steps=[1, 20, 1]).constraint_steps == (1, 20)
    assert MPCConfig(v_max=2.0, q_min=None).v_max == 2.0 and MPCConfig().q_min is None
    assert MPCConfig(q_min=-1.0).q_min == -1.0  # a scalar stays a scalar


@pytest.mark.parametrize(("N", "nb", "want"), [
    (1, None, (1,)), (2, None, (1, 2)), (2, 1, (2,)), (3, 1, (2, 3)),
    (20, 5, (2, 4, 8, 12, 16, 20)),
])
def test_default_constraint_steps_are_the_block_ends_and_step_2(N, nb, want):
    assert MPCConfig(horizon=N, n_blocks=nb).steps() == want


# ------------------------------------------------------------------ input shapes


def _inputs(cfg):
    x0, x_ref, lo, hi, g = _scenario(cfg, seed=5, half_width=0.05)
    return dict(x0=x0, x_ref=x_ref, band_lo=lo, band_hi=hi, dfdq=g)


@pytest.mark.parametrize(("name", "bad", "want"), [
    ("x0", np.zeros(2 * N_J), r"^MPC input x0 must have shape \(7,\), got \(6,\)$"),
    ("x_ref", np.zeros((19, 2 * N_J + 1)), r"^MPC input x_ref must have shape \(20, 7\), "
                                            r"got \(19, 7\)$"),
    ("band_lo", np.zeros((20, 2)), r"^MPC input band_lo must have shape \(20, 3\), got \(20, 2\)$"),
    ("band_hi", np.zeros((20, 4)), r"^MPC input band_hi must have shape \(20, 3\), got \(20, 4\)$"),
])
def test_build_qp_names_the_input_of_the_wrong_shape(name, bad, want):
    cfg = MPCConfig()
    kw = _inputs(cfg)
    kw[name] = bad
    with pytest.raises(DataError, match=want):
        build_qp(kw["x0"], kw["x_ref"], kw["band_lo"], kw["band_hi"], kw["dfdq"], cfg)


@pytest.mark.parametrize(("extra", "want"), [
    ({"dfdqd": np.zeros(2)}, r"^MPC input dfdqd must have shape \(3,\), got \(2,\)$"),
    ({"c": np.zeros(6)}, r"^MPC input c must have shape \(7,\), got \(6,\)$"),
    ({"v_band": (np.zeros((20, 2)), np.zeros((20, 3)))},
     r"^MPC input v_band\[0\] must have shape \(20, 3\), got \(20, 2\)$"),
    ({"v_band": (np.zeros((20, 3)), np.zeros((19, 3)))},
     r"^MPC input v_band\[1\] must have shape \(20, 3\), got \(19, 3\)$"),
])
def test_build_qp_names_the_optional_input_of_the_wrong_shape(extra, want):
    cfg = MPCConfig()
    kw = _inputs(cfg)
    with pytest.raises(DataError, match=want):
        build_qp(kw["x0"], kw["x_ref"], kw["band_lo"], kw["band_hi"], kw["dfdq"], cfg, **extra)


def test_score_cost_and_rows_with_a_velocity_gradient_by_closed_form():
    """eq. 11's score term ``q_s sum_i s_i^2`` with ``s_i`` linear in the block accelerations
    through ``Gs = kron(Lq, dfdq^T) + kron(Lv, dfdqd^T)``: P gains ``2 q_s Gs^T Gs``, q gains
    ``2 q_s (x_free - x_ref)_s Gs`` and the score rows are ``Gs`` at the constrained steps,
    the same whichever path (q_s > 0 or 0) builds them."""
    rng = np.random.default_rng(11)
    base = MPCConfig(q_s=0.0)
    kw = _inputs(base)
    gv = rng.normal(0.0, 0.5, N_J)
    probs = {qs: build_qp(kw["x0"], kw["x_ref"], kw["band_lo"], kw["band_hi"], kw["dfdq"],
                          MPCConfig(q_s=qs), dfdqd=gv) for qs in (0.0, 2.0)}
    p0, p2 = probs[0.0], probs[2.0]
    N, nb = p0.E.shape
    nu = nb * N_J
    Gs = (p0.Lq[:, :, None] * kw["dfdq"] + p0.Lv[:, :, None] * gv).reshape(N, nu)
    assert np.abs(p0.Lv).max() > 0 and np.abs(Gs).max() > 0
    for p in (p0, p2):
        np.testing.assert_allclose(p.G[p.rows["s"], :nu], Gs[p.steps - 1], rtol=1e-12,
                                   atol=1e-15)
    np.testing.assert_allclose(p2.P[:nu, :nu] - p0.P[:nu, :nu], 4.0 * Gs.T @ Gs, rtol=1e-10,
                               atol=1e-12)
    np.testing.assert_allclose(p2.P[nu:, :] - p0.P[nu:, :], 0.0, atol=0.0)
    e_s = (p0.x_free - kw["x_ref"])[:, 0]
    np.testing.assert_allclose(p2.q[:nu] - p0.q[:nu], 4.0 * e_s @ Gs, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(p2.q[nu:], p0.q[nu:], atol=0.0)


@pytest.mark.parametrize("backend", ["PrimalDualLDLT", "PrimalLDLT", "Automatic"])
def test_each_dense_backend_name_accepted_and_others_refused(backend):
    from exocli.errors import ParameterError

    assert MPCConfig(dense_backend=backend).dense_backend == backend
    with pytest.raises(ParameterError, match=r"^MPC dense_backend must be 'PrimalDualLDLT', "
                                             r"'PrimalLDLT' or 'Automatic', got "):
        MPCConfig(dense_backend=backend.lower())
