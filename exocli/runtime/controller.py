"""The controller: the 1 kHz side of the runtime, the part that runs on the robot.

Every control tick (:meth:`Controller.step`):

1. :class:`~exocli.safety.SafetySupervisor` validates the measurement (faulty joints use
   the motor-side estimate ``theta - tau_sea / K``) and decides the safe hold;
2. :class:`~exocli.observer.InteractionObserver` -> ``tau_e_hat``;
3. the reference of this tick's clock: from the planner's latest
   :class:`~exocli.runtime.types.Plan`, asking for a new one at each planner tick of the
   reference clock and right after a hold. Every answer is checked against the robot's own
   limits (shape, finite numbers, the range minus margin, the velocity limit, the band,
   ``w`` within eq. 17's bounds) before it is used; a missing or refused answer raises the
   supervisor's ``planner_lost`` fault: a safe hold until the planner answers again;
4. during a hold the reference comes to a controlled stop (it decelerates from its state
   at the hold's start within the MPC's ``a_max`` and rests where it stops), ``w`` keeps
   its last value and the reference clock is frozen, so the movement resumes where it
   stopped;
5. :class:`~exocli.impedance.ImpedanceController` (eqs. 16, 18, 19) -> motor torque ``u``,
   limited by the supervisor.

The controller imports nothing of the simulator and no file I/O: the simulated robot
(:mod:`exocli.sim.loop`) and a real robot's driver call it the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, cast

import numpy as np

from exocli.control import DynamicsModel, SeaTorqueController
from exocli.friction import FrictionModel
from exocli.impedance import ImpedanceController
from exocli.observer import InteractionObserver, VelocityFilter
from exocli.runtime.config import RuntimeConfig
from exocli.runtime.reference import ReferenceTables
from exocli.runtime.types import Command, Event, Measurement, Plan, PlanRequest
from exocli.safety import SafetySupervisor


class PlanSource(Protocol):
    """Where plans come from: a :class:`~exocli.runtime.planner.Planner` in the same
    process, or a :class:`~exocli.runtime.service.RemotePlanner` (None: no answer)."""

    def reset(self) -> None: ...

    def plan(self, req: PlanRequest) -> Plan | None: ...


@dataclass(frozen=True)
class Robot:
    """What the controller needs to know of the robot.

    Attributes
    ----------
    model : DynamicsModel
        The robot's rigid-body model without the wearer (:class:`exocli.control.
        DynamicsModel`: ``bias``, ``gravity``, ``mass_matrix``, ``inverse_dynamics``).
    friction : FrictionModel
        The identified friction ``F_hat`` of eq. 14 (observer and compensation).
    stiffness : tuple of float, Nm/rad -- SEA spring constants K
    motor_inertia : tuple of float, kg m^2 -- motor-side inertias B
    """

    model: DynamicsModel
    friction: FrictionModel
    stiffness: tuple[float, ...]
    motor_inertia: tuple[float, ...]


class Controller:
    """The 1 kHz loop of the online method (module docstring).

    Parameters
    ----------
    robot : Robot
    config : RuntimeConfig
    tables : ReferenceTables
        The plan's reference and band (:func:`~exocli.runtime.planner.reference_tables`,
        built from the same ProMP as the planner's).
    planner : PlanSource

    Examples
    --------
    A driver's loop (one repetition)::

        controller.reset()
        while not controller.done:
            cmd = controller.step(read_sensors())   # Measurement
            send_motor_torque(cmd.u)
    """

    def __init__(self, robot: Robot, config: RuntimeConfig, tables: ReferenceTables,
                 planner: PlanSource) -> None:
        self.config = config
        self.robot = robot
        self.tables = tables
        self.planner = planner
        limits = config.limits
        self.n = len(limits.joint_names)
        self.dt = config.dt
        self.every = config.mpc_every
        imp = config.impedance
        self.supervisor = SafetySupervisor(limits, robot.stiffness, config.dt)
        self.observer = InteractionObserver(robot.model, robot.friction,
                                            **dict(config.observer))
        self.velocity = None if imp.velocity_filter_hz is None else VelocityFilter(
            imp.velocity_filter_hz)
        sea = SeaTorqueController(robot.stiffness, robot.motor_inertia,
                                  bandwidth_hz=imp.sea_bandwidth_hz, damping=imp.sea_damping)
        self.law = ImpedanceController(robot.model, robot.friction, sea, imp,
                                       config.weighting)
        # the 1 kHz calls, bound once
        self._check, self._limit = self.supervisor.check_l, self.supervisor.limit_command_l
        self._observe, self._law = self.observer.update_l, self.law.update_l
        self._w_bounds = config.weighting.bounds
        self._a_stop = [float(a) for a in np.broadcast_to(  # the hold's deceleration
            np.asarray(config.mpc_config.a_max, dtype=float), (self.n,))]
        self._lo_chk = [v - 1e-9 for v in limits.inner_lower]
        self._hi_chk = [v + 1e-9 for v in limits.inner_upper]
        self._vlim = list(limits.velocity_limit)
        self._zeros = [0.0] * self.n
        self.reset()

    # ------------------------------------------------------------------ API
    def reset(self) -> None:
        """Start a repetition: the reference clock at 0, every filter and fault forgotten,
        the planner reset."""
        n = self.n
        self.observer.reset()
        if self.velocity is not None:
            self.velocity.reset()
        self.law.reset()
        self.supervisor.reset()
        self.planner.reset()
        self.tick = 0
        self.clock = 0
        self.q_d: list[float] | None = None
        self.qd_d: list[float] | None = None
        self.qdd_d = [0.0] * n
        self.s = 0.0
        self.w = float(self.config.weighting(0.0))
        self.events: list[Event] = []
        self._plan: Plan | None = None
        self._plan_end = 0  # the clock at which the plan ends
        self._was_holding = False
        self._lost_tick = 0

    @property
    def done(self) -> bool:
        """The reference clock has reached the plan's end and no hold is active."""
        return self.clock >= self.tables.ticks_plan and not self.supervisor.holding

    def all_events(self) -> list[Event]:
        """The supervisor's and the planner's events of the repetition, by time."""
        # the supervisor's events have the same four keys (exocli.safety, its module doc)
        return sorted(cast("list[Event]", self.supervisor.events) + self.events,
                      key=lambda e: e["t"])

    def step(self, m: Measurement) -> Command:
        """One control tick: validate, estimate, take the reference, command the motors.

        Parameters
        ----------
        m : Measurement

        Returns
        -------
        Command
            ``u`` (Nm) to send to the motors, and what it was computed from.
        """
        dt, sup = self.dt, self.supervisor
        t = self.tick * dt
        qv, qdv = self._check(t, m.q, m.qd, m.tau_sea, m.theta, m.thetad)
        te = self._observe(qv, qdv, m.tau_sea, dt)
        qdc = qdv if self.velocity is None else self.velocity.update_l(qv, dt)
        new: Plan | None = None
        plan = self._plan
        if not sup.holding and not self._was_holding and plan is not None and \
                self.clock < self._plan_end and not plan.events:
            i = self.clock - plan.clock  # within the plan: its row of this clock
            self.q_d, self.qd_d, self.qdd_d = plan.q_d[i], plan.qd_d[i], plan.qdd_d[i]
        elif not sup.holding:
            new = self._reference(t, qv, qdv, te)
        if sup.holding:
            self._hold_reference(t, qv, qdv, te)
        self._was_holding = holding = sup.holding
        q_d, qd_d, qdd_d = self.q_d, self.qd_d, self.qdd_d
        u = self._law(qv, qdc, m.tau_sea, m.thetad, q_d, qd_d, qdd_d, te, self.w,
                      None if self.velocity is None else qdv)
        u = self._limit(t, u)
        # positional: the fields' order (a keyword call costs more at 1 kHz)
        cmd = Command(u, list(sup.limited), qv, qdv, qdc, te, q_d, qd_d, qdd_d, self.s,
                      self.w, holding, self.clock, new)
        self.tick += 1
        if not holding:  # the reference clock advances (frozen during a hold)
            self.clock += 1
        return cmd

    # ------------------------------------------------------------------ parts
    def _reference(self, t: float, qv: list[float], qdv: list[float], te: list[float]
                   ) -> Plan | None:
        """The reference of this tick's clock from the plan, a new plan when one is due."""
        plan, new = self._plan, None
        resumed = self._was_holding
        if resumed:  # resume from the hold pose, at rest, with a fresh plan
            self.qd_d = [0.0] * self.n
        if resumed or plan is None or self.clock >= self._plan_end:
            if plan is not None and not resumed:  # the state the last plan ends in
                self.q_d, self.qd_d = plan.q_d[plan.ticks], plan.qd_d[plan.ticks]
            new = plan = self._ask(t, qv, qdv, te, resumed)
            if plan is None:
                return None
            self._plan, self._plan_end = plan, plan.clock + plan.ticks
        i = self.clock - plan.clock
        self.q_d, self.qd_d, self.qdd_d = plan.q_d[i], plan.qd_d[i], plan.qdd_d[i]
        self.s, self.w = plan.s, plan.w
        for j, e in plan.events:
            if j == i:
                self.events.append(e)
        return new

    def _hold_reference(self, t: float, qv: list[float], qdv: list[float], te: list[float]
                        ) -> None:
        """The safe hold: a controlled stop of the reference, then rest; a lost planner is
        asked again once per planner period.

        The reference decelerates from its state at the start of the hold to rest at
        ``hold_decel`` (rad/s^2, the MPC's ``a_max``) and stays where it stops (a stop of
        category 1 in the sense of IEC 60204-1: controlled, with the drives powered, then
        held). A reference stopped in one tick while the link moves asks eq. 16 for a
        velocity step: the impedance loop then brakes the link, and the wearer with it, at
        the actuator's peak torque. ``w`` stays at its value before the hold (eq. 17 of the
        last valid score): a stiffer impedance would push the wearer harder without making
        the stop safer, since the stop itself is the reference's.
        """
        sup, n, dt = self.supervisor, self.n, self.dt
        if not self._was_holding and (self.q_d is None or self.qd_d is None):
            hp = sup.hold_pose  # a hold on the first tick: at rest where it began
            self.q_d, self.qd_d = (list(hp) if hp is not None else list(qv)), [0.0] * n
        q_d, qd_d = list(self.q_d), list(self.qd_d)  # new lists: each Command keeps its own
        qdd_d, a_stop = [0.0] * n, self._a_stop
        for j in range(n):  # semi-implicit Euler of the controlled stop
            v = qd_d[j]
            dv = a_stop[j] * dt
            v_new = 0.0 if -dv <= v <= dv else (v - dv if v > 0.0 else v + dv)
            qdd_d[j] = (v_new - v) / dt
            qd_d[j] = v_new
            q_d[j] += v_new * dt
        self.q_d, self.qd_d, self.qdd_d = q_d, qd_d, qdd_d
        sup.clamp_reference_l(t, self.q_d, self.qd_d, self.qdd_d)
        if "planner_lost" in sup.external_faults and \
                self.tick - self._lost_tick >= self.every:
            self._lost_tick = self.tick
            req = PlanRequest(self.tick, self.clock, qv, qdv, te, self.q_d, self.qd_d, True)
            if self._accept(t, self.planner.plan(req), req, quiet=True) is not None:
                sup.set_external_fault(t, "planner_lost", False, "the planner answers again")

    def _ask(self, t: float, qv: list[float], qdv: list[float], te: list[float],
             resumed: bool) -> Plan | None:
        req = PlanRequest(self.tick, self.clock, qv, qdv, te, self.q_d, self.qd_d, resumed)
        plan = self._accept(t, self.planner.plan(req), req)
        if plan is None:
            self._lost_tick = self.tick
            self.supervisor.set_external_fault(
                t, "planner_lost", True, "no valid planner answer: safe hold until it "
                "answers again")
        return plan

    def _accept(self, t: float, plan: Plan | None, req: PlanRequest, quiet: bool = False
                ) -> Plan | None:
        """``plan`` if it passes :meth:`check_plan`, else None (logged unless ``quiet``)."""
        why = "no answer in time" if plan is None else self.check_plan(plan, req)
        if why is None:
            return plan
        if not quiet:
            self.events.append({"t": round(t, 6), "kind": "planner_refused", "joint": None,
                                "detail": why})
        return None

    def check_plan(self, plan: Plan, req: PlanRequest) -> str | None:
        """Why the robot refuses ``plan`` (None: it accepts it).

        A plan must cover this clock up to the next planner tick, start from the request's
        reference state (when the MPC adjusts), hold finite numbers, stay within the range
        minus margin and the velocity limit, take the reference no further outside the
        band than ``max(excess at the request, band_tol) + band_check_margin``, and give a
        ``w`` within eq. 17's bounds.
        """
        m = self.every - req.clock % self.every
        if plan.clock != req.clock or plan.ticks != m or len(plan.q_d) != m + 1 or \
                len(plan.qd_d) != m + 1:
            return (f"plan for clock {plan.clock} with {plan.ticks} ticks; asked for clock "
                    f"{req.clock} and {m} ticks")
        lo_w, hi_w = self._w_bounds
        if not (math.isfinite(plan.s) and lo_w - 1e-9 <= plan.w <= hi_w + 1e-9):
            return f"score {plan.s} / w {plan.w} outside [{lo_w:g}, {hi_w:g}]"
        if self.config.adjust and req.q_d is not None and (
                list(plan.q_d[0]) != list(req.q_d) or list(plan.qd_d[0]) != list(req.qd_d or [])):
            return "the plan does not start from the reference state it was given"
        try:
            return self._check_rows(plan, req.clock, m)
        except (TypeError, IndexError):
            return "ragged or non-numeric reference rows"

    def _check_rows(self, plan: Plan, clock: int, m: int) -> str | None:
        """The per-tick checks of :meth:`check_plan` (plain Python: 11 rows of a few joints
        cost less than the numpy calls that would vectorise them)."""
        n, tab = self.n, self.tables
        lo, hi, vl = self._lo_chk, self._hi_chk, self._vlim
        blo, bhi, last = tab.lo_l, tab.hi_l, tab.last
        qs, qds, qdds = plan.q_d, plan.qd_d, plan.qdd_d
        allowed = max(tab.band_excess(clock, qs[0]), self.config.band_tol) + \
            self.config.band_check_margin
        for i in range(m + 1):
            q, qd = qs[i], qds[i]
            a = qdds[i] if i < m else self._zeros
            if len(q) != n or len(qd) != n or len(a) != n:
                return f"tick {i}: a row of {len(q)} joints; the robot has {n}"
            k = clock + i if clock + i < last else last
            bl, bh = blo[k], bhi[k]
            for j in range(n):
                x, v, acc = q[j], qd[j], a[j]
                if not lo[j] <= x <= hi[j]:  # NaN fails every comparison
                    return (f"tick {i}, joint {j}: q_d {x} rad outside the range "
                            f"[{lo[j]:.3f}, {hi[j]:.3f}]")
                if not -vl[j] <= v <= vl[j]:
                    return f"tick {i}, joint {j}: q_d' {v} rad/s beyond the limit {vl[j]:.3f}"
                if not -1e300 < acc < 1e300:
                    return f"tick {i}, joint {j}: q_d'' {acc} is not a finite number"
                e = bl[j] - x if bl[j] - x > x - bh[j] else x - bh[j]
                if e > allowed:
                    return (f"tick {i}, joint {j}: q_d {1e3 * e:.1f} mrad outside the band "
                            f"(allowed {1e3 * allowed:.1f})")
        return None
