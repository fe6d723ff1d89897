"""Closed-loop quality measures of a session (issue #23's goals), from logs or files.

One function per goal, each on plain arrays of one repetition (:class:`Trace`), so the
tests (on :class:`~exocli.sim.session.RepetitionLog`), ``exo report`` (on session files)
and the closing measurements take the same numbers:

* :func:`hold_quality` -- goal 5, gentle safe holds: actuator-saturation events during a
  hold that are not a brake towards a range limit, and the true interaction torque during
  a hold against :data:`WEARER_TORQUE_LIMIT_NM`;
* :func:`ripple` -- goal 3, no ripple: the share of the 3-10 Hz band in the variance of
  ``q - q_d`` and of ``w`` per joint, and the chatter of ``w`` (crossings of the middle of
  its range per second);
* :func:`impedance_tracking` -- goal 1: RMS of the impedance vector ``z`` of eq. 18 over
  RMS of ``q_d'``, broadband and in 0-2 Hz, pooled over the joints, from the simulator's
  truth and from the estimates;
* :func:`score_forecast_correlation` -- goal 4: correlation of the MPC's predicted change
  of its score over the horizon with the change that followed;
* :func:`observer_accuracy` -- goal 2: RMS of ``tau_e_hat - tau_e`` over the true-torque
  RMS of the patient's first session (a fixed denominator), pooled and per joint, on every
  and on moving samples, and J1's absolute error.

Holds are left out of the ripple, tracking and observer measures (the reference is
stopped, eq. 16 does not apply) and are the whole of the hold measure.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: The wearer's torque limit during a safe hold, Nm per joint: the true interaction torque
#: must stay below it while the robot holds. 10 Nm is about the peak true interaction
#: torque of fault-free sessions of this simulator's wearers (J4 peaks at 9-11 Nm in
#: healthy and damped-elbow sessions, J1 and J2 below 7 Nm), so a hold may not push the
#: wearer harder than the therapy itself does; it is a fifth of a healthy adult's maximal
#: voluntary elbow flexion torque (~50 Nm) and below the torque a stroke patient's elbow
#: typically produces (10-20 Nm).
WEARER_TORQUE_LIMIT_NM = 10.0

#: Goals of issue #23 (the tests and the report compare against these).
RIPPLE_BAND_HZ = (3.0, 10.0)
RIPPLE_MAX_FRACTION = 0.10
W_CROSSINGS_MAX_PER_S = 2.0
TRACKING_MAX_BROADBAND = 0.10
TRACKING_MAX_LOW = 0.05
TRACKING_LOW_HZ = 2.0
OBSERVER_MAX = 0.10
OBSERVER_MAX_MOVING = 0.05
OBSERVER_J1_MAX_NM = 0.5
FORECAST_MIN_CORRELATION = 0.6
#: The top of the safe region of the grader's score (paper Fig. 4: safe below 3, a
#: transition zone 3-5): goal 4's MPC on/off comparison counts the samples above it.
SAFE_SCORE = 3.0
#: The shipped impaired profiles (healthy and the sensor-fault profile are not impaired).
IMPAIRED_PROFILES = ("damped-elbow", "spasm", "spastic-elbow", "weak-shoulder")
MOVING_RAD_S = 0.05


@dataclass
class Trace:
    """One repetition's samples (m samples at the log rate, n joints).

    Attributes
    ----------
    t : shape (m,), s
    q, qd : shape (m, n), rad, rad/s -- the validated measurement the controller used
    q_true, qd_true : shape (m, n) -- the simulator's truth
    q_d, qd_d : shape (m, n) -- the adjusted reference
    tau_e_hat, tau_e_true : shape (m, n), Nm
    w : shape (m,) -- eq. 17's weight used
    hold : shape (m,), bool -- safe hold active
    events : list of dict -- the supervisor's events (``t``, ``kind``, ``joint``)
    joint_names : tuple of str
    lower, upper : shape (n,), rad, or None -- the joint range (for :func:`hold_quality`)
    """

    t: FloatArray
    q: FloatArray
    qd: FloatArray
    q_true: FloatArray
    qd_true: FloatArray
    q_d: FloatArray
    qd_d: FloatArray
    tau_e_hat: FloatArray
    tau_e_true: FloatArray
    w: FloatArray
    hold: NDArray[np.bool_]
    events: list[dict[str, Any]]
    joint_names: tuple[str, ...]

    @classmethod
    def from_repetition(cls, r: Any) -> Trace:
        """From a :class:`~exocli.sim.session.RepetitionLog` (its controller velocity)."""
        qd = r.qd_ctrl if getattr(r, "qd_ctrl", None) is not None else r.qd
        return cls(t=np.asarray(r.t), q=np.asarray(r.q), qd=np.asarray(qd),
                   q_true=np.asarray(r.q_true), qd_true=np.asarray(r.qd_true),
                   q_d=np.asarray(r.q_d), qd_d=np.asarray(r.qd_d),
                   tau_e_hat=np.asarray(r.tau_e_hat), tau_e_true=np.asarray(r.tau_e_true),
                   w=np.asarray(r.w), hold=np.asarray(r.hold, dtype=bool),
                   events=list(r.events), joint_names=tuple(r.joint_names))

    @property
    def fs(self) -> float:
        """Sample rate, Hz."""
        return 1.0 / float(np.median(np.diff(self.t))) if self.t.size > 1 else math.nan


# ----------------------------------------------------------------------------- spectra
def band_fraction(x: Any, fs: float, band: tuple[float, float] = RIPPLE_BAND_HZ) -> FloatArray:
    """Share of the variance of each column of ``x`` that lies in ``band`` (Hz).

    The periodogram of the mean-removed signal (Parseval: its sum over the positive
    frequencies is the variance); a constant column gives 0.

    Parameters
    ----------
    x : array_like, shape (m,) or (m, k)
    fs : float, Hz
    band : (float, float), Hz

    Returns
    -------
    ndarray, shape (k,) (a 0-d array for a 1-d ``x``)
    """
    a = np.asarray(x, dtype=float)
    one = a.ndim == 1
    a = a[:, None] if one else a
    a = a - a.mean(axis=0)
    p = np.abs(np.fft.rfft(a, axis=0)) ** 2
    f = np.fft.rfftfreq(a.shape[0], 1.0 / fs)
    p[0] = 0.0
    tot = p.sum(axis=0)
    inb = p[(f >= band[0]) & (f <= band[1])].sum(axis=0)
    out = np.where(tot > 0, inb / np.where(tot > 0, tot, 1.0), 0.0)
    return out[0] if one else out


def lowpass(x: Any, fs: float, f_hi: float) -> FloatArray:
    """Zero-phase brick-wall low-pass of each column (FFT bins above ``f_hi`` Hz zeroed)."""
    a = np.asarray(x, dtype=float)
    spec = np.fft.rfft(a, axis=0)
    spec[np.fft.rfftfreq(a.shape[0], 1.0 / fs) > f_hi] = 0.0
    return np.fft.irfft(spec, n=a.shape[0], axis=0)


def mid_crossings_per_s(w: Any, t: Any, mid: float) -> float:
    """Crossings of ``mid`` by ``w`` per second (a sample equal to ``mid`` does not count).

    Parameters
    ----------
    w : array_like, shape (m,)
    t : array_like, shape (m,), s
    mid : float -- the middle of ``w``'s range (eq. 17's ``l2``)
    """
    w, t = np.asarray(w, dtype=float), np.asarray(t, dtype=float)
    side = np.sign(w - mid)
    side = side[side != 0]
    dur = float(t[-1] - t[0]) if t.size > 1 else 0.0
    return float(np.count_nonzero(np.diff(side))) / dur if dur > 0 else 0.0


def _live_runs(hold: NDArray[np.bool_], min_len: int) -> list[slice]:
    """The stretches without a hold, at least ``min_len`` samples long."""
    out, start = [], None
    for i, h in enumerate(np.r_[hold, True]):
        if not h and start is None:
            start = i
        elif h and start is not None:
            if i - start >= min_len:
                out.append(slice(start, i))
            start = None
    return out


# ----------------------------------------------------------------------------- goal 3
@dataclass(frozen=True)
class Ripple:
    """Goal 3 on one or more repetitions.

    Attributes
    ----------
    error_fraction : dict joint -> float -- 3-10 Hz share of the variance of ``q - q_d``
    w_fraction : float -- 3-10 Hz share of the variance of ``w``
    w_crossings_per_s : float -- crossings of eq. 17's mid value ``l2`` per second
    """

    error_fraction: dict[str, float]
    w_fraction: float
    w_crossings_per_s: float

    @property
    def met(self) -> bool:
        return (max(self.error_fraction.values()) <= RIPPLE_MAX_FRACTION
                and self.w_fraction <= RIPPLE_MAX_FRACTION
                and self.w_crossings_per_s <= W_CROSSINGS_MAX_PER_S)


def ripple(traces: Sequence[Trace], w_mid: float, band: tuple[float, float] = RIPPLE_BAND_HZ
           ) -> Ripple:
    """Goal 3: band shares (variance-weighted over the live stretches) and ``w`` chatter.

    Parameters
    ----------
    traces : sequence of Trace
    w_mid : float -- the middle of ``w``'s range (``WeightingFunction.l2``)
    band : (float, float), Hz
    """
    names = traces[0].joint_names
    e_in = np.zeros(len(names))
    e_tot = np.zeros(len(names))
    w_in = w_tot = 0.0
    cross = dur = 0.0
    for tr in traces:
        fs = tr.fs
        for sl in _live_runs(tr.hold, int(2 * fs)):  # at least 2 s: 0.5 Hz resolution
            e = tr.q[sl] - tr.q_d[sl]
            var = e.var(axis=0)
            e_in += band_fraction(e, fs, band) * var * e.shape[0]
            e_tot += var * e.shape[0]
            w = tr.w[sl]
            wv = float(w.var())
            w_in += float(band_fraction(w, fs, band)) * wv * w.size
            w_tot += wv * w.size
            d = float(tr.t[sl][-1] - tr.t[sl][0])
            cross += mid_crossings_per_s(w, tr.t[sl], w_mid) * d
            dur += d
    frac = np.where(e_tot > 0, e_in / np.where(e_tot > 0, e_tot, 1.0), 0.0)
    return Ripple({j: float(v) for j, v in zip(names, frac, strict=True)},
                  float(w_in / w_tot) if w_tot > 0 else 0.0,
                  float(cross / dur) if dur > 0 else 0.0)


# ----------------------------------------------------------------------------- goal 1
@dataclass(frozen=True)
class Tracking:
    """Goal 1: RMS(z) / RMS(q_d'), pooled over the joints (z of eq. 18).

    Attributes
    ----------
    truth, truth_low : float -- from the simulator's truth, broadband and 0-2 Hz
    estimate, estimate_low : float -- from the measured state and ``tau_e_hat``
    """

    truth: float
    truth_low: float
    estimate: float
    estimate_low: float

    @property
    def met(self) -> bool:
        return self.truth <= TRACKING_MAX_BROADBAND and self.truth_low <= TRACKING_MAX_LOW


def impedance_vector(q: Any, qd: Any, q_d: Any, qd_d: Any, tau_e: Any, w: Any,
                     damping: Any, stiffness: Any) -> FloatArray:
    """``z = q' - q_r'`` of eq. 18, ``q_r' = q_d' - C_d^-1 K_d (q - q_d) + C_d^-1 tau_e / w``.

    Parameters
    ----------
    q, qd, q_d, qd_d, tau_e : array_like, shape (m, n) -- rad, rad/s, Nm
    w : array_like, shape (m,)
    damping, stiffness : float or array_like, shape (n,) -- ``C_d`` (Nm s/rad), ``K_d``
        (Nm/rad) of eq. 16

    Returns
    -------
    ndarray, shape (m, n), rad/s
    """
    cd, kd = np.asarray(damping, dtype=float), np.asarray(stiffness, dtype=float)
    qr = (np.asarray(qd_d) - kd / cd * (np.asarray(q) - np.asarray(q_d))
          + np.asarray(tau_e) / (cd * np.asarray(w, dtype=float)[:, None]))
    return np.asarray(qd, dtype=float) - qr


def impedance_tracking(traces: Sequence[Trace], damping: Any, stiffness: Any,
                       low_hz: float = TRACKING_LOW_HZ) -> Tracking:
    """Goal 1 over the live stretches of ``traces`` (pooled sums of squares)."""
    acc = np.zeros(6)  # z_true^2, z_true_low^2, z_est^2, z_est_low^2, qd_d^2, qd_d_low^2
    for tr in traces:
        fs = tr.fs
        for sl in _live_runs(tr.hold, int(2 * fs)):
            zt = impedance_vector(tr.q_true[sl], tr.qd_true[sl], tr.q_d[sl], tr.qd_d[sl],
                                  tr.tau_e_true[sl], tr.w[sl], damping, stiffness)
            ze = impedance_vector(tr.q[sl], tr.qd[sl], tr.q_d[sl], tr.qd_d[sl],
                                  tr.tau_e_hat[sl], tr.w[sl], damping, stiffness)
            v = tr.qd_d[sl]
            for k, x in enumerate((zt, ze, v)):
                acc[2 * k] += float(np.sum(x ** 2))
                acc[2 * k + 1] += float(np.sum(lowpass(x, fs, low_hz) ** 2))
    den, den_low = max(acc[4], 1e-300), max(acc[5], 1e-300)
    return Tracking(math.sqrt(acc[0] / den), math.sqrt(acc[1] / den_low),
                    math.sqrt(acc[2] / den), math.sqrt(acc[3] / den_low))


# ----------------------------------------------------------------------------- goal 2
@dataclass(frozen=True)
class ObserverAccuracy:
    """Goal 2: observer error over the first session's true-torque RMS.

    Attributes
    ----------
    pooled, pooled_moving : float -- over every joint; on every / on moving samples
    per_joint, per_joint_moving : dict joint -> float
    j1_abs_nm : float -- RMS error of the first joint, Nm
    """

    pooled: float
    pooled_moving: float
    per_joint: dict[str, float]
    per_joint_moving: dict[str, float]
    j1_abs_nm: float

    def met(self, joints: Sequence[str] = ("J2", "J4")) -> bool:
        return (self.pooled <= OBSERVER_MAX and self.pooled_moving <= OBSERVER_MAX_MOVING
                and all(self.per_joint[j] <= OBSERVER_MAX for j in joints)
                and all(self.per_joint_moving[j] <= OBSERVER_MAX_MOVING for j in joints)
                and self.j1_abs_nm <= OBSERVER_J1_MAX_NM)


def true_torque_rms(traces: Sequence[Trace]) -> tuple[float, FloatArray]:
    """Pooled and per-joint RMS of the true interaction torque outside holds, Nm (the
    denominator of :func:`observer_accuracy`, from the patient's first session)."""
    x = np.concatenate([tr.tau_e_true[~tr.hold] for tr in traces])
    return float(np.sqrt(np.mean(x ** 2))), np.sqrt(np.mean(x ** 2, axis=0))


def observer_accuracy(traces: Sequence[Trace], reference: tuple[float, Any],
                      moving_rad_s: float = MOVING_RAD_S) -> ObserverAccuracy:
    """Goal 2 outside holds; ``reference`` is :func:`true_torque_rms` of the first session.

    Moving samples: the joint's true ``|q'|`` above ``moving_rad_s`` (per joint; pooled
    over the joint-samples that move).
    """
    names = traces[0].joint_names
    err = np.concatenate([(tr.tau_e_hat - tr.tau_e_true)[~tr.hold] for tr in traces])
    mov = np.concatenate([np.abs(tr.qd_true[~tr.hold]) > moving_rad_s for tr in traces])
    ref_all, ref_j = float(reference[0]), np.asarray(reference[1], dtype=float)
    rms_j = np.sqrt(np.mean(err ** 2, axis=0))
    mov_j = np.array([np.sqrt(np.mean(err[mov[:, j], j] ** 2)) if mov[:, j].any() else 0.0
                      for j in range(len(names))])
    e_mov = err[mov]
    return ObserverAccuracy(
        pooled=float(np.sqrt(np.mean(err ** 2)) / ref_all),
        pooled_moving=float(np.sqrt(np.mean(e_mov ** 2)) / ref_all) if e_mov.size else 0.0,
        per_joint={j: float(v) for j, v in zip(names, rms_j / ref_j, strict=True)},
        per_joint_moving={j: float(v) for j, v in zip(names, mov_j / ref_j, strict=True)},
        j1_abs_nm=float(rms_j[0]))


# ----------------------------------------------------------------------------- goal 4
def forecast_pairs(forecast: Any) -> tuple[FloatArray, FloatArray]:
    """The MPC's predicted change of its score over the forecast's lead and the change that
    followed.

    Parameters
    ----------
    forecast : array_like, shape (k, 5)
        Rows ``(t, t_ref, lead_s, s_hat, s_hat_pred)`` per solved MPC tick of one
        repetition (:data:`exocli.runtime.planner.FORECAST_FIELDS`;
        ``RepetitionLog.score_forecast``, or the ``/mpc/score_forecast`` channel of a
        session file; ``s_hat`` is the score the MPC models, eq. 9, low-passed and
        compressed).

    Returns
    -------
    (predicted, actual) : ndarray, shape (m,) each
        ``s_hat_pred(k) - s_hat(k)`` and ``s_hat(k + lead) - s_hat(k)`` over the ticks whose
        reference clock ``t_ref + lead_s`` was also a solved MPC tick (a hold freezes the
        clock: the ticks are matched on the reference clock, to the microsecond).
    """
    a = np.asarray(forecast, dtype=float).reshape(-1, 5)
    at = {round(tr * 1e6): sh for tr, sh in zip(a[:, 1].tolist(), a[:, 3].tolist(),
                                                   strict=True)}
    pred, act = [], []
    for _, tr, lead, sh, sp in a.tolist():
        later = at.get(round((tr + lead) * 1e6))
        if later is not None:
            pred.append(sp - sh)
            act.append(later - sh)
    return np.asarray(pred, dtype=float), np.asarray(act, dtype=float)


def correlation(x: Any, y: Any) -> float:
    """Pearson correlation of two samples (NaN for fewer than 3 pairs or a constant one)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.size < 3 or np.std(x) == 0 or np.std(y) == 0:
        return math.nan
    return float(np.corrcoef(x, y)[0, 1])


def score_forecast_correlation(forecasts: Any) -> float:
    """Goal 4: correlation of the MPC's predicted score change over its horizon with the
    actual one, pooled over repetitions.

    Parameters
    ----------
    forecasts : ndarray, shape (k, 5), or a sequence of them (one per repetition)
        :func:`forecast_pairs`' rows.

    Returns
    -------
    float
        Pearson correlation of the pooled :func:`forecast_pairs` (NaN if fewer than 3).
    """
    one = isinstance(forecasts, np.ndarray) and forecasts.ndim == 2
    reps = [forecasts] if one else list(forecasts)
    pairs = [forecast_pairs(f) for f in reps]
    return correlation(np.concatenate([p for p, _ in pairs] or [np.zeros(0)]),
                       np.concatenate([a for _, a in pairs] or [np.zeros(0)]))


# ----------------------------------------------------------------------------- goal 5
@dataclass(frozen=True)
class HoldQuality:
    """Goal 5 on one or more repetitions.

    Attributes
    ----------
    hold_s : float -- time in a hold, s
    saturation_events : int -- ``torque_limit`` events during a hold, not towards a limit
    towards_limit_events : int -- those excused: the joint within ``2 * margin`` of a range
        edge and its velocity pointing there
    max_abs_tau_e_nm : dict joint -> float -- largest true ``|tau_e|`` during a hold
    """

    hold_s: float
    saturation_events: int
    towards_limit_events: int
    max_abs_tau_e_nm: dict[str, float]

    def met(self, limit_nm: float = WEARER_TORQUE_LIMIT_NM) -> bool:
        return self.saturation_events == 0 and all(
            v < limit_nm for v in self.max_abs_tau_e_nm.values())


def hold_intervals(events: Sequence[dict[str, Any]], t_end: float) -> list[tuple[float, float]]:
    """``[(start, end), ...]`` of the holds (``hold_start`` / ``hold_end`` events), s."""
    out, start = [], None
    for e in sorted(events, key=lambda e: e["t"]):
        if e["kind"] == "hold_start" and start is None:
            start = float(e["t"])
        elif e["kind"] == "hold_end" and start is not None:
            out.append((start, float(e["t"])))
            start = None
    if start is not None:
        out.append((start, t_end))
    return out


def hold_quality(traces: Sequence[Trace], lower: Any, upper: Any, margin: float = 0.05
                 ) -> HoldQuality:
    """Goal 5: saturation during holds and the true interaction torque it leaves."""
    names = traces[0].joint_names
    lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    sat = towards = 0
    hold_s = 0.0
    peak = np.zeros(len(names))
    for tr in traces:
        dt = 1.0 / tr.fs if tr.t.size > 1 else 0.0
        hold_s += float(np.sum(tr.hold)) * dt
        if tr.hold.any():
            peak = np.maximum(peak, np.abs(tr.tau_e_true[tr.hold]).max(axis=0))
        spans = hold_intervals(tr.events, float(tr.t[-1]) + dt)
        for e in tr.events:
            if e["kind"] != "torque_limit" or e.get("joint") not in names:
                continue
            te = float(e["t"])
            if not any(a <= te <= b for a, b in spans):
                continue
            j = names.index(e["joint"])
            k = min(int(np.searchsorted(tr.t, te)), tr.t.size - 1)
            q, v = tr.q_true[k, j], tr.qd_true[k, j]
            if (q - lo[j] < 2 * margin and v < 0) or (hi[j] - q < 2 * margin and v > 0):
                towards += 1
            else:
                sat += 1
    return HoldQuality(hold_s, sat, towards,
                       {j: float(v) for j, v in zip(names, peak, strict=True)})


# ----------------------------------------------------------------------------- files
def traces_from_session(path: str | Path) -> list[Trace]:
    """The repetitions of a session file (``exo run-session`` / ``exo iterate``) as traces.

    Reads the validated joint state, the truth (``/sim/``), the adjusted reference, both
    interaction torques, ``w`` and the safety events; holds from ``hold_start`` /
    ``hold_end``.

    Raises
    ------
    DataError
        The file has no simulator truth (``/sim/joint_state``): a real robot's session.
    """
    from exocli.errors import DataError
    from exocli.mcapio import read_mcap

    topics = ("/robot/joint_state", "/sim/joint_state", "/plan/adjusted",
              "/robot/interaction_torque", "/sim/interaction_torque", "/grader/score",
              "/safety/events")
    f = read_mcap(path, topics=topics)
    if not f.messages.get("/sim/joint_state"):
        raise DataError("no /sim/joint_state: the closed-loop measures need the simulator's "
                        "truth (a session of exo run-session)", f.path)
    names = tuple(f.joint_names())

    def by_demo(topic: str, *keys: str) -> dict[int, dict[str, list[Any]]]:
        out: dict[int, dict[str, list[Any]]] = {}
        for _, m in f.messages.get(topic, []):
            d = out.setdefault(int(m["demo"]), {k: [] for k in ("t", *keys)})
            d["t"].append(float(m["t"]))
            for k in keys:
                d[k].append(m[k])
        return out

    js = by_demo("/robot/joint_state", "position", "velocity")
    sj = by_demo("/sim/joint_state", "position", "velocity")
    ad = by_demo("/plan/adjusted", "position", "velocity")
    te = by_demo("/robot/interaction_torque", "torque")
    tt = by_demo("/sim/interaction_torque", "torque")
    sc = by_demo("/grader/score", "w")
    ev: dict[int, list[dict[str, Any]]] = {}
    for _, m in f.messages.get("/safety/events", []):
        ev.setdefault(int(m["demo"]), []).append(dict(m))
    traces = []
    for k in sorted(js):
        t = np.asarray(js[k]["t"])
        n = min(len(t), *(len(src[k]["t"]) for src in (sj, ad, te, tt, sc) if k in src))
        events = ev.get(k, [])
        hold = np.zeros(n, dtype=bool)
        for a, b in hold_intervals(events, float(t[n - 1]) + 1.0):
            hold[(t[:n] >= a) & (t[:n] < b)] = True
        traces.append(Trace(
            t=t[:n], q=np.asarray(js[k]["position"])[:n], qd=np.asarray(js[k]["velocity"])[:n],
            q_true=np.asarray(sj[k]["position"])[:n], qd_true=np.asarray(sj[k]["velocity"])[:n],
            q_d=np.asarray(ad[k]["position"])[:n], qd_d=np.asarray(ad[k]["velocity"])[:n],
            tau_e_hat=np.asarray(te[k]["torque"])[:n],
            tau_e_true=np.asarray(tt[k]["torque"])[:n], w=np.asarray(sc[k]["w"])[:n],
            hold=hold, events=events, joint_names=names))
    return traces


def forecast_from_session(path: str | Path) -> list[FloatArray] | None:
    """The ``/mpc/score_forecast`` rows of a session file, one (k, 5) array per repetition
    (:func:`forecast_pairs`' layout); None when the file has no such channel (a session
    planned by a remote planner, ``exo serve``, or without the MPC)."""
    from exocli.mcapio import read_mcap

    f = read_mcap(path, topics=("/mpc/score_forecast",))
    msgs = f.messages.get("/mpc/score_forecast")
    if not msgs:
        return None
    out: dict[int, list[list[float]]] = {}
    for _, m in msgs:
        out.setdefault(int(m["demo"]), []).append(
            [m["t"], m["t_ref"], m["lead_s"], m["s_hat"], m["s_hat_pred"]])
    return [np.asarray(out[k], dtype=float) for k in sorted(out)]


def unsafe_fraction(path: str | Path, bound: float = SAFE_SCORE) -> float:
    """Share of a session's logged score samples (``/grader/score``) above ``bound``."""
    from exocli.mcapio import read_mcap

    f = read_mcap(path, topics=("/grader/score",), require=("/grader/score",),
                  hint="give a session of exo run-session")
    s = np.array([m["s"] for _, m in f.messages["/grader/score"]], dtype=float)
    return float(np.mean(s > bound))


@dataclass(frozen=True)
class ForecastQuality:
    """Goal 4's forecast measure on one profile's sessions.

    Attributes
    ----------
    profile : str
    sessions : int -- sessions with a forecast channel
    predicted, actual : ndarray, shape (m,) -- :func:`forecast_pairs`, pooled
    correlation : float -- Pearson correlation of the two (NaN below 3 pairs)
    """

    profile: str
    sessions: int
    predicted: FloatArray
    actual: FloatArray
    correlation: float

    @property
    def met(self) -> bool:
        return bool(self.correlation >= FORECAST_MIN_CORRELATION)


def forecast_quality(profile: str, sessions: Sequence[str | Path]) -> ForecastQuality | None:
    """:class:`ForecastQuality` of the sessions that carry ``/mpc/score_forecast`` (None
    when none does)."""
    pairs = []
    n = 0
    for p in sessions:
        reps = forecast_from_session(p)
        if reps is None:
            continue
        n += 1
        pairs += [forecast_pairs(r) for r in reps]
    if not n:
        return None
    pred = np.concatenate([a for a, _ in pairs])
    act = np.concatenate([b for _, b in pairs])
    return ForecastQuality(profile, n, pred, act, correlation(pred, act))


def forecast_figure(quality: Sequence[ForecastQuality]) -> Any:
    """Goal 4: the MPC's predicted change of its score over its horizon against the actual
    change, one panel per profile, the correlation in each title."""
    from exocli.figures import new_figure

    k = len(quality)
    cols = min(k, 2)
    rows = (k + cols - 1) // cols
    fig, ax = new_figure(rows, cols, figsize=(5.5 * cols, 4.2 * rows), squeeze=False)
    for a, q in zip(ax.ravel(), quality, strict=False):
        a.scatter(q.predicted, q.actual, s=4, alpha=0.35, lw=0)
        if q.predicted.size >= 2 and np.std(q.predicted) > 0:
            slope, icpt = np.polyfit(q.predicted, q.actual, 1)
            xs = np.array([q.predicted.min(), q.predicted.max()])
            a.plot(xs, slope * xs + icpt, "k--", lw=1,
                   label=f"least squares: actual = {slope:.3g} predicted + {icpt:.2f}")
            a.legend(fontsize=7, loc="upper left")
        a.axhline(0, color="0.6", lw=0.5)
        a.axvline(0, color="0.6", lw=0.5)
        a.set_title(f"{q.profile}: r = {q.correlation:.2f} (goal >= "
                    f"{FORECAST_MIN_CORRELATION:g}; {q.predicted.size} ticks, "
                    f"{q.sessions} session{'s' if q.sessions != 1 else ''})", fontsize=9)
        a.set_xlabel("predicted change of s_hat over the horizon")
        a.set_ylabel("actual change of s_hat")
        a.grid(alpha=0.3)
    for a in ax.ravel()[k:]:
        a.set_visible(False)
    fig.suptitle("Goal 4: the MPC's score model (eqs. 9-10), predicted vs actual")
    return fig


@dataclass(frozen=True)
class MPCOnOff:
    """Goal 4's comparison on one profile: the same trials with the MPC on and off.

    Attributes
    ----------
    profile : str
    trials : int
    on, off : float -- share of score samples above :data:`SAFE_SCORE`
    """

    profile: str
    trials: int
    on: float
    off: float

    @property
    def lower_with_mpc(self) -> bool:
        return self.on < self.off


def forecast_markdown(quality: Sequence[ForecastQuality], onoff: Sequence[MPCOnOff],
                      note: str) -> list[str]:
    """The report's section on goal 4 (lines of markdown); ``note`` says where the
    sessions come from."""
    lines = ["## The MPC's score model, and the MPC on vs off (issue #23, goal 4)", "", note,
             ""]
    if quality:
        lines += ["| profile | sessions | MPC ticks | correlation predicted / actual score "
                  "change | goal | met |", "|---|---|---|---|---|---|"]
        lines += [f"| {q.profile} | {q.sessions} | {q.predicted.size} | "
                  f"{q.correlation:.3f} | >= {FORECAST_MIN_CORRELATION:g} | "
                  f"{'yes' if q.met else 'no'} |" for q in quality]
    else:
        lines.append("No session carries `/mpc/score_forecast` (sessions planned by a remote "
                     "planner, `exo serve`, or without the MPC): the forecast is not measured.")
    if onoff:
        lines += ["", f"Share of the score samples outside the safe region (s > {SAFE_SCORE:g})"
                  ", the same trials with the MPC on and off:", "",
                  "| profile | trials | MPC on | MPC off | lower with the MPC |",
                  "|---|---|---|---|---|"]
        lines += [f"| {o.profile} | {o.trials} | {o.on:.3f} | {o.off:.3f} | "
                  f"{'yes' if o.lower_with_mpc else 'no'} |" for o in onoff]
    return [*lines, ""]


@dataclass(frozen=True)
class SessionGoals:
    """Every goal's measure on one session (:func:`session_goals`)."""

    ripple: Ripple
    tracking: Tracking
    observer: ObserverAccuracy
    hold: HoldQuality


def session_goals(traces: Sequence[Trace], first_rms: tuple[float, Any], *,
                  damping: Any, stiffness: Any, w_mid: float, lower: Any, upper: Any
                  ) -> SessionGoals:
    """Goals 1, 2, 3 and 5 on one session's traces (``first_rms``: :func:`true_torque_rms`
    of the patient's first session)."""
    return SessionGoals(ripple(traces, w_mid), impedance_tracking(traces, damping, stiffness),
                        observer_accuracy(traces, first_rms),
                        hold_quality(traces, lower, upper))


def run_goals(sessions: Sequence[str | Path], plant_path: str | Path | None = None
              ) -> list[SessionGoals]:
    """:func:`session_goals` of every session of a run, in order (the first is the
    observer's denominator), with the default impedance gains and weighting; empty when a
    session has no simulator truth."""
    from exocli.errors import DataError
    from exocli.impedance import ImpedanceParams, WeightingFunction
    from exocli.sim.params import load_plant

    plant = load_plant(plant_path)
    imp = ImpedanceParams()
    try:
        traces = [traces_from_session(p) for p in sessions]
    except DataError:  # no simulator truth (a real robot's sessions): nothing to measure
        return []
    first = true_torque_rms(traces[0])
    return [session_goals(tr, first, damping=imp.damping, stiffness=imp.stiffness,
                          w_mid=WeightingFunction().l2, lower=plant.lower, upper=plant.upper)
            for tr in traces]


def goals_figure(goals: Sequence[SessionGoals]) -> Any:
    """The closed-loop goals over the sessions of a run: impedance vector ``z`` (goal 1),
    observer error (goal 2), ripple and ``w`` chatter (goal 3), each with its goal line."""
    from exocli.figures import new_figure

    k = np.arange(1, len(goals) + 1)
    fig, ax = new_figure(2, 2, figsize=(11, 7), squeeze=False)
    a = ax[0, 0]
    a.plot(k, [g.tracking.truth for g in goals], "o-", ms=3, label="truth, broadband")
    a.plot(k, [g.tracking.truth_low for g in goals], "o-", ms=3, label="truth, 0-2 Hz")
    a.plot(k, [g.tracking.estimate for g in goals], "x--", ms=3, label="estimate, broadband")
    a.plot(k, [g.tracking.estimate_low for g in goals], "x--", ms=3, label="estimate, 0-2 Hz")
    a.axhline(TRACKING_MAX_BROADBAND, color="C0", ls=":", lw=1)
    a.axhline(TRACKING_MAX_LOW, color="C1", ls=":", lw=1)
    a.set_title("goal 1: RMS(z) / RMS(q_d') (eq. 18), pooled")
    a = ax[0, 1]
    a.plot(k, [g.observer.pooled for g in goals], "o-", ms=3, label="pooled")
    a.plot(k, [g.observer.pooled_moving for g in goals], "o-", ms=3, label="pooled, moving")
    for j in ("J2", "J4"):
        a.plot(k, [g.observer.per_joint.get(j, math.nan) for g in goals], ".--", label=j)
    a.axhline(OBSERVER_MAX, color="k", ls=":", lw=1)
    a.axhline(OBSERVER_MAX_MOVING, color="C1", ls=":", lw=1)
    a.set_title("goal 2: RMS(tau_e_hat - tau_e) / true RMS of session 1")
    a = ax[1, 0]
    a.plot(k, [max(g.ripple.error_fraction.values()) for g in goals], "o-", ms=3,
           label="q - q_d (worst joint)")
    a.plot(k, [g.ripple.w_fraction for g in goals], "o-", ms=3, label="w")
    a.axhline(RIPPLE_MAX_FRACTION, color="k", ls=":", lw=1)
    a.set_title("goal 3: share of the variance in 3-10 Hz")
    a = ax[1, 1]
    a.plot(k, [g.ripple.w_crossings_per_s for g in goals], "o-", ms=3,
           label="w crossings of l2 per s")
    a.axhline(W_CROSSINGS_MAX_PER_S, color="k", ls=":", lw=1)
    a.set_title("goal 3: chatter of w")
    for a in ax.ravel():
        a.set_xlabel("session")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("Closed-loop quality over the run (issue #23's goals; dotted: the goals)")
    return fig


def _span(values: Sequence[float]) -> str:
    v = np.asarray(values, dtype=float)
    return f"{np.median(v):.3f} ({np.min(v):.3f}-{np.max(v):.3f})"


def goals_markdown(goals: Sequence[SessionGoals]) -> list[str]:
    """The report's section on the closed-loop goals (lines of markdown)."""
    if not goals:
        return []
    n = len(goals)

    def met(pred: Any) -> str:
        return f"{sum(bool(pred(g)) for g in goals)} of {n}"

    tk = [g.tracking for g in goals]
    ob = [g.observer for g in goals]
    rp = [g.ripple for g in goals]
    hq = [g.hold for g in goals]
    holds = [h for h in hq if h.hold_s > 0]

    def j24_met(g: SessionGoals) -> bool:
        return max(g.observer.per_joint["J2"], g.observer.per_joint["J4"]) <= OBSERVER_MAX
    lines = [
        "## Closed-loop quality (issue #23)", "",
        f"Median (min-max) over the {n} sessions of the run; holds left out except in goal "
        "5 (`exocli.closed_loop_metrics`).", "",
        "| goal | measure | sessions | goal value | met in |", "|---|---|---|---|---|",
        f"| 1 impedance tracking | RMS(z) / RMS(q_d') truth, broadband | "
        f"{_span([t.truth for t in tk])} | <= {TRACKING_MAX_BROADBAND} | "
        f"{met(lambda g: g.tracking.truth <= TRACKING_MAX_BROADBAND)} |",
        f"| | truth, 0-{TRACKING_LOW_HZ:g} Hz | {_span([t.truth_low for t in tk])} | "
        f"<= {TRACKING_MAX_LOW} | {met(lambda g: g.tracking.truth_low <= TRACKING_MAX_LOW)} |",
        f"| | estimate, broadband / 0-{TRACKING_LOW_HZ:g} Hz | {_span([t.estimate for t in tk])}"
        f" / {_span([t.estimate_low for t in tk])} | (reported) | |",
        f"| 2 observer | pooled, over session 1's true RMS | {_span([o.pooled for o in ob])} | "
        f"<= {OBSERVER_MAX} | {met(lambda g: g.observer.pooled <= OBSERVER_MAX)} |",
        f"| | J2 / J4 | {_span([o.per_joint['J2'] for o in ob])} / "
        f"{_span([o.per_joint['J4'] for o in ob])} | <= {OBSERVER_MAX} | "
        f"{met(j24_met)} |",
        f"| | pooled, moving samples | {_span([o.pooled_moving for o in ob])} | "
        f"<= {OBSERVER_MAX_MOVING} | "
        f"{met(lambda g: g.observer.pooled_moving <= OBSERVER_MAX_MOVING)} |",
        f"| | J1 absolute [Nm] | {_span([o.j1_abs_nm for o in ob])} | "
        f"<= {OBSERVER_J1_MAX_NM} | {met(lambda g: g.observer.j1_abs_nm <= OBSERVER_J1_MAX_NM)} |",
        f"| 3 no ripple | 3-10 Hz share of q - q_d, worst joint | "
        f"{_span([max(r.error_fraction.values()) for r in rp])} | <= {RIPPLE_MAX_FRACTION} | "
        f"{met(lambda g: max(g.ripple.error_fraction.values()) <= RIPPLE_MAX_FRACTION)} |",
        f"| | 3-10 Hz share of w | {_span([r.w_fraction for r in rp])} | "
        f"<= {RIPPLE_MAX_FRACTION} | {met(lambda g: g.ripple.w_fraction <= RIPPLE_MAX_FRACTION)} |",
        f"| | w crossings of its mid value per s | {_span([r.w_crossings_per_s for r in rp])} | "
        f"<= {W_CROSSINGS_MAX_PER_S:g} | "
        f"{met(lambda g: g.ripple.w_crossings_per_s <= W_CROSSINGS_MAX_PER_S)} |",
        f"| 5 gentle holds | sessions with a hold | {len(holds)} | | |"]
    if holds:
        lines.append(
            f"| | saturation events in holds / max true \\|tau_e\\| in a hold [Nm] | "
            f"{sum(h.saturation_events for h in holds)} / "
            f"{max(max(h.max_abs_tau_e_nm.values()) for h in holds):.2f} | 0 / < "
            f"{WEARER_TORQUE_LIMIT_NM:g} | {sum(h.met() for h in holds)} of {len(holds)} |")
    lines += ["", "Goal 4 (the MPC's score model, the MPC on vs off) has its own section.", ""]
    return lines
