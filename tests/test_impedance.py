"""Variable impedance controller (eqs. 16, 18, 19) against hand computations."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from exocli.control import SeaTorqueController
from exocli.errors import ParameterError
from exocli.friction import FrictionModel
from exocli.impedance import ImpedanceController, ImpedanceParams, impedance_error

N = 3
M = np.array([[0.5, 0.05, 0.01], [0.05, 0.4, 0.02], [0.01, 0.02, 0.1]])
G = np.array([1.0, -2.0, 0.5])
rng = np.random.default_rng(3)
GAM = rng.normal(0, 0.1, (N, N, N))
GAM = 0.5 * (GAM + GAM.transpose(0, 2, 1))  # symmetric in the two velocity slots


class FakeModel:
    """M q'' + h(q') + g with h_i(v) = sum_jk GAM_ijk v_j v_k (Christoffel-symmetric)."""

    def inverse_dynamics_l(self, q, qd, qdd):
        v = np.asarray(qd)
        return (M @ np.asarray(qdd) + np.einsum("ijk,j,k->i", GAM, v, v) + G).tolist()

    def mass_matrix(self, q):
        return M


#: The law as the hand computations below write it: friction at the hybrid velocity with
#: the model's own sign width (the torque loop's rate feed-forward adds nothing on a fresh
#: controller's first tick, and ``terms`` does not advance it).
PLAIN = dict(friction_velocity="hybrid", friction_eps=None)


def _ctrl(friction=None, **kw):
    sea = SeaTorqueController(np.array([500.0, 500.0, 300.0]), np.array([0.15, 0.15, 0.08]))
    return ImpedanceController(FakeModel(), friction, sea, ImpedanceParams(**kw))


def _meas():
    return SimpleNamespace(q=np.array([0.3, 0.8, 1.2]), qd=np.array([0.2, -0.4, 0.6]),
                           tau_sea=np.array([2.0, 5.0, 1.0]), thetad=np.array([0.25, -0.5, 0.7]))


REF = dict(q_d=np.array([0.32, 0.75, 1.1]), qd_d=np.array([0.1, -0.3, 0.5]),
           qdd_d=np.array([0.5, 1.0, -2.0]))
TAU_E = np.array([1.5, -3.0, 2.0])


def test_eq18_eq19_terms_by_hand():
    fm = FrictionModel(("J1", "J2", "J4"), [[1.0, 0.1, 0.2], [0.5, 0.0, 0.1], [2.0, -1.0, 1.0]],
                       0.05)
    c = _ctrl(friction=fm, **PLAIN)
    m, w = _meas(), 6.0
    tr = c.terms(m, REF["q_d"], REF["qd_d"], REF["qdd_d"], TAU_E, w)
    cd, kd, kz = 30.0, 50.0, ImpedanceParams().k_z  # K_z default (30)
    qr_d = REF["qd_d"] - kd / cd * (m.q - REF["q_d"]) + TAU_E / (w * cd)  # eq. 18
    qr_dd = REF["qdd_d"] - kd / cd * (m.qd - REF["qd_d"])
    z = m.qd - qr_d
    cqr = np.einsum("ijk,j,k->i", GAM, m.qd, qr_d)  # C(q, q') q_r'
    v_f = np.abs(m.qd) * np.sign(REF["qd_d"])  # hybrid friction velocity
    f_hat = fm.curve(v_f)
    tau_d = M @ qr_dd + cqr + G + f_hat - TAU_E - kz * z  # eq. 19 (cascade)
    np.testing.assert_allclose(tr.qr_d, qr_d, atol=1e-12)
    np.testing.assert_allclose(tr.qr_dd, qr_dd, atol=1e-12)
    np.testing.assert_allclose(tr.z, z, atol=1e-12)
    np.testing.assert_allclose(tr.c_qr_d, cqr, atol=1e-12)
    np.testing.assert_allclose(tr.m_qr_dd, M @ qr_dd, atol=1e-12)
    np.testing.assert_allclose(tr.f_hat, f_hat, atol=1e-12)
    np.testing.assert_allclose(tr.tau_d, tau_d, atol=1e-12)
    np.testing.assert_allclose(tr.u, c.sea.command(tau_d, m.tau_sea, m.thetad, m.qd), atol=1e-12)
    # z is C_d^-1 times the impedance error (eq. 16)
    ie = impedance_error(m.q, m.qd, REF["q_d"], REF["qd_d"], TAU_E, w)
    np.testing.assert_allclose(ie, cd * z, atol=1e-12)


def test_static_balance_zero_impedance_error():
    c = _ctrl()
    w = 8.0
    q_d = np.array([0.2, 0.5, 1.0])
    q = q_d + TAU_E / (w * 50.0)  # C_d*0 + K_d (q - q_d) = tau_e / w
    m = SimpleNamespace(q=q, qd=np.zeros(3), tau_sea=np.zeros(3), thetad=np.zeros(3))
    assert np.max(np.abs(impedance_error(q, np.zeros(3), q_d, np.zeros(3), TAU_E, w))) < 1e-12
    tr = c.terms(m, q_d, np.zeros(3), np.zeros(3), TAU_E, w)
    np.testing.assert_allclose(tr.z, 0.0, atol=1e-12)
    # at rest and balanced, the link torque is gravity minus the interaction torque
    np.testing.assert_allclose(tr.tau_d, G - TAU_E, atol=1e-12)


def test_w_only_scales_the_torque_term():
    m = _meas()
    a = impedance_error(m.q, m.qd, REF["q_d"], REF["qd_d"], TAU_E, 6.0)
    b = impedance_error(m.q, m.qd, REF["q_d"], REF["qd_d"], TAU_E, 15.0)
    np.testing.assert_allclose(a - b, -TAU_E / 6.0 + TAU_E / 15.0, atol=1e-12)
    c = _ctrl()
    r6 = c.terms(m, REF["q_d"], REF["qd_d"], REF["qdd_d"], TAU_E, 6.0)
    r15 = c.terms(m, REF["q_d"], REF["qd_d"], REF["qdd_d"], TAU_E, 15.0)
    np.testing.assert_allclose(r6.qr_d - r15.qr_d, TAU_E / 30.0 * (1 / 6 - 1 / 15), atol=1e-12)
    np.testing.assert_allclose(r6.qr_dd, r15.qr_dd, atol=1e-12)
    # without interaction torque w has no effect at all
    z0 = np.zeros(3)
    u6 = c.update(m, REF["q_d"], REF["qd_d"], REF["qdd_d"], z0, 6.0)
    u15 = c.update(m, REF["q_d"], REF["qd_d"], REF["qdd_d"], z0, 15.0)
    np.testing.assert_allclose(u6, u15, atol=1e-12)
    # vectorised over samples with one w per sample
    ie = impedance_error(np.tile(m.q, (2, 1)), np.tile(m.qd, (2, 1)), np.tile(REF["q_d"], (2, 1)),
                         np.tile(REF["qd_d"], (2, 1)), np.tile(TAU_E, (2, 1)), [6.0, 15.0])
    np.testing.assert_allclose(ie, np.vstack([a, b]), atol=1e-12)


def test_paper_defaults_and_validation():
    p = ImpedanceParams()
    assert (p.damping, p.stiffness) == (30.0, 50.0)
    for bad in ({"damping": 0.0}, {"stiffness": -1.0}, {"k_z": float("nan")},
                {"friction_velocity": "x"}, {"sea_bandwidth_hz": 0.0}):
        with pytest.raises(ParameterError):
            ImpedanceParams(**bad)
    with pytest.raises(ParameterError):
        _ctrl(k_z=(1.0, 2.0))  # wrong joint count


def test_rate_feedforward_by_hand():
    """``u = sea(tau_d) + k_d tau_d' / K``, ``tau_d'`` a 40 Hz first-order filtered
    difference; the first tick (and the first after a reset) has no rate."""
    m = _meas()
    ref = _ctrl(**PLAIN)
    K = np.array([500.0, 500.0, 300.0])
    c = _ctrl(**PLAIN, feedforward_hz=40.0, feedforward_limit=1e6)
    args = (m, REF["q_d"], REF["qd_d"], REF["qdd_d"], TAU_E, 6.0)
    tr = ref.terms(*args)
    np.testing.assert_allclose(tr.tau_d, tr.m_qr_dd + tr.c_qr_d + tr.gravity + tr.f_hat
                               - TAU_E - ImpedanceParams().k_z * tr.z, atol=1e-12)
    u0 = c.update(*args)  # first call: no rate yet
    np.testing.assert_allclose(u0, tr.u, atol=1e-12)
    u1 = c.update(*args)  # same tau_d: rate stays 0
    np.testing.assert_allclose(u1, tr.u, atol=1e-12)
    te2 = TAU_E + 0.1
    td2 = ref.terms(m, REF["q_d"], REF["qd_d"], REF["qdd_d"], te2, 6.0)
    u2 = c.update(m, REF["q_d"], REF["qd_d"], REF["qdd_d"], te2, 6.0)
    a = 1.0 - np.exp(-2 * np.pi * 40.0 * 1e-3)
    rate = a * (td2.tau_d - tr.tau_d) / 1e-3
    np.testing.assert_allclose(u2, td2.u + c.sea.kd / K * rate, atol=1e-9)
    c.reset()
    np.testing.assert_allclose(c.update(*args), tr.u, atol=1e-12)
    for bad in ({"feedforward_hz": 0.0}, {"dt": -1.0}):
        with pytest.raises(ParameterError):
            ImpedanceParams(**bad)


def test_defaults_desired_velocity_regularised_sign_and_rate_feedforward():
    """The shipped law: F_hat at q_d' with a 0.2 rad/s sign, the torque-loop rate
    feed-forward; qd_ff replaces q' in the K_z z of the differentiated tau_d only."""
    p = ImpedanceParams()
    assert (p.friction_velocity, p.friction_eps) == ("desired", 0.2)
    assert p.velocity_filter_hz is None
    rows = [[1.0, 0.1, 0.2], [0.5, 0.0, 0.1], [2.0, -1.0, 1.0]]
    fm = FrictionModel(("J1", "J2", "J4"), rows, 0.01)
    c = _ctrl(friction=fm, feedforward_limit=1e6)
    m, w = _meas(), 6.0
    args = (m, REF["q_d"], REF["qd_d"], REF["qdd_d"], TAU_E, w)
    tr = c.terms(*args)
    np.testing.assert_allclose(tr.f_hat, FrictionModel(fm.names, rows, 0.2).curve(REF["qd_d"]),
                               atol=1e-12)
    assert fm.eps == 0.01  # the caller's model is not changed
    plain = _ctrl(friction=FrictionModel(fm.names, rows, 0.2), friction_velocity="desired",
                  friction_eps=None)
    np.testing.assert_allclose(plain.terms(*args).tau_d, tr.tau_d, atol=1e-12)
    u0 = c.update(*args)  # first call: no rate yet
    np.testing.assert_allclose(u0, tr.u, atol=1e-12)
    # a second tick with another measured velocity, differentiated with qd_ff instead
    m2 = SimpleNamespace(**{**vars(m), "qd": m.qd + 0.05})
    qd_ff = m.qd + 0.01
    tr2 = c.terms(m2, REF["q_d"], REF["qd_d"], REF["qdd_d"], TAU_E, w)
    u2 = c.update(m2, REF["q_d"], REF["qd_d"], REF["qdd_d"], TAU_E, w, qd_ff=qd_ff)
    kz = ImpedanceParams().k_z
    td_ff = tr2.tau_d + kz * (m2.qd - qd_ff)  # -K_z z with qd_ff in place of q'
    a = 1.0 - np.exp(-2 * np.pi * 40.0 * 1e-3)
    K = np.array([500.0, 500.0, 300.0])
    base = c.sea.command(tr2.tau_d, m2.tau_sea, m2.thetad, m2.qd)
    np.testing.assert_allclose(u2, base + c.sea.kd / K * a * (td_ff - tr.tau_d) / 1e-3,
                               atol=1e-9)
    for bad in ({"friction_eps": 0.0}, {"friction_eps": float("nan")},
                {"velocity_filter_hz": 0.0}, {"velocity_filter_hz": (30.0, 600.0)}):
        with pytest.raises(ParameterError):
            ImpedanceParams(**bad)
    assert ImpedanceParams(velocity_filter_hz=[30, 60, 100]).velocity_filter_hz == (
        30.0, 60.0, 100.0)

