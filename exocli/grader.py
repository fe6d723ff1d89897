"""Safety grader: a VAE trained on healthy motion, scoring ``s = f(q, tau)`` (paper eq. 8).

Input and normalisation
-----------------------
One sample is the feature vector ``x = [q (n), q' (n), tau_e (n)]`` ("feature layout"
``q:J1 .. q:Jn, qd:J1 .. qd:Jn, tau_e:J1 .. tau_e:Jn``): joint angles (rad), joint
velocities (rad/s) and the interaction-torque estimate (Nm) of the ``n`` active joints.
It is standardised with the mean and standard deviation of the *training* samples,
``u = (x - mean) / std``; both are stored in the model.

Network (``d = 3 n`` features, ``H = config.hidden``, ``L = config.latent_dim``)
--------------------------------------------------------------------------------
* encoder: ``u -> tanh(Linear) x len(H) -> (mu_z, logvar_z)`` (two linear heads, ``L`` each);
* decoder: ``z -> tanh(Linear) x len(H) (reversed sizes) -> mean u_hat (d)``;
* observation noise: one *learned* log-variance per feature (not input dependent),
  ``var_i = var_floor + exp(dec_logvar_i)`` in standardised units; the floor (default
  1e-3, i.e. 3 % of a feature's spread) keeps a nearly noise-free feature from
  dominating the score.

tanh (not ReLU) keeps ``f`` smooth, so the gradients the MPC linearises with (eq. 9)
change continuously with the state.

Training loss (per sample, averaged over a mini-batch)
------------------------------------------------------
``NLL + beta KL`` with ``NLL = 0.5 sum_i [log(2 pi var_i) + (u_i - u_hat_i)^2 / var_i]``
(decoder fed a reparameterised sample ``z = mu_z + exp(logvar_z / 2) eps``) and
``KL = 0.5 sum_j [mu_j^2 + exp(logvar_j) - 1 - logvar_j]``.  Default ``beta = 1``, the
plain ELBO: with a learned noise variance the reconstruction term is already on the
likelihood scale, so no re-weighting is needed; the small latent (default 2) is the
bottleneck that makes states off the healthy motion manifold hard to reconstruct.
(The choice of beta, latent size and network size: docs/decisions.md, "Grader network".)
Adam with a cosine learning-rate decay (1e-2 -> 2e-4), mini-batches of 256, 200 epochs
(optional early stopping on the validation loss with ``patience``; the best epoch's
weights are kept either way), optional Gaussian input jitter ``input_noise`` (default
off: jitter widens the manifold, and impaired states then reconstruct too).  Everything is
float64.  Default network: three hidden layers of 32 units each side
(9 -> 32 -> 32 -> 32 -> 2 | 2 -> 32 -> 32 -> 32 -> 9).

Score weights: the *score* down-weights the torque residuals (``torque_weight``,
default 0.25; training is unaffected): in transparent mode the impairments show mainly
in the kinematics, and the interaction-torque estimate has friction-estimate errors of
~1 Nm near velocity reversals, so full-weight torque residuals mostly add healthy noise.

Determinism: initial weights (Glorot uniform) and the mini-batch order come from
``numpy.random.default_rng(seed)``; the reparameterisation noise and the jitter from a
private ``torch.Generator`` seeded with ``seed`` (equivalent to ``torch.manual_seed``
but without touching the global RNG).  Training runs on ``config.torch_threads``
threads (default 1) and restores the previous thread count.  Same seed and data ->
bit-identical weights.

Score (eq. 8) and calibration
-----------------------------
The score is deterministic: encoder *mean* (no sampling) -> decoder -> reconstruction
error ``e(x) = 0.5 sum_i w_i (u_i - u_hat_i(mu_z(u)))^2 / var_i`` (the Gaussian NLL without
its constant, torque terms weighted by ``w_i = torque_weight``), then an affine
calibration on held-out healthy data::

    s = threshold * (e - e_50) / (e_q - e_50)

where ``e_50`` and ``e_q`` are the median and the ``calibration_quantile`` (default 0.99)
quantile of ``e`` over the held-out samples.  So the median healthy score is 0 and
1 - q (1 %) of held-out healthy samples score above ``threshold`` (default 3, the lower
edge of the paper's Fig. 4 transition zone 3 < s < 5).  Scores can be negative (about
-1 for a perfectly reconstructed sample).  If ``held_out`` is not given,
``held_out_fraction`` (0.25) of the *whole demonstrations* (at least one) are set aside,
chosen with the seeded generator; they are also the validation set of the training curve.

Who is held out matters: the error varies between *people* (an unusually large or offset
reach scores high throughout), so a threshold calibrated on other trials of the training
people is exceeded far more often by new people. ``exo train-grader`` therefore holds
whole people out (:func:`subject_split`, leave-subjects-out) and records each held-out
person's exceedance; :meth:`GraderModel.recalibrate` re-calibrates a trained network on
other healthy data.

Real-time evaluation
--------------------
:meth:`GraderModel.score_and_grad` uses :class:`FastEvaluator`: plain numpy with
hand-written backpropagation through the encoder-mean path, the decoder, the error and
the calibration, on the folded layers of :func:`_folded_network` (standardisation and
de-standardisation folded into the first and last layers, the encoder's mean head and
the decoder's first layer fused into one matrix), the same matrices
:meth:`GraderModel.raw_error` evaluates batch-wise: the score's forward pass exists once
in numpy, and once in torch for training (:func:`_torch_modules`, autograd). Biases ride
as an extra column on a constant-1 input; all buffers are preallocated
(``python benchmarks/bench_grader.py`` prints its time per call beside torch's).
It matches the torch autograd reference (:func:`torch_score_and_grad`) to ~1e-12.
The evaluator keeps scratch buffers: one instance must not be used from two threads at
once (create one per thread with :meth:`GraderModel.evaluator`).

Torch is imported lazily, only by :func:`train_grader` and :func:`torch_score_and_grad`;
scoring a loaded model needs numpy only.  This is the only module of exo that uses torch.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from exocli.errors import DataError, ModelError, ParameterError

FloatArray = NDArray[np.float64]

#: Name and version of the array layout written by :meth:`GraderModel.to_arrays`.
SCHEMA_NAME = "exo.grader.vae"
SCHEMA_VERSION = 2  # 2: score weights (torque_weight) in the config

#: Feature groups, in order, of one input sample.
FEATURE_GROUPS = ("q", "qd", "tau_e")


def feature_layout(joint_names: Sequence[str]) -> tuple[str, ...]:
    """Names of the ``3 n`` features of one sample, e.g. ``("q:J1", ..., "tau_e:J4")``."""
    return tuple(f"{g}:{j}" for g in FEATURE_GROUPS for j in joint_names)


def make_features(q: ArrayLike, qd: ArrayLike, tau: ArrayLike) -> FloatArray:
    """Stack joint states and torques into grader features.

    Parameters
    ----------
    q, qd, tau : array_like, shape (T, n)
        Joint angles (rad), velocities (rad/s), interaction-torque estimate (Nm).

    Returns
    -------
    ndarray, shape (T, 3 n)
        ``[q, qd, tau]`` per sample.
    """
    qq, vv, tt = (np.atleast_2d(np.asarray(a, dtype=np.float64)) for a in (q, qd, tau))
    if not (qq.shape == vv.shape == tt.shape) or qq.ndim != 2:
        raise DataError(
            f"q, qd and tau must have the same shape (T, n), got {qq.shape}, {vv.shape}, "
            f"{tt.shape}; pass one column per active joint"
        )
    return np.concatenate([qq, vv, tt], axis=1)


# ----------------------------------------------------------------------------- config


@dataclass(frozen=True)
class GraderConfig:
    """Hyper-parameters of the grader VAE, its training and its calibration.

    Attributes
    ----------
    hidden : tuple of int
        Encoder hidden-layer widths (the decoder mirrors them). At least one layer.
    latent_dim : int
        Size of ``z``.
    beta : float
        Weight of the KL term (1 = plain ELBO).
    epochs : int
        Maximum number of passes over the training samples.
    batch_size : int
        Mini-batch size (samples).
    lr : float
        Initial Adam learning rate.
    lr_final_factor : float
        The learning rate follows a cosine decay per epoch from ``lr`` to
        ``lr * lr_final_factor`` at the last epoch (1 = constant).
    seed : int
        Seed of weights, batch order, reparameterisation noise and held-out choice.
    threshold : float
        Calibrated score at the ``calibration_quantile`` of held-out healthy data
        (the "safe region" edge, paper Fig. 4: 3 < s < 5).
    calibration_quantile : float
        Quantile of held-out healthy errors mapped to ``threshold`` (0.5 < q < 1).
    held_out_fraction : float
        Fraction of demonstrations held out for calibration/validation when no
        ``held_out`` set is given (at least one demonstration).
    var_floor : float
        Lower bound of the per-feature noise variance (standardised units).
    weight_decay : float
        Adam L2 weight decay.
    input_noise : float
        Standard deviation (standardised units) of Gaussian jitter added to every
        training mini-batch (data augmentation; the same jittered sample is input and
        target). It thickens the learned manifold so that unseen healthy demonstrations,
        which differ from the training ones, are not scored as anomalies. 0 = off.
    torque_weight : float
        Weight of the ``tau_e`` terms in the *score* error ``e`` (training is unaffected):
        ``e = 0.5 sum_i w_i (u_i - u_hat_i)^2 / var_i`` with ``w_i = 1`` for ``q`` and
        ``q'`` and ``torque_weight`` for ``tau_e``.  The interaction-torque estimate is
        noisy (friction-estimate errors near velocity reversals) and, in transparent
        mode, carries little information about the impairment, so down-weighting it
        sharpens the separation.  In [0, 1]; 1 = the plain NLL.
    state_weight : float
        Weight ``w_i`` of the ``q`` and ``q'`` terms in the score error (training is
        unaffected), in [0, 1]; default 1. 0 scores only how unusual the interaction
        torque is for the joint state (the state still enters the encoder): a patient's
        own, non-healthy kinematics then raise the score only through the torque they go
        with (an option for closed-loop graders, docs/decisions.md, "Grader score weights").
    patience : int or None
        Stop after this many epochs without a better validation loss (None: run all
        ``epochs``). The best epoch's weights are kept either way.
    torch_threads : int
        Threads torch may use while training.
    """

    hidden: tuple[int, ...] = (32, 32, 32)
    latent_dim: int = 2
    beta: float = 1.0
    epochs: int = 200
    batch_size: int = 256
    lr: float = 1e-2
    lr_final_factor: float = 0.02
    seed: int = 0
    threshold: float = 3.0
    calibration_quantile: float = 0.99
    held_out_fraction: float = 0.25
    var_floor: float = 1e-3
    weight_decay: float = 0.0
    input_noise: float = 0.0
    torque_weight: float = 0.25
    state_weight: float = 1.0
    patience: int | None = None
    torch_threads: int = 1

    def validate(self) -> None:
        """Raise :class:`ParameterError` naming the first out-of-range parameter."""
        if len(self.hidden) < 1 or any(int(h) < 1 for h in self.hidden):
            raise ParameterError(f"grader hidden={self.hidden}: give at least one layer width >= 1")
        checks: list[tuple[bool, str]] = [
            (self.latent_dim >= 1, f"grader latent_dim={self.latent_dim}: must be >= 1"),
            (math.isfinite(self.beta) and self.beta >= 0, f"grader beta={self.beta}: must be >= 0"),
            (self.epochs >= 1, f"grader epochs={self.epochs}: must be >= 1"),
            (self.batch_size >= 1, f"grader batch_size={self.batch_size}: must be >= 1"),
            (math.isfinite(self.lr) and self.lr > 0, f"grader lr={self.lr}: must be > 0"),
            (0 < self.lr_final_factor <= 1,
             f"grader lr_final_factor={self.lr_final_factor}: must be in (0, 1]"),
            (math.isfinite(self.threshold) and self.threshold > 0,
             f"grader threshold={self.threshold}: must be > 0 (paper: 3)"),
            (0.5 < self.calibration_quantile < 1,
             f"grader calibration_quantile={self.calibration_quantile}: must be in (0.5, 1), "
             "e.g. 0.99"),
            (0 < self.held_out_fraction < 1,
             f"grader held_out_fraction={self.held_out_fraction}: must be in (0, 1), e.g. 0.2"),
            (math.isfinite(self.var_floor) and self.var_floor > 0,
             f"grader var_floor={self.var_floor}: must be > 0, e.g. 1e-3"),
            (self.weight_decay >= 0, f"grader weight_decay={self.weight_decay}: must be >= 0"),
            (math.isfinite(self.input_noise) and self.input_noise >= 0,
             f"grader input_noise={self.input_noise}: must be >= 0, e.g. 0.05"),
            (math.isfinite(self.torque_weight) and 0 <= self.torque_weight <= 1,
             f"grader torque_weight={self.torque_weight}: must be in [0, 1], e.g. 0.25"),
            (math.isfinite(self.state_weight) and 0 <= self.state_weight <= 1,
             f"grader state_weight={self.state_weight}: must be in [0, 1], e.g. 1"),
            (self.state_weight + self.torque_weight > 0,
             "grader state_weight and torque_weight are both 0: the score would be 0"),
            (self.patience is None or self.patience >= 1,
             f"grader patience={self.patience}: must be >= 1 or None"),
            (self.torch_threads >= 1, f"grader torch_threads={self.torch_threads}: must be >= 1"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ParameterError(msg)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict of all fields."""
        d = asdict(self)
        d["hidden"] = [int(h) for h in self.hidden]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GraderConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`ModelError`."""
        known = set(cls.__dataclass_fields__)
        extra = set(d) - known
        if extra:
            raise ModelError(f"grader config has unknown keys {sorted(extra)}; retrain the grader")
        kw = dict(d)
        if "hidden" in kw:
            kw["hidden"] = tuple(int(h) for h in kw["hidden"])
        return cls(**kw)


# ----------------------------------------------------------------------------- weights


def _param_shapes(d: int, hidden: Sequence[int], latent: int) -> dict[str, tuple[int, ...]]:
    """Names and shapes (torch convention: W is (out, in)) of all VAE parameters."""
    shapes: dict[str, tuple[int, ...]] = {}
    prev = d
    for i, h in enumerate(hidden):
        shapes[f"enc{i}_W"], shapes[f"enc{i}_b"] = (h, prev), (h,)
        prev = h
    shapes["enc_mu_W"], shapes["enc_mu_b"] = (latent, prev), (latent,)
    shapes["enc_logvar_W"], shapes["enc_logvar_b"] = (latent, prev), (latent,)
    prev = latent
    for i, h in enumerate(reversed(hidden)):
        shapes[f"dec{i}_W"], shapes[f"dec{i}_b"] = (h, prev), (h,)
        prev = h
    shapes["dec_out_W"], shapes["dec_out_b"] = (d, prev), (d,)
    shapes["dec_logvar"] = (d,)
    return shapes


def _init_params(shapes: Mapping[str, tuple[int, ...]], rng: np.random.Generator
                 ) -> dict[str, FloatArray]:
    """Glorot-uniform weights, zero biases and zero noise log-variances."""
    out: dict[str, FloatArray] = {}
    for k, shp in shapes.items():
        if k.endswith("_W"):
            lim = math.sqrt(6.0 / (shp[0] + shp[1]))
            out[k] = rng.uniform(-lim, lim, size=shp)
        else:
            out[k] = np.zeros(shp)
    return out


# ----------------------------------------------------------------------------- model


@dataclass(eq=False)
class GraderModel:
    """A trained, calibrated safety grader (eq. 8, ``s = f(q, tau)``).

    Attributes
    ----------
    joint_names : tuple of str
        The ``n`` active joints, in feature order.
    config : GraderConfig
    weights : dict of str to ndarray
        VAE parameters, float64, torch layout (``W`` is (out, in)); see
        :func:`_param_shapes` for the names.
    feature_mean, feature_std : ndarray, shape (3 n,)
        Training-set normalisation of ``[q (rad), qd (rad/s), tau_e (Nm)]``.
    e_median, e_quantile : float
        Held-out median and ``calibration_quantile`` quantile of the raw error ``e``.
    threshold : float
        Calibrated score at ``e_quantile``.
    train_curve, val_curve : ndarray, shape (epochs_run,)
        Per-epoch mean training loss and held-out (validation) loss, nats per sample.
    best_epoch : int
        1-based epoch whose weights were kept.
    held_out_exceed_fraction : float
        Fraction of held-out samples with ``s > threshold`` (about ``1 - q`` by design).
    n_train_samples, n_held_out_samples : int
    train_seconds : float
        Wall time of :func:`train_grader`.
    split : dict
        How training and calibration data were split (:func:`subject_split`): ``by``
        (``"subjects"`` or ``"demonstrations"``), ``train_subjects``,
        ``calibration_subjects`` and ``calibration_exceedance`` (per held-out subject, the
        fraction of his samples above the threshold); empty when not recorded.
    """

    joint_names: tuple[str, ...]
    config: GraderConfig
    weights: dict[str, FloatArray]
    feature_mean: FloatArray
    feature_std: FloatArray
    e_median: float
    e_quantile: float
    threshold: float
    train_curve: FloatArray
    val_curve: FloatArray
    best_epoch: int = 0
    held_out_exceed_fraction: float = float("nan")
    n_train_samples: int = 0
    n_held_out_samples: int = 0
    train_seconds: float = 0.0
    split: dict[str, Any] = field(default_factory=dict)
    _fast: FastEvaluator | None = field(default=None, init=False, repr=False, compare=False)

    # ---------------------------------------------------------------- properties
    @property
    def n_joints(self) -> int:
        """Number of active joints ``n``."""
        return len(self.joint_names)

    @property
    def feature_layout(self) -> tuple[str, ...]:
        """Names of the ``3 n`` input features."""
        return feature_layout(self.joint_names)

    @property
    def noise_var(self) -> FloatArray:
        """Per-feature decoder noise variance, standardised units, shape (3 n,)."""
        return self.config.var_floor + np.exp(self.weights["dec_logvar"])

    @property
    def score_weights(self) -> FloatArray:
        """Per-feature weight ``w_i`` of the score error, shape (3 n,):
        ``config.state_weight`` for ``q`` and ``q'``, ``config.torque_weight`` for
        ``tau_e``."""
        n = self.n_joints
        return np.concatenate([np.full(2 * n, self.config.state_weight),
                               np.full(n, self.config.torque_weight)])

    @property
    def calibration_scale(self) -> float:
        """``a`` in ``s = a (e - e_median)``: ``threshold / (e_quantile - e_median)``."""
        return self.threshold / (self.e_quantile - self.e_median)

    def evaluator(self) -> FastEvaluator:
        """A new :class:`FastEvaluator` (own buffers; one per thread)."""
        return FastEvaluator(self)

    # ---------------------------------------------------------------- scoring
    def raw_error(self, x: ArrayLike) -> FloatArray:
        """Uncalibrated reconstruction error ``e`` (nats), features (T, 3 n) -> (T,).

        Evaluated batch-wise on the folded layers of :func:`_folded_network`, the same
        matrices :class:`FastEvaluator` differentiates one sample at a time.
        """
        xx = self._check_x(x)
        lin, p = _folded_network(self)
        h = xx
        for W, b in lin[:-1]:
            h = np.tanh(h @ W.T + b)
        W, b = lin[-1]
        r = xx - (h @ W.T + b)
        return 0.5 * np.sum(r * r * p, axis=1)

    def calibrate(self, e: ArrayLike) -> FloatArray:
        """Calibrated score from raw errors: ``threshold (e - e_50) / (e_q - e_50)``."""
        return self.calibration_scale * (np.asarray(e, dtype=np.float64) - self.e_median)

    def score_features(self, x: ArrayLike) -> FloatArray:
        """Calibrated score ``s`` of feature rows ``x``, shape (T, 3 n) -> (T,)."""
        return self.calibrate(self.raw_error(x))

    def score(self, q: ArrayLike, qd: ArrayLike, tau: ArrayLike) -> FloatArray:
        """Calibrated score ``s = f(q, tau)`` (eq. 8), vectorised over samples.

        Parameters
        ----------
        q : array_like, shape (T, n) or (n,), rad
        qd : array_like, shape (T, n) or (n,), rad/s
        tau : array_like, shape (T, n) or (n,), Nm
            Interaction-torque estimate.

        Returns
        -------
        ndarray, shape (T,)
            ~0 on typical healthy samples, ``threshold`` at the calibration quantile.
        """
        return self.score_features(make_features(q, qd, tau))

    def score_and_grad(self, q: ArrayLike, qd: ArrayLike, tau: ArrayLike
                       ) -> tuple[float, FloatArray, FloatArray, FloatArray]:
        """Score and its gradients for one sample (eq. 9 needs ``df/dq`` and ``df/dtau``).

        Parameters
        ----------
        q : array_like, shape (n,), rad
        qd : array_like, shape (n,), rad/s
        tau : array_like, shape (n,), Nm

        Returns
        -------
        s : float
        ds_dq : ndarray, shape (n,), 1/rad
        ds_dqd : ndarray, shape (n,), s/rad
        ds_dtau : ndarray, shape (n,), 1/Nm
        """
        if self._fast is None:
            self._fast = FastEvaluator(self)
        return self._fast(q, qd, tau)

    def _check_x(self, x: ArrayLike) -> FloatArray:
        xx = np.atleast_2d(np.asarray(x, dtype=np.float64))
        d = 3 * self.n_joints
        if xx.ndim != 2 or xx.shape[1] != d:
            raise DataError(
                f"grader features have shape {xx.shape}, expected (T, {d}) = [q, qd, tau_e] of "
                f"joints {list(self.joint_names)}"
            )
        if not np.all(np.isfinite(xx)):
            raise DataError("grader features contain NaN or inf; clean the joint state / torque")
        return xx

    def recalibrate(self, held_out: Sequence[ArrayLike]) -> GraderModel:
        """The same network calibrated on other healthy data (no retraining).

        With few demonstrations the default hold-out (a quarter of them) gives a noisy
        99th percentile: its value depends on which demonstrations were held out, and on
        new healthy demonstrations the fraction above the threshold can be several times
        1 - q.  Recalibrating on more healthy demonstrations (ideally >= 10 that were not
        used in training) fixes that.

        Parameters
        ----------
        held_out : sequence of ndarray, each (T_k, 3 n)
            Healthy demonstrations, [q (rad), qd (rad/s), tau_e (Nm)] per sample.

        Returns
        -------
        GraderModel
            A copy with new ``e_median``, ``e_quantile``, ``held_out_exceed_fraction`` and
            ``n_held_out_samples``.
        """
        ho = _check_features(held_out, 3 * self.n_joints, "held-out")
        if not ho:
            raise ModelError("grader recalibration needs at least one healthy demonstration")
        out = replace(self, weights=dict(self.weights))
        out._calibrate(np.concatenate(ho))
        return out

    def _calibrate(self, x_ho: FloatArray) -> None:
        """Affine calibration (docs/design.md, section 'Score calibration'): median -> 0,
        quantile -> threshold."""
        e_ho = self.raw_error(x_ho)
        e50, eq = (float(v) for v in np.quantile(e_ho, [0.5, self.config.calibration_quantile]))
        if not eq > e50:
            raise ModelError("grader held-out errors are degenerate (quantile == median); "
                             "hold out more or longer demonstrations")
        self.e_median, self.e_quantile = e50, eq
        self.held_out_exceed_fraction = float(np.mean(self.calibrate(e_ho) > self.threshold))
        self.n_held_out_samples = int(x_ho.shape[0])
        self._fast = None

    # ---------------------------------------------------------------- serialisation
    def metadata(self) -> dict[str, Any]:
        """JSON-serialisable description (schema, joints, layout, config, calibration)."""
        return {
            "schema": SCHEMA_NAME,
            "schema_version": SCHEMA_VERSION,
            "joint_names": list(self.joint_names),
            "feature_layout": list(self.feature_layout),
            "config": self.config.to_dict(),
            "threshold": self.threshold,
            "e_median": self.e_median,
            "e_quantile": self.e_quantile,
            "calibration_quantile": self.config.calibration_quantile,
            "held_out_exceed_fraction": self.held_out_exceed_fraction,
            "best_epoch": self.best_epoch,
            "epochs_run": int(len(self.train_curve)),
            "n_train_samples": self.n_train_samples,
            "n_held_out_samples": self.n_held_out_samples,
            "train_seconds": self.train_seconds,
            **({"split": self.split} if self.split else {}),
        }

    def to_arrays(self) -> dict[str, NDArray]:
        """All state as plain numpy arrays (no objects: ``np.savez``, ``allow_pickle=False``).

        Returns
        -------
        dict of str to ndarray
            Weights under ``w/<name>``; ``from_arrays(to_arrays())`` is bit-exact.
        """
        out: dict[str, NDArray] = {
            "schema": np.array(SCHEMA_NAME, dtype=np.str_),
            "schema_version": np.array(SCHEMA_VERSION, dtype=np.int64),
            "joint_names": np.array(self.joint_names, dtype=np.str_),
            "feature_layout": np.array(self.feature_layout, dtype=np.str_),
            "config_json": np.array(json.dumps(self.config.to_dict(), sort_keys=True),
                                    dtype=np.str_),
            "feature_mean": self.feature_mean.copy(),
            "feature_std": self.feature_std.copy(),
            "calibration": np.array([self.e_median, self.e_quantile, self.threshold]),
            "train_curve": self.train_curve.copy(),
            "val_curve": self.val_curve.copy(),
            "stats": np.array([self.held_out_exceed_fraction, self.train_seconds]),
            "counts": np.array([self.best_epoch, self.n_train_samples, self.n_held_out_samples],
                               dtype=np.int64),
        }
        if self.split:
            out["split_json"] = np.array(json.dumps(self.split, sort_keys=True), dtype=np.str_)
        for k, v in self.weights.items():
            out[f"w/{k}"] = v.copy()
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, ArrayLike],
                    joint_names: Sequence[str] | None = None) -> GraderModel:
        """Rebuild a model from :meth:`to_arrays` output.

        Parameters
        ----------
        arrays : mapping of str to array_like
            E.g. an ``np.load(..., allow_pickle=False)`` of a saved ``.npz``.
        joint_names : sequence of str, optional
            The joints the caller will score; a model for another joint set is refused.

        Raises
        ------
        ModelError
            Missing key, other schema or version, other joint set or feature layout,
            wrong shapes, or non-finite / invalid values.
        """
        keys = ("schema schema_version joint_names feature_layout config_json feature_mean "
                "feature_std calibration train_curve val_curve stats counts").split()
        missing = [k for k in keys if k not in arrays]
        if missing:
            raise ModelError(f"grader arrays lack {missing}; the model is incomplete, retrain it")
        a = {k: np.asarray(arrays[k]) for k in keys}
        try:
            schema, version = str(a["schema"]), int(a["schema_version"])
        except (TypeError, ValueError) as exc:
            raise ModelError(f"grader schema fields are corrupt ({exc}); retrain it") from None
        if schema != SCHEMA_NAME or version != SCHEMA_VERSION:
            raise ModelError(
                f"grader schema {schema!r} v{version} is not {SCHEMA_NAME!r} v{SCHEMA_VERSION}; "
                "retrain the grader with this version of exo"
            )
        names = tuple(str(s) for s in a["joint_names"].reshape(-1))
        if joint_names is not None and tuple(joint_names) != names:
            raise ModelError(
                f"grader was trained for joints {list(names)}, not {list(joint_names)}; "
                "train a grader for this joint set"
            )
        layout = tuple(str(s) for s in a["feature_layout"].reshape(-1))
        if layout != feature_layout(names):
            raise ModelError(
                f"grader feature layout {list(layout)} is not {list(feature_layout(names))}; "
                "retrain the grader with this version of exo"
            )
        try:
            config = GraderConfig.from_dict(json.loads(str(a["config_json"])))
            config.validate()
        except (ValueError, TypeError, ParameterError) as exc:
            raise ModelError(f"grader config is corrupt ({exc}); retrain the grader") from None
        d = 3 * len(names)

        def arr(k: str, shape: tuple[int, ...], src: Mapping[str, Any] = a) -> FloatArray:
            v = np.asarray(src[k])
            if v.shape != shape or v.dtype.kind not in "fi":
                raise ModelError(f"grader array {k} has shape {v.shape} dtype {v.dtype}, expected "
                                 f"{shape} float64; the model is corrupt, retrain it")
            v = np.array(v, dtype=np.float64)
            if not np.all(np.isfinite(v)):
                raise ModelError(f"grader array {k} contains NaN or inf; retrain the grader")
            return v

        weights = {}
        for k, shp in _param_shapes(d, config.hidden, config.latent_dim).items():
            if f"w/{k}" not in arrays:
                raise ModelError(f"grader weight {k} is missing; the model is corrupt, retrain it")
            weights[k] = arr(f"w/{k}", shp, arrays)
        mean, std = arr("feature_mean", (d,)), arr("feature_std", (d,))
        if np.any(std <= 0):
            raise ModelError("grader feature_std has values <= 0; the model is corrupt, retrain it")
        cal = arr("calibration", (3,))
        if not cal[1] > cal[0] or not cal[2] > 0:
            raise ModelError("grader calibration needs e_quantile > e_median and threshold > 0; "
                             "retrain the grader")
        curve = np.asarray(a["train_curve"])
        n_ep = curve.shape[0] if curve.ndim == 1 else -1
        stats = np.asarray(a["stats"], dtype=np.float64)
        counts = np.asarray(a["counts"])
        if n_ep < 1 or stats.shape != (2,) or counts.shape != (3,):
            raise ModelError("grader training record is corrupt; retrain the grader")
        split: dict[str, Any] = {}
        if "split_json" in arrays:  # optional: models without it have no recorded split
            try:
                split = dict(json.loads(str(np.asarray(arrays["split_json"]))))
            except (ValueError, TypeError):
                raise ModelError("grader split record is corrupt; retrain the grader") from None
        return cls(
            joint_names=names, config=config, weights=weights, feature_mean=mean,
            feature_std=std, e_median=float(cal[0]), e_quantile=float(cal[1]),
            threshold=float(cal[2]), train_curve=np.array(curve, dtype=np.float64),
            val_curve=np.array(a["val_curve"], dtype=np.float64), best_epoch=int(counts[0]),
            held_out_exceed_fraction=float(stats[0]), n_train_samples=int(counts[1]),
            n_held_out_samples=int(counts[2]), train_seconds=float(stats[1]), split=split,
        )


# ----------------------------------------------------------------------------- no grader


class NoGrader:
    """Stand-in for a grader: the score is 0 everywhere (always inside the safe region).

    Used by ``exo run-session`` without ``--grader``: the calibration sessions that make a
    grader's healthy data in the robot-guided mode, where no grader exists yet. ``w(s)``
    then stays at ``w(0)`` (eq. 17) and the MPC's score term vanishes (zero gradients).

    Parameters
    ----------
    joint_names : sequence of str
    threshold : float
        Safe-region threshold reported with the score (nothing exceeds it).
    """

    def __init__(self, joint_names: Sequence[str], threshold: float = 3.0) -> None:
        self.joint_names = tuple(joint_names)
        self.threshold = float(threshold)

    def evaluator(self) -> Callable[[Any, Any, Any], tuple[float, FloatArray, FloatArray,
                                                           FloatArray]]:
        """``(q, qd, tau) -> (0, 0, 0, 0)``: the score and its three gradients (n,)."""
        z = np.zeros(len(self.joint_names))
        z.setflags(write=False)
        return lambda q, qd, tau: (0.0, z, z, z)


# ----------------------------------------------------------------------------- fast path


def _folded_network(model: GraderModel) -> tuple[list[tuple[FloatArray, FloatArray]],
                                                 FloatArray]:
    """The score's network on raw features: the one numpy form of the grader's forward pass.

    Standardisation is folded into the first layer and de-standardisation into the last,
    and the encoder's mean head and the decoder's first layer (no nonlinearity between
    them) are fused into one matrix, so that::

        h_0 = x,  h_k = tanh(W_k h_{k-1} + b_k),  x_hat = W_out h_last + b_out
        e = 0.5 sum_i p_i (x_i - x_hat_i)^2,  p_i = w_i / (std_i^2 var_i)

    is the module docstring's ``e(x)`` (eq. 8 before calibration).

    Returns
    -------
    layers : list of (W (out, in), b (out,))
        The tanh layers, then the output layer last.
    p : ndarray, shape (3 n,)
        Per-feature weight of the squared residual, 1/unit^2 of each feature.
    """
    w, n_h = model.weights, len(model.config.hidden)
    mean, std = model.feature_mean, model.feature_std
    lin: list[tuple[FloatArray, FloatArray]] = []
    w0 = w["enc0_W"] / std[None, :]
    lin.append((w0, w["enc0_b"] - w0 @ mean))
    for i in range(1, n_h):
        lin.append((w[f"enc{i}_W"], w[f"enc{i}_b"]))
    wm, bm = w["enc_mu_W"], w["enc_mu_b"]
    lin.append((w["dec0_W"] @ wm, w["dec0_W"] @ bm + w["dec0_b"]))
    for i in range(1, n_h):
        lin.append((w[f"dec{i}_W"], w[f"dec{i}_b"]))
    lin.append((std[:, None] * w["dec_out_W"], std * w["dec_out_b"] + mean))
    return lin, model.score_weights / (std**2 * model.noise_var)


class FastEvaluator:
    """Score and gradient of one sample in plain numpy (hand-written backprop).

    Folded form of the score (``x`` raw features, ``a`` the calibration scale)::

        h_0 = [x, 1]
        h_k = [tanh(A_k h_{k-1}), 1]        (A_1 has the standardisation folded in,
                                             the encoder-mean head and the first decoder
                                             layer are fused into one A_k)
        x_hat = A_out h_last                (de-standardised reconstruction)
        r = x - x_hat
        s = sum_i P_i r_i^2 - a e_50,       P_i = a w_i / (2 std_i^2 var_i)

    Backward: ``g = 2 P r``; ``ds/dx = g - A_1^T (... (1 - h^2) * A^T (1 - h^2) * A_out^T g)``.
    Not thread-safe (scratch buffers); use one instance per thread.

    Parameters
    ----------
    model : GraderModel
    """

    def __init__(self, model: GraderModel) -> None:
        self.n = model.n_joints
        d = 3 * self.n
        # Linear maps between the tanh layers, (W, b) acting on the previous activation.
        lin, p = _folded_network(model)
        # Augmented matrices [W | b] acting on [h, 1]; transposes (without bias) for backward.
        self._A = [np.ascontiguousarray(np.hstack([W, b[:, None]])) for W, b in lin]
        self._AT = [np.ascontiguousarray(W.T) for W, _ in lin]
        self._AT[-1] = -self._AT[-1]  # d x_hat / d h enters with a minus sign (r = x - x_hat)
        a = model.calibration_scale
        self._P2 = a * p  # 2 P
        self._c0 = -a * model.e_median
        self._one = np.ones(1)
        # All hidden activations [h_1, 1, h_2, 1, ...] in one buffer, so that the tanh
        # derivatives 1 - h^2 of every layer take two numpy calls.
        sizes = [W.shape[0] for W, _ in lin[:-1]]
        offs = np.concatenate([[0], np.cumsum(np.array(sizes) + 1)]).astype(int)
        self._H = np.ones(int(offs[-1]))
        self._D = np.empty(int(offs[-1]))
        self._h = [self._H[o:o + sz + 1] for o, sz in zip(offs[:-1], sizes, strict=True)]
        self._hv = [h[:-1] for h in self._h]  # views without the constant 1
        self._dv = [self._D[o:o + sz] for o, sz in zip(offs[:-1], sizes, strict=True)]
        self._g = [np.empty(sz) for sz in sizes]
        self._xhat = np.empty(d)
        self._r = np.empty(d)
        self._pr = np.empty(d)
        self._d1 = d + 1
        self._h0 = np.ones(d + 1)
        self._fw = [A.dot for A in self._A]
        self._bw = [AT.dot for AT in self._AT]

    def __call__(self, q: ArrayLike, qd: ArrayLike, tau: ArrayLike
                 ) -> tuple[float, FloatArray, FloatArray, FloatArray]:
        """Score and gradients of one sample; see :meth:`GraderModel.score_and_grad`."""
        n = self.n
        h0 = self._h0  # [x, 1], preallocated; bound ``.dot`` methods below (hot path)
        try:
            if len(q) != n or len(qd) != n or len(tau) != n:
                raise ValueError
            h0[:n] = q
            h0[n:2 * n] = qd
            h0[2 * n:3 * n] = tau
        except (ValueError, TypeError):
            raise DataError(f"grader score_and_grad needs q, qd, tau of shape ({n},); got "
                            f"{np.shape(q)}, {np.shape(qd)}, {np.shape(tau)}") from None
        hs, hv, fw, tanh = self._h, self._hv, self._fw, np.tanh
        # forward: layer 0 reads [x, 1], layer k reads [h_k, 1]
        fw[0](h0, out=hv[0])
        tanh(hv[0], out=hv[0])
        for k in range(1, len(hs)):
            fw[k](hs[k - 1], out=hv[k])
            tanh(hv[k], out=hv[k])
        xhat, r, pr = self._xhat, self._r, self._pr
        fw[-1](hs[-1], out=xhat)
        np.subtract(h0[:-1], xhat, out=r)
        np.multiply(self._P2, r, out=pr)  # ds/dr = 2 P r (direct path of ds/dx)
        s = 0.5 * float(pr.dot(r)) + self._c0
        if not math.isfinite(s):
            raise DataError("grader input contains NaN or inf; clean the joint state / torque")
        D = self._D
        np.multiply(self._H, self._H, out=D)
        np.subtract(1.0, D, out=D)  # tanh' = 1 - h^2, all layers at once
        g, dv, bw = self._g, self._dv, self._bw
        gk = pr
        for k in range(len(hs), 0, -1):  # g[k-1]: gradient w.r.t. pre-activation of layer k-1
            gg = g[k - 1]
            bw[k](gk, out=gg)
            np.multiply(gg, dv[k - 1], out=gg)
            gk = gg
        grad = bw[0](gk)  # new array: returned slices do not alias buffers
        grad += pr
        return s, grad[:n], grad[n:2 * n], grad[2 * n:]


# ----------------------------------------------------------------------------- torch


def _torch_modules(params: Mapping[str, Any], hidden: Sequence[int]) -> Callable[..., Any]:
    """Return ``forward(u, eps) -> (u_hat, mu, logvar)`` over a dict of torch tensors."""
    import torch

    n_h = len(hidden)

    def forward(u: Any, eps: Any | None) -> tuple[Any, Any, Any]:
        h = u
        for i in range(n_h):
            h = torch.tanh(h @ params[f"enc{i}_W"].T + params[f"enc{i}_b"])
        mu = h @ params["enc_mu_W"].T + params["enc_mu_b"]
        logvar = h @ params["enc_logvar_W"].T + params["enc_logvar_b"]
        z = mu if eps is None else mu + torch.exp(0.5 * logvar) * eps
        h = z
        for i in range(n_h):
            h = torch.tanh(h @ params[f"dec{i}_W"].T + params[f"dec{i}_b"])
        return h @ params["dec_out_W"].T + params["dec_out_b"], mu, logvar

    return forward


def torch_score_and_grad(model: GraderModel, q: ArrayLike, qd: ArrayLike, tau: ArrayLike
                         ) -> tuple[float, FloatArray, FloatArray, FloatArray]:
    """Reference for :meth:`GraderModel.score_and_grad`: the unfolded score in torch eager,
    gradients by autograd (float64). Slow (~0.4 ms); for tests and benchmarks."""
    import torch

    params = {k: torch.from_numpy(v) for k, v in model.weights.items()}
    forward = _torch_modules(params, model.config.hidden)
    x = torch.tensor(np.concatenate([np.ravel(q), np.ravel(qd), np.ravel(tau)]),
                     dtype=torch.float64, requires_grad=True)
    mean, std = torch.from_numpy(model.feature_mean), torch.from_numpy(model.feature_std)
    u = (x - mean) / std
    uhat, _, _ = forward(u[None, :], None)
    var = model.config.var_floor + torch.exp(params["dec_logvar"])
    w = torch.from_numpy(model.score_weights)
    e = 0.5 * torch.sum(w * (u - uhat[0]) ** 2 / var)
    s = model.threshold * (e - model.e_median) / (model.e_quantile - model.e_median)
    (g,) = torch.autograd.grad(s, x)
    gn = g.numpy().copy()
    n = model.n_joints
    return float(s.detach()), gn[:n], gn[n:2 * n], gn[2 * n:]


def _check_features(feats: Sequence[ArrayLike], d: int, what: str) -> list[FloatArray]:
    out = []
    for k, f in enumerate(feats):
        a = np.asarray(f, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != d or a.shape[0] < 1:
            raise DataError(f"{what} demonstration {k} has shape {a.shape}, expected (T, {d}) = "
                            "[q, qd, tau_e] per sample; build it with grader.make_features")
        if not np.all(np.isfinite(a)):
            raise DataError(f"{what} demonstration {k} contains NaN or inf; clean it first")
        out.append(a)
    return out


def subject_split(subjects: Sequence[str], fraction: float, seed: int
                  ) -> tuple[list[str], list[str]]:
    """Leave-subjects-out: which subjects train the grader and which calibrate it.

    A patient is someone the grader has never seen, so the threshold is calibrated on
    whole *people* held out of training, not on other trials of the training people.

    Parameters
    ----------
    subjects : sequence of str
        The distinct subjects of the healthy data (at least 2).
    fraction : float
        Fraction of them held out (rounded, at least one, at least one left to train).
    seed : int
        Seed of the choice (``numpy.random.default_rng``).

    Returns
    -------
    train, calibration : list of str
        Both sorted.

    Raises
    ------
    ModelError
        Fewer than two subjects.
    """
    names = sorted(set(subjects))
    if len(names) < 2:
        raise ModelError(f"a leave-subjects-out split needs at least 2 subjects, got "
                         f"{len(names)}; give healthy data of more people or split by "
                         "demonstrations")
    n_ho = min(len(names) - 1, max(1, round(fraction * len(names))))
    perm = np.random.default_rng(seed).permutation(len(names))
    return (sorted(names[i] for i in perm[n_ho:]), sorted(names[i] for i in perm[:n_ho]))


def train_grader(
    train_features: Sequence[ArrayLike],
    joint_names: Sequence[str],
    config: GraderConfig | None = None,
    held_out: Sequence[ArrayLike] | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> GraderModel:
    """Train and calibrate the safety grader on healthy demonstrations.

    Parameters
    ----------
    train_features : sequence of ndarray, each (T_k, 3 n)
        One array per healthy demonstration: ``[q (rad), qd (rad/s), tau_e (Nm)]``
        per sample (:func:`make_features`).
    joint_names : sequence of str
        The ``n`` joints, in column order.
    config : GraderConfig, optional
    held_out : sequence of ndarray, optional
        Healthy demonstrations for calibration and the validation curve. If None,
        ``config.held_out_fraction`` of ``train_features`` (whole demonstrations, at
        least one, chosen with the seed) are set aside.
    progress : callable(epoch, val_loss), optional
        Called after every epoch with the 1-based epoch and the validation loss
        (nats per sample).

    Returns
    -------
    GraderModel

    Raises
    ------
    ModelError
        Fewer than two demonstrations (none left to hold out) or a constant feature.
    DataError
        Wrong shapes or non-finite values.
    ParameterError
        A config value is out of range.
    """
    import torch

    t_start = time.perf_counter()
    cfg = config or GraderConfig()
    cfg.validate()
    names = tuple(str(j) for j in joint_names)
    if len(names) < 1 or len(set(names)) != len(names):
        raise ParameterError(f"grader joint_names={list(names)}: give distinct joint names")
    d = 3 * len(names)
    demos = _check_features(train_features, d, "training")
    rng = np.random.default_rng(cfg.seed)
    if held_out is None:
        if len(demos) < 2:
            raise ModelError(f"grader needs at least 2 healthy demonstrations to hold one out for "
                             f"calibration, got {len(demos)}; record more or pass held_out")
        n_ho = min(len(demos) - 1, max(1, round(cfg.held_out_fraction * len(demos))))
        perm = rng.permutation(len(demos))
        ho = [demos[i] for i in sorted(perm[:n_ho])]
        demos = [demos[i] for i in sorted(perm[n_ho:])]
    else:
        ho = _check_features(held_out, d, "held-out")
        if not ho:
            raise ModelError("grader held_out is empty; pass healthy demonstrations or None")
        if not demos:
            raise ModelError("grader needs at least one training demonstration")
    x_tr, x_ho = np.concatenate(demos), np.concatenate(ho)
    mean, std = x_tr.mean(axis=0), x_tr.std(axis=0)
    if np.any(std < 1e-9):
        bad = [feature_layout(names)[i] for i in np.flatnonzero(std < 1e-9)]
        raise ModelError(f"grader features {bad} are constant in the training data; "
                         "drop that joint or record demonstrations that move it")
    u_tr = torch.from_numpy((x_tr - mean) / std)
    u_ho = torch.from_numpy((x_ho - mean) / std)

    shapes = _param_shapes(d, cfg.hidden, cfg.latent_dim)
    init = _init_params(shapes, rng)
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.torch_threads)
    try:
        params = {k: torch.tensor(v, dtype=torch.float64, requires_grad=True)
                  for k, v in init.items()}
        forward = _torch_modules(params, cfg.hidden)
        gen = torch.Generator().manual_seed(int(cfg.seed))
        opt = torch.optim.Adam(list(params.values()), lr=cfg.lr, weight_decay=cfg.weight_decay)
        log2pi = math.log(2 * math.pi)

        def loss_fn(u: Any, eps: Any | None) -> Any:
            uhat, mu, logvar = forward(u, eps)
            var = cfg.var_floor + torch.exp(params["dec_logvar"])
            nll = 0.5 * torch.sum(torch.log(var) + log2pi + (u - uhat) ** 2 / var, dim=1)
            kl = 0.5 * torch.sum(mu**2 + torch.exp(logvar) - 1.0 - logvar, dim=1)
            return torch.mean(nll + cfg.beta * kl)

        n_tr = u_tr.shape[0]
        train_curve: list[float] = []
        val_curve: list[float] = []
        best, best_epoch, best_state, stale = math.inf, 0, init, 0
        for epoch in range(1, cfg.epochs + 1):
            frac = (epoch - 1) / max(1, cfg.epochs - 1)  # cosine learning-rate decay
            for group in opt.param_groups:
                group["lr"] = cfg.lr * (cfg.lr_final_factor + (1 - cfg.lr_final_factor)
                                        * 0.5 * (1 + math.cos(math.pi * frac)))
            order = torch.from_numpy(rng.permutation(n_tr))
            total = 0.0
            for start in range(0, n_tr, cfg.batch_size):
                ub = u_tr[order[start:start + cfg.batch_size]]
                if cfg.input_noise > 0:
                    ub = ub + cfg.input_noise * torch.randn(ub.shape, generator=gen,
                                                            dtype=torch.float64)
                eps = torch.randn(ub.shape[0], cfg.latent_dim, generator=gen,
                                  dtype=torch.float64)
                loss = loss_fn(ub, eps)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += float(loss.detach()) * ub.shape[0]
            with torch.no_grad():
                # Validation: the ELBO with the encoder mean (deterministic, comparable).
                val = float(loss_fn(u_ho, None))
            if not math.isfinite(val):
                raise ModelError(f"grader training diverged at epoch {epoch} (loss {val}); "
                                 "lower lr or check the features for outliers")
            train_curve.append(total / n_tr)
            val_curve.append(val)
            if progress is not None:
                progress(epoch, val)
            if val < best:
                best, best_epoch, stale = val, epoch, 0
                best_state = {k: p.detach().numpy().copy() for k, p in params.items()}
            else:
                stale += 1
                if cfg.patience is not None and stale >= cfg.patience:
                    break
    finally:
        torch.set_num_threads(prev_threads)

    model = GraderModel(
        joint_names=names, config=cfg, weights=best_state, feature_mean=mean, feature_std=std,
        e_median=0.0, e_quantile=1.0, threshold=cfg.threshold,
        train_curve=np.array(train_curve), val_curve=np.array(val_curve), best_epoch=best_epoch,
        n_train_samples=int(x_tr.shape[0]), n_held_out_samples=int(x_ho.shape[0]),
    )
    model._calibrate(x_ho)  # median -> 0, calibration quantile -> threshold
    model.train_seconds = time.perf_counter() - t_start
    return model


# ----------------------------------------------------------------------------- synthetic data


def synthetic_demonstrations(
    n_demos: int = 21,
    n_samples: int = 500,
    n_joints: int = 3,
    seed: int = 0,
    torque_offset: ArrayLike | float = 0.0,
    extra_damping: float = 0.0,
    torque_noise: float = 0.02,
) -> list[tuple[FloatArray, FloatArray, FloatArray]]:
    """Smooth reach-and-return motions with a healthy interaction torque, for tests/benchmarks.

    Each demonstration has its own duration (4-6 s), overall amplitude scale (10 %), small
    per-joint amplitude (3 %) and start-posture (0.02 rad) variations; the
    torque is a smooth function of the state,
    ``tau_i = g_i sin(q_i + 0.3 q_{i+1}) + b_i q'_i + noise``, plus the optional anomalies
    ``torque_offset`` (Nm) and ``- extra_damping * q'`` (Nm s/rad).

    Returns
    -------
    list of (q, qd, tau), each ndarray of shape (n_samples, n_joints)
    """
    rng = np.random.default_rng(seed)
    base_amp = np.array([0.6, 1.0, 1.5, 0.8, 0.5, 0.4, 0.3])[:n_joints]
    gain = np.array([1.5, 1.0, 0.5, 0.4, 0.3, 0.2, 0.1])[:n_joints]
    damp = np.array([0.3, 0.2, 0.15, 0.1, 0.1, 0.1, 0.1])[:n_joints]
    out = []
    for _ in range(n_demos):
        dur = rng.uniform(4.0, 6.0)
        t = np.linspace(0.0, dur, n_samples)
        z = t / dur
        mj = 10 * z**3 - 15 * z**4 + 6 * z**5
        dmj = (30 * z**2 - 60 * z**3 + 30 * z**4) / dur
        # a person scales the whole reach; joints vary a little on top of that
        scale = 1 + 0.1 * rng.standard_normal()
        amp = base_amp * scale * (1 + 0.03 * rng.standard_normal(n_joints))
        q0 = 0.1 + 0.02 * rng.standard_normal(n_joints)
        q = q0 + amp * np.sin(np.pi * mj)[:, None]
        qd = amp * (np.pi * np.cos(np.pi * mj) * dmj)[:, None]
        coupled = q + 0.3 * np.roll(q, -1, axis=1)
        tau = gain * np.sin(coupled) + damp * qd + torque_noise * rng.standard_normal(q.shape)
        tau = tau + np.asarray(torque_offset, dtype=np.float64) - extra_damping * qd
        out.append((q, qd, tau))
    return out
