"""Friction curve and regressor (eq. 14) against their closed forms, at both velocity signs.

``F(v) = (a + b |v| + c v^2) tanh(v / eps)``, ``Y(v) = [tanh, tanh |v|, tanh v^2]``; the
plain-float hot path (``friction_curve_l``, ``FrictionModel.curve_l``, the gradient laws'
rows) gives the numpy numbers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from exocli.friction import (
    AdaptiveFrictionLaw,
    FrictionModel,
    RecursiveLeastSquaresFrictionLaw,
    _row_l,
    friction_curve,
    friction_curve_l,
    friction_curve_of,
    regressor,
)

PSI = np.array([[6.15, -18.69, 16.46], [2.0, 1.5, -0.5], [0.3, 4.0, 0.7]])  # (a, b, c)
V = np.array([0.37, -0.8, 1.9])
EPS = 0.05


def _closed(v, p, eps):
    return (p[:, 0] + p[:, 1] * np.abs(v) + p[:, 2] * v ** 2) * np.tanh(v / eps)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_curve_equals_the_closed_form_and_is_odd(sign):
    v = sign * V
    f = friction_curve(v, PSI, EPS)
    np.testing.assert_allclose(f, _closed(v, PSI, EPS), rtol=1e-14)
    np.testing.assert_allclose(friction_curve(-v, PSI, EPS), -f, rtol=1e-14)
    # by hand, joint 0 at +-0.37 rad/s: (6.15 - 18.69 * 0.37 + 16.46 * 0.1369) tanh(7.4)
    assert f[0] == pytest.approx(sign * (6.15 - 6.9153 + 2.253374) * math.tanh(7.4), rel=1e-12)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_regressor_rows_times_parameters_give_the_curve(sign):
    v = sign * V
    y = regressor(v, EPS)
    s = np.tanh(v / EPS)
    np.testing.assert_allclose(y, np.stack([s, s * np.abs(v), s * v ** 2], axis=-1),
                               rtol=1e-14)
    np.testing.assert_allclose(np.einsum("ij,ij->i", y, PSI), friction_curve(v, PSI, EPS),
                               rtol=1e-13)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_plain_float_curve_equals_numpy(sign):
    v = (sign * V).tolist()
    rows = [tuple(r) for r in PSI.tolist()]
    np.testing.assert_allclose(friction_curve_l(v, rows, EPS), friction_curve(np.array(v), PSI,
                                                                              EPS), rtol=1e-14)
    fm = FrictionModel(("J1", "J2", "J4"), PSI, EPS)
    np.testing.assert_allclose(fm.curve_l(v), _closed(np.array(v), PSI, EPS), rtol=1e-14)
    np.testing.assert_allclose(fm.curve(np.array(v)), _closed(np.array(v), PSI, EPS),
                               rtol=1e-14)
    np.testing.assert_allclose(fm.torque(np.array(v)), -_closed(np.array(v), PSI, EPS),
                               rtol=1e-14)


def test_model_curve_follows_later_parameter_edits():
    fm = FrictionModel(("J1", "J2", "J4"), PSI.copy(), EPS)
    before = fm.curve_l(V.tolist())
    fm.params[1, 0] += 1.0
    after = fm.curve_l(V.tolist())
    assert after[0] == before[0] and after[2] == before[2]
    assert after[1] == pytest.approx(before[1] + math.tanh(-0.8 / EPS))
    fm.params = PSI * 2.0  # replaced wholesale
    np.testing.assert_allclose(fm.curve_l(V.tolist()), 2 * np.array(before), rtol=1e-14)


def test_model_shapes_and_names():
    fm = FrictionModel(["J1", "J2"], [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert fm.names == ("J1", "J2") and fm.params.shape == (2, 3) and fm.eps == 0.01
    assert fm.params[1].tolist() == [4.0, 5.0, 6.0]


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_plain_float_row_is_the_numpy_regressor_to_the_bit(sign):
    y = regressor(sign * V, EPS)
    for i, v in enumerate((sign * V).tolist()):
        assert _row_l(v, 1.0 / EPS) == tuple(y[i].tolist())
    assert _row_l(0.0, 1.0 / EPS) == (0.0, 0.0, 0.0)


def test_gradient_law_step_is_eq_15_with_the_regressor_of_the_desired_velocity():
    law = AdaptiveFrictionLaw(("J1", "J2", "J4"), eps=EPS, psi0=PSI)
    q, qd = np.array([0.1, -0.2, 0.3]), np.array([0.5, -0.1, 0.9])
    q_f, qd_f = np.array([0.12, -0.25, 0.2]), np.array([0.4, 0.3, -0.6])
    s = (qd - qd_f) + 10.0 * (q - q_f)
    gamma = 10.0 * np.array([1.0, 0.5, 0.5])
    want = PSI - 1e-3 * gamma * regressor(qd_f, EPS) * s[:, None]
    np.testing.assert_allclose(law.update(q, qd, q_f, qd_f, 1e-3), want, rtol=1e-14)


def test_rls_law_first_step_is_the_sherman_morrison_update():
    law = RecursiveLeastSquaresFrictionLaw(("J1",), eps=EPS, forgetting=0.0, p0=10.0)
    q, qd, q_f, qd_f, dt = [0.0], [0.2], [0.01], [0.5], 1e-3
    y = regressor(np.array(qd_f), EPS)[0]
    w = dt / 20.0
    P = 10.0 * np.eye(3)
    P = P - w * np.outer(P @ y, P @ y) / (1.0 + w * y @ P @ y)
    s = (qd[0] - qd_f[0]) + 10.0 * (q[0] - q_f[0])
    np.testing.assert_allclose(law.update_l(q, qd, q_f, qd_f, dt)[0], -dt * s * (P @ y),
                               rtol=1e-12)


class _CurveOnly:
    def curve(self, qd):
        return 2.0 * np.asarray(qd)


def test_friction_curve_of_takes_curve_l_or_falls_back_to_curve():
    fm = FrictionModel(("J1", "J2", "J4"), PSI, EPS)
    assert friction_curve_of(fm, V.tolist()) == fm.curve_l(V.tolist())
    assert friction_curve_of(_CurveOnly(), [1.0, -0.5]) == [2.0, -1.0]
