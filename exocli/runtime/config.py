"""The runtime's one configuration object (:class:`RuntimeConfig`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, cast

from exocli.errors import ParameterError
from exocli.impedance import ImpedanceParams, WeightingFunction
from exocli.mpc import MPCConfig
from exocli.runtime.reference import SETTLE_S
from exocli.safety import SafetyLimits


@dataclass(frozen=True)
class RuntimeConfig:
    """Settings of the online method, shared by the planner and the controller.

    Parameters
    ----------
    limits : SafetyLimits
        The robot's joint range, velocity and torque limits (the supervisor's; the MPC's
        limits are derived from them, see :func:`session_mpc_config`).
    dt : float, s
        Control period (the controller's rate, 1 kHz by default).
    mpc_rate_hz : float, Hz
        Planner rate; ``1 / (mpc_rate_hz dt)`` must be an integer.
    band_k : float
        Safe band ``mu +- band_k sigma`` of the ProMP.
    settle_s : float, s
        Reference time after the ProMP mean duration.
    stop_s : float, s
        Deceleration time of the reference after the mean duration (``0 <= stop_s <=
        settle_s``; :class:`~exocli.runtime.reference.ReferenceTables`).
    adjust : bool
        True: the MPC adjusts the reference (eqs. 9-13); False: the reference is the ProMP
        mean itself (the score and ``w`` are still evaluated at the planner rate).
    mpc : MPCConfig or None
        None: :func:`session_mpc_config`.
    mpc_solver : str
        The MPC's QP solver (:func:`exocli.mpc.available_solvers`; default ``"daqp"``).
    mpc_warm_start : bool
        Warm-start the persistent QP from the previous planner tick.
    band_clamp : bool
        Keep the adjusted reference inside the band with the band barrier at every tick.
    band_barrier_s : float, s
        Time constant of the band barrier at an edge (> dt).
    band_tol : float, rad
        Tolerance of "inside the band".
    torque_coupling : float
        Gain on the impedance path of the score model (eq. 9 with ``tau_e`` from eq. 16):
        ``df/dq - torque_coupling w K_d df/dtau``; 0 is eq. 9 as printed.
    score_filter_s : float, s
        Time constant of the first-order filter on the score and gradient the MPC sees.
    weight_filter_s, weight_attack_s : float, s
        Time constants of the first-order filter on the score that eq. 17 maps to ``w``,
        while the score falls / rises (0: the raw score);
        :meth:`~exocli.runtime.planner.Planner._weight_score` says why.
    weighting : WeightingFunction
        ``w(s)`` of eq. 17.
    impedance : ImpedanceParams
        ``C_d``, ``K_d`` of eq. 16 and the impedance law's settings.
    observer : mapping
        Keyword arguments of :class:`~exocli.observer.InteractionObserver`.
    planner_timeout_s : float, s
        How long the controller waits for a planner answer (a remote planner) before it
        counts it as missing and holds.
    band_check_margin : float, rad
        How far past the band a planner answer may take the reference beyond where it
        already was before the controller refuses it.
    """

    limits: SafetyLimits
    dt: float = 0.001
    mpc_rate_hz: float = 100.0
    band_k: float = 2.0
    settle_s: float = SETTLE_S
    stop_s: float = 0.15
    adjust: bool = True
    mpc: MPCConfig | None = None
    mpc_solver: str = "daqp"
    mpc_warm_start: bool = True
    band_clamp: bool = True
    band_barrier_s: float = 0.01
    band_tol: float = 1e-4
    torque_coupling: float = 1.0
    score_filter_s: float = 0.05
    weight_filter_s: float = 0.15
    weight_attack_s: float = 0.02
    weighting: WeightingFunction = field(default_factory=WeightingFunction)
    impedance: ImpedanceParams = field(default_factory=ImpedanceParams)
    observer: Mapping[str, float | str | Sequence[float]] = field(default_factory=dict)
    planner_timeout_s: float = 0.01
    band_check_margin: float = 0.02

    def __post_init__(self) -> None:
        if self.observer is None:  # None: the observer's defaults
            object.__setattr__(self, "observer", {})
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ParameterError(f"runtime dt {self.dt} must be a positive number of seconds")
        every = self.mpc_rate_hz * self.dt
        if not (math.isfinite(every) and every > 0) or abs(round(1.0 / every) * every - 1.0) \
                > 1e-9:
            raise ParameterError(f"mpc_rate_hz {self.mpc_rate_hz} must divide the "
                                 f"{1 / self.dt:g} Hz loop")
        if not (math.isfinite(self.band_barrier_s) and self.band_barrier_s > self.dt):
            raise ParameterError(f"band_barrier_s {self.band_barrier_s} must be larger than "
                                 f"the control period {self.dt} s")
        if not (math.isfinite(self.stop_s) and 0.0 <= self.stop_s <= self.settle_s):
            raise ParameterError(f"stop_s {self.stop_s} must be in [0, settle = "
                                 f"{self.settle_s}] s")
        for name in ("weight_filter_s", "weight_attack_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ParameterError(f"{name} {v} must be >= 0 s")
        if not (math.isfinite(self.band_k) and self.band_k > 0):
            raise ParameterError(f"band_k {self.band_k} must be a positive number")
        if not (math.isfinite(self.planner_timeout_s) and self.planner_timeout_s > 0):
            raise ParameterError("planner_timeout_s must be a positive number of seconds")
        if self.mpc is not None and abs(self.mpc.dt - self.mpc_every * self.dt) > 1e-12:
            raise ParameterError(f"MPC dt {self.mpc.dt} s must equal 1 / mpc_rate_hz")

    @property
    def mpc_every(self) -> int:
        """Control ticks per planner tick."""
        return int(round(1.0 / (self.mpc_rate_hz * self.dt)))

    @property
    def mpc_config(self) -> MPCConfig:
        """The MPC's settings (:attr:`mpc` or :func:`session_mpc_config`)."""
        return self.mpc or session_mpc_config(self.mpc_rate_hz, self.limits)

    def with_overrides(self, **overrides: object) -> RuntimeConfig:
        """A copy with some fields replaced; unknown names raise ParameterError."""
        known = {f.name for f in fields(self)}
        bad = sorted(set(overrides) - known)
        if bad:
            raise ParameterError(f"unknown runtime setting(s) {bad}; known: {sorted(known)}")
        # the names are checked above; the values are the caller's, as dataclasses.replace
        return replace(self, **cast("dict[str, Any]", overrides))


def session_mpc_config(mpc_rate_hz: float, limits: SafetyLimits) -> MPCConfig:
    """The closed loop's MPC settings (:class:`exocli.mpc.MPCConfig`).

    ``dt = 1 / mpc_rate_hz``; the joint range minus the supervisor's margin and its brake
    velocity as limits; velocity tracking ``q_vel = 100``, input weight ``r = 1e-2``; no
    quadratic score cost (``q_s = 0``) and a weak score slack penalty (``1 xi + 0.1
    xi^2``): with a strong penalty the score, far above its bound on an impaired wearer,
    drives the adjustment bang-bang between the band edges; this setting yields smoothly
    towards the wearer (docs/decisions.md).
    """
    return MPCConfig(
        dt=1.0 / mpc_rate_hz, q_min=limits.inner_lower, q_max=limits.inner_upper,
        v_max=tuple(limits.brake_fraction * v for v in limits.velocity_limit),
        q_vel=100.0, r=1e-2, q_s=0.0, slack_linear=1.0, slack_quadratic=0.1)
