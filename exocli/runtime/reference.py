"""The planned reference at the control rate: the ProMP mean, its band, and the small laws
that move the adjusted reference (the score compression, the return to the plan).

Both sides of the runtime build the same :class:`ReferenceTables` from the same ProMP: the
planner plans on them, the controller checks the planner's answers against their band.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

#: Seconds of reference after the ProMP mean duration (the reference comes to rest).
SETTLE_S = 0.5


class PhasePrimitive(Protocol):
    """What :meth:`ReferenceTables.from_promp` reads of a ProMP
    (:class:`exocli.promp.ProMP`): its mean duration (s), and its mean and band at phases
    ``z`` (shape (T,), 0..1): mean positions and velocities ``(T, n)`` (rad, rad/s), and
    the band's lower and upper bounds ``(T, 2n)`` in the y-layout (position and velocity
    of each joint interleaved)."""

    @property
    def duration_mean(self) -> float: ...

    def mean_trajectory(self, *, z: NDArray[np.float64]
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]: ...

    def band(self, *, z: NDArray[np.float64], k: float
             ) -> tuple[NDArray[np.float64], NDArray[np.float64]]: ...


@dataclass(frozen=True)
class ReferenceTables:
    """ProMP mean and safe band at every control tick ``0 .. ticks - 1``, held after z = 1.

    The ProMP mean does not end at rest; after ``duration_mean`` its velocity ramps
    linearly to zero over ``stop_s`` (constant deceleration ``v(D) / stop_s``), the
    position continuing by ``v(D) stop_s / 2`` and the position band shifted with it.
    ``stop_s = 0`` steps the velocity to zero (an impossible reference for the impedance
    law: ``C_d`` times the step).

    Attributes
    ----------
    q, qd, qdd : list of list of float, shape (ticks, n) -- rad, rad/s, rad/s^2
    lo, hi : ndarray, shape (ticks, n), rad -- position band ``mu -+ band_k sigma``
    lo_l, hi_l : list of list of float -- the same as lists (the 1 kHz hot path)
    q_a, qd_a : ndarray, shape (ticks, n) -- ``q``, ``qd`` as arrays (the MPC horizon)
    ticks_plan : int
        The reference clock's end: ``round((duration_mean + settle) / dt) + 1`` ticks.
    dt : float, s
    duration : float, s -- the ProMP mean duration
    """

    q: list[list[float]]
    qd: list[list[float]]
    qdd: list[list[float]]
    lo: np.ndarray
    hi: np.ndarray
    lo_l: list[list[float]]
    hi_l: list[list[float]]
    q_a: np.ndarray
    qd_a: np.ndarray
    ticks_plan: int
    dt: float
    duration: float

    @property
    def last(self) -> int:
        """Index of the last tick of the tables."""
        return len(self.q) - 1

    @classmethod
    def from_promp(cls, promp: PhasePrimitive, dt: float, *, band_k: float, stop_s: float,
                   settle_s: float, extra_ticks: int) -> ReferenceTables:
        """Tables of ``promp`` (a :class:`~exocli.promp.ProMP`) on the ``dt`` grid.

        Parameters
        ----------
        promp : ProMP
        dt : float, s -- control period
        band_k : float -- band half-width in standard deviations
        stop_s : float, s -- deceleration time after the mean duration
        settle_s : float, s -- reference time after the mean duration
        extra_ticks : int -- ticks past the plan's end (the MPC horizon looks ahead)
        """
        D = float(promp.duration_mean)
        n_ref = int(round((D + settle_s) / dt)) + 1
        n_ticks = n_ref + extra_ticks
        t = np.arange(n_ticks) * dt
        z = np.minimum(t / D, 1.0)
        q, qd = promp.mean_trajectory(z=z)
        lo, hi = promp.band(z=z, k=band_k)
        after = t > D
        qd = qd.copy()
        if stop_s > 0.0 and np.any(after) and not after[0]:
            q, lo, hi = q.copy(), lo.copy(), hi.copy()
            k0 = int(np.flatnonzero(after)[0])
            v0 = qd[k0 - 1].copy()
            tau = t[after] - t[k0 - 1]
            qd[after] = v0 * np.clip(1.0 - tau / stop_s, 0.0, 1.0)[:, None]
            off = v0 * np.where(tau < stop_s, tau - tau ** 2 / (2.0 * stop_s),
                                0.5 * stop_s)[:, None]
            q[after] = q[k0 - 1] + off
            # the band continues from its last tick before D, as the mean does
            lo[after, 0::2] = lo[k0 - 1, 0::2] + off
            hi[after, 0::2] = hi[k0 - 1, 0::2] + off
            qdd: NDArray[np.float64] = np.gradient(qd, dt, axis=0)
        else:
            qdd = np.gradient(qd, dt, axis=0)
            qd[after] = 0.0  # at rest after the movement; no acceleration spike at the step
            qdd[after] = 0.0
            qdd[np.flatnonzero(after)[:1] - 1] = 0.0
        lo_p, hi_p = lo[:, 0::2].copy(), hi[:, 0::2].copy()
        return cls(q=q.tolist(), qd=qd.tolist(), qdd=qdd.tolist(), lo=lo_p, hi=hi_p,
                   lo_l=lo_p.tolist(), hi_l=hi_p.tolist(), q_a=q, qd_a=qd, ticks_plan=n_ref,
                   dt=float(dt), duration=D)

    def band_excess(self, clock: int, q_d: Sequence[float]) -> float:
        """Largest distance (rad) of ``q_d`` outside the band at tick ``clock`` (negative
        inside)."""
        k = min(clock, self.last)
        lo, hi = self.lo_l[k], self.hi_l[k]
        worst = -math.inf
        for i in range(len(q_d)):
            e = lo[i] - q_d[i] if lo[i] - q_d[i] > q_d[i] - hi[i] else q_d[i] - hi[i]
            if e > worst:
                worst = e
        return worst


def compressed_score(s: float, b: float) -> tuple[float, float]:
    """The MPC's score state ``s_hat = b (1 + 2 ln((s + b) / 2b))`` and its slope
    ``ds_hat/ds = 2b / (s + b)``.

    ``s_hat`` equals ``s`` with unit slope at the MPC's score bound ``b`` (eq. 13's
    ``s_max``); far above it the gradient stays of the bound's order, where the score's
    linearisation means nothing.
    """
    a = max(s + b, 1e-9)
    return b + 2.0 * b * math.log(a / (2.0 * b)), 2.0 * b / a


def return_to(q: Sequence[float], v: Sequence[float], q_ref: Sequence[float],
              v_ref: Sequence[float], a_ref: Sequence[float], a_max: Sequence[float],
              omega: float = 10.0) -> list[float]:
    """Acceleration (rad/s^2) that brings ``[q, v]`` back onto a reference ``[q_ref, v_ref]``
    accelerating at ``a_ref``: ``a_ref + 2 omega (v_ref - v) + omega^2 (q_ref - q)``, a
    critically damped return (``omega`` 1/s), at most ``a_max``.

    The way back to the ProMP reference after a failed MPC solve and for a reference
    outside the band.
    """
    k_v, k_p = 2.0 * omega, omega * omega
    return [max(-a_max[i], min(a_max[i], float(a_ref[i]) + k_v * (float(v_ref[i]) - v[i])
                               + k_p * (float(q_ref[i]) - q[i]))) for i in range(len(q))]
