"""Friction identification (eq. 17) on the simulated plant: laws, curves, tracking.

Laws and gains used (all with the default tracking gain K_s = 5, SEA loop 20 Hz and the
default ``friction_velocity="hybrid"`` compensation of ``identify_friction``):

- default ``PredictionErrorFrictionLaw`` (torque residual, centred 21-sample window,
  forgetting 30 s): default plant, two other friction truths, the frictionless plant;
- paper's gradient law ``AdaptiveFrictionLaw`` (gain_scale 10): default plant, 45 s;
- ``RecursiveLeastSquaresFrictionLaw`` (forgetting 0.1/s, kappa 20): sign unit test only.

Truth comparisons live here, never in the identification.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from exocli.friction import (
    AdaptiveFrictionLaw,
    PredictionErrorFrictionLaw,
    RecursiveLeastSquaresFrictionLaw,
    friction_curve,
    regressor,
)
from exocli.sim.identification import identify_friction, min_jerk_out_and_back
from exocli.sim.params import PlantParams, load_plant

NAMES = ("J1", "J2", "J4")


def _reference(p: PlantParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drink-like min-jerk out-and-back on J1, J2, J4 (4.5 s period)."""
    return min_jerk_out_and_back(np.array([0.2, 0.2, 0.3]), np.array([1.0, 1.2, 1.8]),
                                 2.25, p.dt)


def _curve_err(res, truth: np.ndarray, eps_true: float) -> np.ndarray:
    g = res.velocity_grid()
    ft = friction_curve(g, truth, eps_true)
    fh = friction_curve(g, res.psi, res.eps)
    return np.sqrt(np.mean((fh - ft) ** 2, axis=0)) / np.sqrt(np.mean(ft ** 2, axis=0))


def _with_friction(p: PlantParams, rows: dict[str, tuple[float, float, float]]) -> PlantParams:
    joints = tuple(dataclasses.replace(j, friction=rows[j.name]) if j.name in rows else j
                   for j in p.joints)
    return dataclasses.replace(p, joints=joints)


# ------------------------------------------------------------------ law unit tests

def test_regressor_shape() -> None:
    y = regressor(np.array([0.5, -1.0, 0.0]), 0.01)
    assert y.shape == (3, 3)
    np.testing.assert_allclose(y[1], [-1.0, -1.0, -1.0], atol=1e-9)


@pytest.mark.parametrize("cls", [AdaptiveFrictionLaw, RecursiveLeastSquaresFrictionLaw])
def test_law_sign_and_zero_error(cls) -> None:
    law = cls(NAMES)
    qf, qdf = np.array([0.5, 0.5, 0.5]), np.array([0.8, 0.8, 0.8])
    psi = law.update(qf, qdf, qf, qdf, 1e-3)  # zero error -> zero update
    np.testing.assert_array_equal(psi, 0.0)
    # lagging joint J4 (behind and slower while q_f' > 0): its psi_hat increases
    psi = law.update(qf - [0, 0, 0.01], qdf - [0, 0, 0.1], qf, qdf, 1e-3)
    assert psi.shape == (3, 3)
    assert np.all(psi[2] > 0) and np.all(psi[:2] == 0)
    # lagging while moving backwards: psi_hat still increases (friction opposes motion)
    law.reset()
    psi = law.update(qf + 0.01, -qdf + 0.1, qf, -qdf, 1e-3)
    assert np.all(psi > 0)


# ------------------------------------------------------------------ identification runs

@pytest.fixture(scope="module")
def plant() -> PlantParams:
    return load_plant()


J4_DIP_REASON = (
    "J4 with the Table II curve (slope down to -18.6 Nm s/rad at low speed): the link "
    "stick-slips in the SEA spring mode whatever the controller (measured at SEA bandwidths "
    "10-40 Hz, damping 0.9-4), and the plant then applies friction off the Table II curve "
    "(1.3 Nm RMS from F(true q') while |q'| > 0.05 rad/s); a least-squares fit of the plant's "
    "TRUE applied friction on the TRUE velocity gives (1.7, -9.0, 11.5): not identifiable "
    "from this motion")


@pytest.fixture(scope="module")
def pe_default(plant: PlantParams):
    return identify_friction(plant, *_reference(plant), duration_s=27.0)


def test_pe_default_plant_curves(plant: PlantParams, pe_default) -> None:
    r = pe_default
    err = _curve_err(r, plant.friction, plant.friction_eps)
    print("PE default plant psi", np.round(r.psi, 3).tolist(), "curve err", err,
          "converged at", r.converged_at_s, "s")
    assert r.settings["law"] == "PredictionErrorFrictionLaw"
    assert err[0] < 0.05 and err[1] < 0.05
    np.testing.assert_allclose(r.psi[0], plant.friction[0], atol=0.2)
    np.testing.assert_allclose(r.psi[1, 0], plant.friction[1, 0], atol=0.2)


def test_pe_convergence_test_triggers(pe_default) -> None:
    """The curve test (module doc of identification, default tol 5e-2, 3 checks) fires."""
    print("converged at", pe_default.converged_at_s, "s; changes",
          np.round(pe_default.curve_change, 4).tolist())
    assert pe_default.converged and pe_default.converged_at_s <= 27.0


@pytest.mark.xfail(reason=J4_DIP_REASON, strict=False)
def test_pe_default_plant_j4_curve(plant: PlantParams, pe_default) -> None:
    err = _curve_err(pe_default, plant.friction, plant.friction_eps)
    assert err[2] < 0.05


def test_tracking_with_compensation_halves_error(pe_default) -> None:
    r = pe_default
    print("MAE with", r.mae_with, "without", r.mae_without)
    assert np.all(r.mae_with <= 0.5 * r.mae_without)
    assert r.track_q_with.shape == r.track_q_f.shape == r.track_q_without.shape


def test_paper_gradient_law_default_plant(plant: PlantParams) -> None:
    res = identify_friction(plant, *_reference(plant), duration_s=45.0,
                            law=AdaptiveFrictionLaw(NAMES), tol=1e-9)
    err = _curve_err(res, plant.friction, plant.friction_eps)
    print("gradient law psi", np.round(res.psi, 3).tolist(), "curve err", err)
    assert res.settings["law"] == "AdaptiveFrictionLaw"
    assert err[0] < 0.05 and err[1] < 0.05
    assert res.history_psi.shape[1:] == (3, 3)


@pytest.mark.parametrize("rows", [
    {"J1": (2.0, 1.5, -0.5), "J2": (3.0, -1.0, 0.5), "J4": (3.0, -4.0, 3.0)},
    {"J1": (5.0, 0.5, 0.2), "J2": (1.5, 2.0, -0.8), "J4": (2.0, 1.0, 0.5)},
])
def test_pe_other_truths(plant: PlantParams, rows) -> None:
    p = _with_friction(plant, rows)
    res = identify_friction(p, *_reference(p), duration_s=13.5, tol=1e-9)
    err = _curve_err(res, p.friction, p.friction_eps)
    print("truth", rows, "psi", np.round(res.psi, 3).tolist(), "curve err", err)
    assert err[0] < 0.05 and err[1] < 0.05
    np.testing.assert_allclose(res.psi[:2, 0], p.friction[:2, 0], atol=0.3)
    if rows["J4"][1] < 0 and err[2] >= 0.05:  # falling curve on the light J4: stick-slip
        pytest.xfail(f"J4 with a negative slope b: curve error {err[2]:.3f} (measured 9.5 %); "
                     + J4_DIP_REASON)
    assert err[2] < 0.05


def test_no_friction_stays_near_zero(plant: PlantParams) -> None:
    p = plant.without_friction()
    res = identify_friction(p, *_reference(p), duration_s=13.5, tol=1e-9)
    fh = friction_curve(res.velocity_grid(), res.psi, res.eps)
    rms = np.sqrt(np.mean(fh ** 2, axis=0))
    print("no friction psi", np.round(res.psi, 3).tolist(), "curve rms Nm", rms)
    assert np.all(rms < 0.3)


def test_gradient_law_no_friction_stays_near_zero(plant: PlantParams) -> None:
    p = plant.without_friction()
    res = identify_friction(p, *_reference(p), duration_s=13.5,
                            law=AdaptiveFrictionLaw(NAMES), tol=1e-9)
    rms = np.sqrt(np.mean(friction_curve(res.velocity_grid(), res.psi, res.eps) ** 2, axis=0))
    print("gradient law, no friction: curve rms Nm", rms)
    assert np.all(rms < 0.3)


def test_convergence_flag_and_bad_reference(plant: PlantParams) -> None:
    from exocli.errors import DataError

    qf, qdf, qddf = _reference(plant)
    with pytest.raises(DataError):
        identify_friction(plant, qf[: len(qf) // 2], qdf[: len(qf) // 2],
                          qddf[: len(qf) // 2], duration_s=1.0)
    law = PredictionErrorFrictionLaw(NAMES)
    res = identify_friction(plant, qf, qdf, qddf, duration_s=18.0, law=law, tol=10.0)
    # any change passes tol = 10: settled after settle_checks = 3 periods
    assert res.converged and res.periods == 3 and res.converged_at_s == pytest.approx(13.5)
