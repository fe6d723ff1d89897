"""Impedance law (eqs. 16-19) pieces that ``make mutation MODULE=impedance`` found unpinned:
the numpy fallbacks of a model / friction model without the list API, a configuration-
dependent model (``q`` reaches every inverse-dynamics call), the controller ``from_plant``
builds, and the texts of the parameter errors."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from exocli.control import SeaTorqueController
from exocli.errors import ParameterError
from exocli.friction import FrictionModel
from exocli.impedance import (
    ImpedanceController,
    ImpedanceParams,
    _joint_vector,
    impedance_error,
)
from tests.test_impedance import GAM, G, M

K = np.array([500.0, 500.0, 300.0])
B = np.array([0.15, 0.15, 0.08])
ROWS = [[1.0, 0.1, 0.2], [0.5, 0.3, 0.1], [2.0, -1.0, 1.0]]
Q = np.array([0.3, 0.8, 1.2])
QD = np.array([0.2, -0.4, 0.6])
Q_D = np.array([0.32, 0.75, 1.1])
QD_D = np.array([0.1, -0.3, 0.5])
QDD_D = np.array([0.5, 1.0, -2.0])
TAU_E = np.array([1.5, -3.0, 2.0])
TAU_SEA = np.array([2.0, 5.0, 1.0])
THETAD = np.array([0.25, -0.5, 0.7])


def _mass(q):
    """A configuration-dependent, symmetric positive definite M(q), kg m^2."""
    return M + np.diag([0.2 * math.sin(q[0]), 0.1 * math.cos(q[1]), 0.05 * math.sin(q[2])])


def _gravity(q):
    return G * np.cos(np.asarray(q)) + np.array([0.0, 0.3, -0.2]) * np.asarray(q)


def _bias(q, v):
    """h(q, v) = C(q, v) v, symmetric bilinear in v, scaled by (1 + q_i)."""
    return (1.0 + np.asarray(q)) * np.einsum("ijk,j,k->i", GAM, v, v)


class NumpyModel:
    """``inverse_dynamics`` on arrays only (no ``inverse_dynamics_l``), depending on q."""

    def inverse_dynamics(self, q, qd, qdd):
        assert isinstance(q, np.ndarray) and isinstance(qd, np.ndarray)
        return _mass(q) @ qdd + _bias(q, qd) + _gravity(q)

    def mass_matrix(self, q):
        return _mass(q)


class ListModel:
    """The same dynamics on plain lists."""

    def inverse_dynamics_l(self, q, qd, qdd):
        return NumpyModel().inverse_dynamics(np.array(q), np.array(qd), np.array(qdd)).tolist()

    def mass_matrix(self, q):
        return _mass(q)


class CurveOnly:
    """A friction model with ``curve`` on arrays only (no ``curve_l``)."""

    def __init__(self):
        self._fm = FrictionModel(("J1", "J2", "J4"), ROWS, 0.05)

    def curve(self, v):
        assert isinstance(v, np.ndarray)
        return self._fm.curve(v)


def _meas(q=Q):
    return SimpleNamespace(q=np.array(q), qd=QD.copy(), tau_sea=TAU_SEA.copy(),
                           thetad=THETAD.copy())


def _hand(q, w, friction):
    """eqs. 18-19 by hand for the configuration-dependent model (hybrid friction velocity)."""
    cd, kd, kz = 30.0, 50.0, 30.0
    qr_d = QD_D - kd / cd * (q - Q_D) + TAU_E / (w * cd)
    qr_dd = QDD_D - kd / cd * (QD - QD_D)
    z = QD - qr_d
    cqr = (1.0 + q) * np.einsum("ijk,j,k->i", GAM, QD, qr_d)
    f_hat = friction.curve(np.abs(QD) * np.sign(QD_D)) if friction is not None else 0.0
    tau_d = _mass(q) @ qr_dd + cqr + _gravity(q) + f_hat - TAU_E - kz * z
    return qr_d, qr_dd, z, cqr, tau_d


@pytest.mark.parametrize("model_cls", [NumpyModel, ListModel])
def test_configuration_dependent_model_by_hand_numpy_and_list_api(model_cls):
    fm = CurveOnly()
    c = ImpedanceController(model_cls(), fm, SeaTorqueController(K, B),
                            ImpedanceParams(friction_velocity="hybrid", friction_eps=None))
    for q in (Q, Q + np.array([0.7, -0.5, 0.4])):
        tr = c.terms(_meas(q), Q_D, QD_D, QDD_D, TAU_E, 7.0)
        qr_d, qr_dd, z, cqr, tau_d = _hand(q, 7.0, fm)
        np.testing.assert_allclose(tr.qr_d, qr_d, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(tr.qr_dd, qr_dd, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(tr.z, z, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(tr.c_qr_d, cqr, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(tr.mass, _mass(q), rtol=1e-14)
        np.testing.assert_allclose(tr.gravity, _gravity(q), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(tr.m_qr_dd, _mass(q) @ qr_dd, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(tr.f_hat, fm.curve(np.abs(QD) * np.sign(QD_D)), rtol=1e-14)
        np.testing.assert_allclose(tr.tau_d, tau_d, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(tr.u, c.sea.command(tau_d, TAU_SEA, THETAD, QD),
                                   rtol=1e-12, atol=1e-12)
        u = c.update(_meas(q), Q_D, QD_D, QDD_D, TAU_E, 7.0)
        assert isinstance(u, np.ndarray) and u.shape == (3,)
        c.reset()


def test_duck_typed_friction_model_is_used_as_given():
    """``friction_eps`` regularises only a :class:`FrictionModel`; another model's ``curve``
    is evaluated at the friction velocity (here the desired one) unchanged."""
    fm = CurveOnly()
    c = ImpedanceController(ListModel(), fm, SeaTorqueController(K, B),
                            ImpedanceParams(friction_eps=0.2))
    tr = c.terms(_meas(), Q_D, QD_D, QDD_D, TAU_E, 6.0)
    np.testing.assert_allclose(tr.f_hat, fm.curve(QD_D), rtol=1e-14)
    assert np.all(np.abs(tr.f_hat) > 0.1)
    none = ImpedanceController(ListModel(), None, SeaTorqueController(K, B))
    tn = none.terms(_meas(), Q_D, QD_D, QDD_D, TAU_E, 6.0)
    np.testing.assert_array_equal(tn.f_hat, 0.0)
    np.testing.assert_allclose(tr.tau_d - tn.tau_d, tr.f_hat, rtol=1e-12, atol=1e-12)


def test_from_plant_controller_evaluates_with_the_given_models():
    from exocli.sim.params import load_plant

    p = load_plant()
    fm = FrictionModel(("J1", "J2", "J4"), ROWS, 0.05)
    params = ImpedanceParams(friction_eps=None, friction_velocity="measured")
    c = ImpedanceController.from_plant(p, ListModel(), fm, params)
    assert c.model.__class__ is ListModel and c.friction_model is fm
    tr = c.terms(_meas(), Q_D, QD_D, QDD_D, TAU_E, 6.0)
    np.testing.assert_allclose(tr.f_hat, fm.curve(QD), rtol=1e-14)
    np.testing.assert_allclose(tr.mass, _mass(Q), rtol=1e-14)
    np.testing.assert_allclose(tr.gravity, _gravity(Q), rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------ messages


@pytest.mark.parametrize(("kw", "match"), [
    ({"damping": (30.0, 20.0)},
     r"^impedance damping must be a scalar or 3 values \(one per joint\), got \(2,\)$"),
    ({"stiffness": (50.0, 40.0, 30.0, 20.0)},
     r"^impedance stiffness must be a scalar or 3 values \(one per joint\), got \(4,\)$"),
    ({"k_z": (1.0, 2.0)},
     r"^impedance k_z must be a scalar or 3 values \(one per joint\), got \(2,\)$"),
])
def test_controller_gain_count_errors_name_the_gain(kw, match):
    with pytest.raises(ParameterError, match=match):
        ImpedanceController(ListModel(), None, SeaTorqueController(K, B), ImpedanceParams(**kw))


def test_impedance_error_names_the_stiffness_when_it_has_the_wrong_count():
    p = ImpedanceParams(damping=30.0, stiffness=(50.0, 40.0, 30.0))
    with pytest.raises(ParameterError, match=r"^impedance stiffness must be a scalar or 2 "
                                             r"values \(one per joint\), got \(3,\)$"):
        impedance_error([0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], 6.0, p)
    with pytest.raises(ParameterError, match=r"^impedance damping must be a scalar or 3"):
        impedance_error(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 6.0,
                        ImpedanceParams(damping=(1.0, 2.0)))


@pytest.mark.parametrize(("args", "match"), [
    ((0.0, 3, "gain"), r"^impedance gain=0.0: must be finite and > 0 per joint$"),
    ((-1.0, 3, "gain", True), r"^impedance gain=-1.0: must be finite and >= 0 per joint$"),
    (((1.0, math.nan, 2.0), 3, "gain", True), r"^impedance gain=\(1.0, nan, 2.0\): must be"),
    (((1.0, math.inf), 2, "gain"), r"^impedance gain=\(1.0, inf\): must be finite and > 0"),
    (((1.0, -0.5), 2, "gain"), r"^impedance gain=\(1.0, -0.5\)"),
])
def test_joint_vector_limits_on_both_sides(args, match):
    with pytest.raises(ParameterError, match=match):
        _joint_vector(*args)


def test_joint_vector_broadcasts_and_accepts_the_edges():
    assert _joint_vector(2.0, 3, "g") == [2.0, 2.0, 2.0]
    assert _joint_vector((1.0, 2.0, 3.0), 3, "g") == [1.0, 2.0, 3.0]
    assert _joint_vector(0.0, 2, "g", allow_zero=True) == [0.0, 0.0]
    assert _joint_vector((5e-300, 1.0), 2, "g") == [5e-300, 1.0]
    assert all(isinstance(v, float) for v in _joint_vector(np.int64(3), 2, "g"))
    with pytest.raises(ParameterError, match=r"got \(2, 2\)"):
        _joint_vector([[1.0, 2.0], [3.0, 4.0]], 2, "g")


@pytest.mark.parametrize(("kw", "match"), [
    ({"damping": -2.0}, r"^impedance damping=-2.0: must be finite and >= 0$"),
    ({"stiffness": (50.0, math.nan, 1.0)},
     r"^impedance stiffness=\(50.0, nan, 1.0\): must be finite and >= 0$"),
    ({"k_z": math.inf}, r"^impedance k_z=inf: must be finite and >= 0$"),
    ({"damping": (30.0, 0.0)}, r"^impedance damping must be > 0 \(C_d is inverted in eq. 18; "
                               r"paper: C_d = 30, K_d = 50\)$"),
    ({"stiffness": 0.0}, r"^impedance stiffness must be > 0"),
    ({"sea_bandwidth_hz": math.nan}, r"^sea_bandwidth_hz must be > 0, got nan$"),
    ({"sea_bandwidth_hz": 0.0}, r"^sea_bandwidth_hz must be > 0, got 0.0$"),
    ({"sea_damping": -1.0}, r"^sea_damping must be > 0, got -1.0$"),
    ({"sea_damping": math.nan}, r"^sea_damping must be > 0, got nan$"),
    ({"feedforward_hz": math.inf}, r"^impedance feedforward_hz must be > 0, got inf$"),
    ({"feedforward_limit": 0.0}, r"^impedance feedforward_limit must be > 0, got 0.0$"),
    ({"dt": 0.0}, r"^impedance dt must be > 0, got 0.0$"),
    ({"friction_eps": -0.1}, r"^impedance friction_eps must be > 0 rad/s or None, got -0.1$"),
    ({"friction_eps": math.inf}, r"^impedance friction_eps must be > 0 rad/s or None, got inf$"),
    ({"velocity_filter_hz": -5.0}, r"^impedance velocity_filter_hz=-5.0: must be > 0 and below "
                                   r"the Nyquist frequency 500 Hz, or None$"),
    ({"velocity_filter_hz": (30.0, math.inf)}, r"^impedance velocity_filter_hz=\(30.0, inf\)"),
    ({"velocity_filter_hz": (30.0, math.nan)}, r"^impedance velocity_filter_hz=\(30.0, nan\)"),
    ({"velocity_filter_hz": 100.0, "dt": 0.01},
     r"^impedance velocity_filter_hz=100.0: must be > 0 and below the Nyquist frequency 50 Hz"),
])
def test_parameter_errors_messages_and_both_sides(kw, match):
    with pytest.raises(ParameterError, match=match):
        ImpedanceParams(**kw)


def test_parameter_values_just_inside_the_limits_accepted():
    p = ImpedanceParams(damping=1e-12, stiffness=(1e-12, 2.0, 3.0), k_z=(0.0, 1.0, 2.0),
                        sea_bandwidth_hz=1e-6, sea_damping=1e-6, feedforward_hz=1e-6,
                        feedforward_limit=1e-6, dt=1e-6, friction_eps=1e-9,
                        velocity_filter_hz=(1e-6, 499_999.0))
    assert p.k_z == (0.0, 1.0, 2.0) and p.stiffness == (1e-12, 2.0, 3.0)
    assert ImpedanceParams(velocity_filter_hz=499.999, dt=1e-3).velocity_filter_hz == 499.999
    assert ImpedanceParams(friction_eps=None).friction_eps is None


class CurveLOnly:
    """A friction model with the list API only (``curve_l``, no ``curve``)."""

    def __init__(self):
        self._fm = FrictionModel(("J1", "J2", "J4"), ROWS, 0.05)

    def curve_l(self, v):
        assert isinstance(v, list)
        return self._fm.curve_l(v)


class PlainSea:
    """A torque loop with ``stiffness`` and ``command_l`` only (no ``kd``): ``u = tau_d``."""

    stiffness = (500.0, 500.0, 300.0)

    def command_l(self, tau_d, tau_o, thetad, qd):
        return list(tau_d)


def test_list_only_friction_model_takes_the_list_path():
    fm = CurveLOnly()
    c = ImpedanceController(ListModel(), fm, SeaTorqueController(K, B),
                            ImpedanceParams(friction_velocity="measured"))
    tr = c.terms(_meas(), Q_D, QD_D, QDD_D, TAU_E, 6.0)
    np.testing.assert_allclose(tr.f_hat, fm._fm.curve(QD), rtol=1e-14)


def test_torque_loop_without_kd_gets_no_rate_feedforward():
    """A torque loop without a ``kd`` has no rate feed-forward (its gain ``k_d / K`` is 0):
    the command is the loop's own ``u`` of ``tau_d`` on every tick, even as ``tau_d`` moves."""
    c = ImpedanceController(ListModel(), None, PlainSea(), ImpedanceParams())
    for k in range(3):
        q_d = (Q_D + 0.01 * k).tolist()
        td = c.desired_torque_l(Q.tolist(), QD.tolist(), q_d, QD_D.tolist(), QDD_D.tolist(),
                                TAU_E.tolist(), 6.0)
        u = c.update_l(Q.tolist(), QD.tolist(), TAU_SEA.tolist(), THETAD.tolist(), q_d,
                       QD_D.tolist(), QDD_D.tolist(), TAU_E.tolist(), 6.0)
        assert u == td and all(math.isfinite(v) for v in u)


def test_weighting_returns_python_floats_for_any_scalar():
    from exocli.impedance import WeightingFunction

    wf = WeightingFunction()
    for s in (3, 3.6, np.float64(3.7), np.int64(4)):
        assert type(wf(s)) is float and type(wf.derivative(s)) is float
        assert wf(s) == pytest.approx(-4.5 * math.tanh(-float(s) / 0.1 + 36.0) + 10.5,
                                      rel=1e-14)
    assert wf(3) == pytest.approx(10.5 - 4.5 * math.tanh(6.0), rel=1e-14)
