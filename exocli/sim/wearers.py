"""Simulated wearers of the exoskeleton: the interface and healthy subjects.

A wearer applies muscle torque ``tau_h`` at the robot's joints. It carries its own arm
segments (:class:`~exocli.sim.params.SegmentMasses`, added to the plant's links), has an
intended motion ``q_int(t)`` and acts through a human impedance around it
(docs/design.md, section 'Wearers and patients')::

    tau_h = g_hat * [M_w q_int'' + C_w q' + g_w](q)  +  K_h (q_int - q) + D_h (q_int' - q')

The first term is the wearer moving his own arm with his own (imperfect, gain ``g_hat``)
internal model, updated at 100 Hz and smoothed by first-order muscle-activation dynamics
(time constant ``activation_tau``, 30 ms); it uses the plant's
:class:`WearerArm` handed over by :meth:`Wearer.attach`.

Patients (extra damping, weak torque, spasticity, tremor, timed events such as a torque
spike or a sensor dropout) implement the same :class:`Wearer` protocol; a sensor dropout
is reported through the optional ``events(t)`` hook that the recording loop may query.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from exocli.sim.params import SegmentMasses
from exocli.sim.tasks import Task, get_task

_TABLE_RATE = 1000.0  # Hz, resolution of the cached intent table


@runtime_checkable
class ArmDynamics(Protocol):
    """Physical dynamics of the wearer's own segments (provided by the plant)."""

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray,
                         qdd: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class Wearer(Protocol):
    """What the recording / session loops need from a wearer.

    Attributes
    ----------
    segments : SegmentMasses
        The wearer's upper arm and forearm+hand, added to the plant.
    duration : float, s
        Length of the intended motion.
    joint_names : tuple of str
        The joints ``intent`` and ``torque`` refer to (the plant's active joints).
    """

    segments: SegmentMasses
    duration: float
    joint_names: tuple[str, ...]

    def attach(self, arm: ArmDynamics | None) -> None:
        """Called once when the wearer dons the robot (None: no own-arm model)."""

    def intent(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Intended ``(q_int, qd_int)`` at time ``t`` (s), shape (n,) each, rad, rad/s."""

    def torque(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Muscle torque ``tau_h`` at the joints, shape (n,), Nm, given the TRUE state."""


def winter_segments(body_mass: float, height: float) -> SegmentMasses:
    """Anthropometric arm segments (Winter, Biomechanics and Motor Control of Human Movement).

    Upper arm: 2.8 % of body mass, length 0.186 H, COM 0.436 from the shoulder, radius of
    gyration 0.322 of its length. Forearm + hand: 2.2 %, forearm length 0.146 H, COM 0.682
    of the forearm length from the elbow, radius of gyration 0.468.

    Parameters
    ----------
    body_mass : float, kg
    height : float, m

    Returns
    -------
    SegmentMasses
    """
    lu, lf = 0.186 * height, 0.146 * height
    mu, mf = 0.028 * body_mass, 0.022 * body_mass
    return SegmentMasses(
        upper_arm_mass=mu, upper_arm_com=0.436 * lu, upper_arm_inertia=mu * (0.322 * lu) ** 2,
        forearm_mass=mf, forearm_com=0.682 * lf, forearm_inertia=mf * (0.468 * lf) ** 2,
    )


@dataclass
class HealthySubject:
    """A healthy subject performing a task with individual style and trial variation.

    Deterministic from ``(seed, subject_id, repetition)``: subject traits (body size,
    amplitude scale, offset, tempo, timing of the via-points, impedance, internal-model
    gain) come from ``(seed, subject_id)``; small trial-to-trial variations from
    ``(seed, subject_id, repetition)``.

    Parameters
    ----------
    subject_id : int
    task : str or Task
    seed : int
    repetition : int
    joint_names : tuple of str
        Must equal the task's joints (J1, J2, J4).
    """

    subject_id: int
    task: str | Task = "drink"
    seed: int = 0
    repetition: int = 0
    joint_names: tuple[str, ...] = ("J1", "J2", "J4")
    ff_period: float = 0.01
    activation_tau: float = 0.03
    # derived
    segments: SegmentMasses = field(init=False)
    duration: float = field(init=False)
    body_mass: float = field(init=False)
    height: float = field(init=False)
    amplitude: np.ndarray = field(init=False)
    offset: np.ndarray = field(init=False)
    via_phase: np.ndarray = field(init=False)
    K_h: np.ndarray = field(init=False)
    D_h: np.ndarray = field(init=False)
    model_gain: float = field(init=False)

    def __post_init__(self) -> None:
        self._task = get_task(self.task) if isinstance(self.task, str) else self.task
        if tuple(self.joint_names) != self._task.joint_names:
            raise ValueError(f"task joints {self._task.joint_names} != {self.joint_names}")
        n = len(self.joint_names)
        rs = np.random.default_rng([self.seed, self.subject_id, 0x5B])
        rr = np.random.default_rng([self.seed, self.subject_id, self.repetition, 0x7E])
        self.body_mass = float(np.clip(rs.normal(72.0, 10.0), 50.0, 100.0))
        self.height = float(np.clip(rs.normal(1.73, 0.08), 1.55, 1.95))
        self.segments = winter_segments(self.body_mass, self.height)
        # individual bias (subject) + trial-to-trial variation (repetition)
        self.amplitude = rs.normal(1.0, 0.08, n) + rr.normal(0.0, 0.02, n)
        self.offset = rs.normal(0.0, 0.04, n) + rr.normal(0.0, 0.01, n)
        tempo = rs.normal(1.0, 0.08) * rr.normal(1.0, 0.03)
        # tempo within +-20 % of the task's nominal duration (drink: 4-6 s; docs/design.md,
        # section 'Wearers and patients')
        self.duration = float(self._task.duration * np.clip(tempo, 0.8, 1.2))
        vp = self._task.via_phase.copy()
        inner = vp[1:-1] + rs.normal(0.0, 0.015, len(vp) - 2) + rr.normal(0.0, 0.007, len(vp) - 2)
        vp[1:-1] = np.maximum.accumulate(np.clip(inner, 0.05, 0.95))
        vp[1:-1] += np.arange(1, len(vp) - 1) * 1e-3  # strictly increasing
        self.via_phase = vp
        self.K_h = rs.uniform(25.0, 50.0, n)
        self.D_h = rs.uniform(1.5, 4.0, n)
        self.model_gain = float(rs.normal(1.0, 0.05))
        self._rest = self._task.via_q[0]
        self._arm: ArmDynamics | None = None
        self._ff = [0.0] * n
        self._ff_target = [0.0] * n
        self._ff_t = -np.inf
        self._table: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._n_table = int(np.ceil(self.duration * _TABLE_RATE)) + 2
        self._Kh, self._Dh = self.K_h.tolist(), self.D_h.tolist()
        self._act = 0.001 / (self.activation_tau + 0.001)

    def attach(self, arm: ArmDynamics | None) -> None:
        """Use ``arm`` for the own-arm feedforward (None: no feedforward)."""
        self._arm = arm
        self._ff = [0.0] * len(self.joint_names)
        self._ff_target = [0.0] * len(self.joint_names)
        self._ff_t = -np.inf

    def intent_full(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Intended ``(q, qd, qdd)`` at ``t`` (s), shape (n,) each (rad, rad/s, rad/s^2).

        Times on the 1 ms grid are served from a table computed once (the hot path).
        """
        i = self._grid_index(t)
        if i is not None:
            tab = self._get_table()
            return tab[0][i], tab[1][i], tab[2][i]
        return self._evaluate(float(t))

    def _grid_index(self, t: float) -> int | None:
        k = t * _TABLE_RATE
        i = int(round(k))
        if abs(k - i) < 1e-6:
            return min(max(i, 0), self._n_table - 1)
        return None

    def _get_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._table is None:
            tt = np.arange(self._n_table) / _TABLE_RATE
            self._table = self._evaluate(tt)
            self._table_l = tuple(a.tolist() for a in self._table)
        return self._table

    def intended(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Intended ``(q, qd, qdd)`` at times ``t`` (s, shape (m,)), each shape (m, n)
        (rad, rad/s, rad/s^2): the whole movement at once, e.g. to check it on the plant."""
        return self._evaluate(np.asarray(t, dtype=float))

    def _evaluate(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        T = self.duration
        q, dq, ddq = self._task.evaluate(np.asarray(t) / T, self.via_phase)
        a = self.amplitude
        return (self._rest + self.offset + a * (q - self._rest), a * dq / T, a * ddq / T**2)

    def intent(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Intended ``(q_int, qd_int)`` at ``t`` (s), shape (n,) each, rad, rad/s."""
        q, qd, _ = self.intent_full(t)
        return q, qd

    def torque(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Muscle torque ``tau_h``, shape (n,), Nm (see the module docstring)."""
        return np.array(self.torque_l(t, np.asarray(q, dtype=float).tolist(),
                                      np.asarray(qd, dtype=float).tolist()))

    def torque_l(self, t: float, q: list[float], qd: list[float]) -> list[float]:
        """:meth:`torque` on plain lists (hot path; same numbers). Returns a new list."""
        k = t * _TABLE_RATE  # the 1 ms grid of the intent table (as _grid_index)
        i = int(round(k))
        if abs(k - i) < 1e-6:
            if self._table is None:
                self._get_table()
            i = 0 if i < 0 else (self._n_table - 1 if i >= self._n_table else i)
            tq, tqd, tqdd = self._table_l
            qi, qdi, qddi = tq[i], tqd[i], tqdd[i]
        else:
            qi, qdi, qddi = (a.tolist() for a in self._evaluate(float(t)))
        ff = self._ff
        if self._arm is not None:
            if t - self._ff_t >= self.ff_period - 1e-12:
                fast = getattr(self._arm, "inverse_dynamics_l", None)
                if fast is not None:
                    tgt = fast(q, qd, qddi)
                else:
                    tgt = np.asarray(self._arm.inverse_dynamics(
                        np.array(q), np.array(qd), np.array(qddi))).tolist()
                g = self.model_gain
                self._ff_target = [g * x for x in tgt]
                if self._ff_t == -np.inf:
                    ff[:] = self._ff_target
                self._ff_t = t
            # muscle activation dynamics (first order), 1 ms steps
            c = self._act
            tgt = self._ff_target
            for j in range(len(ff)):
                ff[j] += (tgt[j] - ff[j]) * c
        Kh, Dh = self._Kh, self._Dh
        n = len(q)
        out = [0.0] * n
        for j in range(n):
            out[j] = ff[j] + Kh[j] * (qi[j] - q[j]) + Dh[j] * (qdi[j] - qd[j])
        return out
