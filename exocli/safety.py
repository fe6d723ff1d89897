"""Safety supervisor of the 1 kHz loop: limits, sensor faults, safe hold.

See docs/design.md, section 'Safety supervisor'.

Every tick the supervisor sees the raw measurement and, later, the motor command:

* **Sensor faults.** A link-encoder reading that is NaN/inf (no reading), or that is
  *identical* for ``frozen_ticks`` consecutive ticks while the motor side moves (frozen
  encoder), marks that joint faulty. A faulty joint's position is replaced by the
  redundant estimate from the motor side, ``q = theta - tau_sea / K`` (motor encoder and
  spring potentiometers are separate sensors), and its velocity by the derivative of that
  estimate, ``q' = theta' - tau_sea' / K``, through the same 30 Hz second-order low-pass
  as the plant's link-velocity channel (:class:`~exocli.observer.VelocityFilter`, run every
  tick so that it is settled when a fault begins). The motor velocity ``theta'`` alone is
  not a link velocity: it carries the spring/motor mode (~9 Hz), and with ``q' = theta'``
  the torque loop's damping ``- k_d (theta' - q')`` vanishes, so a stiff hold on it
  drove the elbow's motor bang-bang into saturation. A NaN
  is caught on the tick it appears; a frozen encoder after ``frozen_ticks`` ticks of
  motion (default 5 ms), and from its first repeated reading while the motor side moves
  the motor-side estimate already replaces it (a frozen angle with a velocity of 0 would
  otherwise reach the impedance law for those ticks). A joint recovers after its reading
  has been valid (finite, changing, within ``consistency_tol`` of the motor-side estimate)
  for ``recover_ticks`` consecutive ticks (default 100 ms).
* **Safe hold.** While any joint is faulty, or after an over-speed, the robot holds:
  :attr:`SafetySupervisor.hold_pose` is the pose when the hold began; the controller
  brings the reference to a controlled stop (within the MPC's ``a_max``) and keeps it
  there, freezes the reference clock, pauses the MPC and keeps ``w``.
* **Velocity.** A measured ``|q'|`` above ``brake_fraction * velocity_limit`` starts a
  braking hold (reference stopped at the current pose); it ends when every ``|q'|`` has
  stayed below ``release_fraction * velocity_limit`` for ``recover_ticks`` ticks.
* **Joint range.** The adjusted reference is clamped to ``[lower + margin, upper -
  margin]`` (its velocity and acceleration zeroed where they point out of the range);
  a measured angle outside that inner range is logged.
* **Torque.** The motor command is limited to ``+-torque_limit``.

Every event is recorded as a dict ``{"t": s, "kind": str, "joint": name or None,
"detail": str}``; limit events are logged when they begin (not every tick).
Plain Python (lists) on the hot path; numpy only at construction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from exocli.errors import ParameterError
from exocli.observer import VelocityFilter

#: Cutoff (Hz) of the motor-side link-velocity estimate of a faulty joint: the plant's own
#: link-velocity channel (``[sensors] velocity_filter_hz`` of the plant file).
MOTOR_SIDE_VELOCITY_HZ = 30.0


def _vec(value: Any, n: int, name: str) -> tuple[float, ...]:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.size == 1:
        arr = np.full(n, float(arr[0]))
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ParameterError(f"safety {name} must be {n} finite values, got {value!r}")
    return tuple(float(a) for a in arr)


@dataclass(frozen=True)
class SafetyLimits:
    """Limits enforced by :class:`SafetySupervisor` (one value per joint unless noted).

    Parameters
    ----------
    joint_names : tuple of str
    lower, upper : tuple of float, rad
        Physical joint range.
    velocity_limit : tuple of float, rad/s
    torque_limit : tuple of float, Nm
        Motor command limit (at most the actuator peak torque).
    margin : float, rad
        The reference is kept ``margin`` inside the range. Default 0.05 rad (2.9 deg).
    brake_fraction : float
        Braking starts above ``brake_fraction * velocity_limit`` (default 0.9).
    release_fraction : float
        Braking ends below ``release_fraction * velocity_limit`` (default 0.5).
    frozen_ticks : int
        Identical readings (ticks) that, while the motor moves, mean a frozen encoder
        (default 5).
    motion_velocity : float, rad/s
        "The motor moves": ``|theta'| >`` this (default 0.05; the motor-velocity noise
        of the simulated sensor is 0.014 rad/s), or the motor-side position estimate
        changed by more than ``motion_angle`` (default 1e-3 rad) while frozen.
    motion_angle : float, rad
    recover_ticks : int
        Consecutive valid ticks before a fault / a braking hold is released (default 100).
    consistency_tol : float, rad
        A recovered reading must agree with ``theta - tau_sea / K`` within this
        (default 0.02 rad).
    """

    joint_names: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    velocity_limit: tuple[float, ...]
    torque_limit: tuple[float, ...]
    margin: float = 0.05
    brake_fraction: float = 0.9
    release_fraction: float = 0.5
    frozen_ticks: int = 5
    motion_velocity: float = 0.05
    motion_angle: float = 1e-3
    recover_ticks: int = 100
    consistency_tol: float = 0.02

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        for name in ("lower", "upper", "velocity_limit", "torque_limit"):
            object.__setattr__(self, name, _vec(getattr(self, name), n, name))
        if not all(v > 0 for v in self.velocity_limit + self.torque_limit):
            raise ParameterError("safety velocity_limit and torque_limit must be > 0")
        if not (math.isfinite(self.margin) and self.margin >= 0):
            raise ParameterError(f"safety margin must be >= 0 rad, got {self.margin}")
        if any(hi - lo <= 2 * self.margin for lo, hi in zip(self.lower, self.upper,
                                                           strict=True)):
            raise ParameterError(f"safety margin {self.margin} rad leaves no joint range; "
                                 "lower it")
        if not 0 < self.release_fraction < self.brake_fraction:
            raise ParameterError("safety needs 0 < release_fraction < brake_fraction")
        for name in ("frozen_ticks", "recover_ticks"):
            v = getattr(self, name)
            if not (isinstance(v, int | np.integer) and v >= 1):
                raise ParameterError(f"safety {name} must be an integer >= 1, got {v!r}")
        for name in ("motion_velocity", "motion_angle", "consistency_tol"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ParameterError(f"safety {name} must be > 0, got {v!r}")

    @classmethod
    def from_params(cls, params: Any, *, margin: float = 0.05, torque_scale: float = 1.0,
                    **kw: Any) -> SafetyLimits:
        """From a ``PlantParams``-like object (``active_names``, ``lower``, ``upper``,
        ``velocity_limit``, ``peak_torque``); ``torque_limit = torque_scale * peak``."""
        if not 0 < torque_scale <= 1:
            raise ParameterError("safety torque_scale must be in (0, 1]")
        return cls(tuple(params.active_names), tuple(params.lower), tuple(params.upper),
                   tuple(params.velocity_limit),
                   tuple(torque_scale * np.asarray(params.peak_torque, dtype=float)),
                   margin=margin, **kw)

    @property
    def inner_lower(self) -> tuple[float, ...]:
        """``lower + margin``, rad."""
        return tuple(lo + self.margin for lo in self.lower)

    @property
    def inner_upper(self) -> tuple[float, ...]:
        """``upper - margin``, rad."""
        return tuple(hi - self.margin for hi in self.upper)


def clamp_reference_l(q_d: list[float], qd_d: list[float], qdd_d: list[float],
                      lo: Sequence[float], hi: Sequence[float]) -> list[bool]:
    """Clamp a reference to ``[lo, hi]`` in place; where a joint is clamped, a velocity or
    acceleration pointing further out is zeroed.

    Parameters
    ----------
    q_d, qd_d, qdd_d : list of float, shape (n,) -- rad, rad/s, rad/s^2 (changed in place)
    lo, hi : sequence of float, shape (n,), rad

    Returns
    -------
    list of bool, shape (n,) -- per joint, clamped
    """
    hit = [False] * len(q_d)
    for i in range(len(q_d)):
        if q_d[i] < lo[i]:
            q_d[i] = lo[i]
            if qd_d[i] < 0.0:
                qd_d[i] = 0.0
            if qdd_d[i] < 0.0:
                qdd_d[i] = 0.0
            hit[i] = True
        elif q_d[i] > hi[i]:
            q_d[i] = hi[i]
            if qd_d[i] > 0.0:
                qd_d[i] = 0.0
            if qdd_d[i] > 0.0:
                qdd_d[i] = 0.0
            hit[i] = True
    return hit


class SafetySupervisor:
    """Per-tick safety checks and the safe hold (module docstring).

    Parameters
    ----------
    limits : SafetyLimits
    stiffness : sequence of float, Nm/rad
        SEA spring constants K (for the motor-side position estimate).
    dt : float, s
        Control period (for the motor-side velocity estimate).

    Attributes
    ----------
    events : list of dict
        ``{"t", "kind", "joint", "detail"}``; kinds: ``sensor_nan``, ``sensor_frozen``,
        ``sensor_recovered``, ``overspeed``, ``brake_released``, ``hold_start``,
        ``hold_end``, ``range``, ``reference_clamped``, ``torque_limit``.
    holding : bool
        True during a safe hold.
    hold_pose : list of float or None, rad
    faulty : list of bool
        Per joint, the encoder is considered failed.
    """

    def __init__(self, limits: SafetyLimits, stiffness: Sequence[float],
                 dt: float = 0.001) -> None:
        self.limits = limits
        self.names = limits.joint_names
        self.n = n = len(self.names)
        K = _vec(stiffness, n, "stiffness")
        if not all(k > 0 for k in K):
            raise ParameterError("safety stiffness must be > 0")
        self._invK = [1.0 / k for k in K]
        self._lo_in = list(limits.inner_lower)
        self._hi_in = list(limits.inner_upper)
        self._vbrake = [limits.brake_fraction * v for v in limits.velocity_limit]
        self._vrel = [limits.release_fraction * v for v in limits.velocity_limit]
        self._umax = list(limits.torque_limit)
        if not (math.isfinite(dt) and dt > 0):
            raise ParameterError(f"safety dt {dt} must be a positive number of seconds")
        self.dt = float(dt)
        self._alt_velocity = VelocityFilter(MOTOR_SIDE_VELOCITY_HZ)
        self.reset()

    def reset(self) -> None:
        """Forget faults, holds and events (a new repetition)."""
        n = self.n
        self.events: list[dict[str, Any]] = []
        self.holding = False
        self.hold_pose: list[float] | None = None
        self.hold_t: float | None = None
        self.faulty = [False] * n
        self._braking = False
        self._brake_ok = 0
        self._last_raw: list[float] | None = None
        self._same = [0] * n
        self._alt_at_same = [0.0] * n
        self._moved = [False] * n
        self._valid = [0] * n
        self._range_out = [False] * n
        self._ref_clamped = [False] * n
        self._u_limited = [False] * n
        self.limited = [False] * n
        self._external: set[str] = set()
        self._last_valid: list[float] | None = None
        self._alt_velocity.reset()

    def _event(self, t: float, kind: str, joint: int | None, detail: str) -> None:
        self.events.append({"t": round(float(t), 6), "kind": kind,
                            "joint": None if joint is None else self.names[joint],
                            "detail": detail})

    # ---------------------------------------------------------------- measurement
    def check_l(self, t: float, q: Sequence[float], qd: Sequence[float],
                tau_sea: Sequence[float], theta: Sequence[float],
                thetad: Sequence[float]) -> tuple[list[float], list[float]]:
        """Validate one tick's measurement; update faults and the hold.

        Parameters
        ----------
        t : float, s
        q, qd : sequence of float, rad, rad/s
            Raw link encoder reading and its filtered velocity (may be NaN).
        tau_sea, theta, thetad : sequence of float, Nm, rad, rad/s
            SEA torque, motor angle and motor velocity (separate, working sensors).

        Returns
        -------
        q_valid, qd_valid : list of float
            The measurement with faulty joints replaced by the motor-side estimate.
        """
        lim = self.limits
        n = self.n
        invK = self._invK
        last = self._last_raw
        qv = list(q)
        qdv = list(qd)
        changed = False
        alts = [theta[i] - tau_sea[i] * invK[i] for i in range(n)]  # motor-side estimate
        alt_v = self._alt_velocity.update_l(alts, self.dt)
        for i in range(n):
            qi, vi = q[i], qd[i]
            alt = alts[i]
            finite = math.isfinite(qi) and math.isfinite(vi)
            same = finite and last is not None and qi == last[i]
            if same:
                if self._same[i] == 0:
                    self._alt_at_same[i] = alt
                    self._moved[i] = False
                self._same[i] += 1
                if abs(thetad[i]) > lim.motion_velocity or \
                        abs(alt - self._alt_at_same[i]) > lim.motion_angle:
                    self._moved[i] = True
            else:
                self._same[i] = 0
            if not self.faulty[i]:
                if not finite:
                    self.faulty[i] = True
                    self._valid[i] = 0
                    changed = True
                    self._event(t, "sensor_nan", i, "link encoder gives no reading (NaN)")
                elif self._same[i] + 1 >= lim.frozen_ticks and self._moved[i]:
                    self.faulty[i] = True
                    self._valid[i] = 0
                    changed = True
                    self._event(t, "sensor_frozen", i,
                                f"link encoder reading unchanged for {self._same[i] + 1} "
                                "ticks while the motor moves")
            else:
                ok = finite and not same and abs(qi - alt) < lim.consistency_tol
                self._valid[i] = self._valid[i] + 1 if ok else 0
                if self._valid[i] >= lim.recover_ticks:
                    self.faulty[i] = False
                    changed = True
                    self._event(t, "sensor_recovered", i,
                                f"valid reading for {self._valid[i]} ticks")
            if self.faulty[i] or (same and self._moved[i]):  # failed, or suspected frozen
                qv[i] = alt
                qdv[i] = alt_v[i]
            # joint range (measured): logged when the angle leaves the inner range
            out = qv[i] < self._lo_in[i] or qv[i] > self._hi_in[i]
            if out and not self._range_out[i]:
                self._event(t, "range", i, f"measured angle {qv[i]:.4f} rad outside the "
                            f"range minus margin [{self._lo_in[i]:.3f}, {self._hi_in[i]:.3f}]")
            self._range_out[i] = out
        self._last_raw = list(q)
        # velocity: braking hold
        over = [i for i in range(n) if abs(qdv[i]) > self._vbrake[i]]
        if over and not self._braking:
            self._braking = True
            changed = True
            for i in over:
                self._event(t, "overspeed", i, f"|q'| = {abs(qdv[i]):.3f} rad/s above "
                            f"{self._vbrake[i]:.3f}: braking")
        if self._braking:
            if all(abs(qdv[i]) < self._vrel[i] for i in range(n)):
                self._brake_ok += 1
            else:
                self._brake_ok = 0
            if self._brake_ok >= lim.recover_ticks:
                self._braking = False
                self._brake_ok = 0
                changed = True
                self._event(t, "brake_released", None, "velocity back under the release "
                            "threshold")
        if changed:
            self._update_hold(t, qv)
        self._last_valid = qv
        return qv, qdv

    # ---------------------------------------------------------------- reference / command
    def clamp_reference_l(self, t: float, q_d: list[float], qd_d: list[float],
                          qdd_d: list[float]) -> bool:
        """Clamp the adjusted reference to the range minus margin, in place
        (:func:`clamp_reference_l`); one ``reference_clamped`` event per episode.

        Returns
        -------
        bool
            True if any joint was clamped.
        """
        lo, hi = self._lo_in, self._hi_in
        hit = clamp_reference_l(q_d, qd_d, qdd_d, lo, hi)
        for i in range(self.n):
            if hit[i] and not self._ref_clamped[i]:
                self._event(t, "reference_clamped", i, "adjusted reference clamped to "
                            f"[{lo[i]:.3f}, {hi[i]:.3f}] rad")
            self._ref_clamped[i] = hit[i]
        return any(hit)

    @property
    def external_faults(self) -> frozenset[str]:
        """The external faults raised (:meth:`set_external_fault`)."""
        return frozenset(self._external)

    def set_external_fault(self, t: float, kind: str, active: bool, detail: str) -> None:
        """Raise or clear a fault that the supervisor cannot see in the measurement (for
        example a planner that stopped answering, ``kind = "planner_lost"``).

        A raised fault holds like a sensor fault; the hold ends when no fault, external or
        measured, and no braking remains. Events ``kind`` (raised) and ``kind + "_end"``
        (cleared).
        """
        if active == (kind in self._external):
            return
        if active:
            self._external.add(kind)
            self._event(t, kind, None, detail)
        else:
            self._external.discard(kind)
            self._event(t, kind + "_end", None, detail)
        self._update_hold(t, self.hold_pose or self._last_valid or [0.0] * self.n)

    def _update_hold(self, t: float, qv: list[float]) -> None:
        want = self._braking or any(self.faulty) or bool(self._external)
        if want and not self.holding:
            self.holding = True
            self.hold_pose = list(qv)
            self.hold_t = float(t)
            self._event(t, "hold_start", None, "safe hold at "
                        + ", ".join(f"{a:.4f}" for a in qv) + " rad")
        elif not want and self.holding:
            self.holding = False
            self._event(t, "hold_end", None,
                        f"hold released after "
                        f"{t - (self.hold_t if self.hold_t is not None else t):.3f} s")
            self.hold_pose = None
            self.hold_t = None

    def limit_command_l(self, t: float, u: list[float]) -> list[float]:
        """Limit the motor command to ``+-torque_limit`` (in place; flags in ``limited``)."""
        um = self._umax
        lim = self.limited
        for i in range(self.n):
            x = u[i]
            if x != x:  # NaN command: never send it
                u[i] = 0.0
                lim[i] = True
                self._event(t, "torque_limit", i, "NaN motor command replaced by 0")
                continue
            c = False
            if x > um[i]:
                u[i] = um[i]
                c = True
            elif x < -um[i]:
                u[i] = -um[i]
                c = True
            if c and not self._u_limited[i]:
                self._event(t, "torque_limit", i, f"motor command {x:.2f} Nm limited to "
                            f"+-{um[i]:.1f}")
            self._u_limited[i] = c
            lim[i] = c
        return u
