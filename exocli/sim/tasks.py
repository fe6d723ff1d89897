"""Daily-living tasks: intended joint trajectories of J1, J2, J4 in phase z in [0, 1].

Each task is a chain of minimum-jerk segments between via-points (rest -> ... -> rest), so
position, velocity and acceleration are continuous and zero at both ends. Angles in rad.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from exocli.errors import ParameterError

TASK_JOINTS: tuple[str, ...] = ("J1", "J2", "J4")


@dataclass(frozen=True)
class Task:
    """A task as via-points in phase.

    Attributes
    ----------
    name : str
    duration : float, s
        Nominal duration of a healthy execution.
    via_phase : ndarray, shape (k,)
        Increasing phases in [0, 1], first 0 and last 1.
    via_q : ndarray, shape (k, n), rad
        Joint angles at the via-points (columns: ``joint_names``).
    joint_names : tuple of str
    description : str
    """

    name: str
    duration: float
    via_phase: np.ndarray
    via_q: np.ndarray
    joint_names: tuple[str, ...] = TASK_JOINTS
    description: str = ""

    def evaluate(self, z: np.ndarray | float, via_phase: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position and phase derivatives at phase(s) ``z``.

        Parameters
        ----------
        z : float or ndarray, shape (m,)
            Phase; clipped to [0, 1].
        via_phase : ndarray, shape (k,), optional
            Replacement via-point phases (timing variation).

        Returns
        -------
        q : ndarray, shape (m, n) (or (n,) for scalar z), rad
        dq : ndarray, same shape, rad per unit phase
        ddq : ndarray, same shape, rad per unit phase^2
        """
        scalar = np.ndim(z) == 0
        z = np.clip(np.atleast_1d(np.asarray(z, dtype=float)), 0.0, 1.0)
        vp = self.via_phase if via_phase is None else np.asarray(via_phase, dtype=float)
        seg = np.clip(np.searchsorted(vp, z, side="right") - 1, 0, len(vp) - 2)
        z0, z1 = vp[seg], vp[seg + 1]
        h = (z1 - z0)[:, None]
        tau = ((z - z0) / (z1 - z0))[:, None]
        # minimum jerk s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
        ds = 30.0 * tau**2 * (1.0 - tau) ** 2 / h
        dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / h**2
        q0, dq = self.via_q[seg], self.via_q[seg + 1] - self.via_q[seg]
        out = (q0 + s * dq, ds * dq, dds * dq)
        return tuple(o[0] for o in out) if scalar else out


@dataclass(frozen=True)
class TrajectoryTask(Task):
    """A task given as a trajectory in phase (a plan's mean) instead of via-points.

    ``via_phase`` are timing knots (evenly spaced); a subject's own knots (the
    ``via_phase`` argument of :meth:`evaluate`, jittered by
    :class:`~exocli.sim.wearers.HealthySubject`) warp the phase through a monotone C1
    (PCHIP) map from his knots to these, so every subject keeps his own timing and a
    continuous velocity. ``via_q`` holds the trajectory at the knots (its
    first row is the rest posture).

    Attributes
    ----------
    table_q, table_dq, table_ddq : ndarray, shape (m, n)
        The trajectory and its phase derivatives (rad, rad per unit phase, per unit
        phase^2) on ``m`` evenly spaced phases from 0 to 1; linearly interpolated.
    """

    table_q: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    table_dq: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    table_ddq: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    def evaluate(self, z: np.ndarray | float, via_phase: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position and phase derivatives at phase(s) ``z`` (see :meth:`Task.evaluate`)."""
        scalar = np.ndim(z) == 0
        z = np.clip(np.atleast_1d(np.asarray(z, dtype=float)), 0.0, 1.0)
        base = self.via_phase
        vp = base if via_phase is None else np.asarray(via_phase, dtype=float)
        if np.array_equal(vp, base):
            u, u1, u2 = z, np.ones_like(z), np.zeros_like(z)
        else:  # the subject's phase -> the table's phase: monotone and C1 (PCHIP)
            from scipy.interpolate import PchipInterpolator

            warp = PchipInterpolator(vp, base)
            u = np.clip(warp(z), 0.0, 1.0)
            u1, u2 = warp.derivative()(z), warp.derivative(2)(z)
        grid = np.linspace(0.0, 1.0, self.table_q.shape[0])

        def at(tab: np.ndarray) -> np.ndarray:
            return np.column_stack([np.interp(u, grid, tab[:, j]) for j in range(tab.shape[1])])

        dq = at(self.table_dq)
        out = (at(self.table_q), dq * u1[:, None],
               at(self.table_ddq) * (u1 ** 2)[:, None] + dq * u2[:, None])
        return tuple(o[0] for o in out) if scalar else out


#: Timing knots of a learnt task. A subject's knots are jittered in phase by the same
#: amounts as a template's via-points (:class:`~exocli.sim.wearers.HealthySubject`), so
#: the knot spacing sets how much faster his fastest part of the movement gets: with 5
#: knots (spacing 1/4) as much as on ``drink``'s via-points (the 95th percentile of his
#: peak phase speed over the task's, 1.23 for both; 7 knots: 1.41;
#: tests/test_task_file.py::test_learnt_task_timing_varies_as_drink).
TRAJECTORY_KNOTS = 5


def task_from_trajectory(name: str, duration: float, q: np.ndarray, joint_names: tuple[str, ...],
                         knots: int = TRAJECTORY_KNOTS, description: str = ""
                         ) -> TrajectoryTask:
    """A :class:`TrajectoryTask` from a trajectory sampled evenly in phase.

    Parameters
    ----------
    name : str
    duration : float, s
        Nominal duration (a subject's tempo varies around it).
    q : ndarray, shape (m, n), rad
        The trajectory at ``m >= 3`` evenly spaced phases from 0 to 1.
    joint_names : tuple of str, length n
    knots : int
        Timing knots (>= 2), evenly spaced in phase (default :data:`TRAJECTORY_KNOTS`).
    description : str
    """
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[0] < 3 or q.shape[1] != len(joint_names) \
            or not np.isfinite(q).all() or not duration > 0 or knots < 2:
        raise ParameterError("a trajectory task needs a finite (m >= 3, n) table, a "
                             "positive duration and at least 2 knots")
    grid = np.linspace(0.0, 1.0, q.shape[0])
    dq = np.gradient(q, grid, axis=0)
    ddq = np.gradient(dq, grid, axis=0)
    vp = np.linspace(0.0, 1.0, knots)
    via_q = np.column_stack([np.interp(vp, grid, q[:, j]) for j in range(q.shape[1])])
    return TrajectoryTask(name, float(duration), vp, via_q, tuple(joint_names), description,
                          table_q=q, table_dq=dq, table_ddq=ddq)


def _task(name: str, duration: float, rows: list[tuple[float, float, float, float]],
          description: str) -> Task:
    a = np.array(rows, dtype=float)
    return Task(name, duration, a[:, 0].copy(), a[:, 1:].copy(), TASK_JOINTS, description)


#: phase, J1 (abduction), J2 (flexion), J4 (elbow flexion)
TASKS: dict[str, Task] = {
    "drink": _task("drink", 5.0, [
        (0.00, 0.10, 0.10, 0.25),   # rest, arm hanging
        (0.20, 0.22, 0.65, 0.70),   # reach to the cup
        (0.24, 0.22, 0.65, 0.70),   # grasp
        (0.52, 0.30, 0.50, 1.60),   # bring it to the mouth: elbow strongly flexed
        (0.58, 0.30, 0.50, 1.60),   # drink
        (0.83, 0.22, 0.65, 0.70),   # put the cup back
        (1.00, 0.10, 0.10, 0.25),   # rest
    ], "reach to a cup, bring it to the mouth, put it back, return"),
    "reach": _task("reach", 4.0, [
        (0.00, 0.10, 0.10, 0.25),
        (0.45, 0.15, 1.10, 0.35),   # reach forward, elbow almost extended
        (0.55, 0.15, 1.10, 0.35),
        (1.00, 0.10, 0.10, 0.25),
    ], "reach forward and return"),
}


def get_task(name: str) -> Task:
    """The task called ``name``.

    Raises
    ------
    ParameterError
        If the name is unknown (the message lists the known tasks).
    """
    try:
        return TASKS[name]
    except KeyError:
        raise ParameterError(
            f"unknown task '{name}'; known tasks: {', '.join(sorted(TASKS))}") from None


def task_from_promp(model: Any, name: str, description: str = "") -> TrajectoryTask:
    """A ProMP's mean movement as a :class:`TrajectoryTask`.

    The mean (:meth:`exocli.promp.ProMP.mean_trajectory`) on 1001 evenly spaced phases,
    :data:`TRAJECTORY_KNOTS` timing knots, nominal duration the model's mean duration.

    Parameters
    ----------
    model : exocli.promp.ProMP
    name, description : str
    """
    z = np.linspace(0.0, 1.0, 1001)
    q, _ = model.mean_trajectory(z * float(model.duration_mean))
    return task_from_trajectory(name, float(model.duration_mean), q, tuple(model.joint_names),
                                description=description)


def time_scaled_task(task: Task, factor: float) -> Task:
    """``task`` performed ``factor`` times slower (the same path, nominal duration x F)."""
    return replace(task, duration=float(task.duration) * float(factor))


#: Values of ``run-session --task`` / ``iterate --task`` besides the built-in task names.
SESSION_TASKS = ("plan", "mean")


def session_task(model: Any, plan_task: str | None, task: str = "plan",
                 source: str | Path = "the plan", movement: Task | None = None
                 ) -> tuple[str, Task]:
    """The movement a simulated patient of a session intends: its name and its task.

    Parameters
    ----------
    model : exocli.promp.ProMP
        The plan.
    plan_task : str or None
        The plan's task name (the demonstrations' task, which ``fit-promp`` stores); None
        for a plan file without one.
    task : str
        ``plan``: the plan's task -- its stored movement (``movement``: the task the
        demonstrations were made of, which ``fit-promp`` stores and ``update-promp``
        keeps, so a patient's task does not follow the individualized plan), else the
        built-in template named ``plan_task`` (:data:`TASKS`; None is ``drink``), else the
        plan's mean movement. ``mean``: the plan's mean movement
        (:func:`task_from_promp`). A built-in name: that template.
    source : str or Path
        The plan file, for the task's description.
    movement : Task, optional
        The plan's stored task (:func:`exocli.taskfile.read_task`).

    Returns
    -------
    (str, Task)
    """
    if task not in SESSION_TASKS and task not in TASKS:
        raise ParameterError(f"--task must be one of {', '.join(SESSION_TASKS + tuple(TASKS))},"
                             f" not '{task}'")
    if task == "plan":
        if movement is not None:
            return movement.name, movement
        task = plan_task if plan_task is not None else "drink"
        if task not in TASKS:
            task = "mean"
    if task != "mean":
        return task, get_task(task)
    name = plan_task if plan_task is not None and plan_task not in TASKS else "plan"
    return name, task_from_promp(model, name, f"the mean movement of {source}")
