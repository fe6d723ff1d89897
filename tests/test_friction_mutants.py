"""The friction cases that docs/testing.md names as mutation gaps (eq. 14's dispatch and shapes).

``friction_curve_of`` must take a model's plain-float ``curve_l`` when it has one (the hot
path), ``regressor`` must keep the eq. 14 row on the last axis for a batch of velocities
(``PredictionErrorFrictionLaw`` calls it on (u, n) samples), and a model's parameters are
floats even when given as integers.
"""

from __future__ import annotations

import numpy as np

from exocli.friction import FrictionModel, friction_curve_of, regressor


class _TwoPaths:
    """``curve`` and ``curve_l`` give different numbers, so the path taken is visible."""

    def curve(self, qd):
        return np.asarray(qd, dtype=float) * 0.0 - 1.0

    def curve_l(self, qd):
        return [2.0 * v for v in qd]


class _CurveOnly:
    def curve(self, qd):
        return np.asarray(qd) * 3


def test_friction_curve_of_prefers_the_plain_float_curve():
    assert friction_curve_of(_TwoPaths(), [0.5, -1.0]) == [1.0, -2.0]


def test_friction_curve_of_falls_back_to_curve_and_returns_floats():
    out = friction_curve_of(_CurveOnly(), [1, -2])
    assert out == [3.0, -6.0]
    assert all(type(v) is float for v in out)


def test_regressor_of_a_batch_keeps_the_row_on_the_last_axis():
    rng = np.random.default_rng(7)
    qd = rng.normal(0.0, 1.0, size=(5, 3))  # u = 5 samples of n = 3 joints, u != n
    eps = 0.05
    y = regressor(qd, eps)
    assert y.shape == (5, 3, 3)
    for k in range(5):
        for i in range(3):
            s = np.tanh(qd[k, i] / eps)
            a = abs(qd[k, i])
            np.testing.assert_allclose(y[k, i], [s, s * a, s * a * a], rtol=1e-14)
    two = regressor(qd[:, :2], eps)  # (5, 2): a transposed result could not have this shape
    assert two.shape == (5, 2, 3)


def test_integer_parameters_become_floats():
    fm = FrictionModel(("J1", "J2"), [[1, 2, 3], [4, 5, 6]])
    assert fm.params.dtype == np.float64
    fm.params[0, 0] += 0.25  # an in-place fractional edit is kept, not truncated
    assert fm.params[0, 0] == 1.25
