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


def _friction_curve_l(fm: Any, qd: list[float]) -> list[float]:
    """``F_hat(qd)`` of a friction model on plain lists."""
    fast = getattr(fm, "curve_l", None)
    if fast is not None:
        return fast(qd)
    return np.asarray(fm.curve(np.array(qd)), dtype=float).tolist()


@dataclass
class TransparentController:
    """Transparent mode for demonstrations (DESIGN.md section 3).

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
