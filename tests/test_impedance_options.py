"""The impedance law's opt-in terms (eqs. 18-19): the friction compensation at ``q_r'``
(``friction_velocity="reference"``) and the clipped integral of the impedance vector
(``k_i``, ``integral_limit``)."""

from __future__ import annotations

import numpy as np
import pytest

from exocli.errors import ParameterError
from exocli.impedance import ImpedanceParams
from tests.test_impedance_law import FM, Q_D, QD, QD_D, QDD_D, TAU_E, Q, _ctrl

TAU_SEA = [1.0, 2.0, 3.0]


def test_friction_at_the_reference_velocity_of_eq_18():
    c = _ctrl(FM, friction_velocity="reference", friction_eps=None)
    qr = c.reference_velocity_l(Q, Q_D, QD_D, TAU_E, 6.0)
    assert c.friction_velocity_l(QD, QD_D, qr) == qr
    with pytest.raises(ParameterError, match=r"^friction_velocity 'reference' needs q_r'"):
        c.friction_velocity_l(QD, QD_D)
    tr = c.terms(_meas(), Q_D, QD_D, QDD_D, TAU_E, 6.0)
    np.testing.assert_allclose(tr.f_hat, FM.curve(np.array(qr)), rtol=1e-14)
    # the only difference to "desired" in tau_d is F_hat(q_r') - F_hat(q_d')
    d = _ctrl(FM, friction_velocity="desired", friction_eps=None)
    td_r = c.desired_torque_l(Q, QD, Q_D, QD_D, QDD_D, TAU_E, 6.0)
    td_d = d.desired_torque_l(Q, QD, Q_D, QD_D, QDD_D, TAU_E, 6.0)
    np.testing.assert_allclose(np.subtract(td_r, td_d),
                               FM.curve(np.array(qr)) - FM.curve(np.array(QD_D)), atol=1e-12)
    assert np.max(np.abs(np.subtract(td_r, td_d))) > 0.02  # q_r' differs from q_d' here


def _meas():
    from types import SimpleNamespace

    return SimpleNamespace(q=np.array(Q), qd=np.array(QD), tau_sea=np.array(TAU_SEA),
                           thetad=np.array(QD))


def test_integral_of_z_accumulates_is_clipped_and_reset():
    # the rate feed-forward made negligible: u then differs from the law without the
    # integral by (1 + k_p) times the integral term, which the torque loop passes
    ki, lim, nff = (200.0, 0.0, 20.0), 0.5, {"feedforward_limit": 1e-12}
    c = _ctrl(k_i=ki, integral_limit=lim, **nff)
    off = _ctrl(**nff)
    dt = ImpedanceParams().dt
    z = np.array(c.terms(_meas(), Q_D, QD_D, QDD_D, TAU_E, 6.0).z)
    assert abs(z[0]) > 0.01 and abs(z[2]) > 0.01
    g1 = 1.0 + np.asarray(c.sea.kp)

    def diff():
        u_i = c.update_l(Q, QD, TAU_SEA, QD, Q_D, QD_D, QDD_D, TAU_E, 6.0)
        u_0 = off.update_l(Q, QD, TAU_SEA, QD, Q_D, QD_D, QDD_D, TAU_E, 6.0)
        return np.array(u_i) - u_0

    acc = np.zeros(3)
    for _ in range(60):
        acc = np.clip(acc - np.array(ki) * z * dt, -lim, lim)  # - K_i int(z) dt, clipped
        np.testing.assert_allclose(diff(), g1 * acc, rtol=1e-9, atol=1e-9)
    assert abs(acc[0]) == lim and acc[1] == 0.0 and 0.0 < abs(acc[2]) < lim
    c.reset()
    off.reset()
    np.testing.assert_allclose(diff(), g1 * np.clip(-np.array(ki) * z * dt, -lim, lim),
                               rtol=1e-9, atol=1e-9)


def test_terms_do_not_advance_the_integral():
    c = _ctrl(k_i=300.0)
    ref = _ctrl(k_i=300.0)
    for _ in range(3):
        c.terms(_meas(), Q_D, QD_D, QDD_D, TAU_E, 6.0)
    a = c.update_l(Q, QD, TAU_SEA, QD, Q_D, QD_D, QDD_D, TAU_E, 6.0)
    b = ref.update_l(Q, QD, TAU_SEA, QD, Q_D, QD_D, QDD_D, TAU_E, 6.0)
    assert a == b


@pytest.mark.parametrize(("kw", "match"), [
    ({"k_i": -1.0}, r"^impedance k_i=-1.0: must be finite and >= 0"),
    ({"integral_limit": 0.0}, r"^impedance integral_limit must be > 0, got 0.0"),
    ({"friction_velocity": "intended"}, r"^impedance friction_velocity must be one of "
     r"hybrid, desired, measured, reference"),
])
def test_bad_option_parameters_raise(kw, match):
    with pytest.raises(ParameterError, match=match):
        ImpedanceParams(**kw)
