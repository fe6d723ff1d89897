"""Tests of the DAQP backend of exocli.mpc.TrajectoryAdjuster (``solver="daqp"``)."""

from __future__ import annotations

import numpy as np
import pytest

from exocli.mpc import MPCConfig, TrajectoryAdjuster, available_solvers, build_qp

pytest.importorskip("daqp")

N_J = 3


def _tick(cfg: MPCConfig, k: int, seed: int = 21) -> tuple[np.ndarray, ...]:
    """Tick k of a sequence whose band, score bound and state bounds bind now and then.

    A moving sinusoidal reference that leaves a narrow band, a score that crosses
    ``s_max`` and a state that starts outside the band and too fast (every 10th tick).
    """
    rng = np.random.default_rng(seed + k)
    N = cfg.horizon
    t = k * cfg.dt + np.arange(1, N + 1) * cfg.dt
    phase = np.arange(N_J)
    q_ref = 0.5 * np.sin(t[:, None] + phase)
    v_ref = 0.5 * np.cos(t[:, None] + phase)
    x_ref = np.concatenate([np.zeros((N, 1)), q_ref, v_ref], axis=1)
    lo, hi = q_ref - 0.04, q_ref + 0.04
    x_ref[:, 1:1 + N_J] += 0.08 * np.sin(k / 4.0)  # the reference leaves the band
    x0 = np.concatenate([[4.0 + 2.0 * np.sin(k / 5.0)],
                         q_ref[0] + 0.01 * rng.standard_normal(N_J), v_ref[0]])
    if k % 10 == 9:  # outside the band and too fast to brake within a_max
        x0[1:1 + N_J] += [0.15, -0.1, 0.0]
        x0[1 + N_J] += 1.0
    return x0, x_ref, lo, hi, rng.normal(size=N_J)


def _objective(prob, z: np.ndarray) -> float:
    return float(0.5 * z @ prob.P @ z + prob.q @ z)


def test_daqp_is_a_selectable_backend():
    assert "daqp" in available_solvers()
    adj = TrajectoryAdjuster(MPCConfig(), N_J, solver="daqp")
    assert adj.solver == "daqp"


@pytest.mark.parametrize("n_blocks", [5, None])
def test_daqp_solution_satisfies_every_constraint_row_and_is_optimal(n_blocks):
    """Every tick: G z <= h row by row and the box hold for DAQP's solution, which is the
    QP's optimum (the objective of the proxsuite path's solution, the same plan);
    after the first tick DAQP is hot-started from the previous active set."""
    cfg = MPCConfig(v_max=0.6, a_max=6.0, q_min=-0.6, q_max=0.6, n_blocks=n_blocks)
    daqp_adj = TrajectoryAdjuster(cfg, N_J, solver="daqp")
    ref_adj = TrajectoryAdjuster(cfg, N_J, solver="proxsuite")
    active_rows = slack_ticks = 0
    for k in range(40):
        args = _tick(cfg, k)
        rd = daqp_adj.step(*args)
        rr = ref_adj.step(*args)
        assert rd.status == "solved", rd.message
        assert rr.status == "solved", rr.message
        prob = build_qp(*args, cfg)
        z = daqp_adj._z_prev
        assert z is not None and z.shape == (prob.n_vars,)
        r = prob.G @ z - prob.h
        assert np.all(r <= cfg.feas_tol * 0.1), (k, float(r.max()))  # every row
        assert np.all(z >= prob.lb - 1e-9) and np.all(z <= prob.ub + 1e-9)
        assert prob.max_violation(z) <= 1e-6
        active_rows += int(np.count_nonzero(r > -1e-7))
        slack_ticks += int(max(rd.q_slack, rd.slack) > 1e-6)
        z_ref = ref_adj._z_prev
        f_d, f_r = _objective(prob, z), _objective(prob, z_ref)
        assert f_d <= f_r + 1e-6 * max(1.0, abs(f_r)), (k, f_d, f_r)
        np.testing.assert_allclose(rd.x_pred, rr.x_pred, atol=1e-6)
    assert active_rows > 40  # constraints do bind (not an unconstrained LQ in disguise)
    assert slack_ticks > 0  # and some ticks need a slack (state outside the band)
    assert daqp_adj.n_warm >= 39 and daqp_adj.n_cold >= 1  # hot-started after tick 0
    assert daqp_adj.n_fallbacks == 0


def test_daqp_hot_start_needs_fewer_iterations_and_gives_the_same_plans():
    cfg = MPCConfig(v_max=0.6, a_max=6.0)
    hot = TrajectoryAdjuster(cfg, N_J, solver="daqp")
    cold = TrajectoryAdjuster(cfg, N_J, solver="daqp", warm_start=False)
    it_hot, it_cold = [], []
    for k in range(30):
        args = _tick(cfg, k, seed=5)
        rh, rc = hot.step(*args), cold.step(*args)
        assert rh.status == rc.status == "solved"
        np.testing.assert_allclose(rh.x_pred, rc.x_pred, atol=1e-8)
        it_hot.append(rh.iterations)
        it_cold.append(rc.iterations)
    assert cold.n_warm == 0 and cold.n_cold == 30
    assert sum(it_hot[1:]) < sum(it_cold[1:])


def test_daqp_falls_back_on_nan_input_then_recovers():
    cfg = MPCConfig()
    adj = TrajectoryAdjuster(cfg, N_J, solver="daqp")
    x0, x_ref, lo, hi, g = _tick(cfg, 0)
    assert adj.step(x0, x_ref, lo, hi, g).status == "solved"
    bad = x0.copy()
    bad[2] = np.nan
    res = adj.step(bad, x_ref, lo, hi, g)
    assert res.status == "fallback" and adj.n_fallbacks == 1
    assert adj._daqp_lam is None  # no hot start from before the fallback
    assert adj.step(x0, x_ref, lo, hi, g).status == "solved"


def test_daqp_without_score_gradient_uses_the_template_hessian():
    """dfdq = 0 (no score term in the Hessian, the closed loop's first ticks): the solve
    works on the template's read-only Hessian and gives the proxsuite path's plan."""
    cfg = MPCConfig(v_max=0.6, a_max=6.0)
    adj = TrajectoryAdjuster(cfg, N_J, solver="daqp")
    ref = TrajectoryAdjuster(cfg, N_J, solver="proxsuite")
    for k in range(5):
        x0, x_ref, lo, hi, _ = _tick(cfg, k)
        g = np.zeros(N_J)
        rd, rr = adj.step(x0, x_ref, lo, hi, g), ref.step(x0, x_ref, lo, hi, g)
        assert rd.status == "solved", rd.message
        np.testing.assert_allclose(rd.x_pred, rr.x_pred, atol=1e-6)
    assert adj.n_fallbacks == 0
