"""Physics of the simulated exoskeleton (seeded, fast)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from exocli.control import GravityCompensation, SeaTorqueController
from exocli.errors import ParameterError
from exocli.friction import friction_curve
from exocli.sim.params import DEFAULT_PLANT, load_plant
from exocli.sim.plant import ExoPlant, RobotModel

Q0 = np.array([0.4, 0.7, 1.0])


@pytest.fixture(scope="module")
def params():
    return load_plant()


def test_gravity_compensation_holds_still_with_noise(params):
    # noise ON: encoder, SEA torque and motor sensors all noisy
    plant, model = ExoPlant(params, seed=3), RobotModel(params)
    ctl = GravityCompensation(model, SeaTorqueController.from_params(params))
    plant.reset(Q0)
    for _ in range(5000):
        plant.step(ctl.update(plant.measure()))
    drift = np.degrees(np.abs(plant.q - Q0))
    assert drift.max() < 0.1, drift


def test_falls_as_gravity_says(params):
    p = params.without_friction().without_noise()
    plant, model = ExoPlant(p), RobotModel(p)
    plant.reset(Q0, hold=False)  # springs relaxed
    plant.step(np.zeros(3))
    expected = np.linalg.solve(model.mass_matrix(Q0), -model.gravity(Q0))
    qdd = plant.truth().qdd
    assert np.allclose(qdd, expected, rtol=0.02, atol=1e-3), (qdd, expected)


def test_sea_torque_is_spring(params):
    plant = ExoPlant(params.without_noise())
    plant.reset(Q0)
    for k in range(100):
        plant.step(np.array([3.0, 5.0, 1.0]) * np.sin(0.05 * k))
    tr, m = plant.truth(), plant.measure()
    assert np.allclose(m.tau_sea, params.stiffness * (tr.theta - tr.q))
    assert np.allclose(tr.tau_o, m.tau_sea)


def test_friction_opposes_motion_and_matches_curve(params):
    plant = ExoPlant(params.without_noise())
    v = np.array([0.3, -0.5, 0.8])
    plant.reset(Q0, qd0=v)
    plant.step(np.zeros(3))
    tr = plant.truth()
    assert np.all(np.sign(tr.tau_f) == -np.sign(v))
    # the (linearly implicit) friction lies on the configured curve between v0 and v1
    f0 = -friction_curve(v, params.friction, params.friction_eps)
    f1 = -friction_curve(tr.qd, params.friction, params.friction_eps)
    lo, hi = np.minimum(f0, f1) - 1e-9, np.maximum(f0, f1) + 1e-9
    assert np.all((tr.tau_f >= lo) & (tr.tau_f <= hi)), (tr.tau_f, f0, f1)
    assert np.allclose(tr.tau_f[:2], f0[:2], rtol=0.05)


def test_saturation_reported(params):
    plant = ExoPlant(params.without_noise())
    plant.reset(Q0)
    plant.step(np.array([60.0, 10.0, -100.0]))
    tr = plant.truth()
    assert tr.saturated.tolist() == [True, False, True]
    assert np.allclose(tr.u, [48.0, 10.0, -48.0])


def test_range_limits_hold(params):
    plant = ExoPlant(params.without_noise())
    plant.reset(np.array([1.4, 1.8, 2.1]))
    lo, hi = params.lower, params.upper
    worst = 0.0
    for _ in range(1500):  # push hard into the upper limits
        m = plant.measure()
        plant.step(m.tau_sea * 0 + np.array([20.0, 20.0, 15.0]))
        q = plant.q
        worst = max(worst, float(np.max(q - hi)), float(np.max(lo - q)))
    assert worst < np.radians(2.0), np.degrees(worst)


def test_same_seed_identical(params):
    def run(seed):
        plant = ExoPlant(params, seed=seed)
        plant.reset(Q0)
        out = []
        for k in range(200):
            m = plant.measure()
            plant.step(np.array([3.0, 4.0, 1.0]) + 0.1 * np.sin(k * 0.01))
            out.append(np.concatenate([m.q, m.qd, m.tau_sea, plant.q]))
        return np.array(out)

    a, b, c = run(5), run(5), run(6)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("q0", [Q0, np.array([1.55, 1.95, 2.25])])
def test_truth_tau_e_independent(params, q0):
    # eq. 1 truth (robot-only M_r q'' + C_r q' + g_r - tau_o - tau_f - tau_lim) must equal
    # the wearer's muscle torque minus his own segment dynamics along the same motion,
    # computed from the applied tau_h and the plant-with-wearer model instead
    from exocli.sim.wearers import winter_segments

    plant = ExoPlant(params, segments=winter_segments(75.0, 1.75), seed=1)
    arm = plant.wearer_arm()
    plant.reset(q0, qd0=np.array([0.3, 0.4, 0.5]))
    checked_lim = False
    for k in range(300):
        q, qd = plant.q, plant.qd
        tau_h = np.array([2.0, 3.0, 1.5]) * np.sin(0.02 * k) + 0.5
        plant.step(np.array([1.0, 8.0, 2.0]), tau_h)
        tr = plant.truth()
        indep = tau_h - arm.inverse_dynamics(q, qd, tr.qdd)
        assert np.allclose(tr.tau_e, indep, atol=1e-9), (k, tr.tau_e, indep)
        checked_lim |= bool(np.any(tr.tau_lim != 0.0))
    assert checked_lim or q0 is Q0  # the second start pushes into the upper limits


def test_no_wearer_tau_e_zero(params):
    plant = ExoPlant(params)
    plant.reset(Q0)
    for _ in range(20):
        plant.step(np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.5, 0.5]))
    assert np.all(plant.truth().tau_e == 0.0)


@pytest.mark.parametrize("edit, key", [
    (("stiffness = 500.0", "stiffness = -5.0", 1), "stiffness"),
    (("lower = -0.3", "lower = 2.0", 1), "lower"),
    (("dt = 0.001", "dt = 0.001\nbogus = 1", 1), "bogus"),
    (("mass_scale = 1.0", 'mass_scale = "one"', 1), "mass_scale"),
])
def test_bad_plant_toml(tmp_path, edit, key):
    text = DEFAULT_PLANT.read_text().replace(*edit)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ParameterError) as err:
        load_plant(path)
    assert str(path) in str(err.value) and key in str(err.value)


def test_not_toml(tmp_path):
    path = tmp_path / "x.toml"
    path.write_text("dt = = 3")
    with pytest.raises(ParameterError, match="x.toml"):
        load_plant(path)


def test_params_api(params):
    assert params.active_names == ("J1", "J2", "J4") and params.n_active == 3
    assert dataclasses.is_dataclass(params)
    assert np.allclose(params.friction[2], [6.136, -18.632, 16.428])
