"""The simulated cable-driven SEA exoskeleton (paper eqs. 1-2, 14) on PyBullet.

Link side (eq. 1), integrated by PyBullet (semi-implicit Euler, 1 ms)::

    M(q) q'' + C q' + g = K (theta - q) + tau_e + tau_f

The project applies ``K (theta - q) + tau_h + tau_f + tau_lim`` as joint torques, where
``tau_h`` is the wearer's muscle torque (the wearer's segments are extra link masses, so
PyBullet's M, C, g include them) and ``tau_lim`` enforces the joint range.

Motor side (eq. 2), integrated here with semi-implicit Euler at the same step::

    B theta'' + K (theta - q) = u,   |u| <= peak torque (saturated and reported)

Friction ``tau_f = -F(q')`` (eq. 14, smooth sign) is stiff near zero speed
(slope ``a / eps`` ~ 600 Nm s/rad for J4), far beyond what an explicit 1 ms step can
integrate; it is therefore applied *linearly implicitly*: with ``D = max(dF/dq', 0)``,
``(M + dt D) a = tau - b - F(q')`` and ``tau_f = -F(q') - dt D a``. At constant speed
``tau_f = -F(q')`` exactly.

The arithmetic of a step between the PyBullet calls (motor side, saturation, joint range,
friction and the predictor solve, the new state, the sensors) runs in the C extension
``exocli.sim._plantcore`` (``_plantcore.c``, compiled by ``pip install -e .``); its
pure-Python reference, equal to it to the last bit, is in ``tests/test_sim_physics.py``.

Only this package (``exocli.sim``) imports pybullet, always in DIRECT mode with
per-client ids.
"""

from __future__ import annotations

import ctypes
import functools
import os
import sys
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from exocli.errors import ParameterError
from exocli.filters import butter2_lowpass
from exocli.sim.params import PlantParams, SegmentMasses
from exocli.sim.urdf import EMPTY_INERTIA, EMPTY_MASS, urdf_file

_PB: ModuleType | None = None


def _silenced(fn, *args, **kwargs):
    """Run ``fn`` with file descriptors 1 and 2 redirected to /dev/null.

    pybullet prints a build banner (stderr) on import and messages on connect; exo's
    stdout carries JSON and its stderr one-line errors, so neither may receive them.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved = (os.dup(1), os.dup(2))
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        try:
            return fn(*args, **kwargs)
        finally:
            try:  # flush C stdio while still redirected, or the banner leaks at exit
                ctypes.CDLL(None).fflush(None)
            except (OSError, AttributeError):  # pragma: no cover - non-glibc platforms
                pass
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])
        os.close(devnull)


def pybullet() -> ModuleType:
    """The pybullet module, imported once with its stdout banner suppressed."""
    global _PB
    if _PB is None:
        import importlib

        _PB = _silenced(importlib.import_module, "pybullet")
    return _PB


class _Body:
    """One PyBullet DIRECT client holding the exoskeleton URDF (fixed base)."""

    def __init__(self, params: PlantParams, mass_scale: float = 1.0) -> None:
        p = pybullet()
        self.p = p
        self.params = params
        self.mass_scale = mass_scale
        self.cid: int = _silenced(p.connect, p.DIRECT)
        cid = self.cid
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(*params.gravity, physicsClientId=cid)
        p.setTimeStep(params.dt, physicsClientId=cid)
        self.body = -1
        self.load(None)

    def load(self, wearer: list[tuple[float, float, float]] | None) -> None:
        """(Re)load the URDF, with the wearer point masses baked in (see ``urdf``)."""
        p, cid, params = self.p, self.cid, self.params
        if self.body >= 0:
            # removeBody would let the new body reuse the id and PyBullet's cached (stale)
            # inverse-dynamics tree; resetSimulation drops that cache too.
            p.resetSimulation(physicsClientId=cid)
            p.setGravity(*params.gravity, physicsClientId=cid)
            p.setTimeStep(params.dt, physicsClientId=cid)
        self.body = p.loadURDF(
            str(urdf_file(params, self.mass_scale, wearer)),
            useFixedBase=True,
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=cid,
        )
        self.movable: list[int] = []
        self.link_index: dict[str, int] = {}
        for i in range(p.getNumJoints(self.body, physicsClientId=cid)):
            info = p.getJointInfo(self.body, i, physicsClientId=cid)
            self.link_index[info[12].decode()] = i
            if info[2] != p.JOINT_FIXED:
                self.movable.append(i)
            p.changeDynamics(self.body, i, linearDamping=0.0, angularDamping=0.0,
                             jointDamping=0.0, maxJointVelocity=1000.0, physicsClientId=cid)
        names = [p.getJointInfo(self.body, i, physicsClientId=cid)[1].decode()
                 for i in self.movable]
        if tuple(names) != params.active_names:  # pragma: no cover - URDF generator bug
            raise ParameterError(f"URDF movable joints {names} != active joints", params.source)
        self.n = len(self.movable)
        # switch off the default velocity motors before torque control
        p.setJointMotorControlArray(self.body, self.movable, p.VELOCITY_CONTROL,
                                    forces=[0.0] * self.n, physicsClientId=cid)
        self.zeros = [0.0] * self.n
        # bound PyBullet calls for the hot path (plain lists in, tuples out)
        b = self.body
        self.id_l = functools.partial(p.calculateInverseDynamics, b, physicsClientId=cid)
        self.mm_l = functools.partial(p.calculateMassMatrix, b, physicsClientId=cid)

    def inverse_dynamics(self, q: list[float], qd: list[float], qdd: list[float]) -> np.ndarray:
        return np.array(self.id_l(q, qd, qdd))

    def mass_matrix(self, q: list[float]) -> np.ndarray:
        return np.array(self.mm_l(q))

    def close(self) -> None:
        try:
            self.p.disconnect(physicsClientId=self.cid)
        except Exception:  # noqa: BLE001 - already disconnected
            pass


def _as_list(x: Any) -> list[float]:
    """A plain list of floats from an array-like (lists pass through)."""
    if type(x) is list:
        return x
    return np.asarray(x, dtype=float).ravel().tolist()


class RobotModel:
    """The robot's own dynamic model, in its own PyBullet DIRECT client.

    No wearer masses; link masses and inertias scaled by ``mass_scale`` (the model error,
    default ``params.model.mass_scale``). The movable joints are exactly the active joints.

    The public methods take and return numpy arrays; the ``*_l`` methods are the hot-path
    versions on plain lists (same numbers), used by the controllers and the observer.

    Parameters
    ----------
    params : PlantParams
    mass_scale : float, optional
        Overrides ``params.model.mass_scale`` (1.0 gives the TRUE robot-only dynamics).
    """

    def __init__(self, params: PlantParams, mass_scale: float | None = None) -> None:
        self.params = params
        self.mass_scale = params.model.mass_scale if mass_scale is None else mass_scale
        self._b = _Body(params, self.mass_scale)
        self.names: tuple[str, ...] = params.active_names
        self.n: int = params.n_active
        self._zeros = [0.0] * self.n
        self._bias_q: list[float] | None = None
        self._bias_qd: list[float] | None = None
        self._bias_val: tuple[float, ...] = ()

    # ------------------------------------------------------------------ hot path (lists)
    def bias_l(self, q: list[float], qd: list[float]) -> tuple[float, ...]:
        """``C(q, q') q' + g(q)`` on plain lists; the last result is cached.

        A controller and an observer evaluating it at the same ``(q, qd)`` in one tick
        cost one PyBullet call.
        """
        if q != self._bias_q or qd != self._bias_qd:
            self._bias_val = self._b.id_l(q, qd, self._zeros)
            self._bias_q, self._bias_qd = list(q), list(qd)
        return self._bias_val

    def mass_matrix_l(self, q: list[float]) -> tuple[tuple[float, ...], ...]:
        """``M(q)`` as a tuple of rows (plain floats)."""
        return self._b.mm_l(q)

    def inverse_dynamics_l(self, q: list[float], qd: list[float],
                           qdd: list[float]) -> tuple[float, ...]:
        """``M q'' + C q' + g`` on plain lists."""
        return self._b.id_l(q, qd, qdd)

    # ------------------------------------------------------------------ numpy API
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia ``M(q)``.

        Parameters
        ----------
        q : ndarray, shape (n,), rad

        Returns
        -------
        ndarray, shape (n, n), kg m^2
        """
        return np.array(self._b.mm_l(_as_list(q)))

    def bias(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """``C(q, q') q' + g(q)`` (inverse dynamics at zero acceleration).

        The last result is cached (see :meth:`bias_l`).

        Parameters
        ----------
        q : ndarray, shape (n,), rad
        qd : ndarray, shape (n,), rad/s

        Returns
        -------
        ndarray, shape (n,), Nm
        """
        return np.array(self.bias_l(_as_list(q), _as_list(qd)))

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque ``g(q)``, shape (n,), Nm."""
        return np.array(self._b.id_l(_as_list(q), self._zeros, self._zeros))

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """``M(q) q'' + C(q, q') q' + g(q)``.

        Parameters
        ----------
        q : ndarray, shape (n,), rad
        qd : ndarray, shape (n,), rad/s
        qdd : ndarray, shape (n,), rad/s^2

        Returns
        -------
        ndarray, shape (n,), Nm
        """
        return np.array(self._b.id_l(_as_list(q), _as_list(qd), _as_list(qdd)))

    def close(self) -> None:
        """Disconnect the PyBullet client."""
        self._b.close()


@dataclass
class Measurement:
    """What the robot's sensors report at one tick (all shape (n,)).

    Attributes
    ----------
    q : ndarray, rad
        Link encoder (QY2204) with white noise.
    qd : ndarray, rad/s
        Encoder difference ``(q_k - q_{k-1}) / dt`` through a causal 2nd-order Butterworth
        low-pass (``sensors.velocity_filter_hz``).
    tau_sea : ndarray, Nm
        SEA output torque ``K (theta - q)`` from the potentiometers, with white noise.
    theta : ndarray, rad
        Motor angle (link side of the reduction) with white noise.
    thetad : ndarray, rad/s
        Motor velocity with white noise of std ``sqrt(2) * motor_encoder_std / dt``.
    """

    q: np.ndarray
    qd: np.ndarray
    tau_sea: np.ndarray
    theta: np.ndarray
    thetad: np.ndarray


@dataclass
class TrueState:
    """Simulator truth after the last step (all shape (n,) except flags).

    Attributes
    ----------
    q, qd, qdd : ndarray, rad, rad/s, rad/s^2
        Link state; ``qdd`` is the acceleration of the last step.
    theta, thetad : ndarray, rad, rad/s
        Motor side.
    tau_o : ndarray, Nm
        SEA torque ``K (theta - q)`` now.
    tau_f : ndarray, Nm
        Friction applied in the last step (``-F(q')``, implicit, see module doc).
    tau_e : ndarray, Nm
        Interaction torque of eq. 1 in the last step:
        ``M_r q'' + C_r q' + g_r - tau_o - tau_f - tau_lim`` with the TRUE robot-only
        dynamics (0 without a wearer).
    tau_h : ndarray, Nm
        Wearer muscle torque applied in the last step.
    tau_lim : ndarray, Nm
        Joint-range torque applied in the last step.
    u : ndarray, Nm
        Motor torque applied (after saturation).
    saturated : ndarray of bool
        ``|u_commanded| > peak_torque`` per joint.
    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    theta: np.ndarray
    thetad: np.ndarray
    tau_o: np.ndarray
    tau_f: np.ndarray
    tau_e: np.ndarray
    tau_h: np.ndarray
    tau_lim: np.ndarray
    u: np.ndarray
    saturated: np.ndarray


class WearerArm:
    """Physical dynamics of the wearer's own segments on the plant (for wearer models).

    ``inverse_dynamics(q, qd, qdd)`` = (plant with wearer) - (true robot only), shape (n,),
    Nm: the torque the wearer's muscles need to move his own arm along ``q(t)``.
    """

    def __init__(self, plant: ExoPlant) -> None:
        self._plant = plant

    def inverse_dynamics_l(self, q: list[float], qd: list[float],
                           qdd: list[float]) -> list[float]:
        """Hot-path version of :meth:`inverse_dynamics` on plain lists."""
        pl = self._plant
        a = pl._body.id_l(q, qd, qdd)
        b = pl._robot._b.id_l(q, qd, qdd)
        return [x - y for x, y in zip(a, b, strict=True)]

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Wearer segment torque ``M_w q'' + C_w q' + g_w``, shape (n,), Nm."""
        return np.array(self.inverse_dynamics_l(_as_list(q), _as_list(qd), _as_list(qdd)))

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Wearer segment gravity torque ``g_w(q)``, shape (n,), Nm."""
        z = [0.0] * self._plant.n
        return np.array(self.inverse_dynamics_l(_as_list(q), z, z))


#: Noise samples drawn per refill (rows of ``4 n`` standard normals); blocks keep the
#: sequence identical for a given seed whatever the block size.
_NOISE_BLOCK = 1000


class _NoiseSource:
    """Blocks of scaled sensor noise for :class:`~exocli.sim._plantcore.PlantCore`.

    Called by the core when its block is used up; returns ``(_NOISE_BLOCK, 4 n)`` float64
    rows ``[encoder, SEA torque, motor encoder, motor velocity]`` (C-contiguous).
    """

    def __init__(self, std: np.ndarray, seed: int) -> None:
        self.std = std
        self.rng = np.random.default_rng(seed)

    def __call__(self) -> np.ndarray:
        return self.rng.standard_normal((_NOISE_BLOCK, self.std.size)) * self.std


class ExoPlant:
    """The simulated exoskeleton: PyBullet link side + project-integrated SEA motor side.

    Parameters
    ----------
    params : PlantParams
    segments : SegmentMasses, optional
        A wearer's segments to add at once (see :meth:`set_wearer`).
    seed : int
        Seed of the sensor noise (``numpy.random.default_rng``); same seed and inputs give
        bit-identical trajectories.
    mass_matrix_every : int
        Refresh period (ticks) of the plant mass matrix used only by the implicit friction
        / joint-limit predictor (M changes slowly; 1 = every tick).

    Notes
    -----
    Cost per tick (hot path): one ``setJointMotorControlArray``, one ``stepSimulation``,
    one ``getJointStates`` and every ``mass_matrix_every`` ticks one ``calculateMassMatrix``;
    the arithmetic between them (SEA motor side, saturation, joint range, friction, the
    predictor solve, the sensors) runs in the C extension :mod:`exocli.sim._plantcore`
    (``exocli/sim/_plantcore.c``; its pure-Python reference, which it equals bit for bit,
    is in ``tests/test_sim_physics.py``).
    The implicit friction predictor needs the plant bias ``b = C q' + g`` at the start of
    the step; it is taken from the exact balance of the previous step,
    ``b ~ tau_applied - M qdd`` (PyBullet's semi-implicit Euler satisfies
    ``M(q_k) qdd_k + b(q_k, q'_k) = tau_k`` to round-off), which differs from ``b(q_{k+1},
    q'_{k+1})`` by ``O(dt)`` (~5e-3 Nm). That only shifts the *prediction* ``a_pred`` by
    ~1e-2 rad/s^2; the applied friction stays on the true curve between ``v`` and the
    predicted ``v_next`` and PyBullet integrates the applied torques exactly. After a
    reset or a wearer change the bias is computed by inverse dynamics.
    """

    def __init__(self, params: PlantParams, segments: SegmentMasses | None = None,
                 seed: int = 0, mass_matrix_every: int = 5) -> None:
        try:
            from exocli.sim._plantcore import NMAX, PlantCore
        except ImportError as e:  # pragma: no cover - an install without the build step
            raise ImportError("the C extension exocli.sim._plantcore is not built: run "
                              "'make setup' (or 'pip install -e .')") from e

        if params.n_active > NMAX:
            raise ParameterError(f"the plant supports at most {NMAX} active joints, "
                                 f"not {params.n_active}", params.source)
        self.params = params
        self._body = _Body(params, 1.0)
        self._robot = RobotModel(params, mass_scale=1.0)  # TRUE robot-only dynamics
        self.p = self._body.p
        self.n = n = params.n_active
        self.names = params.active_names
        self.dt = params.dt
        self.K = params.stiffness
        self.B = params.motor_inertia
        self.peak = params.peak_torque
        self.lower = params.lower
        self.upper = params.upper
        self._fric = params.friction
        self._eps = params.friction_eps
        self._Kl = self.K.tolist()
        self._zeros_n = [0.0] * n
        self._mm_every = max(1, int(mass_matrix_every))
        s = params.sensors
        noise_std = np.concatenate([
            np.full(n, s.encoder_std), np.full(n, s.sea_torque_std),
            np.full(n, s.motor_encoder_std), np.full(n, np.sqrt(2.0) * s.motor_encoder_std
                                                     / params.dt),
        ])
        bf, af = butter2_lowpass(s.velocity_filter_hz, 1.0 / params.dt)
        self._vf_b = bf.astype(float)
        self._vf_a = af.astype(float)
        self._seed = seed
        self._noise = _NoiseSource(noise_std, seed)
        self._core = PlantCore(
            dt=params.dt, stiffness=self._Kl, dt_over_b=(params.dt / self.B).tolist(),
            peak=self.peak.tolist(), lower=self.lower.tolist(), upper=self.upper.tolist(),
            friction=self._fric.tolist(), inv_eps=1.0 / self._eps,
            limit_stiffness=params.limit_stiffness, limit_damping=params.limit_damping,
            velocity_filter=[float(bf[0]), float(bf[1]), float(bf[2]), float(af[1]),
                             float(af[2])],
            refill=self._noise)
        self._zero = np.zeros(n)
        self.segments: SegmentMasses | None = None
        self.set_wearer(segments)
        self.reset(np.zeros(n))

    # ------------------------------------------------------------------ setup
    def close(self) -> None:
        """Disconnect both PyBullet clients."""
        self._body.close()
        self._robot.close()

    def wearer_arm(self) -> WearerArm:
        """Access to the wearer's own segment dynamics (for wearer models)."""
        return WearerArm(self)

    def _new_rng(self, seed: int) -> None:
        self._noise.rng = np.random.default_rng(seed)
        self._core.clear_noise()

    def skip_noise(self, ticks: int) -> None:
        """Consume the sensor noise of ``ticks`` readings without using it.

        A plant that skips the noise a run of ticks would have drawn continues the noise
        stream exactly as if it had simulated them (used to record demonstrations in
        parallel workers, each from the same seed).

        Parameters
        ----------
        ticks : int
            Readings to skip (one per :meth:`reset` and one per :meth:`step`).
        """
        if ticks < 0:
            raise ParameterError(f"skip_noise: ticks must be >= 0, not {ticks}")
        self._core.skip_noise(int(ticks))

    def seek_noise(self, readings: int) -> None:
        """Put the noise stream after its first ``readings`` readings since the seeding.

        Parameters
        ----------
        readings : int
            Position in the stream (re-seeded with the last seed if it lies behind).
        """
        if readings < 0:
            raise ParameterError(f"seek_noise: readings must be >= 0, not {readings}")
        if readings < self.noise_used:
            self._new_rng(self._seed)
        self.skip_noise(readings - self.noise_used)

    @property
    def noise_used(self) -> int:
        """Sensor readings drawn from the noise stream since it was (re-)seeded.

        One per :meth:`reset` and one per :meth:`step`, plus those skipped.
        """
        return self._core.noise_used

    def set_wearer(self, segments: SegmentMasses | None) -> None:
        """Add (or with None remove) a wearer's segment masses on the arm links.

        Each segment is split over the two point links of its span
        (``[wearer_attachment]``) by the lever rule, so mass and COM are exact; the rest of
        the transverse inertia goes into the point links' local inertia. The body is
        reloaded with the new masses (a few ms); the joint state is kept.

        Parameters
        ----------
        segments : SegmentMasses or None

        Raises
        ------
        ParameterError
            If a segment COM lies outside its attachment span or a value is not positive.
        """
        pr = self.params
        if segments is None:
            pts = None
        else:
            pts = []
            for what, m, c, inertia, (p0, p1) in (
                ("upper_arm", segments.upper_arm_mass, segments.upper_arm_com,
                 segments.upper_arm_inertia, pr.upper_arm_span),
                ("forearm", segments.forearm_mass, segments.forearm_com,
                 segments.forearm_inertia, pr.forearm_span),
            ):
                if not (m > 0 and inertia > 0):
                    raise ParameterError(f"wearer {what} mass and inertia must be > 0")
                if not p0 <= c <= p1:
                    raise ParameterError(
                        f"wearer {what} COM {c:.3f} m outside the attachment span "
                        f"[{p0}, {p1}] m; widen [wearer_attachment] {what}_span", pr.source)
                m1 = m * (c - p0) / (p1 - p0)  # lever rule: exact mass and COM
                m0 = m - m1
                two_pt = m0 * (c - p0) ** 2 + m1 * (p1 - c) ** 2
                rest = max(inertia - two_pt, 1e-6)
                for mi in (m0, m1):
                    mi = max(mi, EMPTY_MASS)
                    pts.append((mi, rest * mi / m, max(0.0015 * mi, EMPTY_INERTIA)))
        state = (self._q, self._qd) if hasattr(self, "_q") else None
        self._body.load(pts)
        self.segments = segments
        self._mm_count = 0
        self._core.set_bias(None)  # the bias changed: recompute by inverse dynamics
        self._bind()
        if state is not None:
            p, b, cid = self.p, self._body.body, self._body.cid
            for j, qi, vi in zip(self._body.movable, state[0], state[1], strict=True):
                p.resetJointState(b, j, float(qi), float(vi), physicsClientId=cid)

    def _bind(self) -> None:
        """Bind the per-tick PyBullet calls of the current body."""
        p, b, cid, mv = self.p, self._body.body, self._body.cid, self._body.movable
        self._pb_force = functools.partial(p.setJointMotorControlArray, b, mv,
                                           p.TORQUE_CONTROL, physicsClientId=cid)
        self._pb_step = functools.partial(p.stepSimulation, physicsClientId=cid)
        self._pb_states = functools.partial(p.getJointStates, b, mv, physicsClientId=cid)

    def reset(self, q0: np.ndarray, qd0: np.ndarray | None = None, hold: bool = True,
              seed: int | None = None, sea_torque: np.ndarray | None = None) -> None:
        """Put the plant at rest (or moving) at ``q0``.

        Parameters
        ----------
        q0 : ndarray, shape (n,), rad
        qd0 : ndarray, shape (n,), rad/s, optional (default 0)
        hold : bool
            True: ``theta = q + g(q)/K`` so the springs hold the statics (true gravity,
            incl. the wearer); False: ``theta = q`` (springs relaxed, the arm falls).
        seed : int, optional
            Re-seed the sensor noise.
        sea_torque : ndarray, shape (n,), Nm, optional
            Start with this SEA torque instead (``theta = q + sea_torque / K``; overrides
            ``hold``), e.g. the robot's model gravity when the wearer holds his own arm.
        """
        p, b, cid = self.p, self._body.body, self._body.cid
        n = self.n
        q0l = _as_list(np.array(q0, dtype=float).reshape(n))
        qd0l = [0.0] * n if qd0 is None else _as_list(np.array(qd0, dtype=float).reshape(n))
        for j, qi, vi in zip(self._body.movable, q0l, qd0l, strict=True):
            p.resetJointState(b, j, qi, vi, physicsClientId=cid)
        if seed is not None:
            self._seed = seed
            self._new_rng(seed)
        K = self._Kl
        if sea_torque is not None:
            tau0 = _as_list(np.array(sea_torque, dtype=float).reshape(n))
        elif hold:
            tau0 = list(self._body.id_l(q0l, self._body.zeros, self._body.zeros))
        else:
            tau0 = [0.0] * n
        theta = [qi + ti / k for qi, ti, k in zip(q0l, tau0, K, strict=True)]
        self._q, self._qd = q0l, qd0l
        self._tau_h = [0.0] * n
        # the state, the filters at steady state (output = qd0) and the first readings
        self._m = self._core.reset(q0l, qd0l, theta, list(qd0l))
        self._meas: Measurement | None = None
        self._st: dict[str, list[float]] | None = None
        # truth before any step: the quasi-static interaction b_r(q0, qd0) - tau_o - tau_f
        if self.segments is None:
            self._tau_e: list[float] | None = [0.0] * n
        else:
            br = self._robot._b.id_l(q0l, qd0l, self._zeros_n)
            tf0 = self._core.friction(qd0l)[0]
            tau_o = [k * (th - qi) for k, th, qi in zip(K, theta, q0l, strict=True)]
            self._tau_e = [bi - to + fi for bi, to, fi in zip(br, tau_o, tf0, strict=True)]
        self._mm_count = 0
        self.t = 0.0
        self.ticks = 0

    # ------------------------------------------------------------------ simulation
    def step(self, u: np.ndarray, tau_h: np.ndarray | None = None) -> None:
        """Advance one step ``dt``.

        Parameters
        ----------
        u : ndarray, shape (n,), Nm
            Motor torque command (eq. 2); saturated at ``peak_torque``.
        tau_h : ndarray, shape (n,), Nm, optional
            Wearer muscle torque at the joints (default 0).
        """
        self.step_l(_as_list(u), None if tau_h is None else _as_list(tau_h))

    def step_l(self, u: list[float], tau_h: list[float] | None = None) -> None:
        """:meth:`step` on plain lists (the hot path; same physics).

        ``tau_h`` is kept (truth) as given: pass a list that is not modified afterwards.
        """
        core = self._core
        if self._mm_count % self._mm_every == 0:
            core.set_mass_matrix(self._body.mm_l(self._q))
        self._mm_count += 1
        if not core.has_bias:  # after a reset or a wearer change
            core.set_bias(self._body.id_l(self._q, self._qd, self._body.zeros))
        th = self._zeros_n if tau_h is None else tau_h
        self._pb_force(forces=core.forces(u, th))
        self._pb_step()
        self._q, self._qd, self._m = core.advance(self._pb_states())
        self._tau_h = th
        self._meas = None
        self._st = None
        self._tau_e = None  # computed lazily in truth()
        self.ticks += 1
        self.t = self.ticks * self.dt

    def measure(self) -> Measurement:
        """The sensor readings of the current tick (noise drawn once per tick)."""
        if self._meas is None:
            qm, y, tau, thm, thdm = self._m
            self._meas = Measurement(q=np.array(qm), qd=np.array(y), tau_sea=np.array(tau),
                                     theta=np.array(thm), thetad=np.array(thdm))
        return self._meas

    def measure_l(self) -> tuple[list[float], list[float], list[float], list[float],
                                 list[float]]:
        """The current readings ``(q, qd, tau_sea, theta, thetad)`` as plain lists.

        Hot-path view of :meth:`measure` (same numbers); do not modify the lists.
        """
        return self._m

    def saturated_l(self) -> list[bool]:
        """Whether each motor command of the last step saturated (hot-path view)."""
        return self._core.saturated()

    def state_l(self) -> tuple[list[float], list[float]]:
        """The true joint angles and velocities (rad, rad/s) as plain lists (hot-path
        view of :attr:`q`, :attr:`qd`; do not modify them)."""
        return self._q, self._qd

    def _state(self) -> dict[str, list[float]]:
        if self._st is None:
            self._st = self._core.state()
        return self._st

    def _truth_tau_e(self) -> list[float]:
        if self._tau_e is None:
            if self.segments is None:
                self._tau_e = [0.0] * self.n
            else:  # eq. 1 with the true robot-only dynamics at the start of the last step
                st = self._state()
                idr = self._robot._b.id_l(st["q_prev"], st["qd_prev"], st["qdd"])
                self._tau_e = [a - b - c - d for a, b, c, d in zip(
                    idr, st["tau_o_step"], st["tau_f"], st["tau_lim"], strict=True)]
        return self._tau_e

    def truth_l(self) -> dict[str, list[float]]:
        """The true state as plain lists (hot-path view of :meth:`truth`; same numbers).

        Keys ``q, qd, qdd, theta, thetad, tau_f, tau_e, tau_lim, u, saturated`` as in
        :class:`TrueState`, and ``q_prev, qd_prev, tau_o_step`` (the state and the SEA
        torque at the start of the last step). Do not modify the dict or its lists.
        """
        st = self._state()
        if "tau_e" not in st:
            st["tau_e"] = self._truth_tau_e()
        return st

    def truth(self) -> TrueState:
        """The simulator's true state (see :class:`TrueState`)."""
        te = self._truth_tau_e()
        st = self._state()
        K, q, theta = self._Kl, st["q"], st["theta"]
        return TrueState(
            q=np.array(q), qd=np.array(st["qd"]), qdd=np.array(st["qdd"]),
            theta=np.array(theta), thetad=np.array(st["thetad"]),
            tau_o=np.array([K[i] * (theta[i] - q[i]) for i in range(self.n)]),
            tau_f=np.array(st["tau_f"]), tau_e=np.array(te), tau_h=np.array(self._tau_h),
            tau_lim=np.array(st["tau_lim"]), u=np.array(st["u"]),
            saturated=np.array(st["saturated"], dtype=bool),
        )

    @property
    def q(self) -> np.ndarray:
        """True joint angles, shape (n,), rad (a copy)."""
        return np.array(self._q)

    @property
    def qd(self) -> np.ndarray:
        """True joint velocities, shape (n,), rad/s (a copy)."""
        return np.array(self._qd)
