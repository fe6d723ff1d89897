"""Cable-drive disturbance model (paper eq. 16), plain numpy.

``F(q') = (a + b |q'| + c q'^2) sgn(q')`` per joint, read as the Taylor expansion of a
Stribeck curve in ``|q'|`` (DESIGN.md section 2), with a smooth sign
``sgn(v) ~ tanh(v / eps)``. The disturbance opposes motion: ``tau_f = -F(q')``.

Linear in the parameters: ``F = Y(q') psi`` with the per-joint regressor row
``Y_i = [sgn(q'_i), q'_i, q'_i |q'_i|]`` and ``psi_i = (a_i, b_i, c_i)``
(note ``b |v| sgn(v) = b v`` and ``c v^2 sgn(v) = c v |v|`` for the exact sign).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


def smooth_sign(v: np.ndarray | float, eps: float) -> np.ndarray:
    """Smooth sign ``tanh(v / eps)``.

    Parameters
    ----------
    v : ndarray, shape (n,), rad/s
    eps : float, rad/s
        Width of the transition around zero.

    Returns
    -------
    ndarray, shape (n,)
    """
    return np.tanh(np.asarray(v, dtype=float) / eps)


def regressor(qd: np.ndarray, eps: float) -> np.ndarray:
    """Per-joint friction regressor (eq. 16).

    Parameters
    ----------
    qd : ndarray, shape (n,), rad/s
    eps : float, rad/s

    Returns
    -------
    Y : ndarray, shape (n, 3)
        Row i is ``[sgn(qd_i), sgn(qd_i) |qd_i|, sgn(qd_i) qd_i^2]`` with the smooth sign,
        so that ``F_i = Y[i] @ psi[i]`` for ``psi`` of shape (n, 3). Use
        :func:`block_regressor` for the block-diagonal (n, 3n) form.
    """
    qd = np.asarray(qd, dtype=float)
    s = np.tanh(qd / eps)
    a = np.abs(qd)
    return np.stack([s, s * a, s * a * a], axis=-1)


def block_regressor(qd: np.ndarray, eps: float) -> np.ndarray:
    """Block-diagonal regressor ``Y``, shape (n, 3n), with ``F = Y @ psi.ravel()``.

    Parameters
    ----------
    qd : ndarray, shape (n,), rad/s
    eps : float, rad/s

    Returns
    -------
    ndarray, shape (n, 3n)
    """
    y = regressor(qd, eps)
    n = y.shape[0]
    out = np.zeros((n, 3 * n))
    for i in range(n):
        out[i, 3 * i:3 * i + 3] = y[i]
    return out


def friction_curve(qd: np.ndarray, params: np.ndarray, eps: float) -> np.ndarray:
    """Friction curve ``F(qd) = (a + b|qd| + c qd^2) tanh(qd/eps)`` (eq. 16).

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


def friction_torque(qd: np.ndarray, params: np.ndarray, eps: float) -> np.ndarray:
    """Disturbance torque on the link, ``tau_f = -F(qd)``, shape (n,), Nm."""
    return -friction_curve(qd, params, eps)


def friction_slope(qd: np.ndarray, params: np.ndarray, eps: float) -> np.ndarray:
    """Derivative ``dF/dqd``, shape (n,), Nm s/rad (used for implicit integration)."""
    qd = np.asarray(qd, dtype=float)
    p = np.asarray(params, dtype=float)
    a = np.abs(qd)
    t = np.tanh(qd / eps)
    poly = p[..., 0] + p[..., 1] * a + p[..., 2] * a * a
    dpoly = (p[..., 1] + 2.0 * p[..., 2] * a) * np.sign(qd)
    return poly * (1.0 - t * t) / eps + dpoly * t


def friction_curve_l(qd: Sequence[float], rows: Sequence[tuple[float, float, float]],
                     eps: float) -> list[float]:
    """:func:`friction_curve` on plain floats (hot path; same numbers up to round-off).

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
        """``F(qd)`` on plain floats (hot path; follows later edits of ``params``)."""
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
        """``tau_f = -F(qd)``, shape (n,), Nm."""
        return -friction_curve(qd, self.params, self.eps)

    def regressor(self, qd: np.ndarray) -> np.ndarray:
        """Per-joint regressor, shape (n, 3)."""
        return regressor(qd, self.eps)

    @classmethod
    def zero(cls, names: Sequence[str], eps: float = 0.01) -> FrictionModel:
        """A model with all parameters zero."""
        return cls(tuple(names), np.zeros((len(names), 3)), eps)
