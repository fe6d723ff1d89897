"""Safety grader VAE (eq. 8 s = f(q, tau), eq. 9 gradients), its fast evaluator and I/O."""

from __future__ import annotations

import io
from dataclasses import replace

import numpy as np
import pytest
import torch

from exocli.errors import DataError, ModelError, ParameterError
from exocli.grader import (
    GraderConfig,
    GraderModel,
    make_features,
    synthetic_demonstrations,
    torch_score_and_grad,
    train_grader,
)

torch.set_num_threads(1)

JOINTS = ("J1", "J2", "J4")
# small and fast; jitter 0.05 / lr 5e-3 (the pre-v2 defaults) suit the synthetic reaches
SMALL = GraderConfig(hidden=(32,), latent_dim=4, epochs=60, seed=0, input_noise=0.05, lr=5e-3)
TINY = GraderConfig(hidden=(8, 8), latent_dim=2, epochs=3, batch_size=64)


def features(demos: list) -> list[np.ndarray]:
    return [make_features(*d) for d in demos]


def auc(neg: np.ndarray, pos: np.ndarray) -> float:
    """Probability that a random positive scores above a random negative (ties count 1/2)."""
    from scipy.stats import rankdata

    r = rankdata(np.concatenate([neg, pos]))
    n0, n1 = len(neg), len(pos)
    return float((r[n0:].sum() - n1 * (n1 + 1) / 2) / (n0 * n1))


@pytest.fixture(scope="module")
def healthy() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    return synthetic_demonstrations(21, 300, seed=1)


@pytest.fixture(scope="module")
def model(healthy: list) -> GraderModel:
    return train_grader(features(healthy), JOINTS, SMALL)


@pytest.fixture(scope="module")
def tiny_data() -> list[np.ndarray]:
    return features(synthetic_demonstrations(4, 100, seed=3))


def random_states(rng: np.random.Generator, healthy: list, k: int) -> list[tuple]:
    """Healthy samples with a random perturbation (so also off the data manifold)."""
    x = np.concatenate(features(healthy))
    rows = x[rng.integers(0, len(x), k)] + 0.2 * rng.standard_normal((k, 9))
    return [(r[:3], r[3:6], r[6:]) for r in rows]


# ----------------------------------------------------------------------------- gradients


def test_fast_evaluator_matches_torch(model: GraderModel, healthy: list) -> None:
    rng = np.random.default_rng(0)
    for q, qd, tau in random_states(rng, healthy, 30):
        fast = model.score_and_grad(q, qd, tau)
        ref = torch_score_and_grad(model, q, qd, tau)
        assert abs(fast[0] - ref[0]) < 1e-6 * (1 + abs(ref[0]))
        for a, b in zip(fast[1:], ref[1:], strict=True):
            assert a.shape == (3,)
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
        # the vectorised path gives the same score
        np.testing.assert_allclose(model.score(q[None], qd[None], tau[None])[0], fast[0],
                                   rtol=1e-9, atol=1e-9)


def test_gradients_match_finite_differences(model: GraderModel, healthy: list) -> None:
    rng = np.random.default_rng(1)
    h = 1e-5
    for q, qd, tau in random_states(rng, healthy, 10):
        _, *grads = model.score_and_grad(q, qd, tau)
        x0 = np.concatenate([q, qd, tau])
        steps = np.eye(9) * h
        sp = model.score_features(x0 + steps)
        sm = model.score_features(x0 - steps)
        fd = (sp - sm) / (2 * h)
        g = np.concatenate(grads)
        assert np.linalg.norm(g - fd) / np.linalg.norm(fd) < 1e-4
        np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-4 * np.abs(fd).max())


def test_score_and_grad_results_do_not_alias(model: GraderModel) -> None:
    a = model.score_and_grad([0.1, 0.2, 0.3], [0.0, 0.1, 0.0], [0.2, 0.1, 0.0])
    kept = [np.array(v) for v in a[1:]]
    model.score_and_grad([0.5, -0.2, 1.3], [0.3, 0.1, -0.4], [0.0, 0.4, 0.2])
    for v, k in zip(a[1:], kept, strict=True):
        np.testing.assert_array_equal(v, k)


def test_score_and_grad_rejects_bad_input(model: GraderModel) -> None:
    with pytest.raises(DataError, match="shape"):
        model.score_and_grad([0.1, 0.2], [0.0, 0.1], [0.2, 0.1])
    with pytest.raises(DataError, match="NaN"):
        model.score_and_grad([np.nan, 0.2, 0.3], [0.0, 0.1, 0.0], [0.2, 0.1, 0.0])
    with pytest.raises(DataError, match="shape"):
        model.score(np.zeros((5, 3)), np.zeros((5, 3)), np.zeros((4, 3)))


# ----------------------------------------------------------------------------- training


def test_same_seed_same_weights(tiny_data: list) -> None:
    a = train_grader(tiny_data, JOINTS, TINY)
    b = train_grader(tiny_data, JOINTS, TINY)
    c = train_grader(tiny_data, JOINTS, GraderConfig(**{**TINY.to_dict(), "seed": 1,
                                                        "hidden": TINY.hidden}))
    for k, v in a.weights.items():
        np.testing.assert_array_equal(v, b.weights[k])
    np.testing.assert_array_equal(a.val_curve, b.val_curve)
    assert a.e_quantile == b.e_quantile
    assert any(not np.array_equal(v, c.weights[k]) for k, v in a.weights.items())


def test_training_curve_and_progress(tiny_data: list) -> None:
    seen: list[tuple[int, float]] = []
    m = train_grader(tiny_data, JOINTS, TINY, progress=lambda e, v: seen.append((e, v)))
    assert [e for e, _ in seen] == [1, 2, 3]
    np.testing.assert_array_equal(m.val_curve, [v for _, v in seen])
    assert m.train_curve.shape == (3,) and np.all(np.isfinite(m.train_curve))
    assert 1 <= m.best_epoch <= 3
    assert m.n_held_out_samples == 100  # 0.2 * 4 demos -> one whole demonstration
    assert m.n_train_samples == 300


def test_other_joint_count() -> None:
    demos = synthetic_demonstrations(3, 80, n_joints=2, seed=0)
    m = train_grader(features(demos), ("J1", "J4"), TINY)
    s, gq, gqd, gt = m.score_and_grad([0.1, 0.2], [0.0, 0.1], [0.1, 0.0])
    assert gq.shape == gqd.shape == gt.shape == (2,)
    assert m.feature_layout == ("q:J1", "q:J4", "qd:J1", "qd:J4", "tau_e:J1", "tau_e:J4")


def test_train_rejects_bad_input(tiny_data: list) -> None:
    with pytest.raises(ModelError, match="at least 2"):
        train_grader(tiny_data[:1], JOINTS, TINY)
    bad = [d.copy() for d in tiny_data]
    bad[1][5, 2] = np.nan
    with pytest.raises(DataError, match="NaN"):
        train_grader(bad, JOINTS, TINY)
    with pytest.raises(DataError, match="expected"):
        train_grader([d[:, :6] for d in tiny_data], JOINTS, TINY)
    with pytest.raises(ParameterError, match="calibration_quantile"):
        train_grader(tiny_data, JOINTS, GraderConfig(calibration_quantile=1.5))
    with pytest.raises(ParameterError, match="hidden"):
        train_grader(tiny_data, JOINTS, GraderConfig(hidden=()))
    with pytest.raises(ParameterError, match="torque_weight"):
        train_grader(tiny_data, JOINTS, GraderConfig(torque_weight=1.5))
    with pytest.raises(ParameterError, match="state_weight"):
        train_grader(tiny_data, JOINTS, GraderConfig(state_weight=-0.1))
    with pytest.raises(ParameterError, match="both 0"):
        train_grader(tiny_data, JOINTS, GraderConfig(state_weight=0.0, torque_weight=0.0))


def test_state_weight_scores_the_torque_given_the_state(model: GraderModel, healthy: list
                                                        ) -> None:
    """state_weight 0: only the torque residuals count (the state still enters the encoder);
    the score is linear in the state weight, and a config without the key (older files)
    reads as 1."""
    rng = np.random.default_rng(1)
    x = np.array([np.concatenate(st) for st in random_states(rng, healthy, 60)])
    m0 = replace(model, config=replace(model.config, state_weight=0.0))
    mh = replace(model, config=replace(model.config, state_weight=0.5))
    n = model.n_joints
    assert np.all(m0.score_weights[:2 * n] == 0.0)
    assert np.all(m0.score_weights[2 * n:] == model.config.torque_weight)
    e0, e1 = m0.raw_error(x), model.raw_error(x)
    np.testing.assert_allclose(mh.raw_error(x), 0.5 * (e0 + e1), rtol=1e-12)
    # the fast evaluator (score and gradients for the MPC) follows the weights
    fast = m0.score_and_grad(x[0, :n], x[0, n:2 * n], x[0, 2 * n:])
    ref = torch_score_and_grad(m0, x[0, :n], x[0, n:2 * n], x[0, 2 * n:])
    assert abs(fast[0] - ref[0]) < 1e-6 * (1 + abs(ref[0]))
    for a, b in zip(fast[1:], ref[1:], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    d = model.config.to_dict()
    d.pop("state_weight")
    assert GraderConfig.from_dict(d).state_weight == 1.0


def test_torque_weight_scales_torque_terms_of_the_score(tiny_data: list) -> None:
    m1 = train_grader(tiny_data, JOINTS, GraderConfig(**{**TINY.to_dict(), "hidden": TINY.hidden,
                                                         "torque_weight": 1.0}))
    m0 = GraderModel(**{**{k: getattr(m1, k) for k in (
        "joint_names", "weights", "feature_mean", "feature_std", "e_median", "e_quantile",
        "threshold", "train_curve", "val_curve")}, "config": GraderConfig(
        **{**m1.config.to_dict(), "hidden": m1.config.hidden, "torque_weight": 0.0})})
    x = np.concatenate(tiny_data)[:50]
    mh = replace(m0, config=replace(m0.config, torque_weight=0.5))
    # e is linear in the weight of the torque residual terms
    e0, e1 = m0.raw_error(x), m1.raw_error(x)
    assert np.all(e1 >= e0)
    np.testing.assert_allclose(mh.raw_error(x), 0.5 * (e0 + e1), rtol=1e-12)
    ref = torch_score_and_grad(m0, x[0, :3], x[0, 3:6], x[0, 6:])
    assert abs(ref[0] - m0.score_and_grad(x[0, :3], x[0, 3:6], x[0, 6:])[0]) < 1e-9


# ----------------------------------------------------------------------------- calibration


def test_calibration_on_held_out(model: GraderModel) -> None:
    # the held-out demonstrations: 1 % above the threshold by construction
    assert model.held_out_exceed_fraction == pytest.approx(0.01, abs=0.002)
    assert model.threshold == 3.0
    assert model.n_held_out_samples == 5 * 300  # 0.25 * 21 demos, whole demonstrations


def test_recalibrated_score_generalises_to_new_healthy_demos(model: GraderModel) -> None:
    # The fraction over the threshold varies from demonstration to demonstration (a whole
    # unusual reach scores high), so calibrate on many healthy demonstrations and pool
    # many unseen ones (measured spread of single 60-demo sets: 0.3 - 2.3 %).
    cal = features(synthetic_demonstrations(60, 150, seed=50))
    m = model.recalibrate(cal)
    assert m.held_out_exceed_fraction == pytest.approx(0.01, abs=0.002)
    assert m.n_held_out_samples == 9000
    assert model.n_held_out_samples == 1500  # the original is unchanged
    fresh = np.concatenate([m.score(*d) for seed in (7, 8, 9)
                            for d in synthetic_demonstrations(60, 150, seed=seed)])
    frac = float(np.mean(fresh > m.threshold))
    assert 0.005 <= frac <= 0.02, frac
    assert abs(float(np.median(fresh))) < 0.3


def test_explicit_held_out_set(healthy: list) -> None:
    held = features(synthetic_demonstrations(5, 300, seed=11))
    m = train_grader(features(healthy[:8]), JOINTS,
                     GraderConfig(hidden=(16,), latent_dim=3, epochs=10, seed=2), held_out=held)
    s = np.concatenate([m.score_features(h) for h in held])
    assert 0.005 <= float(np.mean(s > 3.0)) <= 0.02
    assert abs(float(np.median(s))) < 1e-9
    assert m.n_held_out_samples == 1500 and m.n_train_samples == 2400


def test_anomalies_score_higher(model: GraderModel) -> None:
    seed = 7
    normal = np.concatenate([model.score(*d) for d in synthetic_demonstrations(21, 300, seed=seed)])
    offset = np.concatenate([model.score(*d) for d in synthetic_demonstrations(
        21, 300, seed=seed, torque_offset=[0.0, 0.0, 0.3])])
    damped = np.concatenate([model.score(*d) for d in synthetic_demonstrations(
        21, 300, seed=seed, extra_damping=1.0)])
    assert auc(normal, offset) > 0.95
    # extra damping -c qd is invisible where the velocity is ~0: still clearly separable
    assert auc(normal, damped) > 0.8
    assert np.median(damped) > model.threshold > np.median(normal)


# ----------------------------------------------------------------------------- serialisation


def test_round_trip_bit_exact(model: GraderModel) -> None:
    buf = io.BytesIO()
    np.savez(buf, **model.to_arrays())
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as z:
        back = GraderModel.from_arrays(dict(z), joint_names=JOINTS)
    a, b = model.to_arrays(), back.to_arrays()
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k])
    assert back.config == model.config
    x = np.random.default_rng(0).standard_normal((20, 9))
    np.testing.assert_array_equal(back.score_features(x), model.score_features(x))
    assert back.score_and_grad(x[0, :3], x[0, 3:6], x[0, 6:])[0] == \
        model.score_and_grad(x[0, :3], x[0, 3:6], x[0, 6:])[0]
    meta = back.metadata()
    assert meta["joint_names"] == list(JOINTS) and meta["schema_version"] == 2


def corrupt(model: GraderModel, **changes: object) -> dict:
    arrays = model.to_arrays()
    for k, v in changes.items():
        if v is None:
            del arrays[k.replace("__", "/")]
        else:
            arrays[k.replace("__", "/")] = v
    return arrays


def test_from_arrays_refuses_wrong_or_corrupt(model: GraderModel) -> None:
    with pytest.raises(ModelError, match="joints"):
        GraderModel.from_arrays(model.to_arrays(), joint_names=("J1", "J2", "J3"))
    bad_w = model.weights["enc0_W"][:, :5]
    cases = [
        ({"w__enc0_W": bad_w}, "enc0_W"),
        ({"w__dec_out_b": np.full(9, np.nan)}, "NaN"),
        ({"w__dec_logvar": None}, "dec_logvar"),
        ({"schema_version": np.array(99)}, "schema"),
        ({"feature_layout": np.array(["q:J1"] * 9)}, "layout"),
        ({"feature_std": np.zeros(9)}, "feature_std"),
        ({"calibration": np.array([2.0, 1.0, 3.0])}, "calibration"),
        ({"config_json": np.array("{not json")}, "config"),
        ({"feature_mean": None}, "lack"),
    ]
    for change, match in cases:
        with pytest.raises(ModelError, match=match):
            GraderModel.from_arrays(corrupt(model, **change))
