"""The planner: the paper's online trajectory adjustment at the MPC rate (section III-C).

At each planner tick (every ``1 / mpc_rate_hz``, and right after a safe hold) the planner
takes the validated joint state, the observer's interaction-torque estimate and the
adjusted reference's state at the reference clock, and returns the reference up to the
next planner tick (:class:`~exocli.runtime.types.Plan`):

1. the grader's score ``s`` and its gradients at the state and ``tau_e_hat`` (eq. 8) and
   ``w`` by eq. 17 of the low-passed score (:meth:`Planner._weight_score`);
2. the MPC (:class:`exocli.mpc.TrajectoryAdjuster`, eqs. 9-13) with ``x0 = [s_hat, q_d,
   q_d']`` (``s_hat`` the low-passed, log-compressed score), ``x_ref`` the ProMP mean over
   the horizon at the reference clock, the ProMP position band, the score's reference
   gradient ``df/dq - w K_d df/dtau`` and the torque drift ``c`` of eq. 9;
3. the acceleration ``u_a`` integrated at the control rate (semi-implicit Euler) with the
   band barrier (:func:`exocli.mpc.band_barrier`), the velocity cap ``|q_d'| <= v_max``
   and the range clamp; a failed solve, or a reference outside the band, returns to the
   ProMP reference instead (:func:`~exocli.runtime.reference.return_to`).

Without adjustment (``RuntimeConfig.adjust = False``) the plan is the ProMP mean itself at
the reference clock, clamped to the range; the score and ``w`` are evaluated as above.

The planner imports nothing of the simulator and no file I/O: a robot driver, the
simulator (:mod:`exocli.sim.loop`) and the planner service (:mod:`exocli.runtime.service`)
all call :meth:`Planner.plan`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from exocli.errors import ParameterError
from exocli.mpc import MPCResult, TrajectoryAdjuster, band_barrier, score_drift
from exocli.runtime.config import RuntimeConfig
from exocli.runtime.reference import ReferenceTables, compressed_score, return_to
from exocli.runtime.types import Event, Plan, PlanRequest, PlanTelemetry
from exocli.safety import clamp_reference_l

if TYPE_CHECKING:
    from exocli.promp import ProMP

#: The columns of a :attr:`Planner.score_forecast` row: the planner tick's time from the
#: repetition start (s), its reference clock (s), the lead of the forecast on the
#: reference clock (the MPC horizon, s), the MPC's score ``s_hat`` (the low-passed,
#: compressed score of eq. 9's model) and the ``s_hat`` it predicts at ``t_ref + lead_s``.
FORECAST_FIELDS = ("t", "t_ref", "lead_s", "s_hat", "s_hat_pred")


class ScoreEvaluator(Protocol):
    """The grader's online evaluator: ``(q, qd, tau) -> (s, ds/dq, ds/dqd, ds/dtau)``."""

    def __call__(self, q: Sequence[float], qd: Sequence[float], tau: Sequence[float]
                 ) -> tuple[float, NDArray[np.float64], NDArray[np.float64],
                            NDArray[np.float64]]: ...


class Grader(Protocol):
    """What the planner needs of a grader (:class:`exocli.grader.GraderModel`)."""

    joint_names: tuple[str, ...]
    threshold: float

    def evaluator(self) -> ScoreEvaluator: ...


@dataclass
class _PassResult:
    u0: np.ndarray
    status: str = "passthrough"
    solve_time_us: float = 0.0
    build_time_us: float = 0.0
    q_slack: float = 0.0
    message: str = ""


def reference_tables(promp: ProMP, config: RuntimeConfig) -> ReferenceTables:
    """The reference tables the planner plans on (and the controller checks against): the
    ProMP's mean and band on the control grid, past the plan's end by the MPC horizon."""
    horizon = config.mpc_config.horizon if config.adjust else 1
    return ReferenceTables.from_promp(
        promp, config.dt, band_k=config.band_k, stop_s=config.stop_s,
        settle_s=config.settle_s, extra_ticks=(horizon + 1) * config.mpc_every + 1)


class Planner:
    """The online trajectory adjustment (module docstring).

    Parameters
    ----------
    promp : ProMP
        The planned trajectory distribution (its joints are the robot's).
    grader : Grader
        The safety grader (``evaluator()``, ``threshold``, ``joint_names``).
    config : RuntimeConfig

    Examples
    --------
    >>> planner = Planner(promp, grader, config)               # doctest: +SKIP
    >>> planner.reset()                                        # doctest: +SKIP
    >>> plan = planner.plan(PlanRequest(0, 0, q, qd, tau_e, None, None))  # doctest: +SKIP
    """

    def __init__(self, promp: ProMP, grader: Grader, config: RuntimeConfig) -> None:
        names = tuple(config.limits.joint_names)
        if tuple(promp.joint_names) != names or tuple(grader.joint_names) != names:
            raise ParameterError(f"ProMP joints {tuple(promp.joint_names)} / grader joints "
                                 f"{tuple(grader.joint_names)} must equal the robot's {names}")
        self.config = config
        self.joint_names = names
        self.n = n = len(names)
        self.every = config.mpc_every
        self.dt = config.dt
        if config.adjust:
            cfg = config.mpc_config
            if abs(cfg.dt - self.every * config.dt) > 1e-12:
                raise ParameterError(f"MPC dt {cfg.dt} s must equal 1 / mpc_rate_hz")
            self.adjuster: TrajectoryAdjuster | None = TrajectoryAdjuster(
                cfg, n, solver=config.mpc_solver, warm_start=config.mpc_warm_start)
            horizon = cfg.horizon
            self._a_max = np.broadcast_to(np.asarray(cfg.a_max, dtype=float), (n,)).tolist()
            self._vcap = cfg.limits(n)[2].tolist()
            self._s_bound = float(cfg.s_max)
        else:
            self.adjuster = None
            horizon = 1
            self._a_max = [10.0] * n
            self._vcap = [math.inf] * n
            self._s_bound = 5.0
        self.tables = reference_tables(promp, config)
        self._steps = np.arange(1, horizon + 1) * self.every
        self._horizon = horizon
        #: how far ahead :attr:`score_forecast` predicts, on the reference clock, s
        self.forecast_lead_s = horizon * self.every * config.dt
        self._ev = grader.evaluator()
        self.threshold = float(getattr(grader, "threshold", math.inf))
        imp = config.impedance
        self._cd = np.broadcast_to(np.asarray(imp.damping, dtype=float), (n,))
        self._kd = np.broadcast_to(np.asarray(imp.stiffness, dtype=float), (n,))
        self._lo_in = list(config.limits.inner_lower)
        self._hi_in = list(config.limits.inner_upper)
        fs = config.score_filter_s
        self._a_f = 1.0 - math.exp(-self.every * config.dt / fs) if fs > 0 else 1.0
        fw, fa = config.weight_filter_s, config.weight_attack_s
        self._a_w = 1.0 - math.exp(-self.every * config.dt / fw) if fw > 0 else 1.0
        self._a_wa = 1.0 - math.exp(-self.every * config.dt / fa) if fa > 0 else 1.0
        # the score reference of eq. 11 (s = 0) in the MPC's compressed score: s_hat(0)
        self._s_ref = compressed_score(0.0, self._s_bound)[0]
        self.reset()

    def reset(self) -> None:
        """Start a repetition: forget the score filter, the torque rate and the MPC state."""
        if self.adjuster is not None:
            self.adjuster.reset()
        self._te_prev: np.ndarray | None = None
        self._k_prev = 0
        self._tau_rate = np.zeros(self.n)
        self._s_f: float | None = None
        self._s_w: float | None = None
        #: per solved MPC tick of the repetition, the score model's forecast (a
        #: :data:`FORECAST_FIELDS` row): time (s), reference clock (s), lead (s), the
        #: MPC's score ``s_hat`` and its prediction of ``s_hat`` one horizon later (the
        #: session log's ``/mpc/score_forecast``;
        #: :func:`exocli.closed_loop_metrics.score_forecast_correlation`)
        self.score_forecast: list[tuple[float, float, float, float, float]] = []
        self._g_f = self._h_f = np.zeros(self.n)
        self._returning = False
        self._return_t = 0.0
        self._clamped = [False] * self.n

    # ------------------------------------------------------------------ API
    def plan(self, req: PlanRequest) -> Plan:
        """The adjusted reference from ``req.clock`` to the next planner tick.

        Parameters
        ----------
        req : PlanRequest

        Returns
        -------
        Plan
        """
        tab, n, dt = self.tables, self.n, self.dt
        kr, t = req.clock, req.tick * dt
        events: list[tuple[int, Event]] = []
        if req.resumed:  # no torque rate from before the hold
            self._te_prev = None
            self._tau_rate = np.zeros(n)
        m = self.every - kr % self.every  # ticks to the next planner tick of the clock
        seg: tuple[list[list[float]], ...] = ()
        if self.adjuster is None:
            seg = self._table_segment(kr, m, req.tick, events)
            q_d, qd_d = seg[0][0], seg[1][0]
        elif req.q_d is None or req.qd_d is None:  # the repetition's first tick
            q_d, qd_d = list(tab.q[0]), list(tab.qd[0])
            self._clamp(0, t, q_d, qd_d, [0.0] * n, events)
            qd_d = [max(-c, min(c, v)) for v, c in zip(qd_d, self._vcap, strict=True)]
        else:
            q_d, qd_d = list(req.q_d), list(req.qd_d)
        ta = time.perf_counter()
        s, ds_dq, _ds_dqd, ds_dtau = self._ev(req.q, req.qd, req.tau_e)
        w = float(self.config.weighting(self._weight_score(s)))  # eq. 17
        g_ref, h_ref, c, s_hat = self._score_model(s, ds_dq, ds_dtau, w, req)
        tb = time.perf_counter()
        res = self._solve(kr, s_hat, q_d, qd_d, g_ref, h_ref, c)
        xp = getattr(res, "x_pred", None)
        if xp is not None and res.status == "solved":  # the score model's forecast
            self.score_forecast.append((t, kr * dt, self.forecast_lead_s, s_hat,
                                        float(xp[-1][0])))
        # quantised to 1e-6 rad/s^2 (far below the solver's accuracy), so that a seeded
        # session is reproducible across runs (DAQP's solution is exact on its active set)
        u_a = (np.round(np.asarray(res.u0, dtype=float) * 1e6) / 1e6).tolist()
        exc = tab.band_excess(kr, q_d)
        if self.adjuster is not None:
            self._band_return(exc, t, req.resumed, events)
            # a failed solve (its own u0 = 0 would coast on) or the return: towards the
            # ProMP reference of this clock (the state's)
            if res.status == "fallback" or self._returning:
                u_a = return_to(q_d, qd_d, tab.q[kr], tab.qd[kr], tab.qdd[kr], self._a_max)
        tc = time.perf_counter()
        if res.status == "fallback":
            events.append((0, {"t": round(t, 6), "kind": "mpc_fallback", "joint": None,
                               "detail": str(getattr(res, "message", ""))}))
        tel = PlanTelemetry(
            status=res.status, solve_time_us=float(res.solve_time_us),
            build_time_us=float(getattr(res, "build_time_us", 0.0)),
            grader_us=(tb - ta) * 1e6, mpc_us=(tc - tb) * 1e6, in_band=exc <= self.config.band_tol,
            band_excess=max(exc, 0.0), q_slack=float(getattr(res, "q_slack", 0.0)))
        if self.adjuster is None:
            qs, qds, qdds = seg
        else:
            qs, qds, qdds = self._integrate(kr, m, req.tick, q_d, qd_d, u_a, events)
        return Plan(clock=kr, q_d=qs, qd_d=qds, qdd_d=qdds, s=float(s), w=w, telemetry=tel,
                    events=events)

    # ------------------------------------------------------------------ parts
    def _weight_score(self, s: float) -> float:
        """The score that eq. 17 maps to ``w``: first-order low-passed, with
        ``weight_attack_s`` while it rises and ``weight_filter_s`` while it falls (the map
        itself stays eq. 17).

        The score of a wearer near the safe-region threshold fluctuates with the motion at
        3-7 Hz, and eq. 17 is steep there (``w`` from 6 to 15 within about 0.4 of score):
        mapped from the raw score, the stiffness ``w K_d`` switched between 300 and 750
        Nm/rad several times per 100 ms, which a wearer feels as vibration. The slow fall
        (0.15 s: -10 dB at 5 Hz) removes that; the fast rise (0.02 s) keeps a spasm's
        response within 50 ms (docs/decisions.md, "Weight from a low-passed score").
        """
        prev = self._s_w
        if prev is None:
            self._s_w = s
        else:
            self._s_w = prev + (self._a_wa if s > prev else self._a_w) * (s - prev)
        return self._s_w

    def _score_model(self, s: float, ds_dq: np.ndarray, ds_dtau: np.ndarray, w: float,
                     req: PlanRequest
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The MPC's score model: the reference gradients ``g`` (position: ``df/dq - w K_d
        df/dtau``, eq. 9 with ``tau_e`` of eq. 16) and ``h`` (velocity: ``-w C_d
        df/dtau``), low-passed and log-compressed with the score; the torque drift ``c``."""
        te = np.asarray(req.tau_e)
        if self._te_prev is not None:  # low-passed rate of tau_e_hat for eq. 9's drift
            self._tau_rate = 0.7 * self._tau_rate + 0.3 * (te - self._te_prev) / (
                (req.tick - self._k_prev) * self.dt)  # one planner period, fewer after a hold
        self._te_prev, self._k_prev = te, req.tick
        gt = (w * self.config.torque_coupling) * np.asarray(ds_dtau)
        g_raw = np.asarray(ds_dq) - self._kd * gt
        h_raw = -self._cd * gt
        if self._s_f is None:
            self._s_f, self._g_f, self._h_f = s, g_raw, h_raw
        else:
            a_f = self._a_f
            self._s_f += a_f * (s - self._s_f)
            self._g_f = self._g_f + a_f * (g_raw - self._g_f)
            self._h_f = self._h_f + a_f * (h_raw - self._h_f)
        s_hat, comp = compressed_score(self._s_f, self._s_bound)
        c = score_drift(np.asarray(ds_dtau) * comp, self._tau_rate, self.every * self.dt)
        return self._g_f * comp, self._h_f * comp, c, s_hat

    def _solve(self, kr: int, s_hat: float, q_d: list[float], qd_d: list[float],
               g_ref: np.ndarray, h_ref: np.ndarray, c: np.ndarray
               ) -> MPCResult | _PassResult:
        """One MPC step (eqs. 9-13) at the reference clock ``kr``."""
        tab, n = self.tables, self.n
        if self.adjuster is None:
            return _PassResult(u0=np.zeros(n))
        idx = np.minimum(kr + self._steps, tab.last)
        x0 = np.array([s_hat, *q_d, *qd_d])
        xr = np.empty((self._horizon, 2 * n + 1))  # the MPC reference [0, q, q'] (eq. 11)
        xr[:, 0] = self._s_ref
        xr[:, 1:1 + n] = tab.q_a[idx]
        xr[:, 1 + n:] = tab.qd_a[idx]
        kw = {"dfdqd": h_ref} if self.config.torque_coupling else {}
        return self.adjuster.step(x0, xr, tab.lo[idx], tab.hi[idx], g_ref, c=c, **kw)

    def _band_return(self, exc: float, t: float, resumed: bool,
                     events: list[tuple[int, Event]]) -> None:
        """A reference outside the band at a planner tick (a hold released outside it, or
        the velocity cap leaving a faster edge) returns to the ProMP reference until it is
        inside again; one event at each end of the episode."""
        tol = self.config.band_tol
        if exc > tol and not self._returning:
            self._returning, self._return_t = True, t
            events.append((0, {
                "t": round(t, 6), "kind": "band_return", "joint": None,
                "detail": f"adjusted reference {1e3 * exc:.1f} mrad outside the band"
                          + (" after the hold" if resumed else "")
                          + ": back to the ProMP reference (critically damped, "
                          "|q_d''| <= a_max)"}))
        elif self._returning and exc <= tol:
            self._returning = False
            events.append((0, {
                "t": round(t, 6), "kind": "band_return_end", "joint": None,
                "detail": f"adjusted reference inside the band again after "
                          f"{t - self._return_t:.2f} s"}))

    def _integrate(self, kr: int, m: int, tick: int, q_d: list[float], qd_d: list[float],
                   u_a: list[float], events: list[tuple[int, Event]]
                   ) -> tuple[list[list[float]], list[list[float]], list[list[float]]]:
        """``q_d'' = u_a`` over ``m`` control ticks (semi-implicit Euler) with the band
        barrier, the velocity cap and the range clamp of every step's end state."""
        tab, n, dt = self.tables, self.n, self.dt
        last, vcap, a_max = tab.last, self._vcap, self._a_max
        clamp, tau = self.config.band_clamp, self.config.band_barrier_s
        lo_in, hi_in = self._lo_in, self._hi_in
        qs, qds, qdds = [q_d], [qd_d], []
        for i in range(m):
            c0 = min(kr + i, last)
            kb = min(kr + i + 1, last)
            blo, bhi, blo0, bhi0 = tab.lo_l[kb], tab.hi_l[kb], tab.lo_l[c0], tab.hi_l[c0]
            q_n, qd_n, qdd = [0.0] * n, [0.0] * n, [0.0] * n
            for j in range(n):
                a = u_a[j]
                v = qd_d[j] + a * dt
                if clamp:  # the band barrier: q_d never crosses a band edge
                    vb = band_barrier(v, q_d[j], blo0[j], bhi0[j], blo[j], bhi[j], dt,
                                      a_max[j], tau)
                    if vb != v:
                        v = vb
                        a = (v - qd_d[j]) / dt
                if v > vcap[j] or v < -vcap[j]:  # the MPC's velocity bound, every tick
                    v = vcap[j] if v > 0.0 else -vcap[j]
                    a = (v - qd_d[j]) / dt
                q_n[j] = q_d[j] + v * dt
                qd_n[j] = v
                qdd[j] = a
            # the range clamp acts on the state the step reaches and zeroes the
            # acceleration of this step where it points further out
            hit = clamp_reference_l(q_n, qd_n, qdd, lo_in, hi_in)
            if hit != self._clamped:  # a joint starts or stops being clamped
                self._clamp_events(i, (tick + i) * dt, hit, events)
            qs.append(q_n)
            qds.append(qd_n)
            qdds.append(qdd)
            q_d, qd_d = q_n, qd_n
        return qs, qds, qdds

    def _table_segment(self, kr: int, m: int, tick: int,
                       events: list[tuple[int, Event]]
                       ) -> tuple[list[list[float]], list[list[float]], list[list[float]]]:
        """The ProMP mean itself at each tick's clock, clamped to the range (the state at
        ``kr + m``, the next plan's first, without its event)."""
        tab, dt = self.tables, self.dt
        qs, qds, qdds = [], [], []
        for i in range(m + 1):
            kk = min(kr + i, tab.last)
            q, qd, qdd = list(tab.q[kk]), list(tab.qd[kk]), list(tab.qdd[kk])
            if i < m:
                self._clamp(i, (tick + i) * dt, q, qd, qdd, events)
                qdds.append(qdd)
            else:
                clamp_reference_l(q, qd, qdd, self._lo_in, self._hi_in)
            qs.append(q)
            qds.append(qd)
        return qs, qds, qdds

    def _clamp(self, i: int, t: float, q: list[float], qd: list[float], qdd: list[float],
               events: list[tuple[int, Event]]) -> None:
        """The range clamp (:func:`exocli.safety.clamp_reference_l`), one event per
        clamping episode of a joint."""
        hit = clamp_reference_l(q, qd, qdd, self._lo_in, self._hi_in)
        if hit != self._clamped:
            self._clamp_events(i, t, hit, events)

    def _clamp_events(self, i: int, t: float, hit: list[bool],
                      events: list[tuple[int, Event]]) -> None:
        """A ``reference_clamped`` event for each joint whose clamping starts."""
        lo, hi = self._lo_in, self._hi_in
        for j in range(self.n):
            if hit[j] and not self._clamped[j]:
                events.append((i, {"t": round(float(t), 6), "kind": "reference_clamped",
                                   "joint": self.joint_names[j],
                                   "detail": "adjusted reference clamped to "
                                             f"[{lo[j]:.3f}, {hi[j]:.3f}] rad"}))
        self._clamped = hit
