"""Interaction-torque estimate ``tau_e_hat`` — the ONE shared estimator.

Used identically in recordings (``exo record``) and in closed loop (eq. 19), so that the
grader's torque input means the same thing everywhere (docs/design.md, section
'Interaction torque observer').

Generalized-momentum observer (De Luca) in discrete time
--------------------------------------------------------
Eq. 1, ``M(q) q'' + C q' + g = tau_o + tau_e + tau_f``, written for the generalized
momentum ``p = M(q) q'`` reads ``p' = tau_o + tau_e + tau_f + C^T q' - g`` with
``C^T q' = M' q' - C q'``. Sampled at the control period ``dt`` with the encoder velocity
``v_k = (q_k - q_{k-1}) / dt`` (which is exactly the simulator's velocity for its
semi-implicit Euler step, plus noise), the momentum balance of the step ``k-1 -> k`` is::

    p_k - p_{k-1} = dt [tau_o + tau_e + tau_f - (C q' + g)]_{k-1} + (M_k - M_{k-1}) v_k

(``(M_k - M_{k-1}) v_k`` is the finite-difference ``M' q'``; ``C q' + g`` comes from
inverse dynamics at zero acceleration, the call shared with the controller). Solving for
``tau_e`` gives the momentum residual of that step::

    rho_{k-1} = [p_k - p_{k-1} - (M_k - M_{k-1}) v_k] / dt + (C q' + g)_{k-1}
                - tau_o_{k-1} - tau_f_hat_{k-1}
              = M_{k-1} (v_k - v_{k-1}) / dt + (C q' + g)_{k-1} - tau_o_{k-1} - tau_f_hat_{k-1}

and ``tau_e_hat = F(z) rho``. De Luca's first-order residual
``r = K_O [p - int(tau_o + tau_f_hat + C^T q' - g + r) dt]`` is ``F = K_O / (s + K_O)``;
with a 16-bit-class encoder (1e-4 rad) the noise of ``rho`` grows with frequency like
``M w^2``, so a first-order ``F`` is far too noisy and a plain low-pass too slow (its lag
alone costs ~15 % RMS on a 1 Hz arm motion at 10 Hz cutoff). ``F`` is therefore a
4th-order all-pole low-pass ``P(s)`` (cutoff ``cutoff_hz``, unit DC gain) with one lead
zero that removes the fraction ``lead`` of its DC group delay ``tau_g``::

    F(s) = (1 + lead tau_g s) P(s),    P(s) = c0a c0b / ((s^2 + c1a s + c0a)(s^2 + c1b s + c0b)),
    tau_g = c1a / c0a + c1b / c0b      (P(0) = 1; tau_g: P's group delay at DC)

discretized by the bilinear transform as two biquads per joint, the zero in the better
damped pair.

Default: a Bessel ``P`` (maximally flat group delay, -3 dB at ``cutoff_hz``), 15 Hz,
``lead = 0.25``. The alternative, a Butterworth ``P`` at 10 Hz with ``lead = 1``
(``F = 1 + O(s^2)``, ``prototype="butterworth"``), removes the whole first-order lag but
pays with a resonance: ``|F|`` = 1.27 / 1.64 / 2.03 / 1.98 at 3 / 5 / 7 / 10 Hz (peak
2.16), i.e. ``|F - 1|`` = 0.31 / 0.85 / 1.64 / 2.52. On the sessions of ``make
reproduce`` (damped-elbow, the pipeline's grader: ``w`` ~12-15, the MPC yielding) the
interaction torque carries 5x more power at 3-7 Hz than with the MPC off (J2; a 3-7 Hz
ripple of the adjusted reference, present with the true ``tau_e`` in the loop as well),
and that resonance turns it into error. Relative RMS over every session of a ``make
reproduce`` run (all samples pooled), Butterworth -> Bessel: J1 44 -> 25 %, J2 19 -> 13 %,
J4 13 -> 13 %, pooled 15.4 -> 13.5 % (``|F| <= 1`` at every frequency, ``|F - 1|`` =
0.11 / 0.21 / 0.52 at 1 / 2 / 5 Hz: 17 ms of group delay left at DC instead of the
resonance). What remains (README, "The observer in the pipeline's sessions"): friction
that the velocity cannot resolve near zero speed (stick, creep and stick-slip on J4's
falling branch) and interaction content above 100 Hz (stick-slip
spikes; ~6 % pooled, that no causal estimator at this encoder noise follows).

``tau_f_hat = -F_model(q'_meas)`` is the robot's friction model evaluated on the filtered
measured velocity with the model's own smooth-sign width (never the simulator's).

The estimate returned at tick ``k`` is that of the step ``k-1 -> k`` (one tick delay).
``M`` is refreshed every ``mass_matrix_every`` ticks (it changes by < 1e-4 kg m^2 per
tick at 1 rad/s; the error ``dM * (v_k - v_{k-1}) / dt`` is far below the noise).

The bias and ``M`` come from the robot model (PyBullet) in Python; the per-tick arithmetic
(rest term, momentum residual, the two biquads per joint and the known friction curve) is
``ObserverCore`` of the C extension ``exocli.runtime._observercore``, equal to the last bit to
the pure-Python reference kept in ``tests/test_observer_core.py``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from exocli.errors import ParameterError
from exocli.filters import butterworth2

_UNSET = object()  # no friction model seen yet
_C1 = 2.0 * math.sin(math.pi / 8.0)  # damping terms of the 4th-order Butterworth
_C2 = 2.0 * math.sin(3.0 * math.pi / 8.0)
PROTOTYPES = ("bessel", "butterworth")
#: Defaults of :class:`InteractionObserver` and :func:`observer_filter` (module docstring).
DEFAULT_CUTOFF_HZ = 15.0
DEFAULT_LEAD = 0.25
DEFAULT_PROTOTYPE = "bessel"


def _biquad(n1: float, n0: float, c1: float, c0: float, dt: float) -> tuple[float, ...]:
    """Bilinear transform of ``(n1 s + n0) / (s^2 + c1 s + c0)``: (b0, b1, b2, a1, a2)."""
    c = 2.0 / dt
    d0 = c * c + c1 * c + c0
    return ((n1 * c + n0) / d0, 2.0 * n0 / d0, (n0 - n1 * c) / d0,
            (2.0 * c0 - 2.0 * c * c) / d0, (c * c - c1 * c + c0) / d0)


#: ``(c1, c0)`` of the two pole pairs ``s^2 + c1 s + c0`` of the 4th-order Bessel low-pass,
#: -3 dB at 1 rad/s (less damped pair first): ``scipy.signal.bessel(4, 1.0, analog=True,
#: output="zpk", norm="mag")``, written out so that the coefficients do not depend on
#: scipy's root finder (tests/test_observer_filter.py compares them).
BESSEL4_PAIRS = ((1.990417528700544, 2.570755324809453),
                 (2.7401356611028844, 2.0453906910156383))


def _check_filter_shape(lead: float, prototype: str) -> None:
    if prototype not in PROTOTYPES:
        raise ParameterError(f"observer prototype {prototype!r} must be one of "
                             f"{', '.join(PROTOTYPES)}")
    if not (math.isfinite(lead) and lead >= 0.0):
        raise ParameterError(f"observer lead {lead} must be a finite number >= 0 (default "
                             f"{DEFAULT_LEAD})")


def observer_filter(cutoff_hz: float, dt: float, lead: float = DEFAULT_LEAD,
                    prototype: str = DEFAULT_PROTOTYPE
                    ) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The two biquads ``(b0, b1, b2, a1, a2)`` of ``F`` (module docstring), unit DC gain.

    Parameters
    ----------
    cutoff_hz : float, Hz
        -3 dB frequency of the all-pole part ``P``.
    dt : float, s
    lead : float
        Fraction (>= 0) of ``P``'s DC group delay removed by the lead zero (1: ``F = 1 +
        O(s^2)``; 0: ``F = P``).
    prototype : {"bessel", "butterworth"}

    Returns
    -------
    (section_a, section_b) : tuple of two 5-tuples
        Section b holds the zero.
    """
    _check_filter_shape(lead, prototype)
    w = 2.0 * math.pi * cutoff_hz
    if prototype == "butterworth":  # with lead 1: F = 1 + O(s^2), the module doc's alternative
        tau = lead * ((_C1 + _C2) / w)
        return (_biquad(0.0, w * w, _C1 * w, w * w, dt),
                _biquad(w * w * tau, w * w, _C2 * w, w * w, dt))
    (c1a, c0a), (c1b, c0b) = BESSEL4_PAIRS
    c1a, c0a, c1b, c0b = c1a * w, c0a * w * w, c1b * w, c0b * w * w
    tau = lead * (c1a / c0a + c1b / c0b)
    return (_biquad(0.0, c0a, c1a, c0a, dt), _biquad(c0b * tau, c0b, c1b, c0b, dt))


class InteractionObserver:
    """Causal estimate of the interaction torque ``tau_e`` (eq. 1), see the module doc.

    Parameters
    ----------
    model : object
        Robot model with ``bias(q, qd)`` and ``mass_matrix(q)`` (numpy; the list versions
        ``bias_l`` / ``mass_matrix_l`` of :class:`~exocli.sim.plant.RobotModel` are used
        when present).
    friction_model : object or None
        With ``curve(qd) -> F_hat (n,)`` (``tau_f_hat = -F_hat``; ``curve_l`` used when
        present); None assumes no friction.
    cutoff_hz : float or sequence of n float
        Bandwidth of the residual filter ``F``, Hz (one value or one per joint).
    damping : float
        Kept for compatibility (the filter shape is set by ``prototype`` and ``lead``);
        must be > 0.
    mass_matrix_every : int
        Refresh period of ``M(q)`` in ticks (1 = every tick).
    lead : float
        Fraction (>= 0) of the low-pass's DC group delay removed by ``F``'s lead zero
        (:func:`observer_filter`).
    prototype : {"bessel", "butterworth"}
        All-pole part of ``F``. ``prototype="butterworth", lead=1, cutoff_hz=10`` is the
        module docstring's alternative (it resonates, ``|F|`` up to 2.16:
        ``tests/test_observer_filter.py``).
    """

    def __init__(self, model: Any, friction_model: Any | None = None,
                 cutoff_hz: float | Sequence[float] = DEFAULT_CUTOFF_HZ,
                 damping: float = 0.7071, mass_matrix_every: int = 4,
                 lead: float = DEFAULT_LEAD, prototype: str = DEFAULT_PROTOTYPE) -> None:
        cut = [float(c) for c in np.atleast_1d(np.asarray(cutoff_hz, dtype=float))]
        if not all(c > 0 for c in cut) or not damping > 0:
            raise ParameterError("observer cutoff_hz and damping must be > 0")
        _check_filter_shape(lead, prototype)
        self.lead = float(lead)
        self.prototype = prototype
        self.model = model
        self.friction_model = friction_model
        self.cutoff_hz: float | list[float] = cut[0] if np.ndim(cutoff_hz) == 0 else cut
        self._cut = cut
        self.damping = float(damping)
        self.mass_matrix_every = max(1, int(mass_matrix_every))
        self._bias = getattr(model, "bias_l", None)
        self._mm = getattr(model, "mass_matrix_l", None)
        self._coef_dt: float | None = None
        self._core: Any = None  # ObserverCore of the C extension, made at the first update
        self._n = 0
        self._fm: Any = _UNSET
        self._fm_in_core = False
        self._fkey: bytes | None = None
        self._feps: float | None = None
        self.reset()

    # ------------------------------------------------------------------ helpers
    def _bias_l(self, q: list[float], qd: list[float]) -> Sequence[float]:
        if self._bias is not None:
            return self._bias(q, qd)
        return np.asarray(self.model.bias(np.array(q), np.array(qd)), dtype=float).tolist()

    def _mass_l(self, q: list[float]) -> Sequence[Sequence[float]]:
        if self._mm is not None:
            return self._mm(q)
        return np.asarray(self.model.mass_matrix(np.array(q)), dtype=float).tolist()

    def _friction_l(self, qd: list[float]) -> list[float] | None:
        fm = self.friction_model
        if fm is None:
            return None
        fast = getattr(fm, "curve_l", None)
        if fast is not None:
            return fast(qd)
        return (-np.asarray(fm.torque(np.array(qd)), dtype=float)).tolist()

    def filter_sections(self, n: int, dt: float) -> list[tuple[tuple[float, ...], ...]]:
        """The residual filter of each joint: two biquads ``(b0, b1, b2, a1, a2)``.

        Parameters
        ----------
        n : int
            Number of joints.
        dt : float, s
            Sample period.

        Returns
        -------
        list of n pairs of 5-tuples (:func:`observer_filter`)
        """
        cut = self._cut * n if len(self._cut) == 1 else self._cut
        if len(cut) != n:
            raise ParameterError(f"observer cutoff_hz has {len(cut)} values for {n} joints; "
                                 "give one, or one per joint")
        for c in cut:
            if c >= 0.5 / dt:
                raise ParameterError(f"observer cutoff_hz {c} must be below the Nyquist "
                                     "frequency 1 / (2 dt)")
        return [observer_filter(c, dt, self.lead, self.prototype) for c in cut]

    def _coefficients(self, n: int, dt: float) -> Any:
        self._coef = self.filter_sections(n, dt)
        if self._core is None or self._n != n:
            try:
                from exocli.runtime._observercore import NMAX, ObserverCore
            except ImportError as e:  # pragma: no cover - an install without the build step
                raise ImportError("the C extension exocli.runtime._observercore is not built: run "
                                  "'make setup' (or 'pip install -e .')") from e
            if not 1 <= n <= NMAX:
                raise ParameterError(f"the observer supports 1 to {NMAX} joints, not {n}")
            self._core = ObserverCore(n)
            self._n = n
            self._fresh = True
            self._fm = _UNSET
        self._core.set_coefficients([[*a, *b] for a, b in self._coef], dt)
        self._coef_dt = dt
        return self._core

    def _use_friction(self, fm: Any) -> None:
        """Where ``F_hat`` is evaluated: in the C core for a FrictionModel, else in Python."""
        from exocli.friction import FrictionModel

        self._fm = fm
        self._fm_in_core = type(fm) is FrictionModel
        self._fkey, self._feps = None, None
        if not self._fm_in_core:
            self._core.set_friction(None, 0.0)

    # ------------------------------------------------------------------ API
    def reset(self) -> None:
        """Forget the state (the next update initialises it at steady state)."""
        self._fresh = True
        if self._core is not None:
            self._core.reset()

    @property
    def tau_e_hat(self) -> np.ndarray | None:
        """The last estimate, shape (n,), Nm (None before the first update)."""
        est = None if self._core is None else self._core.estimate()
        return None if est is None else np.array(est)

    def update(self, q: np.ndarray, qd: np.ndarray, tau_o: np.ndarray, dt: float) -> np.ndarray:
        """Advance the observer by one sample.

        Parameters
        ----------
        q : ndarray, shape (n,), rad
            Measured joint angles (encoder).
        qd : ndarray, shape (n,), rad/s
            Measured (filtered) joint velocities (used in ``C q'`` and ``tau_f_hat``).
        tau_o : ndarray, shape (n,), Nm
            Measured SEA output torque.
        dt : float, s
            Sample period.

        Returns
        -------
        tau_e_hat : ndarray, shape (n,), Nm
            Estimate of the interaction torque over the last step.
        """
        return np.array(self.update_l(np.asarray(q, dtype=float).tolist(),
                                      np.asarray(qd, dtype=float).tolist(),
                                      np.asarray(tau_o, dtype=float).tolist(), float(dt)))

    def update_l(self, q: list[float], qd: list[float], tau_o: list[float],
                 dt: float) -> list[float]:
        """:meth:`update` on plain lists (hot path; same numbers). Returns a new list.

        The bias ``C q' + g`` and ``M(q)`` come from the model (PyBullet) here; the rest of
        the arithmetic (the rest term, the momentum residual, the filter ``F`` and, for a
        :class:`~exocli.friction.FrictionModel`, ``F_hat``) runs in the C extension
        ``exocli.runtime._observercore`` (``ObserverCore``), equal to the last bit to the
        pure-Python reference of ``tests/test_observer_core.py``.
        """
        core = self._core
        if self._coef_dt != dt or core is None or self._n != len(q):
            core = self._coefficients(len(q), dt)
        bias = self._bias_l(q, qd)
        fm = self.friction_model
        if fm is not self._fm:
            self._use_friction(fm)
        if self._fm_in_core:
            p = fm.params
            key = p.tobytes()
            if key != self._fkey or fm.eps != self._feps:  # follows edits, as curve_l
                core.set_friction(np.asarray(p, dtype=float).tolist(), 1.0 / fm.eps)
                self._fkey, self._feps = key, fm.eps
            out = core.update(q, qd, tau_o, bias, None)
        else:
            out = core.update(q, qd, tau_o, bias, self._friction_l(qd))
        if self._fresh:  # steady state: at rest the residual is the statics
            core.set_mass_matrix(self._mass_l(q))
            self._fresh = False
            self._count = 1
            return out
        if self._count % self.mass_matrix_every == 0:
            core.set_mass_matrix(self._mass_l(q))
        self._count += 1
        return out


class VelocityFilter:
    """The impedance loop's own link-velocity estimate from the encoder angle.

    Per joint, the encoder difference ``(q_k - q_{k-1}) / dt`` through a second-order
    Butterworth low-pass at ``cutoff_hz`` (one value or one per joint). The plant's
    velocity channel is the same filter at 30 Hz (``[sensors] velocity_filter_hz``); its
    group delay, ``sqrt(2) / (2 pi f_c)`` = 7.5 ms at 30 Hz, is a lag inside the
    impedance loop of eq. 19. A higher cutoff on the faster joints trades noise (the
    difference of a 1e-4 rad white encoder noise grows like ``f_c^1.5``) for lag.

    No model-based estimate is provided: a predictor / corrector on eq. 1 has, on the
    falling branch of Table II's J4 curve, three velocities that balance the same torque
    (the prediction can settle on the wrong one), and it would need the worn arm's
    inertia, which the robot-only model lacks (the observer's ``tau_e_hat`` holds it only
    below its 10 Hz bandwidth).

    Parameters
    ----------
    cutoff_hz : float or sequence of float, Hz
    """

    def __init__(self, cutoff_hz: float | Sequence[float]) -> None:
        cut = [float(c) for c in np.atleast_1d(np.asarray(cutoff_hz, dtype=float))]
        if not all(math.isfinite(c) and c > 0 for c in cut):
            raise ParameterError(f"velocity filter cutoff {cutoff_hz} must be > 0 Hz")
        self.cutoff_hz = cutoff_hz
        self._cut = cut
        self._dt: float | None = None
        self._coef: list[tuple[float, float, float, float, float]] = []
        self.reset()

    def reset(self) -> None:
        """Forget the state (the next update starts at rest at its reading)."""
        self._q: list[float] | None = None
        self._s1: list[float] = []
        self._s2: list[float] = []

    def update_l(self, q: Sequence[float], dt: float) -> list[float]:
        """Advance one tick with the angle reading ``q`` (rad); the velocity (rad/s).

        Parameters
        ----------
        q : sequence of n float, rad
        dt : float, s

        Returns
        -------
        list of n float, rad/s (a new list)
        """
        n = len(q)
        if self._dt != dt or len(self._coef) != n:
            cut = self._cut * n if len(self._cut) == 1 else self._cut
            if len(cut) != n:
                raise ParameterError(f"velocity filter: {len(cut)} cutoffs for {n} joints; give "
                                     "one, or one per joint")
            self._coef = [butterworth2(c, dt) for c in cut]
            self._dt = dt
            self._q = None
        if self._q is None:
            self._q = list(q)
            self._s1 = [0.0] * n
            self._s2 = [0.0] * n
            return [0.0] * n
        prev, s1, s2 = self._q, self._s1, self._s2
        inv = 1.0 / dt
        out = [0.0] * n
        for i in range(n):  # transposed direct form II
            b0, b1, b2, a1, a2 = self._coef[i]
            x = (q[i] - prev[i]) * inv
            y = b0 * x + s1[i]
            s1[i] = b1 * x - a1 * y + s2[i]
            s2[i] = b2 * x - a2 * y
            out[i] = y
        self._q = list(q)
        return out
