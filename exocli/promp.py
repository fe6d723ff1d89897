"""Probabilistic movement primitives of joint positions and velocities (paper eqs. 3-7).

Model
-----
Every time step of a movement is the vector ``y_t = [q_1, q_1', ..., q_n, q_n']``
(eqs. 3-4, "y-layout", shape ``(2n,)``), modelled as ``y_t = Psi_t^T w + eps`` with
``eps ~ N(0, Sigma_y)``, ``Sigma_y`` diagonal (one position and one velocity noise
variance per joint) and ``w ~ N(mu_w, Sigma_w)`` (eq. 6) with a full cross-joint
covariance.  The weight vector is ``w = [w_1, ..., w_n]`` with ``D`` weights per joint
(``len(w) == D n``); ``Psi_t^T`` has ``phi(z_t)`` in the position row of joint ``i``
(columns of block ``i``) and ``dphi/dz(z_t) * dz/dt`` in its velocity row.

Phase and time scaling
----------------------
Each demonstration is phase-normalised, ``z = (t - t0) / duration`` with
``duration = t[-1] - t0``, so ``dz/dt = 1 / duration``: the *position* profile depends
only on the phase, velocities scale with ``1 / duration``.  The model keeps the mean
duration and its standard deviation; ``mean_and_cov(t=...)`` evaluates at the mean
duration unless another ``duration`` is given.  :func:`estimate_time_scale` finds the
duration of a new, possibly truncated movement (a search over the time scale of the mean,
invariant to each joint's offset and gain); :func:`update_promp` takes a ``duration``
longer than the samples' span as a partial trajectory.

Basis functions
---------------
Normalised Gaussians ``phi_j(z) = b_j(z) / sum_l b_l(z)``, ``b_j = exp(-(z-c_j)^2/(2h^2))``
with ``D`` centres ``c_j`` evenly spaced on ``[0, 1]`` and width (standard deviation)
``h = basis_width``.  Default ``h = 0.6 / (D - 1)``, 0.6 centre spacings (movement_primitives
uses about 0.56).  The choice trades two effects seen on min-jerk reaching profiles
with D = 20: wider bases make the basis Gram matrix ill-conditioned (condition number
59 at 0.7 spacings, 6800 at 1.0), which slows EM to 20-35 iterations; narrower ones make
normalised Gaussians ripple, visible in the velocity rows (max error of dq/dz about 10 %
of its peak at 0.5 spacings, 2 % at 0.6).  At 0.6 EM converges in 5-7 iterations.

Fit (EM, Lazaric & Ghavamzadeh 2010, as the paper says after eq. 7)
--------------------------------------------------------------------
Each demonstration ``k`` has a latent weight vector ``w_k``.  Because ``Sigma_y`` is
diagonal and the bases are shared by all joints, a demonstration enters only through
its sufficient statistics ``Phi^T Phi``, ``dPhi^T dPhi``, ``Phi^T q``, ``dPhi^T q'``,
``sum q^2``, ``sum q'^2`` and its sample count (computed once, no loop over time).

* E-step: ``P_k = Sigma_w^-1 + Psi_k^T Sigma_y^-1 Psi_k`` (block diagonal data term),
  ``S_k = P_k^-1``, ``m_k = S_k (Sigma_w^-1 mu_w + Psi_k^T Sigma_y^-1 y_k)`` (batched
  Cholesky).
* M-step, weights: the conjugate normal-inverse-Wishart prior ``NIW(mu_0, kappa_0,
  Psi_0, nu_0)`` is updated with the expected statistics ``K = sum_k 1``,
  ``mbar = mean_k m_k``, ``M2 = sum_k [(m_k - mbar)(m_k - mbar)^T + S_k]``::

      mu_w    = (kappa_0 mu_0 + K mbar) / (kappa_0 + K)
      Psi_K   = Psi_0 + M2 + kappa_0 K / (kappa_0 + K) (mbar - mu_0)(mbar - mu_0)^T
      Sigma_w = Psi_K / (nu_0 + K - d - 1)          (d = D n)

  i.e. the NIW *posterior mean* of Sigma_w, not its mode.  With the default
  ``nu_0 = d + 2`` the mode's denominator ``nu_0 + K + d + 2 = 2d + 4 + K`` would shrink
  the data scatter of 5 demonstrations 25-fold; the posterior mean divides by ``K + 1``,
  so it is nearly unbiased, and ``Psi_0 / (K + 1)`` keeps ``Sigma_w`` positive definite
  and well conditioned when there are fewer demonstrations than weights.
* M-step, noise: per output ``a`` (position / velocity of each joint) a scaled
  inverse-chi^2 prior with ``noise_prior_count`` pseudo-samples of variance
  ``noise_prior_std[a]^2``: ``sigma_a^2 = (nu_y s_a^2 + E[SSE_a]) / (nu_y + N)``.
* Stop when the marginal log-likelihood (eq. 6 integrated over w, all demos) changes by
  less than ``tol * (1 + |LL|)`` or after ``max_iter`` iterations.  Deterministic.

Prior hyper-parameters (:class:`NIWPrior`, defaults)
----------------------------------------------------
* ``mu_0``: mean of per-demonstration ridge fits (``mean="ridge"``) or zero;
  ``kappa_0 = 0.01`` (worth 1 % of a demonstration).
* ``nu_0 = d + 2`` (the smallest integer for which the inverse-Wishart has a mean).
* ``Psi_0 = (nu_0 - d - 1) Sigma_0``, so the prior mean of ``Sigma_w`` is ``Sigma_0``:
  block diagonal, joint ``i`` gets ``scale * v_i * I_D`` where ``v_i`` is the average
  over its D weights of the ridge fits' across-demonstration variance (``scale = 0.1``),
  floored at ``min_weight_std^2`` (1e-4 rad) so a joint that never moves stays PD.

Individualisation update (docs/design.md, section 'Individualization update')
-----------------------------------------------------------------------------
The model keeps ``(K, mbar, M2)`` (plus the noise and duration statistics), a state of
fixed size ``O(d^2)``.  :func:`update_promp` runs one E-step for the new trajectory
under the current model (``m``, ``S``), applies the forgetting factor ``lambda`` to the
data statistics (``K, M2 <- lambda K, lambda M2``), adds the trajectory with weight
``omega``::

    K' = K + omega,  mbar' = mbar + omega / K' (m - mbar),
    M2' = M2 + omega S + omega K / K' (m - mbar)(m - mbar)^T

and re-derives ``mu_w, Sigma_w`` with the formulas above: the same cost after 7 or 700
trajectories, no EM over old data.  With ``lambda = omega = 1`` this is exactly
"append one more equal-weight demonstration".

Effect on the number of updates: with ``n_0`` effective demonstrations the recursion
``n_k = lambda n_{k-1} + omega`` moves the mean a fraction ``omega / n_k`` of the way to
the new trajectory.  For a fixed target the gap after ``k`` updates is
``g_k = g_0 prod_j (1 - omega / n_j)``; for ``lambda = 1`` that is
``g_0 n_0 / (n_0 + k omega)``.  If the patient moves only a fraction ``beta`` of the way
(``g_k = g_0 (n_0 / (n_0 + k))^beta``, n_0 = 8), the count to go from
``g_0`` to ``g`` is ``k = n_0 ((g_0 / g)^(1/beta) - 1) / omega``: 5 -> 2 deg with
beta = 0.5 takes 42 updates at ``omega = 1``, 11 at ``omega = 4``.  With ``lambda < 1``
``n_k -> omega / (1 - lambda)`` and the gap shrinks geometrically, by ``lambda^beta``
per update once ``n_k`` has settled (:func:`updates_needed` evaluates the recursion).

The safe band of an updated model (``band_width``)
---------------------------------------------------
:meth:`ProMP.band` is ``mu(t) -/+ k sigma(t)``. After an update the mean is the
individualized one; its width comes from ``band_Sigma_w`` / ``band_noise_var`` when they
are set, else from the model's own ``Sigma_w`` / ``noise_var``. ``update_promp(...,
band_width="fitted")`` (the default) sets them, at the first update, to the covariance of
the model it started from (the fitted demonstrations' spread, normally the healthy
subjects') and keeps them: the band moves with the individualized mean and keeps the
healthy width in phase (the velocity band still scales with ``1 / duration`` of the
updated model). Conditioning (:meth:`ProMP.condition`) narrows that band at its
via-points as it narrows the distribution. ``band_width="updated"`` lets the band follow
``Sigma_w^(k+1)`` (the paper's literal update). Why "fitted" is the default: the
sessions a patient adds were made inside the band of the previous model, so their spread,
and with forgetting ``Sigma_w``, shrinks the band the MPC may adjust in, session by
session, below anything the patient chose (docs/decisions.md, "Safe band keeps the
healthy width"). ``Sigma_w`` itself
is updated either way (the distribution of eq. 6, :meth:`ProMP.mean_and_std`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.lapack import dtrtri as _trtri

from exocli.errors import DataError, ModelError, ParameterError

__all__ = [
    "BAND_WIDTHS",
    "FORMAT_VERSION",
    "NIWPrior",
    "ProMP",
    "ViaPoint",
    "fit_promp",
    "gaussian_basis",
    "rmse_deg",
    "TimeScale",
    "estimate_time_scale",
    "split_y",
    "check_band_width",
    "update_promp",
    "updates_needed",
]

FORMAT_VERSION = 1
"""Version of the :meth:`ProMP.to_arrays` layout."""

BAND_WIDTHS = ("fitted", "updated")
"""How :func:`update_promp` sets the width of the safe band (module docstring)."""

FloatArray = NDArray[np.float64]
_LOG_2PI = math.log(2.0 * math.pi)
_DEFAULT_WIDTH = 0.6
"""Default basis standard deviation in centre spacings (module docstring)."""


# ----------------------------------------------------------------------------- basis


def gaussian_basis(
    z: ArrayLike, n_bases: int, width: float
) -> tuple[FloatArray, FloatArray]:
    """Normalised Gaussian bases and their phase derivatives (eqs. 3-4).

    Parameters
    ----------
    z : array_like, shape (T,)
        Phase, nominally in [0, 1] (evaluated as is outside).
    n_bases : int
        Number of bases D (centres evenly spaced on [0, 1]).
    width : float
        Standard deviation h of each Gaussian, in phase units.

    Returns
    -------
    phi : ndarray, shape (T, D)
        ``phi_j(z)``; each row sums to 1.
    dphi : ndarray, shape (T, D)
        ``d phi_j / dz`` (per unit phase; multiply by ``dz/dt = 1/duration`` for time).
    """
    z = np.atleast_1d(np.asarray(z, dtype=np.float64))
    centres = np.linspace(0.0, 1.0, n_bases)
    inv_w2 = 1.0 / width**2
    diff = centres[None, :] - z[:, None]  # (T, D)
    expo = (diff * diff) * (-0.5 * inv_w2)
    if z.size and (z.min() < 0.0 or z.max() > 1.0):
        # shift each row by its distance to [0, 1] so that z far outside does not
        # underflow (inside [0, 1] the nearest centre is at most half a spacing away)
        out = z - np.clip(z, 0.0, 1.0)
        expo += (0.5 * inv_w2) * (out * out)[:, None]
    b = np.exp(expo)
    phi = b * (1.0 / b.sum(axis=1))[:, None]
    # derivative of a normalised Gaussian: phi_j (g_j - sum_l phi_l g_l), g = (c - z) / h^2
    dphi = phi * (diff - np.einsum("td,td->t", phi, diff)[:, None]) * inv_w2
    return phi, dphi


def split_y(y: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Split y-layout arrays ``[..., 2n]`` into positions and velocities.

    Parameters
    ----------
    y : array_like, shape (..., 2n)
        ``[q_1, q_1', ..., q_n, q_n']`` (rad, rad/s).

    Returns
    -------
    q : ndarray, shape (..., n), rad
    qd : ndarray, shape (..., n), rad/s
    """
    y = np.asarray(y)
    return y[..., 0::2], y[..., 1::2]


# ----------------------------------------------------------------- trajectory stats


@dataclass(frozen=True)
class _TrajStats:
    """Sufficient statistics of one trajectory (no time dimension left)."""

    gp: FloatArray  # (D, D)  Phi^T Phi
    gv: FloatArray  # (D, D)  dPhi^T dPhi / duration^2
    bp: FloatArray  # (n, D)  (Phi^T q)^T
    bv: FloatArray  # (n, D)  (dPhi^T q')^T / duration
    yy: FloatArray  # (2n,)   sum of squares per output, y-layout
    n_samples: int
    duration: float


def _check_traj(
    t: ArrayLike, q: ArrayLike, qd: ArrayLike | None, n_joints: int, what: str
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Validate one trajectory and return float copies-or-views (never written to)."""
    t_arr = np.asarray(t, dtype=np.float64)
    q_arr = np.asarray(q, dtype=np.float64)
    if t_arr.ndim != 1:
        raise DataError(f"{what}: t must be 1-D (T,), got shape {t_arr.shape}; pass one time "
                        f"per sample")
    if q_arr.ndim == 1 and n_joints == 1:
        q_arr = q_arr[:, None]
    if q_arr.ndim != 2 or q_arr.shape[0] != t_arr.shape[0]:
        raise DataError(
            f"{what}: q must have shape (T, n) = ({t_arr.shape[0]}, {n_joints}), got "
            f"{q_arr.shape}; give one row of joint angles per time sample"
        )
    if q_arr.shape[1] != n_joints:
        raise DataError(
            f"{what}: q has {q_arr.shape[1]} joints but the model has {n_joints}; "
            "pass the same joints, in the same order, for every trajectory"
        )
    if t_arr.shape[0] < 3:
        raise DataError(f"{what}: needs at least 3 samples, got {t_arr.shape[0]}; record a "
                        f"longer trajectory")
    if not (np.all(np.isfinite(t_arr)) and np.all(np.isfinite(q_arr))):
        raise DataError(f"{what}: t or q contains NaN/inf; drop or interpolate the bad samples "
                        f"first")
    if np.any(np.diff(t_arr) <= 0.0):
        raise DataError(f"{what}: time is not strictly increasing; sort the samples and drop "
                        f"duplicates")
    if qd is None:
        # second-order central differences inside, second-order one-sided at the ends;
        # exact for quadratics, works on non-uniform time grids
        qd_arr = np.gradient(q_arr, t_arr, axis=0, edge_order=2)
    else:
        qd_arr = np.asarray(qd, dtype=np.float64)
        if qd_arr.ndim == 1 and n_joints == 1:
            qd_arr = qd_arr[:, None]
        if qd_arr.shape != q_arr.shape:
            raise DataError(f"{what}: qd has shape {qd_arr.shape}, q has {q_arr.shape}; they "
                            f"must match")
        if not np.all(np.isfinite(qd_arr)):
            raise DataError(f"{what}: qd contains NaN/inf; drop the bad samples or omit qd")
    return t_arr, q_arr, qd_arr


def _traj_stats(
    t: FloatArray, q: FloatArray, qd: FloatArray, n_bases: int, width: float,
    duration: float | None = None,
) -> _TrajStats:
    """Sufficient statistics of one validated trajectory.

    ``duration`` (s, default ``t[-1] - t[0]``) sets the phase ``z = (t - t0) / duration``;
    a longer one makes a partial trajectory, observed on ``z <= (t[-1] - t0) / duration``.
    """
    if duration is None:
        duration = float(t[-1] - t[0])
    z = (t - t[0]) / duration
    phi, dphi = gaussian_basis(z, n_bases, width)
    dphi_t = dphi / duration  # velocity rows: dphi/dz * dz/dt
    yy = np.empty(2 * q.shape[1])
    yy[0::2] = np.einsum("ti,ti->i", q, q)
    yy[1::2] = np.einsum("ti,ti->i", qd, qd)
    return _TrajStats(
        gp=phi.T @ phi,
        gv=dphi_t.T @ dphi_t,
        bp=(phi.T @ q).T,
        bv=(dphi_t.T @ qd).T,
        yy=yy,
        n_samples=int(t.shape[0]),
        duration=duration,
    )


def _stack(stats: Sequence[_TrajStats]) -> dict[str, FloatArray]:
    return {
        "gp": np.stack([s.gp for s in stats]),  # (K, D, D)
        "gv": np.stack([s.gv for s in stats]),
        "bp": np.stack([s.bp for s in stats]),  # (K, n, D)
        "bv": np.stack([s.bv for s in stats]),
        "yy": np.stack([s.yy for s in stats]),  # (K, 2n)
        "N": np.array([s.n_samples for s in stats], dtype=np.float64),  # (K,)
    }


def _estep(
    st: Mapping[str, FloatArray],
    mu: FloatArray,
    sigma: FloatArray,
    noise: FloatArray,
) -> dict[str, FloatArray]:
    """Posterior of each trajectory's weights and its expected SSE / log-evidence.

    Returns ``m`` (K, d), ``S_sum`` (d, d) = sum_k S_k, ``sse`` (K, 2n) =
    E[||y_a - Psi_a w||^2] and ``loglik`` (K,) = log N(y_k | Psi mu, Psi Sigma Psi^T +
    Sigma_y) (eq. 6 over a whole trajectory).
    """
    gp, gv, bp, bv = st["gp"], st["gv"], st["bp"], st["bv"]
    n_traj, n_j, n_b = bp.shape
    d = n_j * n_b
    sp, sv = noise[0::2], noise[1::2]  # (n,)
    # data precision Psi^T Sigma_y^-1 Psi: block diagonal, block i = Gp/sp_i + Gv/sv_i
    blocks = gp[:, None] / sp[None, :, None, None] + gv[:, None] / sv[None, :, None, None]
    h = (bp / sp[None, :, None] + bv / sv[None, :, None]).reshape(n_traj, d)
    # Sigma_w^-1 from its Cholesky factor via trtri and one small GEMM (OpenBLAS's
    # threaded triangular solves, as in cho_solve, stall on a busy 2-CPU machine)
    try:
        l_sig = np.linalg.cholesky(sigma)
    except np.linalg.LinAlgError as exc:
        raise ModelError(
            "Sigma_w is not positive definite; refit or raise the prior scale"
        ) from exc
    l_sig_inv_t, info = _trtri(l_sig.T, lower=0)  # L^-T (upper, Fortran order)
    if info != 0:
        raise ModelError("Sigma_w is singular; refit or raise the prior scale")
    sig_inv = l_sig_inv_t @ l_sig_inv_t.T
    rhs = h + (sig_inv @ mu)[None, :]
    prec = np.empty((n_traj, d, d))
    prec[:] = sig_inv
    for i in range(n_j):  # loop over joints only
        sl = slice(i * n_b, (i + 1) * n_b)
        prec[:, sl, sl] += blocks[:, i]
    try:
        chol = np.linalg.cholesky(prec)  # P_k = L_k L_k^T, batched
    except np.linalg.LinAlgError as exc:
        raise ModelError(
            "posterior precision not positive definite; check the demonstrations for "
            "duplicated or constant data, or raise the prior scale"
        ) from exc
    linv = np.empty_like(chol)
    for k in range(n_traj):  # loop over trajectories (never over time steps)
        # L^T is Fortran-ordered upper triangular: trtri gives L^-T without a copy
        inv_t, info = _trtri(chol[k].T, lower=0)
        if info != 0:
            raise ModelError("posterior covariance inversion failed; raise the prior scale")
        linv[k] = inv_t.T
    # S_k = L^-T L^-1, m_k = S_k rhs_k; batched small GEMMs (each below OpenBLAS's
    # threading threshold: one big GEMM would start threads, which costs more here)
    s_k = np.swapaxes(linv, 1, 2) @ linv
    m = (s_k @ rhs[:, :, None])[:, :, 0]
    out: dict[str, FloatArray] = {"m": m, "S_sum": s_k.sum(axis=0)}
    # expected SSE per output: yy - 2 b.m + m^T G m + tr(G S_ii)
    mj = m.reshape(n_traj, n_j, n_b)
    sse = np.empty((n_traj, 2 * n_j))
    for col, g, b in ((0, gp, bp), (1, gv, bv)):
        gm = np.einsum("kde,kie->kid", g, mj)
        sse[:, col::2] = (
            st["yy"][:, col::2] - 2.0 * np.einsum("kid,kid->ki", b, mj)
            + np.einsum("kid,kid->ki", mj, gm)
        )
        for i in range(n_j):
            sl = slice(i * n_b, (i + 1) * n_b)
            sse[:, 2 * i + col] += np.einsum("kab,kab->k", g, s_k[:, sl, sl])  # tr(G S_ii)
    out["sse"] = np.maximum(sse, 0.0)
    # marginal log-likelihood via the determinant lemma and the Woodbury identity
    muj = mu.reshape(n_j, n_b)
    rr = np.empty((n_traj, 2 * n_j))
    for col, g, b in ((0, gp, bp), (1, gv, bv)):
        gmu = np.einsum("kde,ie->kid", g, muj)
        rr[:, col::2] = (
            st["yy"][:, col::2]
            - 2.0 * np.einsum("kid,id->ki", b, muj)
            + np.einsum("id,kid->ki", muj, gmu)
        )
    g_vec = h - np.einsum("kide,ie->kid", blocks, muj).reshape(n_traj, d)
    lg = np.einsum("krb,kb->kr", linv, g_vec)
    quad_form = (rr / noise[None, :]).sum(axis=1) - np.einsum("kr,kr->k", lg, lg)
    logdet_sig = 2.0 * np.log(np.diag(l_sig)).sum()
    logdet_p = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
    n_obs = st["N"]
    logdet_c = n_obs * np.log(noise).sum() + logdet_sig + logdet_p
    out["loglik"] = -0.5 * (2 * n_j * n_obs * _LOG_2PI + logdet_c + quad_form)
    return out


# -------------------------------------------------------------------------- prior


@dataclass(frozen=True)
class NIWPrior:
    """Weak conjugate prior on ``(mu_w, Sigma_w)`` and on the noise variances.

    Parameters
    ----------
    mean : {"ridge", "zero"}
        Prior mean ``mu_0``: the mean of per-demonstration ridge fits, or zero.
    kappa0 : float
        Strength of ``mu_0`` in pseudo-demonstrations (> 0).
    nu0 : float or None
        Inverse-Wishart degrees of freedom; None means ``d + 2`` (``d = D n``).
        Must exceed ``d + 1``.
    scale : float
        ``Sigma_0`` (prior mean of ``Sigma_w``) is ``scale`` times the ridge fits'
        per-joint average weight variance, times identity (> 0).
    min_weight_std : float, rad
        Floor of the per-joint ``Sigma_0`` standard deviation.
    noise_prior_std : tuple of float, (rad, rad/s)
        Prior scale of the position and velocity noise standard deviations.
    noise_prior_count : float
        Pseudo-samples behind ``noise_prior_std`` (scaled inverse-chi^2 prior).
    """

    mean: Literal["ridge", "zero"] = "ridge"
    kappa0: float = 0.01
    nu0: float | None = None
    scale: float = 0.1
    min_weight_std: float = 1e-4
    noise_prior_std: tuple[float, float] = (1e-3, 1e-2)
    noise_prior_count: float = 4.0

    def validate(self, d: int) -> None:
        """Raise :class:`ParameterError` if a hyper-parameter is out of range."""
        if self.mean not in ("ridge", "zero"):
            raise ParameterError(f"prior mean must be 'ridge' or 'zero', got {self.mean!r}")
        if not self.kappa0 > 0:
            raise ParameterError(f"prior kappa0 must be > 0, got {self.kappa0}; try 0.01")
        if self.nu0 is not None and not self.nu0 > d + 1:
            raise ParameterError(f"prior nu0 must exceed D*n + 1 = {d + 1}, got {self.nu0}; "
                                 f"leave it None")
        if not (self.scale > 0 and self.min_weight_std > 0 and self.noise_prior_count > 0):
            raise ParameterError("prior scale, min_weight_std and noise_prior_count must be > 0")
        if len(self.noise_prior_std) != 2 or min(self.noise_prior_std) <= 0:
            raise ParameterError("prior noise_prior_std must be two positive numbers (rad, rad/s)")


# -------------------------------------------------------------------------- model


@dataclass(frozen=True)
class ViaPoint:
    """An observation to condition a ProMP on (start, goal or intermediate point).

    Parameters
    ----------
    value : array_like, shape (m,)
        Observed positions (rad) or velocities (rad/s) of ``joints``.
    t : float, s, optional
        Time from the movement start, converted with the model's mean duration
        (or the ``duration`` given to :meth:`ProMP.condition`).  Give ``t`` or ``z``.
    z : float, optional
        Phase in [0, 1].
    joints : sequence of int or str, optional
        Joint indices or names, ``len == m``; default all joints in model order.
    derivative : {0, 1}
        0 for positions, 1 for velocities.
    cov : float or array_like, shape (m,) or (m, m), optional
        Observation covariance (rad^2 or rad^2/s^2); default ``1e-10`` (hard constraint).
    """

    value: ArrayLike
    t: float | None = None
    z: float | None = None
    joints: Sequence[int | str] | None = None
    derivative: int = 0
    cov: float | ArrayLike | None = None


@dataclass(frozen=True, eq=False)
class ProMP:
    """A ProMP over ``[q, q']`` of n joints (eqs. 3-7) with its update statistics.

    Attributes
    ----------
    joint_names : tuple of str, length n
    n_bases : int
        D, bases per joint.
    basis_width : float
        Standard deviation of each Gaussian basis, phase units.
    mu_w : ndarray, shape (D n,)
        Weight mean, joint-major blocks (rad).
    Sigma_w : ndarray, shape (D n, D n)
        Weight covariance (rad^2), full cross-joint.
    noise_var : ndarray, shape (2n,)
        Diagonal of Sigma_y in y-layout (rad^2, rad^2/s^2).
    duration_mean, duration_std : float, s
        Mean and standard deviation (ddof=1 in frequency-weight form) of the durations.
    n_trajectories : int
        Trajectories seen (demonstrations + updates).
    stat_count : float
        K, effective (weighted, forgotten) number of trajectories.
    stat_mean : ndarray, shape (D n,)
        mbar, weighted mean of the per-trajectory posterior weight means.
    stat_scatter : ndarray, shape (D n, D n)
        M2, weighted scatter of the posterior means plus their posterior covariances.
    noise_sse : ndarray, shape (2n,)
        Weighted expected squared residuals per output.
    noise_count : float
        Weighted number of time samples behind ``noise_sse``.
    duration_m2 : float, s^2
        Weighted scatter of the durations.
    prior_mean, prior_kappa, prior_nu, prior_psi :
        NIW hyper-parameters ``mu_0 (D n,)``, ``kappa_0``, ``nu_0``, ``Psi_0 (D n, D n)``.
    noise_prior_var : ndarray, shape (2n,)
        Prior noise variances; ``noise_prior_count`` their pseudo-sample count.
    em_iterations : int
        EM iterations of the original fit; ``em_converged`` whether it met ``tol``.
    band_Sigma_w : ndarray, shape (D n, D n), or None
        Weight covariance (rad^2) that sets the width of :meth:`band`; None: ``Sigma_w``.
    band_noise_var : ndarray, shape (2n,), or None
        ``Sigma_y`` diagonal (rad^2, rad^2/s^2 in y-layout) for the band's width; None:
        ``noise_var``. Both or neither are set, by :func:`update_promp` with
        ``band_width="fitted"`` (module docstring).
    """

    joint_names: tuple[str, ...]
    n_bases: int
    basis_width: float
    mu_w: FloatArray
    Sigma_w: FloatArray
    noise_var: FloatArray
    duration_mean: float
    duration_std: float
    n_trajectories: int
    stat_count: float
    stat_mean: FloatArray
    stat_scatter: FloatArray
    noise_sse: FloatArray
    noise_count: float
    duration_m2: float
    prior_mean: FloatArray
    prior_kappa: float
    prior_nu: float
    prior_psi: FloatArray
    noise_prior_var: FloatArray
    noise_prior_count: float
    em_iterations: int = 0
    em_converged: bool = True
    band_Sigma_w: FloatArray | None = None
    band_noise_var: FloatArray | None = None
    _chol: FloatArray | None = field(default=None, repr=False, compare=False)

    # ---------------------------------------------------------------- basics
    @property
    def n_joints(self) -> int:
        """Number of joints n."""
        return len(self.joint_names)

    @property
    def n_weights(self) -> int:
        """Length of the weight vector, D n."""
        return self.n_bases * self.n_joints

    def basis(self, z: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Bases and phase derivatives at phase ``z``, see :func:`gaussian_basis`.

        Parameters
        ----------
        z : array_like, shape (T,)

        Returns
        -------
        phi, dphi : ndarray, shape (T, D)
        """
        return gaussian_basis(z, self.n_bases, self.basis_width)

    def _phase(
        self, t: ArrayLike | None, z: ArrayLike | None, duration: float | None
    ) -> tuple[FloatArray, float]:
        dur = self.duration_mean if duration is None else float(duration)
        if not dur > 0:
            raise ParameterError(f"duration must be > 0 s, got {dur}")
        if (t is None) == (z is None):
            raise ParameterError("give exactly one of t (s from the movement start) or z (phase)")
        if z is None:
            zz = np.atleast_1d(np.asarray(t, dtype=np.float64)) / dur
        else:
            zz = np.atleast_1d(np.asarray(z, dtype=np.float64))
        if zz.ndim != 1 or not np.all(np.isfinite(zz)):
            raise DataError("t / z must be a finite 1-D array")
        return zz, dur

    def psi(self, z: ArrayLike, duration: float | None = None) -> FloatArray:
        """The basis matrices ``Psi_t^T`` (eq. 3) stacked over time.

        Parameters
        ----------
        z : array_like, shape (T,)
            Phase.
        duration : float, s, optional
            Sets ``dz/dt`` of the velocity rows; default the mean duration.

        Returns
        -------
        psi_t : ndarray, shape (T, 2n, D n)
        """
        zz, dur = self._phase(None, z, duration)
        phi, dphi = self.basis(zz)
        n, nb = self.n_joints, self.n_bases
        out = np.zeros((zz.shape[0], 2 * n, n * nb))
        for i in range(n):
            out[:, 2 * i, i * nb:(i + 1) * nb] = phi
            out[:, 2 * i + 1, i * nb:(i + 1) * nb] = dphi / dur
        return out

    def mean_and_cov(
        self,
        t: ArrayLike | None = None,
        *,
        z: ArrayLike | None = None,
        duration: float | None = None,
        include_noise: bool = True,
    ) -> tuple[FloatArray, FloatArray]:
        """Mean and per-time covariance of ``y_t = [q, q']`` (eq. 6).

        Parameters
        ----------
        t : array_like, shape (T,), s, optional
            Time from the movement start (phase ``z = t / duration``).
        z : array_like, shape (T,), optional
            Phase instead of ``t``.
        duration : float, s, optional
            Movement duration (time scaling); default the model's mean duration.
        include_noise : bool
            Add ``Sigma_y`` (eq. 6 as printed); False gives the weight-induced part only.

        Returns
        -------
        mean : ndarray, shape (T, 2n)
            ``Psi_t^T mu_w`` in y-layout (rad, rad/s).
        cov : ndarray, shape (T, 2n, 2n)
            ``Psi_t^T Sigma_w Psi_t (+ Sigma_y)``.
        """
        zz, dur = self._phase(t, z, duration)
        psi = self.psi(zz, dur)
        mean = psi @ self.mu_w
        cov = psi @ self.Sigma_w @ np.swapaxes(psi, 1, 2)
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        if include_noise:
            cov = cov + np.diag(self.noise_var)[None]
        return mean, cov

    def mean_and_std(
        self,
        t: ArrayLike | None = None,
        *,
        z: ArrayLike | None = None,
        duration: float | None = None,
        include_noise: bool = True,
    ) -> tuple[FloatArray, FloatArray]:
        """Mean and per-output standard deviation, both shape (T, 2n); see :meth:`mean_and_cov`."""
        return self._mean_std(self.Sigma_w, self.noise_var, t, z, duration, include_noise)

    def _mean_std(self, sigma_w: FloatArray, noise_var: FloatArray, t: ArrayLike | None,
                  z: ArrayLike | None, duration: float | None, include_noise: bool
                  ) -> tuple[FloatArray, FloatArray]:
        """Mean (from ``mu_w``) and the standard deviation that ``sigma_w``, ``noise_var`` give."""
        zz, dur = self._phase(t, z, duration)
        phi, dphi = self.basis(zz)
        w = self.mu_w.reshape(self.n_joints, self.n_bases)
        mean = np.empty((zz.shape[0], 2 * self.n_joints))
        mean[:, 0::2] = phi @ w.T
        mean[:, 1::2] = (dphi @ w.T) / dur
        var = np.empty_like(mean)
        nb = self.n_bases
        for i in range(self.n_joints):
            blk = sigma_w[i * nb:(i + 1) * nb, i * nb:(i + 1) * nb]
            var[:, 2 * i] = np.einsum("td,de,te->t", phi, blk, phi)
            var[:, 2 * i + 1] = np.einsum("td,de,te->t", dphi, blk, dphi) / dur**2
        if include_noise:
            var = var + noise_var[None, :]
        return mean, np.sqrt(np.maximum(var, 0.0))

    def mean_trajectory(
        self,
        t: ArrayLike | None = None,
        *,
        z: ArrayLike | None = None,
        duration: float | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Mean positions and velocities.

        Returns
        -------
        q : ndarray, shape (T, n), rad
        qd : ndarray, shape (T, n), rad/s
        """
        zz, dur = self._phase(t, z, duration)
        phi, dphi = self.basis(zz)
        w = self.mu_w.reshape(self.n_joints, self.n_bases)
        return phi @ w.T, (dphi @ w.T) / dur

    def band(
        self,
        t: ArrayLike | None = None,
        k: float = 2.0,
        *,
        z: ArrayLike | None = None,
        duration: float | None = None,
        include_noise: bool = True,
    ) -> tuple[FloatArray, FloatArray]:
        """Safe band ``mu(t) -/+ k sigma(t)`` of positions and velocities.

        ``mu`` is the model's mean; ``sigma`` comes from ``band_Sigma_w`` and
        ``band_noise_var`` when they are set (an update with ``band_width="fitted"``: the
        width of the model first updated), else from ``Sigma_w`` and ``noise_var``.
        ``k`` is the band's half-width in standard deviations (``--band-k``).

        Returns
        -------
        lower, upper : ndarray, shape (T, 2n)
            y-layout (rad, rad/s); use :func:`split_y` to separate q and q'.
        """
        if not k >= 0:
            raise ParameterError(f"band half-width k (in std) must be >= 0, got {k}")
        sig = self.Sigma_w if self.band_Sigma_w is None else self.band_Sigma_w
        noise = self.noise_var if self.band_noise_var is None else self.band_noise_var
        mean, std = self._mean_std(sig, noise, t, z, duration, include_noise)
        return mean - k * std, mean + k * std

    def _weight_chol(self) -> FloatArray:
        chol = self._chol
        if chol is None:
            try:
                chol = np.linalg.cholesky(self.Sigma_w)
            except np.linalg.LinAlgError as exc:
                raise ModelError("Sigma_w is not positive definite; refit the ProMP") from exc
            object.__setattr__(self, "_chol", chol)  # cache on the frozen dataclass
        return chol

    def sample(
        self,
        n_samples: int,
        rng: np.random.Generator | int | None = None,
        t: ArrayLike | None = None,
        *,
        z: ArrayLike | None = None,
        duration: float | None = None,
        include_noise: bool = False,
    ) -> FloatArray:
        """Draw trajectories ``Psi_t^T w`` with ``w ~ N(mu_w, Sigma_w)``.

        Parameters
        ----------
        n_samples : int
        rng : numpy Generator or int seed
            Same seed, same samples.
        t, z, duration :
            As in :meth:`mean_and_cov`; default 100 phase points on [0, 1].
        include_noise : bool
            Add i.i.d. ``Sigma_y`` observation noise.

        Returns
        -------
        y : ndarray, shape (n_samples, T, 2n)
            y-layout (rad, rad/s).
        """
        if int(n_samples) < 1:
            raise ParameterError(f"n_samples must be >= 1, got {n_samples}")
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        if t is None and z is None:
            z = np.linspace(0.0, 1.0, 100)
        zz, dur = self._phase(t, z, duration)
        psi = self.psi(zz, dur)
        eps = gen.standard_normal((int(n_samples), self.n_weights))
        w = self.mu_w[None, :] + eps @ self._weight_chol().T
        y = np.einsum("tad,sd->sta", psi, w)
        if include_noise:
            y = y + gen.standard_normal(y.shape) * np.sqrt(self.noise_var)
        return y

    # ----------------------------------------------------------- conditioning
    def condition(
        self, via_points: Sequence[ViaPoint], duration: float | None = None
    ) -> ProMP:
        """Gaussian conditioning of the weights on via-points (Paraschos et al. 2013).

        All via-points are stacked into one linear observation ``o = H w + v``,
        ``v ~ N(0, R)``: ``mu' = mu + K (o - H mu)``, ``Sigma' = Sigma - K H Sigma`` with
        ``K = Sigma H^T (H Sigma H^T + R)^-1``.

        Parameters
        ----------
        via_points : sequence of ViaPoint
            Positions and/or velocities at any phases, jointly.
        duration : float, s, optional
            Converts via-point times to phase and sets the velocity scale.

        Returns
        -------
        ProMP
            A new model; its update statistics are re-expressed so that later
            :func:`update_promp` calls start from the conditioned distribution.
        """
        if len(via_points) == 0:
            raise ParameterError("condition needs at least one ViaPoint")
        rows, vals, covs = [], [], []
        for vp in via_points:
            if vp.derivative not in (0, 1):
                raise ParameterError(f"ViaPoint.derivative must be 0 (position) or 1 "
                                     f"(velocity), got {vp.derivative}")
            idx = self._joint_indices(vp.joints)
            zz, dur = self._phase(
                None if vp.t is None else [vp.t], None if vp.z is None else [vp.z], duration
            )
            if zz.shape[0] != 1:
                raise ParameterError("a ViaPoint has one time t or one phase z")
            psi = self.psi(zz, dur)[0]  # (2n, d)
            h = psi[[2 * i + vp.derivative for i in idx]]
            val = np.atleast_1d(np.asarray(vp.value, dtype=np.float64))
            if val.shape != (len(idx),):
                raise DataError(f"ViaPoint value has shape {val.shape}, expected ({len(idx)},) "
                                f"for its joints")
            if vp.cov is None:
                r = np.eye(len(idx)) * 1e-10
            else:
                c = np.asarray(vp.cov, dtype=np.float64)
                if c.ndim == 0:
                    r = np.eye(len(idx)) * float(c)
                elif c.shape == (len(idx),):
                    r = np.diag(c)
                elif c.shape == (len(idx), len(idx)):
                    r = c
                else:
                    raise DataError(f"ViaPoint cov has shape {c.shape}; give a scalar, (m,) or "
                                    f"(m, m)")
            if not (np.all(np.isfinite(val)) and np.all(np.isfinite(r))):
                raise DataError("ViaPoint value or cov contains NaN/inf")
            rows.append(h)
            vals.append(val)
            covs.append(r)
        h_mat = np.vstack(rows)
        o = np.concatenate(vals)
        r_mat = np.zeros((o.shape[0], o.shape[0]))
        pos = 0
        for r in covs:
            m = r.shape[0]
            r_mat[pos:pos + m, pos:pos + m] = r
            pos += m
        gain, sig = _condition_cov(self.Sigma_w, h_mat, r_mat)
        mu = self.mu_w + gain @ (o - h_mat @ self.mu_w)
        out = self._with_distribution(mu, sig)
        if self.band_Sigma_w is None:
            return out
        # a fitted-width band narrows at the via-points as the distribution does
        return replace(out, band_Sigma_w=_condition_cov(self.band_Sigma_w, h_mat, r_mat)[1])

    def _joint_indices(self, joints: Sequence[int | str] | None) -> list[int]:
        if joints is None:
            return list(range(self.n_joints))
        idx: list[int] = []
        for j in joints:
            if isinstance(j, str):
                if j not in self.joint_names:
                    raise ParameterError(f"unknown joint {j!r}; the model has "
                                         f"{list(self.joint_names)}")
                idx.append(self.joint_names.index(j))
            else:
                jj = int(j)
                if not 0 <= jj < self.n_joints:
                    raise ParameterError(f"joint index {jj} out of range 0..{self.n_joints - 1}")
                idx.append(jj)
        return idx

    def time_scaled(self, factor: float) -> ProMP:
        """The same movement ``factor`` times slower (``factor < 1``: faster).

        Positions are a function of the phase only, so the weights stay; durations (mean,
        standard deviation) are multiplied by ``factor`` (their scatter by ``factor^2``),
        and the velocity entries of the noise variances (rad^2/s^2: ``noise_var``,
        ``noise_sse``, ``noise_prior_var``, ``band_noise_var``) divided by ``factor^2``:
        velocities ``q' = dPhi/dz w / duration`` scale with ``1 / factor``, accelerations
        with ``1 / factor^2``.

        Parameters
        ----------
        factor : float
            Time scale, > 0.

        Returns
        -------
        ProMP
        """
        f = float(factor)
        if not (math.isfinite(f) and f > 0):
            raise ParameterError(f"the time scale must be a positive number, not {factor!r}")
        vel = np.tile([1.0, 1.0 / (f * f)], self.n_joints)

        def y(a: FloatArray | None) -> FloatArray | None:
            return None if a is None else np.asarray(a, dtype=float) * vel

        return replace(self, duration_mean=self.duration_mean * f,
                       duration_std=self.duration_std * f, duration_m2=self.duration_m2 * f * f,
                       noise_var=y(self.noise_var), noise_sse=y(self.noise_sse),
                       noise_prior_var=y(self.noise_prior_var),
                       band_noise_var=y(self.band_noise_var), _chol=None)

    def _with_distribution(self, mu: FloatArray, sig: FloatArray) -> ProMP:
        """A copy with weight distribution (mu, sig) and statistics consistent with it."""
        k = self.stat_count
        kap = self.prior_kappa
        mbar = ((kap + k) * mu - kap * self.prior_mean) / k
        dm = mbar - self.prior_mean
        m2 = (
            sig * (self.prior_nu + k - self.n_weights - 1)
            - self.prior_psi
            - (kap * k / (kap + k)) * np.outer(dm, dm)
        )
        return replace(
            self,
            mu_w=mu,
            Sigma_w=sig,
            stat_mean=mbar,
            stat_scatter=0.5 * (m2 + m2.T),
            _chol=None,
        )

    # ---------------------------------------------------------- likelihood
    def log_likelihood(self, t: ArrayLike, q: ArrayLike, qd: ArrayLike | None = None) -> float:
        """Log density of a whole trajectory, ``log N(y | Psi mu_w, Psi Sigma_w Psi^T + Sigma_y)``.

        The trajectory is phase-normalised by its own duration (which also sets its
        velocity scale); the duration itself is not scored.

        Parameters
        ----------
        t : array_like, shape (T,), s
        q : array_like, shape (T, n), rad
        qd : array_like, shape (T, n), rad/s, optional
            Default: numerical derivative of q (see :func:`fit_promp`).

        Returns
        -------
        float
            Log-likelihood in nats of all 2 n T observations.
        """
        tt, qq, qdd = _check_traj(t, q, qd, self.n_joints, "trajectory")
        st = _stack([_traj_stats(tt, qq, qdd, self.n_bases, self.basis_width)])
        return float(_estep(st, self.mu_w, self.Sigma_w, self.noise_var)["loglik"][0])

    # --------------------------------------------------------- serialisation
    def to_arrays(self) -> dict[str, NDArray]:
        """All state as plain numpy arrays (0-d arrays for scalars), no pickle needed.

        Returns
        -------
        dict of str to ndarray
            ``from_arrays(to_arrays())`` reproduces the model bit for bit.
        """
        return {
            "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
            "joint_names": np.array(self.joint_names, dtype=np.str_),
            "n_bases": np.array(self.n_bases, dtype=np.int64),
            "basis_width": np.array(self.basis_width, dtype=np.float64),
            "mu_w": self.mu_w.copy(),
            "Sigma_w": self.Sigma_w.copy(),
            "noise_var": self.noise_var.copy(),
            "duration_mean": np.array(self.duration_mean, dtype=np.float64),
            "duration_std": np.array(self.duration_std, dtype=np.float64),
            "n_trajectories": np.array(self.n_trajectories, dtype=np.int64),
            "stat_count": np.array(self.stat_count, dtype=np.float64),
            "stat_mean": self.stat_mean.copy(),
            "stat_scatter": self.stat_scatter.copy(),
            "noise_sse": self.noise_sse.copy(),
            "noise_count": np.array(self.noise_count, dtype=np.float64),
            "duration_m2": np.array(self.duration_m2, dtype=np.float64),
            "prior_mean": self.prior_mean.copy(),
            "prior_kappa": np.array(self.prior_kappa, dtype=np.float64),
            "prior_nu": np.array(self.prior_nu, dtype=np.float64),
            "prior_psi": self.prior_psi.copy(),
            "noise_prior_var": self.noise_prior_var.copy(),
            "noise_prior_count": np.array(self.noise_prior_count, dtype=np.float64),
            "em_iterations": np.array(self.em_iterations, dtype=np.int64),
            "em_converged": np.array(self.em_converged, dtype=np.bool_),
            **({} if self.band_Sigma_w is None else {"band_Sigma_w": self.band_Sigma_w.copy()}),
            **({} if self.band_noise_var is None
               else {"band_noise_var": self.band_noise_var.copy()}),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, ArrayLike]) -> ProMP:
        """Rebuild a model from :meth:`to_arrays` output.

        ``band_Sigma_w`` and ``band_noise_var`` are optional (files written before them:
        the band follows ``Sigma_w``).

        Raises
        ------
        ModelError
            A key is missing, the format version is unknown or a shape is inconsistent.
        """
        keys = (
            "format_version joint_names n_bases basis_width mu_w Sigma_w noise_var duration_mean "
            "duration_std n_trajectories stat_count stat_mean stat_scatter noise_sse noise_count "
            "duration_m2 prior_mean prior_kappa prior_nu prior_psi noise_prior_var "
            "noise_prior_count em_iterations em_converged"
        ).split()
        missing = [k for k in keys if k not in arrays]
        if missing:
            raise ModelError(f"ProMP arrays lack {missing}; the model file is incomplete, refit it")
        a = {k: np.asarray(arrays[k]) for k in (*keys, "band_Sigma_w", "band_noise_var")
             if k in arrays}
        if ("band_Sigma_w" in a) != ("band_noise_var" in a):
            raise ModelError("ProMP arrays have only one of band_Sigma_w and band_noise_var; "
                             "the model file is incomplete, refit it")
        if int(a["format_version"]) != FORMAT_VERSION:
            raise ModelError(
                f"ProMP format version {int(a['format_version'])} is not {FORMAT_VERSION}; "
                "refit the model with this version of exo"
            )
        names = tuple(str(s) for s in a["joint_names"].reshape(-1))
        nb = int(a["n_bases"])
        d = nb * len(names)

        def vec(k: str, size: int) -> FloatArray:
            v = np.array(a[k], dtype=np.float64)
            if v.shape != (size,):
                raise ModelError(f"ProMP array {k} has shape {v.shape}, expected ({size},); "
                                 f"refit the model")
            return v

        def mat(k: str) -> FloatArray:
            v = np.array(a[k], dtype=np.float64)
            if v.shape != (d, d):
                raise ModelError(f"ProMP array {k} has shape {v.shape}, expected ({d}, {d}); "
                                 f"refit the model")
            return v

        return cls(
            joint_names=names,
            n_bases=nb,
            basis_width=float(a["basis_width"]),
            mu_w=vec("mu_w", d),
            Sigma_w=mat("Sigma_w"),
            noise_var=vec("noise_var", 2 * len(names)),
            duration_mean=float(a["duration_mean"]),
            duration_std=float(a["duration_std"]),
            n_trajectories=int(a["n_trajectories"]),
            stat_count=float(a["stat_count"]),
            stat_mean=vec("stat_mean", d),
            stat_scatter=mat("stat_scatter"),
            noise_sse=vec("noise_sse", 2 * len(names)),
            noise_count=float(a["noise_count"]),
            duration_m2=float(a["duration_m2"]),
            prior_mean=vec("prior_mean", d),
            prior_kappa=float(a["prior_kappa"]),
            prior_nu=float(a["prior_nu"]),
            prior_psi=mat("prior_psi"),
            noise_prior_var=vec("noise_prior_var", 2 * len(names)),
            noise_prior_count=float(a["noise_prior_count"]),
            em_iterations=int(a["em_iterations"]),
            em_converged=bool(a["em_converged"]),
            band_Sigma_w=_finite(mat("band_Sigma_w"), "band_Sigma_w") if "band_Sigma_w" in a
            else None,
            band_noise_var=(_finite(vec("band_noise_var", 2 * len(names)), "band_noise_var")
                            if "band_noise_var" in a else None),
        )


# ---------------------------------------------------------------- M-step helpers


def _condition_cov(sigma: FloatArray, h: FloatArray, r: FloatArray
                   ) -> tuple[FloatArray, FloatArray]:
    """Gain and posterior covariance of conditioning ``N(., sigma)`` on ``h w = o`` (eq. 6).

    Parameters
    ----------
    sigma : ndarray, shape (d, d), rad^2
    h : ndarray, shape (m, d)
        Observation rows (via-points).
    r : ndarray, shape (m, m)
        Observation covariance.

    Returns
    -------
    gain : ndarray, shape (d, m)
    posterior : ndarray, shape (d, d)
        ``sigma - gain h sigma``, symmetrised.
    """
    sh = sigma @ h.T  # (d, m)
    s_mat = h @ sh + r
    try:
        c_s = cho_factor(0.5 * (s_mat + s_mat.T), lower=True)
    except np.linalg.LinAlgError as exc:
        raise ParameterError(
            "via-points are contradictory or duplicated; give each a positive cov"
        ) from exc
    gain = cho_solve(c_s, sh.T).T
    post = sigma - gain @ sh.T
    return gain, 0.5 * (post + post.T)


def _finite(v: FloatArray, name: str) -> FloatArray:
    """``v`` unchanged, or :class:`ModelError` if it holds NaN or inf."""
    if not np.all(np.isfinite(v)):
        raise ModelError(f"ProMP array {name} holds NaN or inf; refit the model")
    return v


def _weights_from_stats(
    count: float,
    mbar: FloatArray,
    m2: FloatArray,
    prior_mean: FloatArray,
    kappa: float,
    nu: float,
    psi0: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """NIW posterior mean of mu_w and of Sigma_w from the weighted statistics."""
    d = mbar.shape[0]
    mu = (kappa * prior_mean + count * mbar) / (kappa + count)
    dm = mbar - prior_mean
    psi_n = psi0 + m2 + (kappa * count / (kappa + count)) * np.outer(dm, dm)
    sig = psi_n / (nu + count - d - 1)
    return mu, 0.5 * (sig + sig.T)


def _noise_from_stats(
    sse: FloatArray, count: float, prior_var: FloatArray, prior_count: float
) -> FloatArray:
    """Scaled inverse-chi^2 posterior mode-like estimate of the noise variances."""
    return (prior_count * prior_var + sse) / (prior_count + count)


def _check_names(joint_names: Sequence[str]) -> tuple[str, ...]:
    names = tuple(str(j) for j in joint_names)
    if len(names) == 0:
        raise ParameterError("joint_names is empty; name every joint column of q")
    if len(set(names)) != len(names):
        raise ParameterError(f"joint_names has duplicates: {list(names)}; give each joint a "
                             f"unique name")
    return names


def _unpack_demo(
    demo: Sequence[ArrayLike], k: int
) -> tuple[ArrayLike, ArrayLike, ArrayLike | None]:
    if not isinstance(demo, Sequence) or len(demo) not in (2, 3):
        raise DataError(f"demonstration {k} must be a tuple (t, q) or (t, q, qd)")
    return demo[0], demo[1], (demo[2] if len(demo) == 3 else None)


# ----------------------------------------------------------------------------- fit


def fit_promp(
    demos: Sequence[Sequence[ArrayLike]],
    joint_names: Sequence[str],
    n_bases: int = 20,
    *,
    basis_width: float | None = None,
    prior: NIWPrior | None = None,
    max_iter: int = 200,
    tol: float = 1e-6,
) -> ProMP:
    """Fit a ProMP to demonstrations of different durations by EM (eqs. 3-7).

    Parameters
    ----------
    demos : sequence of (t, q) or (t, q, qd)
        ``t`` shape (T_k,) in s, strictly increasing; ``q`` shape (T_k, n) in rad;
        optional ``qd`` shape (T_k, n) in rad/s.  Without ``qd`` velocities are
        ``numpy.gradient(q, t, edge_order=2)`` (second-order central differences).
        Inputs are never modified.
    joint_names : sequence of str, length n
    n_bases : int
        Bases per joint D (>= 2).
    basis_width : float, optional
        Gaussian standard deviation in phase units; default ``0.6 / (D - 1)``.
    prior : NIWPrior, optional
        Hyper-parameters; default ``NIWPrior()`` (see the module docstring).
    max_iter : int
        Maximum EM iterations.
    tol : float
        Stop when ``|LL_new - LL_old| < tol * (1 + |LL|)``.

    Returns
    -------
    ProMP

    Raises
    ------
    ModelError
        Fewer than 2 demonstrations.
    DataError
        NaN/inf, wrong joint count, non-monotonic time, too short a demonstration.
    ParameterError
        ``n_bases < 2``, non-positive width, bad prior or EM settings.
    """
    names = _check_names(joint_names)
    n_j = len(names)
    if not isinstance(n_bases, int | np.integer) or n_bases < 2:
        raise ParameterError(f"n_bases must be an integer >= 2, got {n_bases}; the default is 20")
    n_bases = int(n_bases)
    width = _DEFAULT_WIDTH / (n_bases - 1) if basis_width is None else float(basis_width)
    if not (np.isfinite(width) and width > 0):
        raise ParameterError(f"basis_width must be > 0 (phase units), got {basis_width}")
    if max_iter < 1 or not tol > 0:
        raise ParameterError(f"need max_iter >= 1 and tol > 0, got {max_iter}, {tol}")
    prior = NIWPrior() if prior is None else prior
    d = n_bases * n_j
    prior.validate(d)
    if len(demos) < 2:
        raise ModelError(
            f"fit_promp needs at least 2 demonstrations, got {len(demos)}; record more "
            f"demonstrations"
        )

    stats = []
    for k, demo in enumerate(demos):
        t, q, qd = _unpack_demo(demo, k)
        tt, qq, qdd = _check_traj(t, q, qd, n_j, f"demonstration {k}")
        stats.append(_traj_stats(tt, qq, qdd, n_bases, width))
    st = _stack(stats)
    n_demo = len(stats)
    n_total = float(st["N"].sum())

    # --- initialisation: per-demo ridge fits of the positions
    gp, bp = st["gp"], st["bp"]
    lam = 1e-6 * np.trace(gp, axis1=1, axis2=2) / n_bases
    ridge = np.linalg.solve(
        gp + lam[:, None, None] * np.eye(n_bases), np.swapaxes(bp, 1, 2)
    )  # (K, D, n)
    w_ridge = np.swapaxes(ridge, 1, 2).reshape(n_demo, d)
    wj = np.swapaxes(ridge, 1, 2)  # (K, n, D)
    sse0 = np.empty((n_demo, 2 * n_j))
    for col, g, b in ((0, st["gp"], st["bp"]), (1, st["gv"], st["bv"])):
        sse0[:, col::2] = (
            st["yy"][:, col::2]
            - 2.0 * np.einsum("kid,kid->ki", b, wj)
            + np.einsum("kid,kde,kie->ki", wj, g, wj)
        )
    noise_prior_var = np.tile(np.square(np.asarray(prior.noise_prior_std, dtype=np.float64)), n_j)
    noise = _noise_from_stats(
        np.maximum(sse0, 0.0).sum(axis=0), n_total, noise_prior_var, prior.noise_prior_count
    )

    prior_mean = w_ridge.mean(axis=0) if prior.mean == "ridge" else np.zeros(d)
    nu0 = float(d + 2) if prior.nu0 is None else float(prior.nu0)
    var_w = w_ridge.var(axis=0, ddof=1).reshape(n_j, n_bases).mean(axis=1)  # (n,)
    sig0_diag = np.repeat(np.maximum(prior.scale * var_w, prior.min_weight_std**2), n_bases)
    psi0 = np.diag((nu0 - d - 1) * sig0_diag)
    kappa = float(prior.kappa0)

    mbar = w_ridge.mean(axis=0)
    cen = w_ridge - mbar
    mu, sigma = _weights_from_stats(float(n_demo), mbar, cen.T @ cen, prior_mean, kappa, nu0, psi0)

    # --- EM
    ll_old = -np.inf
    converged = False
    it = 0
    e: dict[str, FloatArray] = {}
    for it in range(1, max_iter + 1):  # noqa: B007 - `it` is reported after the loop
        e = _estep(st, mu, sigma, noise)
        ll = float(e["loglik"].sum())
        mbar = e["m"].mean(axis=0)
        cen = e["m"] - mbar
        m2 = cen.T @ cen + e["S_sum"]
        mu, sigma = _weights_from_stats(float(n_demo), mbar, m2, prior_mean, kappa, nu0, psi0)
        noise = _noise_from_stats(
            e["sse"].sum(axis=0), n_total, noise_prior_var, prior.noise_prior_count
        )
        if abs(ll - ll_old) < tol * (1.0 + abs(ll)):
            converged = True
            break
        ll_old = ll

    durations = np.array([s.duration for s in stats])
    dur_mean = float(durations.mean())
    dur_m2 = float(np.sum((durations - dur_mean) ** 2))
    return ProMP(
        joint_names=names,
        n_bases=n_bases,
        basis_width=width,
        mu_w=mu,
        Sigma_w=sigma,
        noise_var=noise,
        duration_mean=dur_mean,
        duration_std=_duration_std(dur_m2, float(n_demo)),
        n_trajectories=n_demo,
        stat_count=float(n_demo),
        stat_mean=mbar,
        stat_scatter=0.5 * (m2 + m2.T),
        noise_sse=e["sse"].sum(axis=0),
        noise_count=n_total,
        duration_m2=dur_m2,
        prior_mean=prior_mean,
        prior_kappa=kappa,
        prior_nu=nu0,
        prior_psi=psi0,
        noise_prior_var=noise_prior_var,
        noise_prior_count=float(prior.noise_prior_count),
        em_iterations=it,
        em_converged=converged,
    )


def _duration_std(m2: float, count: float) -> float:
    """Frequency-weighted sample std (ddof=1); population std if count <= 1."""
    if count <= 0:
        return 0.0
    return math.sqrt(max(m2, 0.0) / (count - 1.0 if count > 1.0 else count))


# -------------------------------------------------------------------------- update


def update_promp(
    model: ProMP,
    t: ArrayLike,
    q: ArrayLike,
    qd: ArrayLike | None = None,
    *,
    weight: float = 1.0,
    forgetting: float = 1.0,
    update_noise: bool = True,
    duration: float | None = None,
    band_width: str = "fitted",
) -> ProMP:
    """Add one trajectory (e.g. a patient session) to the model, incrementally.

    One E-step for the new trajectory under the current model, then the recursive
    NIW update of the module docstring: ``mu_w^(k) <- mu_w^(k+1)``,
    ``Sigma_w^(k) <- Sigma_w^(k+1)`` (paper, end of section III).  The cost depends on
    D, n and the trajectory length only, not on how many trajectories were seen.

    Parameters
    ----------
    model : ProMP
    t : array_like, shape (T,), s
    q : array_like, shape (T, n), rad
    qd : array_like, shape (T, n), rad/s, optional
        Default: numerical derivative of q.
    weight : float
        omega > 0, the trajectory counts as ``omega`` demonstrations.  With
        ``n_0`` effective demonstrations the mean moves ``omega / (n_0 + omega)`` of
        the way to it; see :func:`updates_needed`.
    forgetting : float
        lambda in (0, 1]; the old data statistics are multiplied by it first, so the
        effective count tends to ``omega / (1 - lambda)``.
    update_noise : bool
        Also update Sigma_y with the trajectory's residuals.
    duration : float, s, optional
        The movement's duration (default ``t[-1] - t[0]``): phase ``z = (t - t0) /
        duration``; it also enters the duration statistics.  Longer than the samples'
        span, the trajectory is partial (observed on ``z <= (t[-1] - t0) / duration``):
        the E-step's posterior of the weights whose bases lie beyond follows the observed
        ones through ``Sigma_w``'s correlations (as conditioning does, eq. 6); with
        uncorrelated weights they keep the model's mean.  See :func:`estimate_time_scale`.
    band_width : {"fitted", "updated"}
        ``"fitted"``: the safe band (:meth:`ProMP.band`) keeps the input model's width
        (``band_Sigma_w``, ``band_noise_var`` are carried on, or set to the input's
        ``Sigma_w``, ``noise_var`` if unset: for a model from :func:`fit_promp`, the
        demonstrations' spread); ``"updated"``: the band follows the updated ``Sigma_w``
        (both unset). Module docstring.

    Returns
    -------
    ProMP
        A new model; ``model`` is unchanged.
    """
    if not (np.isfinite(weight) and weight > 0):
        raise ParameterError(f"update weight must be > 0, got {weight}; 1 = one more demonstration")
    if not (np.isfinite(forgetting) and 0 < forgetting <= 1):
        raise ParameterError(f"forgetting factor must be in (0, 1], got {forgetting}; 1 = no "
                             f"forgetting")
    check_band_width(band_width)
    tt, qq, qdd = _check_traj(t, q, qd, model.n_joints, "update trajectory")
    if duration is not None:
        duration = float(duration)
        span = float(tt[-1] - tt[0])
        if not (math.isfinite(duration) and duration >= span * (1.0 - 1e-9) and span > 0):
            raise ParameterError(f"update duration must be >= the trajectory's span "
                                 f"{span:.6g} s, got {duration}; omit it to use the span")
    ts = _traj_stats(tt, qq, qdd, model.n_bases, model.basis_width, duration)
    e = _estep(_stack([ts]), model.mu_w, model.Sigma_w, model.noise_var)
    m, s_post, sse = e["m"][0], e["S_sum"], e["sse"][0]

    lam, om = float(forgetting), float(weight)
    k_old = lam * model.stat_count
    k_new = k_old + om
    delta = m - model.stat_mean
    mbar = model.stat_mean + (om / k_new) * delta
    m2 = lam * model.stat_scatter + om * s_post + (om * k_old / k_new) * np.outer(delta, delta)
    m2 = 0.5 * (m2 + m2.T)
    mu, sigma = _weights_from_stats(
        k_new, mbar, m2, model.prior_mean, model.prior_kappa, model.prior_nu, model.prior_psi
    )
    try:
        np.linalg.cholesky(sigma)
    except np.linalg.LinAlgError as exc:
        raise ModelError(
            "the update made Sigma_w indefinite; use a forgetting factor closer to 1"
        ) from exc

    noise_sse, noise_count, noise = model.noise_sse, model.noise_count, model.noise_var
    if update_noise:
        noise_sse = lam * model.noise_sse + om * sse
        noise_count = lam * model.noise_count + om * ts.n_samples
        noise = _noise_from_stats(
            noise_sse, noise_count, model.noise_prior_var, model.noise_prior_count
        )

    if band_width == "fitted":  # the band keeps the width of the model first updated
        band_sig = model.Sigma_w if model.band_Sigma_w is None else model.band_Sigma_w
        band_noise = model.noise_var if model.band_noise_var is None else model.band_noise_var
    else:
        band_sig = band_noise = None
    d_delta = ts.duration - model.duration_mean
    dur_mean = model.duration_mean + (om / k_new) * d_delta
    dur_m2 = lam * model.duration_m2 + (om * k_old / k_new) * d_delta**2
    return replace(
        model,
        mu_w=mu,
        Sigma_w=sigma,
        noise_var=noise,
        duration_mean=dur_mean,
        duration_std=_duration_std(dur_m2, k_new),
        n_trajectories=model.n_trajectories + 1,
        stat_count=k_new,
        stat_mean=mbar,
        stat_scatter=m2,
        noise_sse=noise_sse,
        noise_count=noise_count,
        duration_m2=dur_m2,
        band_Sigma_w=band_sig,
        band_noise_var=band_noise,
        _chol=None,
    )


def check_band_width(band_width: str) -> None:
    """Raise :class:`ParameterError` unless ``band_width`` is one of :data:`BAND_WIDTHS`."""
    if band_width not in BAND_WIDTHS:
        raise ParameterError(f"--band-width must be one of {', '.join(BAND_WIDTHS)}, not "
                             f"{band_width!r} (fitted: the safe band keeps the input "
                             "model's width, for a fitted model the demonstrations' spread; "
                             "updated: it follows the updated Sigma_w)")


def updates_needed(
    gap0: float,
    gap_target: float,
    n0: float = 8.0,
    weight: float = 1.0,
    forgetting: float = 1.0,
    beta: float = 1.0,
    max_updates: int = 100_000,
) -> int:
    """Number of updates for the mean's gap to fall from ``gap0`` to ``gap_target``.

    Evaluates ``n_j = lambda n_{j-1} + omega``, ``g_k = g_0 (prod_j (1 - omega/n_j))^beta``
    (module docstring).  ``beta`` is the fraction of the way the patient ends up
    following the plan (docs/design.md, section 'Individualization update'); ``beta = 1``
    is a fixed target.

    Parameters
    ----------
    gap0, gap_target : float
        Initial and wanted gap (any unit, e.g. deg), ``gap0 > gap_target > 0``.
    n0 : float
        Effective number of demonstrations before the first update.
    weight, forgetting : float
        As in :func:`update_promp`.
    beta : float
        Exponent in (0, 1].
    max_updates : int
        Give up after this many (returns ``max_updates``).

    Returns
    -------
    int
    """
    if not (gap0 > 0 and gap_target > 0 and n0 > 0 and weight > 0 and beta > 0
            and 0 < forgetting <= 1):
        raise ParameterError("updates_needed needs positive gaps, n0, weight, beta and "
                             "forgetting in (0, 1]")
    if gap_target >= gap0:
        return 0
    log_ratio = math.log(gap_target / gap0)
    n, acc = float(n0), 0.0
    for k in range(1, max_updates + 1):
        n = forgetting * n + weight
        acc += beta * math.log(max(1.0 - weight / n, 1e-300))
        if acc <= log_ratio:
            return k
    return max_updates


# --------------------------------------------------------------------------- RMSE


def rmse_deg(model: ProMP, t: ArrayLike, q: ArrayLike) -> FloatArray:
    """Per-joint RMSE in degrees between the model's mean and a trajectory, by phase.

    The mean is time-scaled to the trajectory's own duration (``z = (t - t0) / (t[-1] - t0)``).

    Parameters
    ----------
    model : ProMP
    t : array_like, shape (T,), s
    q : array_like, shape (T, n), rad

    Returns
    -------
    ndarray, shape (n,), deg
    """
    tt, qq, _ = _check_traj(t, q, None, model.n_joints, "trajectory")
    z = (tt - tt[0]) / (tt[-1] - tt[0])
    q_mean, _ = model.mean_trajectory(z=z)
    return np.degrees(np.sqrt(np.mean((q_mean - qq) ** 2, axis=0)))


def planned_samples(t_ref: ArrayLike, phase: ArrayLike) -> NDArray[np.bool_]:
    """The samples of a session repetition that belong to its planned movement.

    The stop rule's RMSE (``update-promp``, ``iterate``) and the session summary's (Fig.
    10) are both taken on these: the reference clock advances (a safe hold stops it; the
    first sample counts) and the phase is at most 1 (not the settling time after it).

    Parameters
    ----------
    t_ref : array_like, shape (T,), s
        The reference clock of each sample.
    phase : array_like, shape (T,)
        ``t_ref / duration`` of the plan.

    Returns
    -------
    ndarray of bool, shape (T,)
    """
    return clock_running(t_ref) & (np.asarray(phase, dtype=float) <= 1.0 + 1e-9)


def clock_running(t_ref: ArrayLike) -> NDArray[np.bool_]:
    """Samples at which a session's reference clock advanced (the first one counts; a safe
    hold stops the clock), bool, shape (T,), for ``t_ref`` shape (T,), s."""
    tr = np.asarray(t_ref, dtype=float)
    moving = np.ones(tr.shape[0], dtype=bool)
    moving[1:] = np.diff(tr) > 1e-9
    return moving


# --------------------------------------------------------------------- time scaling


#: Least motion (the largest joint's range over its range in the model's mean) for an
#: informative time scale.
MIN_TIME_SCALE_MOTION = 0.25


@dataclass(frozen=True)
class TimeScale:
    """Result of :func:`estimate_time_scale`.

    Attributes
    ----------
    alpha : float
        Time scale of the trajectory relative to the model's mean duration (1.2 = the
        movement takes 20 % longer).
    duration : float, s
        ``alpha * duration_mean``.
    cost, cost_at_1 : float
        The shape mismatch ``J`` of :func:`estimate_time_scale` (0 = the trajectory is an
        offset and scaled copy of the time-scaled mean) at ``alpha`` and at 1.
    at_bound : bool
        The minimum lies on a bound of the search: the trajectory is slower or faster
        than the search allows, or the cost is flat (nothing to align).
    motion : float
        The largest ``ptp(q_i) / ptp(mu_i)`` over the joints (``ptp(mu_i)`` floored at
        1 deg): how much of the model's motion the trajectory shows.
    informative : bool
        Property: see :attr:`informative`.
    """

    alpha: float
    duration: float
    cost: float
    cost_at_1: float
    at_bound: bool
    motion: float

    @property
    def informative(self) -> bool:
        """Worth using: inside the search bounds, on a trajectory that moved (some joint
        covers at least ``MIN_TIME_SCALE_MOTION``, a quarter, of its range in the model's
        mean).  A motionless or noise-only trajectory has a flat cost whose minimum is
        arbitrary (0.67, a bound, for a patient held still; 0.835 for noise alone, 0.1 %
        better than 1)."""
        return (not self.at_bound) and self.motion >= MIN_TIME_SCALE_MOTION


def estimate_time_scale(
    model: ProMP,
    t: ArrayLike,
    q: ArrayLike,
    *,
    bounds: tuple[float, float] = (0.67, 1.5),
    step: float = 0.005,
    max_samples: int = 2000,
) -> TimeScale:
    """Time scale that best aligns a (possibly truncated) trajectory with the model's mean.

    A ProMP models the position profile over the phase ``z = t / duration`` (eqs. 3-4);
    the duration of a new movement is estimated by a search over the time scale
    ``alpha`` of the mean (phase estimation, as for ProMPs in human-robot interaction).
    The match is invariant to each joint's offset and gain, because a patient moves
    the same phases with another range (a smaller elbow flexion, a lower arm): per
    joint ``i`` the mean ``m_i(t) = mu_i(min(t / (alpha D), 1))`` is fitted to
    ``q_i(t)`` by ``a_i + b_i m_i(t)`` (least squares, ``b_i > 0``: a joint whose best
    gain would be negative is not explained at all) and::

        J(alpha) = (1 / n) sum_i SSres_i / (SStot_i + T eps^2),   eps = 0.5 deg

    (``SStot_i`` the spread of ``q_i`` about its mean: each joint counts by how well its
    shape is explained; a joint that hardly moves adds little).  Matching the angles
    themselves instead lets the shape difference pose as a time scale: on a weak-
    shoulder patient (half the J1 range) it found 0.77 and, fed back through the
    updates, shortened the plan from 5.4 to 3.4 s (docs/decisions.md, "Time scale
    invariant to offset and gain").  ``mu`` is held at its end
    after phase 1, so a trajectory that lasts longer than ``alpha D`` is compared with
    the rest pose; samples may end before ``alpha D`` (a session that stopped while the
    patient was still moving): only the observed part is compared.  Grid search on
    ``bounds`` with ``step``, refined by a parabola through the best grid point and its
    neighbours.

    Parameters
    ----------
    model : ProMP
    t : array_like, shape (T,), s
        From the movement start (``t - t[0]`` is used).
    q : array_like, shape (T, n), rad
    bounds : tuple of float
        Search interval of ``alpha`` (``0 < lo < 1 < hi``).
    step : float
        Grid step of ``alpha``.
    max_samples : int
        The trajectory is thinned to at most this many samples.

    Returns
    -------
    TimeScale
    """
    lo, hi = (float(b) for b in bounds)
    if not (0 < lo < 1 < hi and math.isfinite(hi)):
        raise ParameterError(f"time-scale bounds must satisfy 0 < lo < 1 < hi, got {bounds}")
    if not (0 < step <= 0.1 * (hi - lo)):
        raise ParameterError(f"time-scale step must be in (0, (hi - lo) / 10], got {step}")
    tt, qq, _ = _check_traj(t, q, None, model.n_joints, "trajectory")
    stride = max(1, -(-tt.shape[0] // max(int(max_samples), 3)))
    tt, qq = tt[::stride] - tt[0], qq[::stride]
    d_mean = float(model.duration_mean)
    qc = qq - qq.mean(axis=0)
    ss_q = np.einsum("ti,ti->i", qc, qc)  # (n,)
    denom = ss_q + tt.shape[0] * math.radians(0.5) ** 2

    def cost(alpha: float) -> float:
        mc = model.mean_trajectory(z=np.minimum(tt / (alpha * d_mean), 1.0))[0]
        mc -= mc.mean(axis=0)
        ss_m = np.einsum("ti,ti->i", mc, mc)
        cross = np.einsum("ti,ti->i", qc, mc)
        # only a positive gain explains a joint (a mirrored motion is no match)
        explained = np.where((ss_m > 1e-300) & (cross > 0.0),
                             cross**2 / np.maximum(ss_m, 1e-300), 0.0)
        return float(np.mean((ss_q - explained) / denom))

    grid = np.arange(lo, hi + 0.5 * step, step)
    c = np.array([cost(a) for a in grid])
    i = int(np.argmin(c))
    alpha = float(grid[i])
    if 0 < i < grid.size - 1:
        c0, c1, c2 = c[i - 1], c[i], c[i + 1]
        den = c0 - 2.0 * c1 + c2
        if den > 0:
            alpha += 0.5 * step * (c0 - c2) / den
    alpha = float(alpha)
    mean_range = np.maximum(np.ptp(model.mean_trajectory(z=np.linspace(0.0, 1.0, 201))[0],
                                   axis=0), math.radians(1.0))
    motion = float(np.max(np.ptp(qq, axis=0) / mean_range))
    return TimeScale(alpha=alpha, duration=alpha * d_mean, cost=cost(alpha),
                     cost_at_1=cost(1.0), at_bound=i in (0, grid.size - 1), motion=motion)
