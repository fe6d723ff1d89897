"""Low-level controllers of the SEA exoskeleton (plain numpy).

The controllers receive the robot's model as a duck-typed object with
``bias(q, qd) -> (n,)`` (C q' + g), ``gravity(q) -> (n,)``, and optionally
``mass_matrix(q)`` / ``inverse_dynamics(q, qd, qdd)`` (e.g. ``exocli.sim.plant.RobotModel``),
and a measurement with fields ``q, qd, tau_sea, theta, thetad`` (shape (n,) each).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from exocli.friction import friction_curve_of as _friction_curve_l


class DynamicsModel(Protocol):
    """What the controllers and the observer need from the robot's model."""

    def bias(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray: ...  # C q' + g, (n,)
    def gravity(self, q: np.ndarray) -> np.ndarray: ...  # g(q), (n,)
    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray,
                         qdd: np.ndarray) -> np.ndarray: ...  # (n,)


@dataclass
class SeaTorqueController:
    """SEA output-torque tracking through the motor side (eq. 2).

    With the motor reference ``theta_r = q + tau_d / K`` (so that ``tau_o = tau_d`` at
    ``theta = theta_r``)::

        u = tau_d + k_p (tau_d - tau_o) - k_d (theta' - q')

    Inserting into ``B theta'' + tau_o = u`` gives, for ``e = theta_r - theta`` and slowly
    varying ``q', tau_d``: ``B e'' + k_d e' + (1 + k_p) K e = 0``. The gains are set per
    joint from a closed-loop bandwidth and damping ratio:
    ``(1 + k_p) K / B = (2 pi f)^2``, ``k_d = 2 zeta sqrt((1 + k_p) K B)``. Defaults
    (20 Hz, zeta = 0.9) keep ``omega dt`` ~ 0.13 at 1 kHz, stable with sensor noise.

    Parameters
    ----------
    stiffness : ndarray, shape (n,), Nm/rad
        SEA K.
    motor_inertia : ndarray, shape (n,), kg m^2
        Motor-side B.
    bandwidth_hz : float
        Closed-loop torque bandwidth f, Hz (k_p >= 0 is enforced).
    damping : float
        Damping ratio zeta.
    """

    stiffness: np.ndarray
    motor_inertia: np.ndarray
    bandwidth_hz: float = 20.0
    damping: float = 0.9
    kp: np.ndarray = field(init=False)
    kd: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        K = np.asarray(self.stiffness, dtype=float)
        B = np.asarray(self.motor_inertia, dtype=float)
        self.stiffness, self.motor_inertia = K, B
        w2 = (2.0 * np.pi * self.bandwidth_hz) ** 2
        self.kp = np.maximum(w2 * B / K - 1.0, 0.0)
        self.kd = 2.0 * self.damping * np.sqrt((1.0 + self.kp) * K * B)
        self._gains = list(zip((1.0 + self.kp).tolist(), self.kp.tolist(), self.kd.tolist(),
                               strict=True))

    @classmethod
    def from_params(cls, params: Any, **kw: float) -> SeaTorqueController:
        """Build from a ``PlantParams``-like object (``stiffness``, ``motor_inertia``)."""
        return cls(params.stiffness, params.motor_inertia, **kw)

    def command(self, tau_d: np.ndarray, tau_o: np.ndarray, thetad: np.ndarray,
                qd: np.ndarray) -> np.ndarray:
        """Motor torque for a desired SEA torque.

        Parameters
        ----------
        tau_d : ndarray, shape (n,), Nm
            Desired SEA output torque.
        tau_o : ndarray, shape (n,), Nm
            Measured SEA torque.
        thetad : ndarray, shape (n,), rad/s
            Measured motor velocity.
        qd : ndarray, shape (n,), rad/s
            Measured (filtered) link velocity.

        Returns
        -------
        u : ndarray, shape (n,), Nm
        """
        return tau_d + self.kp * (tau_d - tau_o) - self.kd * (thetad - qd)

    def command_l(self, tau_d: list[float], tau_o: list[float], thetad: list[float],
                  qd: list[float]) -> list[float]:
        """:meth:`command` on plain lists (hot path; gains as set at construction)."""
        return [g1 * td - kp * to - kd * (w - v) for (g1, kp, kd), td, to, w, v
                in zip(self._gains, tau_d, tau_o, thetad, qd, strict=True)]


@dataclass
class GravityCompensation:
    """Hold the arm against the model's gravity: ``tau_d = g_model(q)`` through the SEA.

    Parameters
    ----------
    model : DynamicsModel
    sea : SeaTorqueController
    """

    model: Any
    sea: SeaTorqueController

    def desired_torque(self, m: Any) -> np.ndarray:
        """Desired SEA torque ``g(q)``, shape (n,), Nm."""
        return self.model.gravity(m.q)

    def update(self, m: Any, t: float = 0.0) -> np.ndarray:
        """Motor command ``u``, shape (n,), Nm, for measurement ``m``."""
        return self.sea.command(self.desired_torque(m), m.tau_sea, m.thetad, m.qd)

    def reset(self) -> None:
        """No internal state."""


def _model_bias_l(model: Any, q: list[float], qd: list[float]) -> list[float] | tuple:
    """``C q' + g`` of a model on plain lists (its ``bias_l`` if it has one)."""
    fast = getattr(model, "bias_l", None)
    if fast is not None:
        return fast(q, qd)
    return np.asarray(model.bias(np.array(q), np.array(qd)), dtype=float).tolist()


@dataclass
class TransparentController:
    """Transparent mode for demonstrations (docs/design.md, section 'Transparent mode').

    The SEA output torque tracks the robot's own model dynamics and the friction it knows::

        tau_d = C(q, q') q' + g(q) + F_hat(q')     (eq. 1 with tau_f_hat = -F_hat)

    so the wearer feels the robot's inertia (not compensated, no acceleration is measured)
    and the model errors only.

    Parameters
    ----------
    model : DynamicsModel
    friction_model : FrictionModel or None
        Known (nominal) friction; None compensates no friction.
    sea : SeaTorqueController
    """

    model: Any
    friction_model: Any
    sea: SeaTorqueController

    def desired_torque(self, m: Any) -> np.ndarray:
        """Desired SEA torque, shape (n,), Nm."""
        tau = self.model.bias(m.q, m.qd)
        if self.friction_model is not None:
            tau = tau + self.friction_model.curve(m.qd)
        return tau

    def update(self, m: Any, t: float = 0.0) -> np.ndarray:
        """Motor command ``u``, shape (n,), Nm, for measurement ``m`` at time ``t`` (s)."""
        return self.sea.command(self.desired_torque(m), m.tau_sea, m.thetad, m.qd)

    def update_l(self, q: list[float], qd: list[float], tau_sea: list[float],
                 thetad: list[float], t: float = 0.0) -> list[float]:
        """:meth:`update` on plain lists (hot path of the recording loop; same numbers)."""
        tau = _model_bias_l(self.model, q, qd)
        fm = self.friction_model
        if fm is not None:
            fr = _friction_curve_l(fm, qd)
        gains = self.sea._gains
        n = len(q)
        u = [0.0] * n
        for i in range(n):
            g1, kp, kd = gains[i]
            td = tau[i] + fr[i] if fm is not None else tau[i]
            u[i] = g1 * td - kp * tau_sea[i] - kd * (thetad[i] - qd[i])
        return u

    def reset(self) -> None:
        """No internal state."""


@dataclass
class TrackingController:
    """Trajectory tracking through the SEA (computed-torque / backstepping form).

    With ``e = q - q_f``, ``s = e' + alpha e`` and the reference acceleration
    ``q_r'' = q_f'' - alpha e'``, the desired link (SEA output) torque is::

        tau_d = M(q) q_r'' + C(q, q') q' + g(q) - K_s s + F_hat(q_f')

    (eq. 1 with ``tau_e = 0`` and ``tau_f_hat = -F_hat``), and the
    :class:`SeaTorqueController` makes the SEA torque track ``tau_d`` (eq. 2). With an exact
    model and a perfect torque loop the link obeys ``M s' = -K_s s + Y (psi_hat - psi)``
    (the error system of the adaptive law, eq. 15). ``M q_r'' + C q' + g`` is one
    inverse-dynamics call of the model. The friction compensation is evaluated at the
    velocity chosen by ``friction_velocity`` (default: the desired ``q_f'``).

    Parameters
    ----------
    model : DynamicsModel
        Needs ``inverse_dynamics`` (or ``inverse_dynamics_l`` on lists).
    sea : SeaTorqueController
    friction_model : object with ``curve(qd)`` / ``curve_l(qd)``, or None
        ``F_hat``; None compensates no friction. An adaptive law
        (:class:`exocli.friction.AdaptiveFrictionLaw`) can be passed directly: its
        current estimate is used at every call.
    alpha : float, 1/s
        Error-filter constant (paper: 10).
    k_s : float or ndarray (n,), Nm s/rad
        Feedback gain on ``s`` (docs/design.md, section 'Disturbance learning': 20).
    friction_velocity : {"desired", "measured", "hybrid"}
        Velocity at which ``F_hat`` is evaluated. ``"desired"``: ``q_f'`` (the paper's
        choice; noise-free). The true friction acts at ``q'``, so the closed loop gets
        ``F(q') - F_hat(q_f') ~ F'(v) e'``: where the curve falls faster than ``K_s``
        (J4 of Table II: ``F'`` down to -18.6 Nm s/rad against ``K_s`` = 5) that is negative
        damping and the joint stick-slips (Notes), even with the true friction as ``F_hat``.
        ``"measured"``: the measured ``q'`` (cancels the
        negative slope, but the sign chatters with the velocity noise around rest).
        ``"hybrid"``: ``sgn(q_f') |q'|`` -- the magnitude at the measured speed (cancels
        the slope), the direction from the reference (no chatter at rest or at turns).

    Notes
    -----
    No setting of this controller makes J4 of Table II slide smoothly at low speed. Link
    inertia 0.0187 kg m^2, SEA spring 300 Nm/rad and ``dF/dq'`` = -18.6 Nm s/rad put a pole
    of ``M s^2 + dF/dq' s + K`` at +978 1/s: sliding on the falling branch (``|q'| <
    0.567`` rad/s) grows e-fold every 1.0 ms (one tick), faster than the 30 Hz velocity
    filter and the SEA can react (to cancel the 5.3 Nm drop of the curve in the ~2 ms of a
    breakaway the motor would need ~350 Nm, against a 48 Nm peak). A larger ``K_s`` does
    not outrun that pole either: it only trades sticking for chatter through the velocity
    noise. The friction is therefore learnt from the smooth windows of the movement
    (:class:`exocli.friction.PredictionErrorFrictionLaw`).
    """

    model: Any
    sea: SeaTorqueController
    friction_model: Any = None
    alpha: float = 10.0
    k_s: Any = 20.0
    friction_velocity: str = "desired"

    def __post_init__(self) -> None:
        from exocli.errors import ParameterError

        n = len(np.atleast_1d(self.sea.stiffness))
        ks = np.broadcast_to(np.asarray(self.k_s, dtype=float), (n,)).copy()
        if not (self.alpha > 0 and np.isfinite(self.alpha)):
            raise ParameterError(f"alpha must be a positive number, got {self.alpha!r}")
        if not np.all(np.isfinite(ks)) or np.any(ks < 0):
            raise ParameterError(f"k_s must be >= 0 per joint, got {self.k_s!r}")
        self._ks = ks.tolist()
        if self.friction_velocity not in ("desired", "measured", "hybrid"):
            raise ParameterError("friction_velocity must be 'desired', 'measured' or "
                                 f"'hybrid', got {self.friction_velocity!r}")
        fast = getattr(self.model, "inverse_dynamics_l", None)
        self._id_l = fast if fast is not None else (
            lambda q, qd, a: np.asarray(self.model.inverse_dynamics(
                np.array(q), np.array(qd), np.array(a)), dtype=float).tolist())

    def friction_velocity_l(self, qd: list[float], qd_f: list[float]) -> list[float]:
        """Velocity at which ``F_hat`` is evaluated (see ``friction_velocity``), rad/s."""
        mode = self.friction_velocity
        if mode == "desired":
            return qd_f
        if mode == "measured":
            return qd
        return [abs(v) if vf > 0.0 else (-abs(v) if vf < 0.0 else 0.0)
                for v, vf in zip(qd, qd_f, strict=True)]

    def desired_torque_l(self, q: list[float], qd: list[float], q_f: list[float],
                         qd_f: list[float], qdd_f: list[float],
                         f_hat: list[float] | None = None) -> list[float]:
        """``tau_d`` on plain lists (hot path); ``f_hat`` overrides ``friction_model``."""
        al = self.alpha
        n = len(q)
        qrdd = [0.0] * n
        s = [0.0] * n
        for i in range(n):
            ed = qd[i] - qd_f[i]
            qrdd[i] = qdd_f[i] - al * ed  # q_r'' = q_f'' - alpha e'
            s[i] = ed + al * (q[i] - q_f[i])  # s = e' + alpha e
        tau = self._id_l(q, qd, qrdd)  # M q_r'' + C q' + g
        if f_hat is None and self.friction_model is not None:
            f_hat = _friction_curve_l(self.friction_model, self.friction_velocity_l(qd, qd_f))
        ks = self._ks
        if f_hat is None:
            return [tau[i] - ks[i] * s[i] for i in range(n)]
        return [tau[i] - ks[i] * s[i] + f_hat[i] for i in range(n)]

    def update_l(self, q: list[float], qd: list[float], tau_sea: list[float],
                 thetad: list[float], q_f: list[float], qd_f: list[float],
                 qdd_f: list[float], f_hat: list[float] | None = None) -> list[float]:
        """Motor command ``u`` on plain lists (hot path of the identification loop).

        :meth:`desired_torque_l` and :meth:`SeaTorqueController.command_l` in one loop (the
        same operations in the same order: the same numbers).
        """
        al = self.alpha
        n = len(q)
        qrdd = [qdd_f[i] - al * (qd[i] - qd_f[i]) for i in range(n)]  # q_r''
        tau = self._id_l(q, qd, qrdd)  # M q_r'' + C q' + g
        if f_hat is None and self.friction_model is not None:
            f_hat = _friction_curve_l(self.friction_model, self.friction_velocity_l(qd, qd_f))
        ks, gains = self._ks, self.sea._gains
        u = [0.0] * n
        for i in range(n):
            s = (qd[i] - qd_f[i]) + al * (q[i] - q_f[i])  # s = e' + alpha e
            td = tau[i] - ks[i] * s if f_hat is None else tau[i] - ks[i] * s + f_hat[i]
            g1, kp, kd = gains[i]
            u[i] = g1 * td - kp * tau_sea[i] - kd * (thetad[i] - qd[i])
        return u

    def desired_torque(self, m: Any, q_f: np.ndarray, qd_f: np.ndarray,
                       qdd_f: np.ndarray) -> np.ndarray:
        """Desired SEA torque ``tau_d``.

        Parameters
        ----------
        m : Measurement
            Fields ``q, qd`` (shape (n,)).
        q_f, qd_f, qdd_f : ndarray, shape (n,), rad, rad/s, rad/s^2
            Reference.

        Returns
        -------
        ndarray, shape (n,), Nm
        """
        lst = [np.asarray(x, dtype=float).ravel().tolist() for x in (m.q, m.qd, q_f, qd_f, qdd_f)]
        return np.array(self.desired_torque_l(*lst))

    def update(self, m: Any, q_f: np.ndarray, qd_f: np.ndarray,
               qdd_f: np.ndarray) -> np.ndarray:
        """Motor command ``u``, shape (n,), Nm, for measurement ``m`` and the reference."""
        return self.sea.command(self.desired_torque(m, q_f, qd_f, qdd_f), m.tau_sea,
                                m.thetad, m.qd)

    def reset(self) -> None:
        """No internal state (the adaptive law is reset by its owner)."""
