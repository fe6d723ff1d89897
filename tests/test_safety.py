"""Safety supervisor: range / velocity / torque enforcement, sensor faults, safe hold."""

from __future__ import annotations

import math

import numpy as np
import pytest

from exocli.errors import ParameterError
from exocli.safety import SafetyLimits, SafetySupervisor
from exocli.sim.params import load_plant

K = [500.0, 500.0, 300.0]
DT = 0.001


@pytest.fixture
def sup() -> SafetySupervisor:
    return SafetySupervisor(SafetyLimits.from_params(load_plant()), K)


def _tick(s, t, q, qd=(0.0, 0.0, 0.0), theta=None, tau=(1.0, 2.0, 3.0), thetad=None):
    theta = [qi + ti / k for qi, ti, k in zip(q, tau, K, strict=True)] if theta is None else theta
    thetad = list(qd) if thetad is None else thetad
    return s.check_l(t, list(q), list(qd), list(tau), theta, thetad)


def test_limits_from_params_and_validation():
    p = load_plant()
    lim = SafetyLimits.from_params(p)
    assert lim.joint_names == p.active_names
    np.testing.assert_allclose(lim.inner_lower, p.lower + 0.05)
    np.testing.assert_allclose(lim.torque_limit, p.peak_torque)
    with pytest.raises(ParameterError):
        SafetyLimits.from_params(p, margin=2.0)
    with pytest.raises(ParameterError):
        SafetyLimits.from_params(p, frozen_ticks=0)


def test_reference_clamp_and_command_limit(sup):
    q_d, qd_d, qdd_d = [-1.0, 1.0, 5.0], [-0.5, 0.3, 1.0], [-1.0, 0.0, 2.0]
    assert sup.clamp_reference_l(0.1, q_d, qd_d, qdd_d)
    assert q_d == pytest.approx([-0.25, 1.0, 2.25])
    assert qd_d == [0.0, 0.3, 0.0] and qdd_d == [0.0, 0.0, 0.0]
    u = sup.limit_command_l(0.1, [60.0, -70.0, 10.0])
    assert u == [48.0, -48.0, 10.0] and sup.limited == [True, True, False]
    u = sup.limit_command_l(0.2, [math.nan, 1.0, 1.0])
    assert u[0] == 0.0
    kinds = [e["kind"] for e in sup.events]
    assert kinds.count("reference_clamped") == 2 and "torque_limit" in kinds
    assert all(set(e) == {"t", "kind", "joint", "detail"} for e in sup.events)


def test_overspeed_brakes_and_releases(sup):
    rng = np.random.default_rng(2)
    q = np.array([0.2, 0.5, 1.0])

    def noisy():  # a real encoder reading is never exactly identical while moving
        return q + 1e-4 * rng.standard_normal(3)

    _tick(sup, 0.0, noisy())
    assert not sup.holding
    _tick(sup, 0.001, noisy(), qd=(0.0, 2.8, 0.0))  # > 0.9 * 3 rad/s
    assert sup.holding and sup.hold_pose == pytest.approx(q, abs=1e-3)
    for k in range(99):
        _tick(sup, 0.002 + k * DT, noisy())
    assert sup.holding
    _tick(sup, 0.2, noisy())
    assert not sup.holding
    kinds = [e["kind"] for e in sup.events]
    assert kinds == ["overspeed", "hold_start", "brake_released", "hold_end"]


def test_nan_holds_within_one_tick_and_recovers(sup):
    rng = np.random.default_rng(0)
    q = np.array([0.2, 0.5, 1.0])
    t = 0.0
    for _ in range(10):
        _tick(sup, t, q + 1e-4 * rng.standard_normal(3))
        t += DT
    theta = [qi + ti / k for qi, ti, k in zip(q, (1.0, 2.0, 3.0), K, strict=True)]
    qraw = list(q)
    qraw[1] = math.nan
    qv, qdv = sup.check_l(t, qraw, [0.0, math.nan, 0.0], [1.0, 2.0, 3.0], theta, [0.0, 0.1, 0.0])
    assert sup.holding and sup.faulty == [False, True, False]
    assert qv[1] == pytest.approx(q[1], abs=1e-12)  # theta - tau / K
    # the derivative of the (resting) motor-side estimate, not the motor velocity 0.1
    assert qdv[1] == pytest.approx(0.0, abs=0.05)
    hold = [e for e in sup.events if e["kind"] == "hold_start"][0]
    assert hold["t"] - t < 0.010 and hold["t"] == pytest.approx(t)
    assert [e["kind"] for e in sup.events if e["t"] == hold["t"]] == ["sensor_nan", "hold_start"]
    # valid again: released only after recover_ticks valid readings
    for k in range(100):
        t += DT
        _tick(sup, t, q + 1e-4 * rng.standard_normal(3))
        if k < 99:
            assert sup.holding
    assert not sup.holding and sup.faulty == [False, False, False]
    assert [e["kind"] for e in sup.events][-2:] == ["sensor_recovered", "hold_end"]


def test_frozen_encoder_detected_only_while_moving(sup):
    rng = np.random.default_rng(1)
    q = np.array([0.2, 0.5, 1.0])
    t = 0.0
    _tick(sup, t, q)
    # static: identical readings are harmless (no motion) -> no fault
    for _ in range(20):
        t += DT
        _tick(sup, t, q, thetad=[0.0, 0.0, 0.0])
    assert not sup.holding
    # J4 freezes while the motor moves at 0.5 rad/s
    frozen = q[2]
    t_fault = None
    for k in range(20):
        t += DT
        qt = q + np.array([0.0, 0.0, 0.5 * (k + 1) * DT])
        raw = qt + 1e-4 * rng.standard_normal(3)
        raw[2] = frozen
        _tick(sup, t, raw, qd=(0.0, 0.0, 0.0), theta=[a + b / c for a, b, c in zip(
            qt, (1.0, 2.0, 3.0), K, strict=True)], thetad=[0.0, 0.0, 0.5])
        if sup.holding and t_fault is None:
            t_fault = t
            assert sup.faulty == [False, False, True]
    assert t_fault is not None and t_fault - DT <= 0.010 + t - 20 * DT
    assert any(e["kind"] == "sensor_frozen" and e["joint"] == "J4" for e in sup.events)
