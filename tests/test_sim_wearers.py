"""Healthy subjects, demonstrations and the interaction-torque observer."""

from __future__ import annotations

import numpy as np
import pytest

from exocli.control import SeaTorqueController, TransparentController
from exocli.errors import ParameterError
from exocli.friction import FrictionModel
from exocli.observer import InteractionObserver
from exocli.sim.demo import record_demonstration
from exocli.sim.params import load_plant
from exocli.sim.plant import ExoPlant, RobotModel
from exocli.sim.tasks import get_task
from exocli.sim.wearers import HealthySubject, Wearer


def _traj(w, dt=0.01):
    t = np.arange(0.0, w.duration, dt)
    return np.array([w.intent(x)[0] for x in t])


def test_subjects_and_repetitions_differ():
    a, b = HealthySubject(0, seed=1), HealthySubject(1, seed=1)
    a2 = HealthySubject(0, seed=1, repetition=1)
    assert isinstance(a, Wearer)
    n = 300
    ta, tb, ta2 = _traj(a)[:n], _traj(b)[:n], _traj(a2)[:n]
    d_subj = np.sqrt(np.mean((ta - tb) ** 2))
    d_rep = np.sqrt(np.mean((ta - ta2) ** 2))
    assert 0 < d_rep < d_subj
    assert np.array_equal(_traj(HealthySubject(0, seed=1)), _traj(a))  # deterministic


def test_durations_and_range():
    p = load_plant()
    durs = []
    for s in range(6):
        for r in range(2):
            w = HealthySubject(s, "drink", seed=0, repetition=r)
            durs.append(w.duration)
            q = _traj(w)
            assert np.all(q > p.lower + 0.02) and np.all(q < p.upper - 0.02)
            q0, qd0 = w.intent(0.0)
            assert np.allclose(qd0, 0.0)
    assert min(durs) >= 4.0 and max(durs) <= 6.0 and np.std(durs) > 0.05


def test_unknown_task():
    with pytest.raises(ParameterError, match="drink"):
        get_task("juggle")


@pytest.fixture(scope="module")
def rig():
    p = load_plant()
    plant, model = ExoPlant(p, seed=2), RobotModel(p)
    fm = FrictionModel(p.active_names, p.model_friction, p.model.friction_eps)
    ctl = TransparentController(model, fm, SeaTorqueController.from_params(p))
    return p, plant, model, fm, ctl


def test_demo_follows_intent(rig):
    p, plant, model, fm, ctl = rig
    obs = InteractionObserver(model, fm, 10.0)
    log = record_demonstration(plant, model, HealthySubject(0, "drink", seed=0), ctl, obs)
    assert log.q.shape == (len(log.t), 3) and log.joint_names == ("J1", "J2", "J4")
    rmse = np.degrees(log.rmse_intent)
    assert np.all(rmse < 3.0), rmse
    assert not log.saturated.any()


def _observer_errors(p, seed=4, subject=2):
    plant, model = ExoPlant(p, seed=seed), RobotModel(p)
    ctl = TransparentController(model, None, SeaTorqueController.from_params(p))
    obs = InteractionObserver(model, None, 10.0)
    log = record_demonstration(plant, model, HealthySubject(subject, "drink", seed=0), ctl, obs,
                               log_every=1)
    err = np.sqrt(np.mean((log.tau_e_hat - log.tau_e_true) ** 2, axis=0))
    ref = np.sqrt(np.mean(log.tau_e_true ** 2, axis=0))
    return err, ref


def test_observer_accuracy_frictionless():
    # momentum observer (its 10 Hz, default-shape residual filter) on a frictionless plant,
    # noise ON: error vs the raw true tau_e. Measured 0.23 / 0.16 / 0.16 relative RMS (J1
    # carries M11 ~ 0.12-0.25 kg m^2 against an RMS interaction torque of only 0.17 Nm, so
    # its encoder-noise share is largest). A transparent-mode demonstration is smooth and
    # its torque tiny: the former resonant filter (Butterworth, the whole lag removed, see
    # exocli/observer.py) did better here, 0.24 / 0.09 / 0.09 -- and far worse in the
    # closed-loop sessions the grader is trained on and the observer feeds (with the
    # friction on, both give ~0.8 here: the friction near zero speed dominates)
    err, ref = _observer_errors(load_plant().without_friction())
    rel = err / ref
    assert np.all(rel < np.array([0.3, 0.2, 0.2])), rel
    assert np.sum(err**2) / np.sum(ref**2) < 0.04


def test_observer_structure_noise_free():
    # without noise only the residual filter's lag remains: measured 0.147-0.157 at 10 Hz
    # (the default lead removes 25 % of the low-pass's DC group delay: 25 ms are left at
    # 10 Hz, 17 ms at the default 15 Hz, measured 0.098-0.105 there; the former fully
    # lag-compensated filter: 0.044-0.053)
    err, ref = _observer_errors(load_plant().without_friction().without_noise())
    assert np.all(err / ref < 0.18), err / ref

