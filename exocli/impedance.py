"""Variable impedance (paper section IV, eqs. 18-19).

For now this module holds the score weighting function of eq. 19; the impedance
controller (eqs. 18, 20-22) will live here too.  numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from exocli.errors import ParameterError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class WeightingFunction:
    """Score weighting ``w(s) = l1 tanh(-s / m + h) + l2`` (eq. 19).

    The variable impedance model (eq. 18) is
    ``C_d (q' - q_d') + K_d (q - q_d) = tau_e / w(s)``: the interaction torque is divided
    by ``w``, so a larger ``w`` means a smaller deviation from the reference for the same
    torque, i.e. a *higher* effective impedance.  The paper writes "two positive
    constants" but uses ``l1 < 0`` in every example; with ``l1 < 0`` the tanh term
    *rises* with ``s`` (``tanh(-s/m + h)`` falls from +1 to -1), so ``w`` goes from
    ``l2 - |l1|`` inside the safe region (small score) to ``l2 + |l1|`` outside it.  The
    transition is centred at ``s = m h`` with a width of a few ``m``.

    Defaults are the paper's parameters (DESIGN.md section 6): ``l1 = -4.5, m = 0.1,
    h = 36, l2 = 10.5``: ``w(0) = 6``, ``w(s >> 3.6) = 15``, switching around
    ``s = 3.6``.  Fig. 4's example is ``WeightingFunction(l1=-4.5, l2=5.5, m=0.4, h=10)``
    (``w`` from 1 to 10, transition over ``3 < s < 5``).

    Parameters
    ----------
    l1 : float
        Half range (sign sets the direction; < 0 makes ``w`` rise with ``s``).
    m : float
        Score scale (> 0); the transition width.
    h : float
        Offset; the transition centre is at ``s = m h``.
    l2 : float
        Midpoint of the range; ``l2 - |l1|`` must be > 0 so that ``w > 0`` always.

    Raises
    ------
    ParameterError
        ``m <= 0``, ``l2 - |l1| <= 0`` or a non-finite parameter.
    """

    l1: float = -4.5
    m: float = 0.1
    h: float = 36.0
    l2: float = 10.5

    def __post_init__(self) -> None:
        for name in ("l1", "m", "h", "l2"):
            if not math.isfinite(getattr(self, name)):
                raise ParameterError(f"weighting function {name}={getattr(self, name)}: "
                                     "must be a finite number")
        if self.m <= 0:
            raise ParameterError(f"weighting function m={self.m}: must be > 0 "
                                 "(paper: 0.1); it scales the score in eq. 19")
        if self.l2 - abs(self.l1) <= 0:
            raise ParameterError(
                f"weighting function l2={self.l2}, l1={self.l1}: w(s) can reach "
                f"{self.l2 - abs(self.l1)} <= 0; raise l2 above |l1| (paper: l2=10.5, l1=-4.5)"
            )

    def __call__(self, s: ArrayLike) -> FloatArray | float:
        """``w(s)`` (eq. 19), elementwise; a float for a scalar ``s``."""
        out = self.l1 * np.tanh(-np.asarray(s, dtype=np.float64) / self.m + self.h) + self.l2
        return float(out) if out.ndim == 0 else out

    def derivative(self, s: ArrayLike) -> FloatArray | float:
        """``dw/ds = -(l1 / m) (1 - tanh^2(-s/m + h))``, elementwise (1 / score unit)."""
        t = np.tanh(-np.asarray(s, dtype=np.float64) / self.m + self.h)
        out = -(self.l1 / self.m) * (1.0 - t * t)
        return float(out) if out.ndim == 0 else out

    @property
    def bounds(self) -> tuple[float, float]:
        """``(l2 - |l1|, l2 + |l1|)``: the range of ``w`` over all scores."""
        return (self.l2 - abs(self.l1), self.l2 + abs(self.l1))

    @property
    def center(self) -> float:
        """Score at the middle of the transition, ``m h``."""
        return self.m * self.h
