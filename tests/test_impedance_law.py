"""Impedance law and weighting (eqs. 16-19): closed forms, modes, filters and validation that
``tests/test_impedance.py`` does not pin down (found by ``make mutation MODULE=impedance``)."""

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
    WeightingFunction,
    impedance_error,
)
from tests.test_impedance import FakeModel, G, M

K = np.array([500.0, 500.0, 300.0])
B = np.array([0.15, 0.15, 0.08])
FM = FrictionModel(("J1", "J2", "J4"), [[1.0, 0.1, 0.2], [0.5, 0.3, 0.1], [2.0, -1.0, 1.0]], 0.05)
Q = [0.3, 0.8, 1.2]
QD = [0.2, -0.4, 0.6]
Q_D = [0.32, 0.75, 1.1]
QD_D = [0.1, -0.3, 0.5]
QDD_D = [0.5, 1.0, -2.0]
TAU_E = [1.5, -3.0, 2.0]


def _ctrl(friction=None, weighting=None, **kw):
    return ImpedanceController(FakeModel(), friction, SeaTorqueController(K, B),
                               ImpedanceParams(**kw), weighting)


# ------------------------------------------------------------------ eq. 17


def test_weighting_values_by_hand_and_scalar_types():
    wf = WeightingFunction(l1=-2.0, m=0.5, h=4.0, l2=3.0)
    for s in (-1.0, 0.0, 1.7, 2.0, 2.4, 9.0):
        assert wf(s) == pytest.approx(-2.0 * math.tanh(-s / 0.5 + 4.0) + 3.0, rel=1e-14)
        t = math.tanh(-s / 0.5 + 4.0)
        assert wf.derivative(s) == pytest.approx((2.0 / 0.5) * (1 - t * t), rel=1e-14)
    assert isinstance(wf(1.0), float) and isinstance(wf.derivative(1.0), float)
    assert wf(np.array([1.0, 2.0])).shape == (2,) and wf.derivative(np.array([[1.0]])).shape \
        == (1, 1)
    assert wf.bounds == (1.0, 5.0) and wf.center == 2.0
    # positive l1: w falls with the score, bounds the same
    up = WeightingFunction(l1=2.0, m=0.5, h=4.0, l2=3.0)
    assert up.bounds == (1.0, 5.0) and up(0.0) > up(4.0)
    assert up.derivative(2.0) == pytest.approx(-4.0)


@pytest.mark.parametrize(("kw", "match"), [
    ({"l1": -4.5, "l2": 4.5}, r"w\(s\) can reach 0.0 <= 0; raise l2 above \|l1\|"),
    ({"l1": 5.0, "l2": 4.0}, r"w\(s\) can reach -1.0 <= 0"),
    ({"m": 0.0}, r"^weighting function m=0.0: must be > 0 \(paper: 0.1\); it scales the score"),
    ({"h": math.nan}, r"^weighting function h=nan: must be a finite number$"),
    ({"l1": math.inf}, r"^weighting function l1=inf: must be a finite number$"),
])
def test_weighting_bad_parameters_messages(kw, match):
    with pytest.raises(ParameterError, match=match):
        WeightingFunction(**kw)


def test_controller_weight_uses_its_own_weighting():
    wf = WeightingFunction(l1=-4.5, l2=5.5, m=0.4, h=10.0)
    c = _ctrl(weighting=wf)
    for s in (0.0, 4.0, 4.3, 10.0):
        assert c.weight(s) == wf(s) and isinstance(c.weight(s), float)
    assert _ctrl().weight(3.6) == pytest.approx(10.5)


# ------------------------------------------------------------------ eq. 16 residual


def test_impedance_error_per_joint_gains_and_per_sample_w():
    p = ImpedanceParams(damping=(30.0, 20.0, 10.0), stiffness=(50.0, 40.0, 60.0))
    q = np.array([Q, QD])
    qd = np.array([QD, Q])
    q_d, qd_d, te = np.array([Q_D, Q_D]), np.array([QD_D, QD_D]), np.array([TAU_E, TAU_E])
    w = np.array([6.0, 12.0])
    cd, kd = np.array([30.0, 20.0, 10.0]), np.array([50.0, 40.0, 60.0])
    want = cd * (qd - qd_d) + kd * (q - q_d) - te / w[:, None]
    np.testing.assert_allclose(impedance_error(q, qd, q_d, qd_d, te, w, p), want, rtol=1e-14)
    one = impedance_error(Q, QD, Q_D, QD_D, TAU_E, 6.0, p)
    np.testing.assert_allclose(one, want[0], rtol=1e-14)
    with pytest.raises(ParameterError, match="impedance damping must be a scalar or 2 values"):
        impedance_error([0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], 6.0, p)


# ------------------------------------------------------------------ eq. 18, friction velocity


@pytest.mark.parametrize("mode", ["desired", "measured", "hybrid"])
def test_friction_velocity_modes(mode):
    c = _ctrl(friction_velocity=mode)
    qd, qd_d = [0.3, -0.4, 0.6], [-0.1, 0.2, 0.0]
    v = c.friction_velocity_l(qd, qd_d)
    if mode == "desired":
        assert v == qd_d
    elif mode == "measured":
        assert v == qd
    else:  # the reference's sign, the measured magnitude; 0 where q_d' = 0
        assert v == [-0.3, 0.4, 0.0]
        assert c.friction_velocity_l([-0.3, 0.4, -0.6], [0.5, -0.5, 1e-9]) == [0.3, -0.4, 0.6]
        with pytest.raises(ValueError):
            c.friction_velocity_l([0.1, 0.2], [0.1, 0.2, 0.3])


def test_reference_velocity_and_acceleration_by_hand():
    c = _ctrl(damping=(30.0, 20.0, 10.0), stiffness=(50.0, 40.0, 60.0))
    lam = np.array([50 / 30, 40 / 20, 60 / 10])
    w = 7.0
    qr = c.reference_velocity_l(Q, Q_D, QD_D, TAU_E, w)
    want = np.array(QD_D) - lam * (np.array(Q) - Q_D) + np.array(TAU_E) / (
        w * np.array([30.0, 20.0, 10.0]))
    np.testing.assert_allclose(qr, want, rtol=1e-14)
    qrr = c.reference_acceleration_l(QD, QD_D, QDD_D)
    np.testing.assert_allclose(qrr, np.array(QDD_D) - lam * (np.array(QD) - QD_D), rtol=1e-14)


# ------------------------------------------------------------------ eq. 19


def test_regularised_friction_compensation_uses_friction_eps():
    c = _ctrl(friction=FM, friction_eps=0.2, friction_velocity="desired")
    m = SimpleNamespace(q=np.array(Q), qd=np.array(QD), tau_sea=np.zeros(3),
                        thetad=np.array(QD))
    tr = c.terms(m, Q_D, QD_D, QDD_D, TAU_E, 6.0)
    np.testing.assert_allclose(tr.f_hat, FrictionModel(FM.names, FM.params, 0.2).curve(
        np.array(QD_D)), rtol=1e-14)
    assert FM.eps == 0.05  # the given model is not changed
    sharp = _ctrl(friction=FM, friction_eps=None, friction_velocity="desired")
    np.testing.assert_allclose(sharp.terms(m, Q_D, QD_D, QDD_D, TAU_E, 6.0).f_hat,
                               FM.curve(np.array(QD_D)), rtol=1e-14)


def _rate_run(steps: list[list[float]], **kw) -> tuple[list, list, list, ImpedanceController]:
    """Motor commands with the rate feed-forward, the desired torques, and the commands of
    the plain torque loop without it (``sea.command_l`` of the same ``tau_d``)."""
    c = _ctrl(**kw)
    us, tds, base = [], [], []
    for q_d in steps:
        td = c.desired_torque_l(Q, QD, q_d, QD_D, QDD_D, TAU_E, 6.0)
        tds.append(td)
        base.append(c.sea.command_l(td, [1.0, 2.0, 3.0], QD, QD))
        us.append(c.update_l(Q, QD, [1.0, 2.0, 3.0], QD, q_d, QD_D, QDD_D, TAU_E, 6.0))
    return us, tds, base, c


def test_rate_feedforward_is_the_first_order_filtered_difference_of_tau_d():
    steps = [[0.32, 0.75, 1.1], [0.321, 0.749, 1.1005], [0.3225, 0.7485, 1.1],
             [0.3226, 0.7488, 1.0999]]
    p = ImpedanceParams()
    rate_u, tds, base, c = _rate_run(steps)
    a = 1.0 - math.exp(-2.0 * math.pi * p.feedforward_hz * p.dt)
    kdk = np.asarray(c.sea.kd) / K
    rate = np.zeros(3)
    for k in range(len(steps)):
        if k > 0:
            rate = rate + a * ((np.array(tds[k]) - tds[k - 1]) / p.dt - rate)
        ff = np.clip(kdk * rate, -p.feedforward_limit, p.feedforward_limit)
        np.testing.assert_allclose(np.array(rate_u[k]) - base[k], ff, rtol=1e-9, atol=1e-9)
    assert np.any(np.abs(kdk * rate) > 0.1)  # the case is not trivially zero
    # reset: the next call starts the filter again (no rate from before)
    c.reset()
    again = c.update_l(Q, QD, [1.0, 2.0, 3.0], QD, steps[0], QD_D, QDD_D, TAU_E, 6.0)
    np.testing.assert_allclose(again, base[0], rtol=1e-12)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_feedforward_clipped_at_its_limit_in_both_directions(direction):
    steps = [[0.32, 0.75, 1.1], [0.32 + direction * 0.5, 0.75 + direction * 0.5,
                                 1.1 + direction * 0.5]]
    rate_u, _, base, _ = _rate_run(steps, feedforward_limit=0.7)
    diff = np.array(rate_u[1]) - base[1]
    np.testing.assert_allclose(np.abs(diff), 0.7, rtol=1e-12)
    assert len(set(np.sign(diff))) == 1  # one direction on every joint


def test_qd_ff_changes_only_the_rate_of_the_feedforward():
    c1, c2 = _ctrl(), _ctrl()
    ff = [0.25, -0.35, 0.55]
    a1 = c1.update_l(Q, QD, [1.0, 2.0, 3.0], QD, Q_D, QD_D, QDD_D, TAU_E, 6.0)
    a2 = c2.update_l(Q, QD, [1.0, 2.0, 3.0], QD, Q_D, QD_D, QDD_D, TAU_E, 6.0, qd_ff=ff)
    np.testing.assert_allclose(a1, a2, rtol=1e-14)  # first tick: no rate yet
    b1 = c1.update_l(Q, QD, [1.0, 2.0, 3.0], QD, Q_D, QD_D, QDD_D, TAU_E, 6.0)
    b2 = c2.update_l(Q, QD, [1.0, 2.0, 3.0], QD, Q_D, QD_D, QDD_D, TAU_E, 6.0, qd_ff=QD)
    # c2's tau_d for the rate moved by K_z (qd - qd_ff) between the ticks
    kz = ImpedanceParams().k_z
    p = ImpedanceParams()
    a = 1.0 - math.exp(-2.0 * math.pi * p.feedforward_hz * p.dt)
    kdk = np.asarray(c1.sea.kd) / K
    jump = -kz * (np.array(QD) - ff)  # tau_d(rate) tick 1 minus tick 0
    want = np.clip(kdk * a * jump / p.dt, -p.feedforward_limit, p.feedforward_limit)
    np.testing.assert_allclose(np.array(b2) - b1, want, rtol=1e-9, atol=1e-9)
    u = c1.update(SimpleNamespace(q=np.array(Q), qd=np.array(QD), tau_sea=np.array(
        [1.0, 2.0, 3.0]), thetad=np.array(QD)), Q_D, QD_D, QDD_D, TAU_E, 6.0,
        qd_ff=np.array(QD))
    assert u.shape == (3,)


def test_from_plant_builds_the_torque_loop_from_the_parameters():
    from exocli.sim.params import load_plant

    p = load_plant()
    imp = ImpedanceParams(sea_bandwidth_hz=15.0, sea_damping=2.0)
    wf = WeightingFunction(l1=-4.5, l2=5.5, m=0.4, h=10.0)
    c = ImpedanceController.from_plant(p, FakeModel(), None, imp, wf)
    ref = SeaTorqueController.from_params(p, bandwidth_hz=15.0, damping=2.0)
    np.testing.assert_allclose(c.sea.stiffness, ref.stiffness)
    np.testing.assert_allclose(c.sea.kd, ref.kd)
    np.testing.assert_allclose(c.sea.kp, ref.kp)
    assert c.params is imp and c.weighting is wf and c.friction_model is None
    d = ImpedanceController.from_plant(p, FakeModel(), None)
    assert d.params == ImpedanceParams() and d.weighting == WeightingFunction()
    np.testing.assert_allclose(d.sea.kd, SeaTorqueController.from_params(
        p, bandwidth_hz=20.0, damping=3.0).kd)


# ------------------------------------------------------------------ parameters


@pytest.mark.parametrize(("kw", "match"), [
    ({"damping": 0.0}, r"^impedance damping must be > 0"),
    ({"stiffness": (50.0, 0.0, 50.0)}, r"^impedance stiffness must be > 0"),
    ({"k_z": -1.0}, r"^impedance k_z=-1.0: must be finite and >= 0"),
    ({"friction_velocity": "x"}, r"^impedance friction_velocity must be one of hybrid, "
                                 r"desired, measured"),
    ({"sea_bandwidth_hz": -1.0}, r"^sea_bandwidth_hz must be > 0"),
    ({"sea_damping": 0.0}, r"^sea_damping must be > 0"),
    ({"sea_damping": math.inf}, r"^sea_damping must be > 0"),
    ({"feedforward_hz": 0.0}, r"^impedance feedforward_hz must be > 0"),
    ({"feedforward_limit": -1.0}, r"^impedance feedforward_limit must be > 0"),
    ({"dt": math.nan}, r"^impedance dt must be > 0"),
    ({"friction_eps": 0.0}, r"^impedance friction_eps must be > 0 rad/s or None"),
    ({"velocity_filter_hz": 500.0}, r"^impedance velocity_filter_hz=500.0: must be > 0 and "
                                    r"below the Nyquist frequency 500 Hz"),
    ({"velocity_filter_hz": (30.0, 0.0)}, r"^impedance velocity_filter_hz"),
    ({"velocity_filter_hz": ()}, r"^impedance velocity_filter_hz"),
])
def test_bad_impedance_parameters_raise_with_the_parameter_named(kw, match):
    with pytest.raises(ParameterError, match=match):
        ImpedanceParams(**kw)


def test_valid_edge_parameters_accepted_and_tuples_normalised():
    p = ImpedanceParams(k_z=0.0, velocity_filter_hz=[30, 60, 499.9],
                        damping=np.array([30.0, 20.0, 10.0]), stiffness=[1e-9, 1.0, 2.0])
    assert p.damping == (30.0, 20.0, 10.0) and p.stiffness == (1e-9, 1.0, 2.0)
    assert p.velocity_filter_hz == (30.0, 60.0, 499.9)
    assert isinstance(p.damping, tuple) and all(isinstance(v, float) for v in p.damping)
    c = _ctrl(k_z=0.0)
    m = SimpleNamespace(q=np.array(Q), qd=np.array(QD), tau_sea=np.zeros(3),
                        thetad=np.array(QD) + 1.0)
    tr = c.terms(m, Q_D, QD_D, QDD_D, TAU_E, 6.0)
    # K_z = 0: the desired torque is the model terms minus tau_e_hat (no z feedback)
    np.testing.assert_allclose(tr.tau_d, M @ tr.qr_dd + tr.c_qr_d + G - np.array(TAU_E),
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(("kw", "match"), [
    ({"k_z": (1.0, 2.0)}, r"^impedance k_z must be a scalar or 3 values \(one per joint\), "
                          r"got \(2,\)"),
])
def test_gains_of_the_wrong_joint_count_raise(kw, match):
    with pytest.raises(ParameterError, match=match):
        _ctrl(**kw)


def test_terms_report_the_mass_matrix_gravity_and_the_friction_model():
    c = _ctrl(friction=FM)
    m = SimpleNamespace(q=np.array(Q), qd=np.array(QD), tau_sea=np.zeros(3),
                        thetad=np.array(QD))
    tr = c.terms(m, Q_D, QD_D, QDD_D, TAU_E, 6.0)
    np.testing.assert_allclose(tr.mass, M)
    np.testing.assert_allclose(tr.gravity, G, rtol=1e-14)
    assert c.friction_model is FM


def test_scalar_velocity_filter_kept_and_infinite_sea_bandwidth_refused():
    assert ImpedanceParams(velocity_filter_hz=45.0).velocity_filter_hz == 45.0
    with pytest.raises(ParameterError, match=r"^sea_bandwidth_hz must be > 0"):
        ImpedanceParams(sea_bandwidth_hz=math.inf)
