"""What goes in and out of the runtime: measurements, plan requests, plans, commands.

All vectors are plain lists of float of the robot's joint count ``n`` (the 1 kHz path
avoids numpy's per-call overhead); angles in rad, velocities rad/s, torques Nm.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from exocli.jsontypes import Event


@dataclass(slots=True)
class Measurement:
    """One control tick's sensor readings.

    Attributes
    ----------
    q : list of float, rad -- link encoder (NaN: no reading)
    qd : list of float, rad/s -- link velocity (filtered encoder difference)
    tau_sea : list of float, Nm -- SEA (spring) torque
    theta : list of float, rad -- motor angle (through the gear)
    thetad : list of float, rad/s -- motor velocity
    """

    q: list[float]
    qd: list[float]
    tau_sea: list[float]
    theta: list[float]
    thetad: list[float]


@dataclass(slots=True)
class PlanRequest:
    """What the controller sends the planner at a planner tick.

    Attributes
    ----------
    tick : int -- control tick of the measurement (physical time ``tick dt``)
    clock : int -- reference clock tick (the ProMP phase is ``clock dt / duration``)
    q, qd : list of float -- validated joint state
    tau_e : list of float, Nm -- the observer's interaction-torque estimate
    q_d, qd_d : list of float or None
        The adjusted reference's state at ``clock``; None at the start of a repetition
        (the planner starts from the ProMP mean).
    resumed : bool -- the first request after a safe hold
    """

    tick: int
    clock: int
    q: list[float]
    qd: list[float]
    tau_e: list[float]
    q_d: list[float] | None
    qd_d: list[float] | None
    resumed: bool = False


@dataclass(slots=True)
class PlanTelemetry:
    """The planner tick's figures (one per plan).

    Attributes
    ----------
    status : str -- ``"solved"``, ``"fallback"`` or ``"passthrough"``
    solve_time_us, build_time_us : float -- QP wall times
    grader_us, mpc_us : float -- wall time of the score evaluation, of the MPC step
    in_band : bool -- the reference state at the tick inside the band (``band_tol``)
    band_excess : float, rad -- its distance outside the band (0 inside)
    q_slack : float, rad -- the MPC solution's own band slack (NaN on fallback)
    """

    status: str
    solve_time_us: float
    build_time_us: float
    grader_us: float
    mpc_us: float
    in_band: bool
    band_excess: float
    q_slack: float


@dataclass(slots=True)
class Plan:
    """The adjusted reference from ``clock`` to the next planner tick (m control ticks).

    Attributes
    ----------
    clock : int -- reference clock of the first tick
    q_d, qd_d : list of list of float, shape (m + 1, n)
        Reference states at ``clock .. clock + m`` (the last starts the next plan).
    qdd_d : list of list of float, shape (m, n) -- the acceleration of each step
    s : float -- grader score at the planner tick
    w : float -- ``w(s)`` of eq. 17
    telemetry : PlanTelemetry
    events : list of (int, dict)
        Events with the index of the tick they belong to (logged when it is executed).
    """

    clock: int
    q_d: list[list[float]]
    qd_d: list[list[float]]
    qdd_d: list[list[float]]
    s: float
    w: float
    telemetry: PlanTelemetry
    events: list[tuple[int, Event]] = field(default_factory=list)

    @property
    def ticks(self) -> int:
        """Number of control ticks the plan covers (m)."""
        return len(self.qdd_d)


@dataclass(slots=True)
class Command:
    """The controller's output of one tick, with what it acted on.

    Attributes
    ----------
    u : list of float, Nm -- motor torque to send (after the supervisor's limit)
    limited : list of bool -- per joint, the command was limited
    q, qd : list of float -- validated joint state
    qd_ctrl : list of float, rad/s -- the velocity the impedance law used
    tau_e : list of float, Nm -- observer estimate
    q_d, qd_d, qdd_d : list of float -- the adjusted reference of this tick
    s, w : float -- score (of the last planner tick) and the weighting in force
    holding : bool -- safe hold active
    clock : int -- reference clock of this tick
    plan : Plan or None -- the plan received at this tick (None between planner ticks)
    """

    u: list[float]
    limited: list[bool]
    q: list[float]
    qd: list[float]
    qd_ctrl: list[float]
    tau_e: list[float]
    q_d: list[float]
    qd_d: list[float]
    qdd_d: list[float]
    s: float
    w: float
    holding: bool
    clock: int
    plan: Plan | None = None
