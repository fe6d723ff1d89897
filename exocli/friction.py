"""Cable-drive disturbance model (paper eq. 14), plain numpy.

``F(q') = (a + b |q'| + c q'^2) sgn(q')`` per joint, read as the Taylor expansion of a
Stribeck curve in ``|q'|`` (docs/design.md, section 'Friction model and sign convention'),
with a smooth sign ``sgn(v) ~ tanh(v / eps)``. The disturbance opposes motion: ``tau_f = -F(q')``.

Linear in the parameters: ``F = Y(q') psi`` with the per-joint regressor row
``Y_i = [sgn(q'_i), q'_i, q'_i |q'_i|]`` and ``psi_i = (a_i, b_i, c_i)``
(note ``b |v| sgn(v) = b v`` and ``c v^2 sgn(v) = c v |v|`` for the exact sign).

Laws (plain Python on the hot path; the default one vectorises its windows per block):

- :class:`PredictionErrorFrictionLaw` -- DEFAULT of
  :func:`exocli.sim.identification.identify_friction`. Least squares on the torque residual
  ``F = tau_sea - ID(q, q', q'')`` (centred Savitzky-Golay windows of the encoder and the
  SEA torque), on smooth sliding windows only (a residual test against the encoder noise
  floor keeps stick-slip jumps and stuck phases out). It does not learn through the
  tracking loop, so it is insensitive to the negative damping of a falling Stribeck curve.
  On the default plant (sensor noise on, 18 s to convergence; ``python
  benchmarks/bench_identify.py --duration 45``): curve RMS error
  J1 0.02 %, J2 0.2 %, J4 0.9 % (Table II dip; seeds 0-4: 0.9-1.0 %); four other truths
  (slopes -25..+2) within 1.3 % on every joint in 13.5-27 s (see
  ``tests/test_friction_identification.py``).
- :class:`AdaptiveFrictionLaw` -- the paper's gradient law (eq. 15), ``Gamma = gain_scale
  diag(1, 0.5, 0.5)``, default gain_scale 10 (paper: 1). Learns from the tracking error ``s``
  only: J1/J2 within 5 % in 45-60 s, J4 (dip) 44 % after 45 s (``bench_identify.py
  --duration 45 --law gradient``).
- :class:`RecursiveLeastSquaresFrictionLaw` -- eq. 15 with a least-squares gain.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


def regressor(qd: np.ndarray, eps: float) -> np.ndarray:
    """Per-joint friction regressor (eq. 14).

    Parameters
    ----------
    qd : ndarray, shape (..., n), rad/s
    eps : float, rad/s

    Returns
    -------
    Y : ndarray, shape (..., n, 3)
        Row i is ``[sgn(qd_i), sgn(qd_i) |qd_i|, sgn(qd_i) qd_i^2]`` with the smooth sign,
        so that ``F_i = Y[i] @ psi[i]`` for ``psi`` of shape (n, 3).
    """
    qd = np.asarray(qd, dtype=float)
    s = np.tanh(qd * (1.0 / eps))  # the argument of the plain-float rows (_row_l)
    a = np.abs(qd)
    return np.stack([s, s * a, s * a * a], axis=-1)


def friction_curve(qd: np.ndarray, params: np.ndarray, eps: float) -> np.ndarray:
    """Friction curve ``F(qd) = (a + b|qd| + c qd^2) tanh(qd/eps)`` (eq. 14).

    Parameters
    ----------
    qd : ndarray, shape (n,), rad/s
    params : ndarray, shape (n, 3)
        ``(a, b, c)`` per joint, units Nm, Nm s/rad, Nm s^2/rad^2.
    eps : float, rad/s

    Returns
    -------
    F : ndarray, shape (n,), Nm
    """
    qd = np.asarray(qd, dtype=float)
    p = np.asarray(params, dtype=float)
    a = np.abs(qd)
    return (p[..., 0] + p[..., 1] * a + p[..., 2] * a * a) * np.tanh(qd / eps)


def friction_curve_l(qd: Sequence[float], rows: Sequence[Sequence[float]],
                     eps: float) -> list[float]:
    """:func:`friction_curve` on plain floats (same numbers up to round-off).

    For the 1 kHz loop, which holds the velocities as a list: 6x faster than
    :func:`friction_curve` with its list-to-array conversions (3 joints; ``python
    benchmarks/bench_friction.py``).

    Parameters
    ----------
    qd : sequence of n float, rad/s
    rows : sequence of n ``(a, b, c)``
    eps : float, rad/s

    Returns
    -------
    list of n float, Nm
    """
    inv = 1.0 / eps
    n = len(qd)
    out = [0.0] * n
    for i in range(n):
        v = qd[i]
        a, b, c = rows[i]
        av = abs(v)
        out[i] = (a + b * av + c * av * av) * math.tanh(v * inv)
    return out


class FrictionCurve(Protocol):
    """What the controllers and the observer need of a friction model: ``F_hat(qd)``.

    :class:`FrictionModel` and the laws below have it (and the faster ``curve_l``).
    """

    def curve(self, qd: np.ndarray) -> np.ndarray:
        """``F_hat(qd)``, shape (n,), Nm, for ``qd`` of shape (n,), rad/s."""
        ...


def friction_curve_of(fm: FrictionCurve, qd: list[float]) -> list[float]:
    """``F_hat(qd)`` of a friction model on plain lists: its ``curve_l`` when it has one.

    Parameters
    ----------
    fm : FrictionCurve
        :class:`FrictionModel`, a law, or any object with ``curve(qd)``.
    qd : list of n float, rad/s

    Returns
    -------
    list of n float, Nm
    """
    fast = getattr(fm, "curve_l", None)
    if fast is not None:
        return fast(qd)
    return np.asarray(fm.curve(np.array(qd)), dtype=float).tolist()


@dataclass
class FrictionModel:
    """A friction model for named joints.

    Attributes
    ----------
    names : tuple of str, length n
    params : ndarray, shape (n, 3)
        ``(a, b, c)`` per joint.
    eps : float, rad/s
        Smooth-sign width.
    """

    names: Sequence[str]
    params: np.ndarray
    eps: float = 0.01
    _key: bytes = field(default=b"", init=False, repr=False, compare=False)
    _rows: list = field(default_factory=list, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.names = tuple(self.names)
        self.params = np.array(self.params, dtype=float).reshape(len(self.names), 3)

    def curve_l(self, qd: Sequence[float]) -> list[float]:
        """``F(qd)`` on plain floats; follows later edits of ``params``.

        For the 1 kHz loop: 5x faster than :meth:`curve` with its list-to-array conversions
        (3 joints; ``python benchmarks/bench_friction.py``).
        """
        p = self.params
        key = p.tobytes()
        if key != self._key:
            self._rows = [tuple(r) for r in np.asarray(p, dtype=float).tolist()]
            self._key = key
        return friction_curve_l(qd, self._rows, self.eps)

    def curve(self, qd: np.ndarray) -> np.ndarray:
        """``F(qd)``, shape (n,), Nm."""
        return friction_curve(qd, self.params, self.eps)

    def torque(self, qd: np.ndarray) -> np.ndarray:
        """``tau_f = -F(qd)``, shape (n,), Nm (the observer's interface, ``tau_f_hat``)."""
        return -friction_curve(qd, self.params, self.eps)


# --------------------------------------------------------------------------- adaptive laws


def _check_laws(names: Sequence[str], gamma: Sequence[float], alpha: float, eps: float,
                gain_scale: float) -> None:
    from exocli.errors import ParameterError

    if len(tuple(names)) == 0:
        raise ParameterError("friction law needs at least one joint name")
    if len(tuple(gamma)) != 3 or any(not (g > 0 and math.isfinite(g)) for g in gamma):
        raise ParameterError(f"gamma must be 3 positive numbers (a, b, c), got {gamma!r}")
    for key, v in (("alpha", alpha), ("eps", eps), ("gain_scale", gain_scale)):
        if not (v > 0 and math.isfinite(v)):
            raise ParameterError(f"{key} must be a positive finite number, got {v!r}")


def _row_l(v: float, inv_eps: float) -> tuple[float, float, float]:
    """Regressor row ``[sgn(v), sgn(v) |v|, sgn(v) v^2]`` (smooth sign, eq. 14) of one joint.

    :func:`regressor` on a plain float, for the gradient laws' per-tick update: their
    ``update_l`` is 11x faster than the same step with the numpy regressor
    (``python benchmarks/bench_friction.py``, 3 joints).
    """
    s = math.tanh(v * inv_eps)
    av = abs(v)
    y1 = s * av
    return s, y1, y1 * av


class _LawEstimate:
    """The estimate ``psi_hat`` the laws below share, held as plain-float rows, and its
    read-outs (the laws are dataclasses; this base holds no fields of theirs)."""

    names: Sequence[str]
    eps: float
    psi0: np.ndarray | None
    _psi: list[list[float]]
    _inv_eps: float

    @property
    def n(self) -> int:
        """Number of joints."""
        return len(self.names)

    def _reset_psi(self, psi0: np.ndarray | None) -> None:
        """``psi_hat`` from ``psi0`` (default: the constructor's ``psi0`` or zeros)."""
        p = self.psi0 if psi0 is None else psi0
        p = np.zeros((self.n, 3)) if p is None else np.asarray(p, dtype=float)
        if p.shape != (self.n, 3) or not np.all(np.isfinite(p)):
            from exocli.errors import ParameterError

            raise ParameterError(f"psi0 must be a finite ({self.n}, 3) array, got {p.shape}")
        self._psi = p.tolist()
        self._inv_eps = 1.0 / self.eps

    @property
    def psi(self) -> np.ndarray:
        """Current estimate, shape (n, 3)."""
        return np.array(self._psi)

    def update_l(self, q: Sequence[float], qd: Sequence[float], q_f: Sequence[float],
                 qd_f: Sequence[float], dt: float) -> list[list[float]]:
        """One step of the law on plain floats; returns the internal rows."""
        raise NotImplementedError

    def update(self, q: np.ndarray, qd: np.ndarray, q_f: np.ndarray, qd_f: np.ndarray,
               dt: float) -> np.ndarray:
        """One step of eq. 15 (our sign).

        Parameters
        ----------
        q, qd : ndarray, shape (n,), rad, rad/s
            Measured joint position and (filtered) velocity.
        q_f, qd_f : ndarray, shape (n,), rad, rad/s
            Desired (persistently exciting) trajectory and its velocity.
        dt : float, s
            Step.

        Returns
        -------
        psi_hat : ndarray, shape (n, 3)
        """
        a = [np.asarray(x, dtype=float).ravel().tolist() for x in (q, qd, q_f, qd_f)]
        self.update_l(a[0], a[1], a[2], a[3], float(dt))
        return self.psi

    def curve_l(self, qd: Sequence[float]) -> list[float]:
        """Estimated friction curve ``F_hat(qd) = Y(qd) psi_hat`` on plain floats, Nm."""
        return friction_curve_l(qd, self._psi, self.eps)

    def curve(self, qd: np.ndarray) -> np.ndarray:
        """Estimated friction curve ``F_hat(qd)``, shape (n,) (or (..., n)), Nm."""
        return friction_curve(qd, self.psi, self.eps)

    def model(self) -> FrictionModel:
        """The current estimate as a :class:`FrictionModel`."""
        return FrictionModel(self.names, self.psi, self.eps)


def _gains(n: int, p0: float) -> list[list[list[float]]]:
    """``P = p0 I`` per joint, as plain-float 3x3 rows."""
    p0 = float(p0)
    return [[[p0, 0.0, 0.0], [0.0, p0, 0.0], [0.0, 0.0, p0]] for _ in range(n)]


@dataclass
class AdaptiveFrictionLaw(_LawEstimate):
    """The paper's disturbance-learning law (eq. 15), with our sign convention.

    Paper, eq. 15::

        psi_hat' = Gamma Y^T(q') [q' - q_f' + alpha (q - q_f)]

    **Sign.** Here the disturbance is ``tau_f = -Y psi`` with a positive, Table-II-like ``psi``
    (docs/design.md, section 'Friction model and sign convention'), i.e. ``psi_paper = -psi_ours``.
    With the tracking error ``s = e' + alpha e`` (``e = q - q_f``) and a controller that compensates
    ``+Y psi_hat`` (:class:`exocli.control.TrackingController`), the link closes as
    ``M s' + C s = -K_s s + Y (psi_hat - psi)``. ``V = s^T M s / 2 + psi~^T Gamma^-1 psi~ / 2``
    (``psi~ = psi_hat - psi``) gives ``V' = -s^T K_s s + psi~^T (Y^T s + Gamma^-1 psi_hat')``,
    so the law that makes ``V' <= 0`` (and ``psi_hat -> psi`` under persistent excitation) is
    ::

        psi_hat' = -Gamma Y^T(q_f') [q' - q_f' + alpha (q - q_f)]        (eq. 15, our sign)

    A lagging joint (``q' < q_f'`` while ``q_f' > 0``) has ``s < 0`` and ``Y > 0``, so its
    ``psi_hat`` grows: more friction compensation.

    **Regressor on the desired velocity.** ``Y`` is evaluated on ``q_f'`` (noise-free, known
    in advance) instead of the encoder's ``q'``: near zero speed the smooth sign of a noisy
    sensed velocity flips randomly and drives the estimate. Being
    noise-free, ``q_f'`` affords a sharp sign (``eps`` = 0.01 rad/s).

    **Gains.** ``Gamma = gain_scale * diag(gamma)``. The paper's ``Gamma = diag(1, 0.5,
    0.5)`` is ``gain_scale = 1``; it barely moves the estimates in minutes. On this plant
    ``K_s = 20`` makes the SEA loop chatter and the default tracking gain is ``K_s = 5``
    (see :mod:`exocli.sim.identification`), with which ``gain_scale = 100`` diverges within
    30 s and ``gain_scale = 10`` brings the J1/J2 curves within 3 % in 60 s simulated
    (``exo identify-friction PROMP --law gradient --gain-scale G --duration 60``;
    docs/decisions.md, "Disturbance learning: the default law"). Default: 10. Too large a gain
    makes the estimate wander along the poorly separated b/c direction.

    Parameters
    ----------
    names : sequence of str, length n
        Joint names.
    alpha : float, 1/s
        Error-filter constant of ``s = e' + alpha e`` (paper: 10).
    gamma : tuple of 3 float
        Per-parameter gains for (a, b, c) (paper: 1, 0.5, 0.5).
    gain_scale : float
        Multiplies ``gamma`` (default 10, see above).
    eps : float, rad/s
        Smooth-sign width of the regressor.
    psi0 : ndarray, shape (n, 3), optional
        Initial estimate (default zeros).

    Attributes
    ----------
    psi : ndarray, shape (n, 3)
        Current estimate ``(a, b, c)`` per joint (a copy).
    """

    names: Sequence[str]
    alpha: float = 10.0
    gamma: tuple[float, float, float] = (1.0, 0.5, 0.5)
    gain_scale: float = 10.0
    eps: float = 0.01
    psi0: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.names = tuple(self.names)
        self.gamma = tuple(float(g) for g in self.gamma)  # type: ignore[assignment]
        _check_laws(self.names, self.gamma, self.alpha, self.eps, self.gain_scale)
        self.reset()

    def reset(self, psi0: np.ndarray | None = None) -> None:
        """Restart from ``psi0`` (default: the constructor's ``psi0`` or zeros), shape (n, 3)."""
        self._reset_psi(psi0)

    def update_l(self, q: Sequence[float], qd: Sequence[float], q_f: Sequence[float],
                 qd_f: Sequence[float], dt: float) -> list[list[float]]:
        """One explicit-Euler step of eq. 15 (our sign) on plain floats (hot path: 11x
        faster than the step with the numpy :func:`regressor`, ``python
        benchmarks/bench_friction.py``).

        Returns the internal rows ``[[a, b, c], ...]`` (do not modify).
        """
        al = self.alpha
        k = self.gain_scale * dt
        g0, g1, g2 = self.gamma[0] * k, self.gamma[1] * k, self.gamma[2] * k
        inv = self._inv_eps
        psi = self._psi
        for i in range(len(psi)):
            v = qd_f[i]
            s = (qd[i] - v) + al * (q[i] - q_f[i])  # s = e' + alpha e
            y0, y1, y2 = _row_l(v, inv)
            r = psi[i]
            r[0] -= g0 * y0 * s  # psi_hat' = -Gamma Y^T(q_f') s   (eq. 15, our sign)
            r[1] -= g1 * y1 * s
            r[2] -= g2 * y2 * s
        return psi


@dataclass
class RecursiveLeastSquaresFrictionLaw(_LawEstimate):
    """Eq. 15 with a least-squares gain matrix and exponential forgetting (faster option).

    Same error signal and sign as :class:`AdaptiveFrictionLaw`, but the constant
    ``Gamma`` is replaced per joint by a 3x3 gain ``P`` that whitens the regressor (the
    continuous-time "tracking-error RLS" of Slotine & Li, sec. 8.7)::

        psi_hat' = -P Y^T(q_f') s,          s = q' - q_f' + alpha (q - q_f)
        (P^-1)'  = -lambda P^-1 + Y^T Y / kappa

    With the tracking loop ``s ~ Y psi~ / K_s`` (quasi-static), ``kappa = K_s`` makes every
    parameter direction, including the poorly excited b/c trade-off, converge at about the
    forgetting rate ``lambda``. Forgetting is stopped while ``trace(P) > p_max``
    (no wind-up at rest). Discretised with the Sherman-Morrison rank-1 update.

    Parameters
    ----------
    names : sequence of str, length n
    alpha : float, 1/s
        Error-filter constant (paper: 10).
    forgetting : float, 1/s
        lambda; the convergence rate (default 0.1/s: time constant 10 s).
    kappa : float, Nm s/rad
        Normalisation; set it to the tracking feedback gain ``K_s`` (default 20).
    p0 : float
        Initial ``P = p0 I``.
    p_max : float
        Bound on ``trace(P)`` per joint.
    eps : float, rad/s
        Smooth-sign width of the regressor.
    psi0 : ndarray, shape (n, 3), optional
    """

    names: Sequence[str]
    alpha: float = 10.0
    forgetting: float = 0.1
    kappa: float = 20.0
    p0: float = 100.0
    p_max: float = 1000.0
    eps: float = 0.01
    psi0: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.names = tuple(self.names)
        _check_laws(self.names, (1.0, 1.0, 1.0), self.alpha, self.eps, self.kappa)
        from exocli.errors import ParameterError

        for key, v in (("forgetting", self.forgetting), ("p0", self.p0), ("p_max", self.p_max)):
            if not (v >= 0 and math.isfinite(v)) or (key != "forgetting" and v <= 0):
                raise ParameterError(f"{key} must be a positive finite number, got {v!r}")
        self.reset()

    def reset(self, psi0: np.ndarray | None = None) -> None:
        """Restart from ``psi0`` (default constructor's / zeros) with ``P = p0 I``."""
        self._reset_psi(psi0)
        self._P = _gains(self.n, self.p0)

    def update_l(self, q: Sequence[float], qd: Sequence[float], q_f: Sequence[float],
                 qd_f: Sequence[float], dt: float) -> list[list[float]]:
        """One step of the law on plain floats (hot path); returns the internal rows."""
        al = self.alpha
        inv = self._inv_eps
        w = dt / self.kappa
        grow = 1.0 / (1.0 - self.forgetting * dt)
        pmax = self.p_max
        for i in range(len(self._psi)):
            v = qd_f[i]
            s = (qd[i] - v) + al * (q[i] - q_f[i])
            y = _row_l(v, inv)
            P = self._P[i]
            if P[0][0] + P[1][1] + P[2][2] < pmax:  # forgetting: P <- P / (1 - lambda dt)
                for r in P:
                    r[0] *= grow
                    r[1] *= grow
                    r[2] *= grow
            py = [r[0] * y[0] + r[1] * y[1] + r[2] * y[2] for r in P]  # P y (P symmetric)
            den = 1.0 + w * (y[0] * py[0] + y[1] * py[1] + y[2] * py[2])
            f = w / den
            for a in range(3):
                ra = P[a]
                pa = py[a] * f
                ra[0] -= pa * py[0]
                ra[1] -= pa * py[1]
                ra[2] -= pa * py[2]
            # psi_hat' = -P Y^T s with the updated P (eq. 15, our sign, RLS gain)
            r = self._psi[i]
            k = dt * s
            r[0] -= k * (P[0][0] * y[0] + P[0][1] * y[1] + P[0][2] * y[2])
            r[1] -= k * (P[1][0] * y[0] + P[1][1] * y[1] + P[1][2] * y[2])
            r[2] -= k * (P[2][0] * y[0] + P[2][1] * y[1] + P[2][2] * y[2])
        return self._psi


@dataclass
class PredictionErrorFrictionLaw(_LawEstimate):
    """Torque prediction-error least squares on smooth sliding windows (default law).

    Without a wearer the link obeys ``M(q) q'' + C(q, q') q' + g(q) = tau_sea - F(q')``
    (eq. 1, ``tau_e = 0``, ``tau_f = -F``), so the measured SEA torque and the robot's model
    give the friction directly: ``F(q') = tau_sea - ID(q, q', q'')``, linear in ``psi`` with
    the regressor ``Y(q')`` of eq. 14. Every ``decimate`` ticks a window of ``2 h + 1``
    samples (``h = half_window_s / dt``) centred on tick c gives ``q(c)`` and ``q''(c)``
    from a quadratic Savitzky-Golay fit of the encoder, ``q'(c)`` from a cubic one (the
    quadratic fit's slope is off by about ``q''' (h dt)^2 / 10``), and the SEA torque through
    the same quadratic smoothing (same lag; exact for torques cubic in time). The residual
    ``F`` updates a per-joint recursive least-squares estimate of ``psi`` with exponential
    forgetting (time constant ``forget_s``).

    **Only smooth sliding windows enter the fit.** On joint i, window c is used only if
    (i) the quadratic fits of windows c - ``decimate``, c and c + ``decimate`` explain the
    encoder samples to the noise level: RMS fit residual below ``residual_ratio`` times the
    noise floor, the lower quartile of the residuals of the last ``floor_windows`` windows
    (estimated from the data; never below ``floor_min_rad``), and (ii) the fitted velocity
    keeps one sign and stays above ``v_min`` over the window (``|q'| - |q''| h dt >
    v_min``). Why: the smoothed torque is a window average of ``F(q'(t)) + M q''(t)``,
    which equals ``F(q'(c)) + M q''(c)`` only if ``q(t)`` is smooth over the window; and
    the smooth sign of eq. 14 carries no information where the direction is not known.

    The joint these tests are for: J4 of Table II, whose curve falls at up to 18.6 Nm s/rad
    on a link of 0.0187 kg m^2. Sliding at ``0 < |q'| < 0.567`` rad/s (``dF/dq' < 0``) is
    unstable with the time constant of one control tick (pole of ``M s^2 + dF/dq' s + K``
    at +978 1/s), so the joint stick-slips whatever the controller
    (:class:`~exocli.control.TrackingController`): it sticks (creeping at ~0.01 rad/s
    inside the smooth sign), breaks away and crosses the falling branch in 1-5 ms (up to
    0.9 rad/s in one 1 ms step), 31 slips per 4.5 s period. The plant's applied
    friction stays on the true curve at the step's start velocity (a least-squares fit of
    the plant's true applied friction on that velocity, ``|q'| > 0.05``, returns the truth
    to 0.2 %), but a 41-sample window holding a jump averages ``F`` over velocities that
    its one regressor row does not see: fitted on every window with ``|q'| > 0.05``, the
    default-plant J4 curve error is 17-19 %; with the tests, 0.9 % (seeds 0-4: 0.9-1.0 %). The
    windows kept (``|q'|`` 0.2-1.3 rad/s on J4: the stable branch and the slower decelerations)
    determine the three parameters of the quadratic family. Sensitivity (Table II and a J4 truth
    (3, -4, 3), 27 s): J4 curve error < 1 % for ``residual_ratio`` 1.3-2.0, < 2.4 % for
    ``half_window_s`` 0.015-0.03, 8 % at ``residual_ratio`` = 3, 18-19 % without test (i).

    Why this and not eq. 15 (docs/design.md, section 'Disturbance learning'): eq. 15 learns from
    the tracking error ``s``, i.e. through the closed loop ``M s' = -K_s s + Y(q_f') psi_hat -
    Y(q') psi``. On J4 the stick-slip makes ``s`` a poor measure of ``Y psi~`` (the estimate
    settles on a flat curve: 44 % curve error after 45 s). The torque residual does not depend
    on how well the joint tracks, and the regressor is evaluated at the velocity at which the
    friction acts.

    Parameters
    ----------
    names : sequence of str, length n
    alpha : float, 1/s
        Error-filter constant of the tracking controller that runs with this law (paper: 10;
        not used by the law itself).
    half_window_s : float, s
        Half width of the Savitzky-Golay window (default 0.02 s: 41 samples at 1 kHz).
    decimate : int
        A window is centred on every this many ticks.
    forget_s : float, s
        Forgetting time constant of the least squares (``inf``: none).
    p0 : float
        Initial covariance ``P = p0 I`` (per joint).
    p_max : float
        Forgetting stops while ``trace(P) > p_max`` (no wind-up while the joint rests).
    v_min : float, rad/s
        Smallest speed over a window that enters the fit (test (ii)).
    residual_ratio : float
        Test (i): largest RMS fit residual, in noise floors (default 1.5; for white encoder
        noise the 99.9th percentile of the residual of a 41-sample window is 1.48 floors).
    floor_windows : int
        Windows of the noise floor of test (i); no window enters the fit before
        ``floor_windows // 10`` have been seen.
    floor_min_rad : float, rad
        Lower bound of the noise floor (an 18-bit encoder's step, 2 pi / 2^18), for a
        noise-free simulation, where the residual of a stuck window is zero.
    block_s : float, s
        The windows are processed in blocks of this length (vectorised); the estimate
        lags by about ``block_s + half_window_s``.
    warmup_s : float, s
        Settling time before the first update.
    eps : float, rad/s
        Smooth-sign width of the regressor.
    psi0 : ndarray, shape (n, 3), optional

    Attributes
    ----------
    samples : int
        (window, joint) pairs that entered the fit.
    windows : int
        Windows seen (each on every joint).

    Notes
    -----
    Needs the robot's model: :func:`exocli.sim.identification.identify_friction` calls
    :meth:`bind` with it (any object with ``inverse_dynamics_l(q, qd, qdd)`` or
    ``inverse_dynamics``) and feeds :meth:`update_torque_l` with the measured SEA torque.
    """

    names: Sequence[str]
    alpha: float = 10.0
    half_window_s: float = 0.02
    decimate: int = 5
    forget_s: float = 30.0
    p0: float = 100.0
    p_max: float = 1000.0
    v_min: float = 0.05
    residual_ratio: float = 1.5
    floor_windows: int = 2000
    floor_min_rad: float = 2.4e-5
    block_s: float = 0.2
    warmup_s: float = 0.5
    eps: float = 0.01
    psi0: np.ndarray | None = None

    uses_torque = True

    def __post_init__(self) -> None:
        from exocli.errors import ParameterError

        self.names = tuple(self.names)
        _check_laws(self.names, (1.0, 1.0, 1.0), self.alpha, self.eps, 1.0)
        for key, v in (("half_window_s", self.half_window_s), ("forget_s", self.forget_s),
                       ("p0", self.p0), ("p_max", self.p_max),
                       ("residual_ratio", self.residual_ratio), ("block_s", self.block_s),
                       ("floor_min_rad", self.floor_min_rad)):
            if not (v > 0) or math.isnan(v):
                raise ParameterError(f"{key} must be a positive number, got {v!r}")
        for key, v in (("v_min", self.v_min), ("warmup_s", self.warmup_s)):
            if not (v >= 0 and math.isfinite(v)):
                raise ParameterError(f"{key} must be >= 0, got {v!r}")
        for key, v in (("decimate", self.decimate), ("floor_windows", self.floor_windows)):
            if int(v) < 1:
                raise ParameterError(f"{key} must be >= 1, got {v!r}")
        self.decimate = int(self.decimate)
        self.floor_windows = int(self.floor_windows)
        self._id: Callable[[list[float], list[float], list[float]], Sequence[float]] | None = None
        self.reset()

    def reset(self, psi0: np.ndarray | None = None) -> None:
        """Restart from ``psi0`` with ``P = p0 I`` and empty buffers."""
        self._reset_psi(psi0)
        self._P: list[list[list[float]]] = _gains(self.n, self.p0)
        self._h = 0  # set at the first tick (needs dt), with the four below
        self._dt = 0.0
        self._block = 0
        self._rows = np.zeros((3, 1))  # Savitzky-Golay rows: q, q', q'' at the centre
        self._orth = np.zeros((3, 1))  # orthonormal basis of the quadratic fit
        self._buf: list[tuple[float, ...]] = []  # sensed (q, tau_sea) per tick, g0 ...
        self._g0 = 0
        self._next = 0  # tick of the next window centre
        self._ticks = 0
        self._rss = np.zeros((self.floor_windows, self.n))  # ring of window residuals
        # least squares in information form: R psi = r per joint, prior R = I / p0
        self._R = np.repeat(np.eye(3)[None] / float(self.p0), self.n, axis=0)  # (n, 3, 3)
        self._r = np.einsum("nij,nj->ni", self._R, np.array(self._psi))  # (n, 3)
        self.windows = 0
        self.samples = 0

    def bind(self, model: Any) -> None:
        """Use ``model`` (``inverse_dynamics_l`` or ``inverse_dynamics``) for ``ID``."""
        fast = getattr(model, "inverse_dynamics_l", None)
        self._id = fast if fast is not None else (
            lambda q, qd, a: np.asarray(model.inverse_dynamics(
                np.array(q), np.array(qd), np.array(a)), dtype=float).tolist())

    def update_l(self, q: Sequence[float], qd: Sequence[float], q_f: Sequence[float],
                 qd_f: Sequence[float], dt: float) -> list[list[float]]:
        """Tracking-error interface of the other laws: not usable (needs the SEA torque)."""
        from exocli.errors import ParameterError

        raise ParameterError("PredictionErrorFrictionLaw needs the SEA torque: use "
                             "update_torque_l (identify_friction does)")

    def update_torque_l(self, q: Sequence[float], qd: Sequence[float],
                        tau_sea: Sequence[float], dt: float) -> list[list[float]]:
        """One tick on plain floats: measured ``q``, ``q'`` (rad, rad/s), SEA torque (Nm).

        ``q'`` is not used (the window fit differentiates ``q``). The samples are buffered
        and processed every ``block_s``. Returns the internal rows ``[[a, b, c], ...]``
        (do not modify).
        """
        if self._id is None:
            from exocli.errors import ParameterError

            raise ParameterError("PredictionErrorFrictionLaw: call bind(model) first")
        if not self._h:  # the window and its Savitzky-Golay rows need dt
            h = max(2, int(round(self.half_window_s / dt)))
            t = np.arange(-h, h + 1) * dt
            basis = np.stack([np.ones_like(t), t, t * t], axis=1)  # (2h+1, 3)
            pinv = np.linalg.pinv(basis)  # quadratic fit: value, slope, half curvature
            # the velocity from a cubic fit: unbiased by the jerk (the quadratic fit's
            # slope is off by about q''' (h dt)^2 / 10); its value and curvature rows are
            # the quadratic ones (symmetric window)
            dcubic = np.linalg.pinv(np.column_stack([basis, t ** 3]))[1]
            self._rows = np.stack([pinv[0], dcubic, 2.0 * pinv[2]])  # q, q', q'' at c
            self._orth = np.linalg.qr(basis)[0].T  # (3, 2h+1), orthonormal basis
            self._h, self._dt = h, dt
            self._block = self.decimate * max(1, int(round(self.block_s / dt / self.decimate)))
            # first centre whose left neighbour's window starts at tick >= 0
            self._next = self.decimate * -(-(h + self.decimate) // self.decimate)
        self._buf.append((*q, *tau_sea))
        self._ticks += 1
        if self._ticks % self._block == 0:
            self._process()
        return self._psi

    def _process(self) -> None:
        """Fit, test and use every window whose samples (and its neighbours') have arrived."""
        h, dt, dec, n = self._h, self._dt, self.decimate, self.n
        last = self._g0 + len(self._buf) - 1  # tick of the newest sample
        # the windows to use and one neighbour on each side (test (i) covers them too)
        ext = np.arange(self._next - dec, last - h + 1, dec)
        if ext.size < 3:
            return
        m = 2 * h + 1
        A = np.array(self._buf)  # (L, 2n): q, tau_sea per tick
        W = A[(ext - h - self._g0)[:, None] + np.arange(m)]  # (k + 2, m, 2n)
        Qc = W[:, :, :n] - W[:, h:h + 1, :n]  # q about the centre sample (round-off)
        # RMS residual of the quadratic fit: |Qc|^2 minus its projection on the basis
        ss = np.einsum("kmj,kmj->kj", Qc, Qc) - np.square(self._orth @ Qc).sum(axis=1)
        rss = np.sqrt(np.maximum(ss, 0.0) / m)  # (k + 2, n), rad
        centres = ext[1:-1]
        est = self._rows @ Qc[1:-1]  # (k, 3, n): q - q_c, q', q'' at the centres
        x = est[:, 0] + W[1:-1, h, :n]
        xd, xdd = est[:, 1], est[:, 2]
        ty = np.einsum("m,kmj->kj", self._rows[0], W[1:-1, :, n:])  # same smoothing, (k, n)
        # the encoder noise floor of test (i): lower quartile of the recent residuals
        nf = self.floor_windows
        self._rss[(self.windows + np.arange(centres.size)) % nf] = rss[1:-1]
        self.windows += centres.size
        seen = min(self.windows, nf)
        quart = np.partition(self._rss[:seen], seen // 4, axis=0)[seen // 4]  # (n,)
        smooth = rss < self.residual_ratio * np.maximum(quart, self.floor_min_rad)
        ok = ((np.abs(xd) - np.abs(xdd) * (h * dt) > self.v_min)  # test (ii)
              & smooth[:-2] & smooth[1:-1] & smooth[2:]  # test (i), with the neighbours
              & (centres * dt >= self.warmup_s)[:, None])
        if seen < max(1, nf // 10):
            ok[:] = False
        self._next = int(ext[-1])
        drop = self._next - dec - h - self._g0
        del self._buf[:drop]
        self._g0 += drop
        use = np.flatnonzero(ok.any(axis=1))
        if use.size == 0:
            return
        # F(q') = tau_sea - ID(q, q', q'')   (eq. 1 with tau_e = 0, tau_f = -F)
        ident = self._id
        if ident is None:  # update_torque_l checks it first
            from exocli.errors import ParameterError

            raise ParameterError("PredictionErrorFrictionLaw: call bind(model) first")
        tau_id = np.array([ident(*r) for r in np.stack(
            [x[use], xd[use], xdd[use]], axis=1).tolist()])
        w = ok[use].astype(float)  # (u, n): window used on joint i
        F, v = ty[use] - tau_id, xd[use]
        Y = regressor(v, self.eps)  # eq. 14 rows, (u, n, 3)
        # least squares with forgetting, information form: R <- lam R + Y^T Y, r <- ...
        used = w.sum(axis=0)  # (n,)
        P = np.array(self._P)
        lam = np.exp(-used * (dec * dt / self.forget_s))
        lam[np.trace(P, axis1=1, axis2=2) >= self.p_max] = 1.0  # no wind-up at rest
        self._R = lam[:, None, None] * self._R + np.einsum("un,uni,unj->nij", w, Y, Y)
        self._r = lam[:, None] * self._r + np.einsum("un,uni,un->ni", w, Y, F)
        self._P = np.linalg.inv(self._R).tolist()
        psi = np.linalg.solve(self._R, self._r[..., None])[..., 0]
        for i, row in enumerate(psi.tolist()):
            if used[i]:
                self._psi[i][:] = row
        self.samples += int(used.sum())

    def update_torque(self, q: np.ndarray, qd: np.ndarray, tau_sea: np.ndarray,
                      dt: float) -> np.ndarray:
        """:meth:`update_torque_l` on arrays; returns ``psi_hat``, shape (n, 3)."""
        a = [np.asarray(x, dtype=float).ravel().tolist() for x in (q, qd, tau_sea)]
        self.update_torque_l(a[0], a[1], a[2], float(dt))
        return self.psi
