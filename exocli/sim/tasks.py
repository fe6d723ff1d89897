"""Daily-living tasks: intended joint trajectories of J1, J2, J4 in phase z in [0, 1].

Each task is a chain of minimum-jerk segments between via-points (rest -> ... -> rest), so
position, velocity and acceleration are continuous and zero at both ends. Angles in rad.
"""

from __future__ import annotations

from dataclasses import dataclass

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
        return tuple(o[0] for o in out) if scalar else out  # type: ignore[return-value]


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
