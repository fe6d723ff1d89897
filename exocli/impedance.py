"""Variable impedance (paper section IV, eqs. 16-17).

The score weighting function (eq. 17), the variable impedance model (eq. 16), the
impedance vector (eq. 18) and the interaction control law (eq. 19).  numpy / plain Python
only (the robot model is duck-typed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from exocli.errors import ParameterError
from exocli.friction import FrictionModel

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class WeightingFunction:
    """Score weighting ``w(s) = l1 tanh(-s / m + h) + l2`` (eq. 17).

    The variable impedance model (eq. 16) is
    ``C_d (q' - q_d') + K_d (q - q_d) = tau_e / w(s)``: the interaction torque is divided
    by ``w``, so a larger ``w`` means a smaller deviation from the reference for the same
    torque, i.e. a *higher* effective impedance.  The paper writes "two positive
    constants" but uses ``l1 < 0`` in every example; with ``l1 < 0`` the tanh term
    *rises* with ``s`` (``tanh(-s/m + h)`` falls from +1 to -1), so ``w`` goes from
    ``l2 - |l1|`` inside the safe region (small score) to ``l2 + |l1|`` outside it.  The
    transition is centred at ``s = m h`` with a width of a few ``m``.

    Defaults are the paper's parameters (docs/design.md, section 'Interaction
    control'): ``l1 = -4.5, m = 0.1, h = 36, l2 = 10.5``: ``w(0) = 6``,
    ``w(s >> 3.6) = 15``, switching around ``s = 3.6``.  Fig. 4's example is
    ``WeightingFunction(l1=-4.5, l2=5.5, m=0.4, h=10)``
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
                                 "(paper: 0.1); it scales the score in eq. 17")
        if self.l2 - abs(self.l1) <= 0:
            raise ParameterError(
                f"weighting function l2={self.l2}, l1={self.l1}: w(s) can reach "
                f"{self.l2 - abs(self.l1)} <= 0; raise l2 above |l1| (paper: l2=10.5, l1=-4.5)"
            )

    def __call__(self, s: ArrayLike) -> FloatArray | float:
        """``w(s)`` (eq. 17), elementwise; a float for a scalar ``s``.

        A Python float takes ``math.tanh`` (the online path: no numpy call per planner
        tick); arrays take ``np.tanh``, which can differ from it in the last bit.
        """
        if isinstance(s, float):
            return self.l1 * math.tanh(-s / self.m + self.h) + self.l2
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


# ----------------------------------------------------------------------------- eqs. 16, 18-19

_FRICTION_VELOCITIES = ("hybrid", "desired", "measured")


def _joint_vector(value: float | tuple[float, ...] | list[float] | None, n: int, name: str,
                  allow_zero: bool = False) -> list[float]:
    """Broadcast a scalar or per-joint sequence to ``n`` validated floats."""
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.size == 1:
        arr = np.full(n, float(arr[0]))
    if arr.shape != (n,):
        raise ParameterError(f"impedance {name} must be a scalar or {n} values (one per "
                             f"joint), got {np.shape(value)}")
    ok = np.all(np.isfinite(arr)) and (np.all(arr >= 0) if allow_zero else np.all(arr > 0))
    if not ok:
        raise ParameterError(f"impedance {name}={value}: must be finite and "
                             f"{'>= 0' if allow_zero else '> 0'} per joint")
    return [float(a) for a in arr]


@dataclass(frozen=True)
class ImpedanceParams:
    """Parameters of the variable impedance controller (eqs. 16, 18-19).

    Scalars apply to every joint; tuples give one value per joint (diagonal matrices).

    Parameters
    ----------
    damping : float or tuple of float
        ``C_d`` of eq. 16, Nm s/rad (paper: 30 I).
    stiffness : float or tuple of float
        ``K_d`` of eq. 16, Nm/rad (paper: 50 I).
    k_z : float or tuple of float
        ``K_z`` of eq. 19, gain on the impedance vector ``z`` (a velocity), Nm s/rad.
        With an exact model the link obeys ``M z' + (C + K_z) z = d`` (``d`` the model,
        friction and observer errors), so ``K_z / M`` is the bandwidth of the impedance
        loop (30 Nm s/rad on M ~ 0.1-0.6 kg m^2: 50-300 rad/s). Default 30 with
        ``sea_damping = 3`` (with 3-4, 40-60 are stable but no better; docs/decisions.md,
        "Impedance control as a cascade").
    sea_bandwidth_hz, sea_damping : float
        Torque-loop bandwidth (Hz) and damping ratio of the
        :class:`~exocli.control.SeaTorqueController` built by
        :meth:`ImpedanceController.from_plant` and the sessions. Default
        damping 3 (overdamped): the loop's ``- k_d (theta' - q')`` term is then a strong
        motor-to-link velocity damping (the role of eq. 19's ``K_v`` term), which an
        underdamped loop (0.9) lacks: it rings at the SEA/link mode.
    feedforward_hz, feedforward_limit : float
        The torque loop's rate feed-forward ``+ k_d tau_d' / K`` (the motor reference
        velocity ``theta_r' = q' + tau_d' / K`` in its damping term, so the loop damps the
        tracking error instead of the spring deflection rate; it cancels the slow 3.4 Hz
        pole of the overdamped loop): ``tau_d'`` is a first-order filtered difference of
        ``tau_d`` at ``feedforward_hz`` (Hz), the feed-forward clipped to
        ``+- feedforward_limit`` (Nm).
        Cutoff (Hz) of the ``tau_d'`` filter and clip of the feedforward (Nm).
    dt : float
        Control period of :meth:`ImpedanceController.update_l` (s), for ``tau_d'``.
    friction_velocity : str
        Velocity at which ``F_hat`` is evaluated: ``"desired"`` (default; the adjusted
        reference velocity ``q_d'``: smooth, known ahead of the link, the standard
        feed-forward against stick-slip), ``"hybrid"`` (sign of ``q_d'``, magnitude of the
        measured ``q'``: cancels the falling slope of the curve, but through the measured
        velocity's lag) or ``"measured"`` (``q'``).
    friction_eps : float or None
        Smooth-sign width (rad/s) of the friction *compensation* ``F_hat`` (eq. 14's
        ``sgn``, ``tanh(v / eps)``), for a :class:`~exocli.friction.FrictionModel`; None:
        the model's own (the identified 0.01 rad/s, as sharp as the plant's). Default
        0.2: a regularised compensation. With the sharp sign, ``F_hat(q_d')`` steps by
        ``2 a`` (J4: 12 Nm) within a few ms at every reversal of the reference, which the
        SEA cannot deliver (12 Nm is ~0.04 rad of spring, >= 16 ms of motor travel at
        the 48 Nm peak) and which kicks the link off the falling branch of Table II's J4
        curve; with 0.2 the step is spread over ``|q_d'| < ~0.4`` rad/s and the link
        passes the reversals with fewer stick-slip cycles (docs/decisions.md, "Impedance
        control as a cascade").
    velocity_filter_hz : float, tuple of float or None
        Cutoff (Hz, one or one per joint) of a faster link-velocity estimate for the
        impedance loop (:class:`~exocli.observer.VelocityFilter`, built by the session,
        which passes the plant's 30 Hz velocity channel as ``qd_ff``); None (default):
        the 30 Hz channel itself. ``(30, 60, 100)`` on J1, J2, J4 lowers the impedance
        error ratio by a further 0-15 % for ~10 % more motor-command activity
        (RMS change of ``u`` per 10 ms, damped-elbow: 6.0 against 5.4 Nm); it is specific
        to this plant's joints, so not the default. One cutoff for every joint (45-60 Hz)
        adds command noise on J1 (its small torque is then noisier in the healthy data
        the grader learns from) and, the grader retrained, delays the spasm detection
        to 50-60 ms (goal 50 ms).
    """

    damping: float | tuple[float, ...] = 30.0
    stiffness: float | tuple[float, ...] = 50.0
    k_z: float | tuple[float, ...] = 30.0
    sea_bandwidth_hz: float = 20.0
    sea_damping: float = 3.0
    friction_velocity: str = "desired"
    feedforward_hz: float = 40.0
    feedforward_limit: float = 10.0
    dt: float = 0.001
    friction_eps: float | None = 0.2
    velocity_filter_hz: float | tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("damping", "stiffness", "k_z"):
            v = getattr(self, name)
            if v is not None and np.ndim(v) > 0:
                object.__setattr__(self, name, tuple(float(a) for a in np.ravel(v)))
            if v is not None:
                arr = np.atleast_1d(np.asarray(getattr(self, name), dtype=float))
                if not (np.all(np.isfinite(arr)) and np.all(arr >= 0)):
                    raise ParameterError(f"impedance {name}={v}: must be finite and >= 0")
        for name in ("damping", "stiffness"):
            if np.any(np.atleast_1d(np.asarray(getattr(self, name), dtype=float)) <= 0):
                raise ParameterError(f"impedance {name} must be > 0 (C_d is inverted in "
                                     "eq. 18; paper: C_d = 30, K_d = 50)")
        if self.friction_velocity not in _FRICTION_VELOCITIES:
            raise ParameterError("impedance friction_velocity must be one of "
                                 f"{', '.join(_FRICTION_VELOCITIES)}, got "
                                 f"{self.friction_velocity!r}")
        if not (math.isfinite(self.sea_bandwidth_hz) and self.sea_bandwidth_hz > 0):
            raise ParameterError(f"sea_bandwidth_hz must be > 0, got {self.sea_bandwidth_hz}")
        if not (math.isfinite(self.sea_damping) and self.sea_damping > 0):
            raise ParameterError(f"sea_damping must be > 0, got {self.sea_damping}")
        for name in ("feedforward_hz", "feedforward_limit", "dt"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ParameterError(f"impedance {name} must be > 0, got {v}")
        if self.friction_eps is not None and not (math.isfinite(self.friction_eps)
                                                  and self.friction_eps > 0):
            raise ParameterError("impedance friction_eps must be > 0 rad/s or None, got "
                                 f"{self.friction_eps}")
        vf = self.velocity_filter_hz
        if vf is not None:
            if np.ndim(vf) > 0:
                object.__setattr__(self, "velocity_filter_hz",
                                   tuple(float(a) for a in np.ravel(vf)))
            arr = np.atleast_1d(np.asarray(self.velocity_filter_hz, dtype=float))
            if not (arr.size and np.all(np.isfinite(arr)) and np.all(arr > 0)
                    and np.all(arr < 0.5 / self.dt)):
                raise ParameterError(f"impedance velocity_filter_hz={vf}: must be > 0 and "
                                     f"below the Nyquist frequency {0.5 / self.dt:g} Hz, or "
                                     "None")


def impedance_error(q: ArrayLike, qd: ArrayLike, q_d: ArrayLike, qd_d: ArrayLike,
                    tau_e: ArrayLike, w: ArrayLike,
                    params: ImpedanceParams | None = None) -> FloatArray:
    """Residual of the variable impedance model (eq. 16, the paper's Fig. 7).

    ``C_d (q' - q_d') + K_d (q - q_d) - tau_e / w(s)``; zero when eq. 16 holds. It equals
    ``C_d z`` for the impedance vector ``z`` of eq. 18.

    Parameters
    ----------
    q, qd : array_like, shape (n,) or (m, n), rad, rad/s
    q_d, qd_d : array_like, shape (n,) or (m, n), rad, rad/s
        (Adjusted) reference.
    tau_e : array_like, shape (n,) or (m, n), Nm
    w : float or array_like, shape () or (m,)
        Weighting ``w(s)`` (eq. 17), one per sample.
    params : ImpedanceParams, optional
        ``C_d`` and ``K_d`` (default: the paper's 30 I and 50 I).

    Returns
    -------
    ndarray, shape of ``q``, Nm
    """
    p = params or ImpedanceParams()
    qa = np.asarray(q, dtype=float)
    n = qa.shape[-1]
    cd = np.array(_joint_vector(p.damping, n, "damping"))
    kd = np.array(_joint_vector(p.stiffness, n, "stiffness"))
    wa = np.asarray(w, dtype=float)
    if wa.ndim == 1:
        wa = wa[:, None]
    return (cd * (np.asarray(qd, dtype=float) - np.asarray(qd_d, dtype=float))
            + kd * (qa - np.asarray(q_d, dtype=float)) - np.asarray(tau_e, dtype=float) / wa)


@dataclass
class ImpedanceTerms:
    """Every term of eqs. 18-19 at one tick (numpy, shape (n,) unless noted).

    Attributes
    ----------
    qr_d : rad/s -- reference velocity ``q_r'`` (eq. 18)
    qr_dd : rad/s^2 -- ``q_r''`` (analytic, see :meth:`ImpedanceController.terms`)
    z : rad/s -- impedance vector ``q' - q_r'`` (eq. 18)
    mass : shape (n, n), kg m^2 -- ``M(q)``
    m_qr_dd : Nm -- ``M q_r''``
    c_qr_d : Nm -- ``C(q, q') q_r'`` (Christoffel form)
    gravity : Nm -- ``g(q)``
    f_hat : Nm -- friction compensation ``F_hat = -tau_f_hat``
    tau_d : Nm -- desired link torque of the cascade law
    u : Nm -- motor command
    """

    qr_d: FloatArray
    qr_dd: FloatArray
    z: FloatArray
    mass: FloatArray
    m_qr_dd: FloatArray
    c_qr_d: FloatArray
    gravity: FloatArray
    f_hat: FloatArray
    tau_d: FloatArray
    u: FloatArray


class ImpedanceController:
    """Variable impedance control (eqs. 16, 18, 19) of the SEA exoskeleton.

    Impedance vector and reference velocity (eq. 18), with ``Lambda = C_d^-1 K_d``::

        q_r'  = q_d' - Lambda (q - q_d) + (1 / w) C_d^-1 tau_e_hat
        z     = q' - q_r'                       (= C_d^-1 * impedance error, eq. 16)
        q_r'' = q_d'' - Lambda (q' - q_d')      (d/dt[(1/w) C_d^-1 tau_e_hat] neglected)

    The neglected term is the rate of the weighted interaction torque; differentiating
    the observer's estimate would inject its noise (``M d/dt(tau_e / (w C_d))`` is
    ~0.05 Nm for a 10 Nm change over 0.3 s at w = 6). ``q_d''`` is the adjusted
    reference acceleration (the MPC input ``u_a``), known exactly.

    Control law, a cascade: the desired *link* torque of eq. 19::

        tau_d = M q_r'' + C(q, q') q_r' + g - tau_f_hat - tau_e_hat - K_z z

    (``tau_f_hat = -F_hat``) tracked by the :class:`~exocli.control.SeaTorqueController`,
    whose ``u = tau_d + k_p (tau_d - tau_o) - k_d (theta' - q')`` plays the role of the
    actuator terms ``-K_v (q' - theta') + B q_r''`` of eq. 19. With a perfect torque
    loop the link obeys ``M z' + (C + K_z) z = (tau_e - tau_e_hat) + (tau_f - tau_f_hat)``.

    The friction compensation uses a regularised sign (``friction_eps``) and the torque
    loop a rate feed-forward (``feedforward_hz``); the measurements that chose them are in
    docs/decisions.md, "Impedance control as a cascade". The cascade is the only
    realisation: eq. 19 as a motor torque relies on the singular perturbation
    ``theta ~ q`` (a stiff SEA), and this plant's spring/motor mode at ``sqrt(K / B)``
    ~ 9 Hz (J1, J2) is not fast against the impedance loop.

    ``C(q, q') q_r'`` uses the Christoffel form, evaluated from the model's bias
    ``h(q, v) = C(q, v) v`` (symmetric bilinear in its two velocity arguments):
    ``C(q, q') q_r' = [h(q, q' + q_r') - h(q, q' - q_r')] / 4``. ``M q_r'' + g`` is one
    inverse-dynamics call: three calls per tick.

    Parameters
    ----------
    model : RobotModel-like
        ``inverse_dynamics_l`` (lists) or ``inverse_dynamics`` (numpy), ``mass_matrix``
        for :meth:`terms`.
    friction_model : FrictionModel-like or None
        ``curve_l`` / ``curve``: ``F_hat`` (the robot's ``[model]`` friction by default
        in sessions); None compensates no friction.
    sea : SeaTorqueController
        Torque loop; its ``stiffness`` (K) and ``kd`` give the rate feed-forward's gain.
    params : ImpedanceParams, optional
    weighting : WeightingFunction, optional
        Only used by :meth:`weight` (the session passes ``w`` explicitly).
    """

    def __init__(self, model: Any, friction_model: Any | None, sea: Any,
                 params: ImpedanceParams | None = None,
                 weighting: WeightingFunction | None = None) -> None:
        self.model = model
        self.friction_model = friction_model
        self.sea = sea
        self.params = params or ImpedanceParams()
        self.weighting = weighting or WeightingFunction()
        K = np.asarray(sea.stiffness, dtype=float).ravel()
        n = K.size
        self.n = n
        p = self.params
        self._cd = _joint_vector(p.damping, n, "damping")
        self._kd = _joint_vector(p.stiffness, n, "stiffness")
        self._inv_cd = [1.0 / c for c in self._cd]
        self._lam = [k / c for k, c in zip(self._kd, self._cd, strict=True)]
        self._kz = _joint_vector(p.k_z, n, "k_z", allow_zero=True)
        self._zeros = [0.0] * n
        fast = getattr(model, "inverse_dynamics_l", None)
        self._id_l = fast if fast is not None else (
            lambda q, qd, a: np.asarray(model.inverse_dynamics(
                np.array(q), np.array(qd), np.array(a)), dtype=float).tolist())
        fm = friction_model
        if fm is not None and p.friction_eps is not None and type(fm) is FrictionModel:
            fm = FrictionModel(fm.names, fm.params, p.friction_eps)  # regularised sign
        if fm is None:
            self._fric = None
        else:
            fl = getattr(fm, "curve_l", None)
            self._fric = fl if fl is not None else (
                lambda v: np.asarray(fm.curve(np.array(v)), dtype=float).tolist())
        self._fv = p.friction_velocity
        kd_sea = np.asarray(getattr(sea, "kd", np.zeros(n)), dtype=float).ravel()
        self._kd_over_k = (kd_sea / K).tolist()
        self._ff_a = 1.0 - math.exp(-2.0 * math.pi * p.feedforward_hz * p.dt)
        self._ff_inv_dt = 1.0 / p.dt
        self._ff_lim = float(p.feedforward_limit)
        self._td_prev: list[float] | None = None
        self._td_rate = [0.0] * n

    @classmethod
    def from_plant(cls, plant_params: Any, model: Any, friction_model: Any | None,
                   params: ImpedanceParams | None = None,
                   weighting: WeightingFunction | None = None) -> ImpedanceController:
        """Build with a :class:`~exocli.control.SeaTorqueController` from ``PlantParams``.

        The torque loop uses ``params.sea_bandwidth_hz`` and ``params.sea_damping``.
        """
        from exocli.control import SeaTorqueController

        p = params or ImpedanceParams()
        sea = SeaTorqueController.from_params(plant_params, bandwidth_hz=p.sea_bandwidth_hz,
                                              damping=p.sea_damping)
        return cls(model, friction_model, sea, p, weighting)

    # ---------------------------------------------------------------- pieces
    def weight(self, s: float) -> float:
        """``w(s)`` of the controller's weighting function (eq. 17)."""
        return float(self.weighting(s))

    def reference_velocity_l(self, q: list[float], q_d: list[float], qd_d: list[float],
                             tau_e_hat: list[float], w: float) -> list[float]:
        """``q_r' = q_d' - C_d^-1 K_d (q - q_d) + (1/w) C_d^-1 tau_e_hat`` (eq. 18), rad/s."""
        inv_w = 1.0 / w
        lam, icd = self._lam, self._inv_cd
        return [qd_d[i] - lam[i] * (q[i] - q_d[i]) + inv_w * icd[i] * tau_e_hat[i]
                for i in range(self.n)]

    def reference_acceleration_l(self, qd: list[float], qd_d: list[float],
                                 qdd_d: list[float]) -> list[float]:
        """``q_r'' = q_d'' - C_d^-1 K_d (q' - q_d')``, rad/s^2 (d/dt(tau_e/w) neglected)."""
        lam = self._lam
        return [qdd_d[i] - lam[i] * (qd[i] - qd_d[i]) for i in range(self.n)]

    def friction_velocity_l(self, qd: list[float], qd_d: list[float]) -> list[float]:
        """Velocity at which ``F_hat`` is evaluated (``params.friction_velocity``), rad/s."""
        mode = self._fv
        if mode == "desired":
            return qd_d
        if mode == "measured":
            return qd
        return [abs(v) if vf > 0.0 else (-abs(v) if vf < 0.0 else 0.0)
                for v, vf in zip(qd, qd_d, strict=True)]

    def _parts_l(self, q: list[float], qd: list[float], q_d: list[float], qd_d: list[float],
                 qdd_d: list[float], tau_e_hat: list[float], w: float
                 ) -> tuple[list[float], list[float], list[float], tuple, list[float],
                            list[float]]:
        """(q_r', q_r'', z, M q_r'' + g, C q_r', F_hat) on lists."""
        n = self.n
        qr_d = self.reference_velocity_l(q, q_d, qd_d, tau_e_hat, w)
        qr_dd = self.reference_acceleration_l(qd, qd_d, qdd_d)
        z = [qd[i] - qr_d[i] for i in range(n)]
        mg = self._id_l(q, self._zeros, qr_dd)  # M q_r'' + g
        vp = [qd[i] + qr_d[i] for i in range(n)]
        vm = [qd[i] - qr_d[i] for i in range(n)]
        hp = self._id_l(q, vp, self._zeros)
        hm = self._id_l(q, vm, self._zeros)
        cqr = [0.25 * (hp[i] - hm[i]) for i in range(n)]  # C(q, q') q_r', Christoffel form
        fr = self._fric
        f_hat = fr(self.friction_velocity_l(qd, qd_d)) if fr is not None else self._zeros
        return qr_d, qr_dd, z, mg, cqr, f_hat

    def desired_torque_l(self, q: list[float], qd: list[float], q_d: list[float],
                         qd_d: list[float], qdd_d: list[float], tau_e_hat: list[float],
                         w: float) -> list[float]:
        """Cascade desired link torque (eq. 19 without the actuator terms), Nm."""
        _qr_d, _qr_dd, z, mg, cqr, f_hat = self._parts_l(q, qd, q_d, qd_d, qdd_d,
                                                          tau_e_hat, w)
        kz = self._kz
        # eq. 19: M q_r'' + C q_r' + g - tau_f_hat - tau_e_hat - K_z z  (tau_f_hat = -F_hat)
        return [mg[i] + cqr[i] + f_hat[i] - tau_e_hat[i] - kz[i] * z[i]
                for i in range(self.n)]

    def update_l(self, q: list[float], qd: list[float], tau_sea: list[float],
                 thetad: list[float], q_d: list[float], qd_d: list[float],
                 qdd_d: list[float], tau_e_hat: list[float], w: float,
                 qd_ff: list[float] | None = None) -> list[float]:
        """Motor command ``u`` (Nm) on plain lists (the 1 kHz hot path).

        Parameters
        ----------
        q, qd : list of float, rad, rad/s -- measured (validated) link state
        tau_sea : list of float, Nm -- measured SEA torque
        thetad : list of float, rad/s -- measured motor velocity
        q_d, qd_d, qdd_d : list of float -- adjusted reference (rad, rad/s, rad/s^2)
        tau_e_hat : list of float, Nm -- observer estimate
        w : float -- weighting ``w(s)`` (eq. 17), > 0
        qd_ff : list of float or None, rad/s
            Velocity in the ``-K_z z`` term of the ``tau_d`` that the torque-loop rate
            feed-forward differentiates (None: ``qd``). The session passes the plant's
            30 Hz velocity channel when ``qd`` is the faster
            :class:`~exocli.observer.VelocityFilter`: differentiated, the faster
            estimate's noise doubles the motor-command activity (RMS step of ``u``
            10.5 Nm against 6.0 Nm, damped-elbow) for a similar impedance error.
        """
        n = self.n
        _qr_d, _qr_dd, z, mg, cqr, f_hat = self._parts_l(q, qd, q_d, qd_d, qdd_d, tau_e_hat,
                                                          w)
        kz = self._kz
        # eq. 19's desired link torque, tracked by the SEA torque loop
        td = [mg[i] + cqr[i] + f_hat[i] - tau_e_hat[i] - kz[i] * z[i] for i in range(n)]
        u = self.sea.command_l(td, tau_sea, thetad, qd)
        # the torque loop's rate feed-forward k_d tau_d' / K (ImpedanceParams)
        prev, rate, a, idt = self._td_prev, self._td_rate, self._ff_a, self._ff_inv_dt
        if qd_ff is not None:  # tau_d with qd_ff in -K_z z, for its rate only
            td = [td[i] + kz[i] * (qd[i] - qd_ff[i]) for i in range(n)]
        if prev is not None:
            for i in range(n):
                rate[i] += a * ((td[i] - prev[i]) * idt - rate[i])
        self._td_prev = td
        kdk, lim = self._kd_over_k, self._ff_lim
        for i in range(n):
            ff = kdk[i] * rate[i]
            u[i] += lim if ff > lim else (-lim if ff < -lim else ff)
        return u

    # ---------------------------------------------------------------- numpy API
    def update(self, m: Any, q_d: ArrayLike, qd_d: ArrayLike, qdd_d: ArrayLike,
               tau_e_hat: ArrayLike, w: float, qd_ff: ArrayLike | None = None) -> FloatArray:
        """Motor command ``u``, shape (n,), Nm, for a measurement ``m``.

        Parameters
        ----------
        m : Measurement-like
            ``q, qd, tau_sea, thetad``, shape (n,) each.
        q_d, qd_d, qdd_d : array_like, shape (n,), rad, rad/s, rad/s^2
        tau_e_hat : array_like, shape (n,), Nm
        w : float
        qd_ff : array_like, shape (n,), rad/s, optional (see :meth:`update_l`)
        """
        lst = [np.asarray(x, dtype=float).ravel().tolist()
               for x in (m.q, m.qd, m.tau_sea, m.thetad, q_d, qd_d, qdd_d, tau_e_hat)]
        ff = None if qd_ff is None else np.asarray(qd_ff, dtype=float).ravel().tolist()
        return np.array(self.update_l(*lst, float(w), qd_ff=ff))

    def terms(self, m: Any, q_d: ArrayLike, qd_d: ArrayLike, qdd_d: ArrayLike,
              tau_e_hat: ArrayLike, w: float) -> ImpedanceTerms:
        """Every term of eqs. 18-19 at one tick (for tests and figures)."""
        q, qd, tau_sea, thetad, qdl, qddl, qdddl, tel = [
            np.asarray(x, dtype=float).ravel().tolist()
            for x in (m.q, m.qd, m.tau_sea, m.thetad, q_d, qd_d, qdd_d, tau_e_hat)]
        qr_d, qr_dd, z, mg, cqr, f_hat = self._parts_l(q, qd, qdl, qddl, qdddl, tel, float(w))
        g = np.asarray(self._id_l(q, self._zeros, self._zeros), dtype=float)
        mass = np.asarray(self.model.mass_matrix(np.array(q)), dtype=float)
        td = self.desired_torque_l(q, qd, qdl, qddl, qdddl, tel, float(w))
        state = (self._td_prev, list(self._td_rate))  # terms() does not advance the filter
        u = self.update_l(q, qd, tau_sea, thetad, qdl, qddl, qdddl, tel, float(w))
        self._td_prev, self._td_rate = state
        return ImpedanceTerms(qr_d=np.array(qr_d), qr_dd=np.array(qr_dd), z=np.array(z),
                              mass=mass, m_qr_dd=np.asarray(mg) - g, c_qr_d=np.array(cqr),
                              gravity=g, f_hat=np.array(f_hat), tau_d=np.array(td),
                              u=np.array(u))

    def reset(self) -> None:
        """Clear the ``tau_d'`` filter of the torque-loop feedforward (the only state)."""
        self._td_prev = None
        self._td_rate = [0.0] * self.n
